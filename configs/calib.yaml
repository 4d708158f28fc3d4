# The calibration-loss twin of configs/default.yaml for Table I (paper Sec. III-C): same data, grid,
# network, schedule and seed; phase 2 adds lambda * |sigma^2 - (y - u)^2| (Eq. 5). lambda = 5 balances its
# gradient against the attenuation term's at the variances this model reaches (sigma^2 ~ 0.02-0.1 in
# normalised units); the paper does not publish its lambda.
name: calib
geometry: {x_min: 0.0, x_max: 70.4, y_min: -32.0, y_max: 32.0, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.25, downsample: 4}
width: 0.5
blocks: [2, 3, 3, 2]
batch_size: 2
epochs_plain: 5
epochs_attenuated: 3
lr: 0.01
lr_attenuated: 0.002
momentum: 0.9
weight_decay: 0.0001
calib_weight: 5.0
val_frames: 100
workers: 1
threads: 2
seed: 0
