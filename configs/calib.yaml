# The calibration-loss twin of configs/default.yaml for Table I (paper Sec. III-C): same data, grid,
# network, augmentation, schedule and seed; phase 2 adds lambda * |sigma^2 - (y - u)^2| (Eq. 5). lambda = 5
# balances its gradient against the attenuation term's at the variances the earlier default reached
# (sigma^2 ~ 0.02-0.1 in normalised units); the paper does not publish its lambda.
name: calib
geometry: {x_min: 0.0, x_max: 70.4, y_min: -32.0, y_max: 32.0, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.25, downsample: 4, intensity_channel: density}
width: 0.5
blocks: [2, 3, 3, 2]
batch_size: 2
epochs_plain: 3
epochs_attenuated: 2
lr: 0.01
lr_attenuated: 0.002
momentum: 0.9
weight_decay: 0.0001
calib_weight: 5.0
# standard LiDAR augmentation: mirror, rotation about the sensor, scaling, point and beam dropout
augment: {rotation: 0.39, scale: [0.95, 1.05], point_dropout: 0.1, beam_dropout: 4, beam_step_deg: 0.4,
          reflectance_gain: 0.1, reflectance_noise: 0.02}
val_frames: 100
workers: 1
threads: 1  # one core for the network, one for the augmenting loader worker
seed: 0
