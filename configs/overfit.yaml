# Overfit a couple of frames (tests): the model must then find their cars.
name: overfit
geometry: {x_min: 0.0, x_max: 25.6, y_min: -12.8, y_max: 12.8, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.5, downsample: 4}
width: 0.25
blocks: [1, 1, 1, 1]
batch_size: 2
epochs_plain: 120
epochs_attenuated: 0
lr: 0.02
warmup_iters: 10
max_frames: 2
val_frames: 0
workers: 0
