# The calibration-loss sweep (benchmarks/lambda_sweep.py): a PIXOR small enough that 4 weights x 2 seeds
# train on one core of this machine in about two hours (~100-200 s per epoch under load). Same data, input
# and augmentation as configs/default.yaml on a third of its area (38.4 m x 38.4 m), a shallower backbone,
# 600 frames and a short schedule: 4 plain epochs, then 3 attenuated ones (no rate decay) where lambda acts.
name: sweep
geometry: {x_min: 0.0, x_max: 38.4, y_min: -19.2, y_max: 19.2, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.25, downsample: 4, intensity_channel: density}
width: 0.5
blocks: [1, 2, 2, 1]
batch_size: 2
epochs_plain: 4
epochs_attenuated: 3
lr: 0.01
lr_attenuated: 0.002
momentum: 0.9
weight_decay: 0.0001
calib_weight: 0.0
augment: {rotation: 0.39, scale: [0.95, 1.05], point_dropout: 0.1, beam_dropout: 4, beam_step_deg: 0.4,
          reflectance_gain: 0.1, reflectance_noise: 0.02}
max_frames: 600
val_frames: 0
workers: 1
threads: 1
seed: 0
