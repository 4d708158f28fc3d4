# The shipped default model (models/default/): PIXOR with variance heads on synthetic kitti64.
# Sized for this 2-core CPU: 0.2 m grid, 70.4 m x 64 m, half width, a shallower backbone than the
# published (3, 6, 6, 3): 0.25 s per training frame instead of 0.41 s, so ~16 k frame-iterations fit in
# about 70 minutes. Data: calidet simulate --profile kitti64 --frames 4000 --seed 0 --out data/kitti64
name: default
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
calib_weight: 0.0
val_frames: 100
workers: 1
threads: 2
seed: 0
