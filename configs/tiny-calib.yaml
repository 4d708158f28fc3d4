# The calibration-loss twin of tiny.yaml (calidet reproduce --quick): only name and calib_weight differ.
name: tiny-calib
geometry: {x_min: 0.0, x_max: 25.6, y_min: -12.8, y_max: 12.8, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.5, downsample: 4}
width: 0.25
blocks: [1, 1, 1, 1]

batch_size: 2
epochs_plain: 4
epochs_attenuated: 1
lr: 0.02
warmup_iters: 0
lr_attenuated: 0.005
max_frames: 8
val_frames: 4
workers: 0
calib_weight: 5.0
# smoke runs learn a few frames in seconds: no augmentation (tests/test_augment.py covers it)
augment: false
