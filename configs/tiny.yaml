# A tiny config: trains end to end in CI in a minute or two (small grid, narrow layers, few frames).
name: tiny
# point density, not reflectance, as configs/default.yaml: kitti64's cars are dark to the laser and
# nuscenes32's are not, so a reflectance input learns a feature the other domain lacks
geometry: {x_min: 0.0, x_max: 25.6, y_min: -12.8, y_max: 12.8, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.5, downsample: 4, intensity_channel: density}
width: 0.25
blocks: [1, 1, 1, 1]

batch_size: 2
epochs_plain: 8
epochs_attenuated: 1
lr: 0.02
warmup_iters: 0
lr_attenuated: 0.005
max_frames: 8
val_frames: 4
workers: 0
# smoke runs learn a few frames in seconds: no augmentation (tests/test_augment.py covers it)
augment: false
