# The shipped default model (models/default/): PIXOR with variance heads, pre-trained on the synthetic
# kitti64 world (the HDL-64E-like simulator measured in reports/realism), then fine-tuned on real KITTI
# frames (configs/finetune-real.yaml). Sized for this 2-core CPU: 0.2 m grid, 70.4 m x 64 m, half width, a
# shallower backbone than the published (3, 6, 6, 3): 0.25 s per training frame on one thread on an idle
# machine, 0.55 s on a busy one (measured), so the 19.5 k frame-iterations below take 1.5 to 3 h here
# (1 torch thread; 2 threads since 12-13 14:15: ~0.29 s per batch of 2). Validation AP still rose 7 points from epoch 5 to 6, hence 13 epochs.
# Data: calidet simulate --profile kitti64 --frames 3000 --seed 0 --out data/kitti64 (train: 1500 frames)
# Input: the last channel is point density, not reflectance: simulated reflectance matches the real
# histogram only in the aggregate (reports/realism), and a user's sensor may report another scale.
name: default
geometry: {x_min: 0.0, x_max: 70.4, y_min: -32.0, y_max: 32.0, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.25, downsample: 4, intensity_channel: density}
width: 0.5
blocks: [2, 3, 3, 2]
batch_size: 2
epochs_plain: 3
epochs_attenuated: 10
lr: 0.01
lr_attenuated: 0.002
lr_decay_epochs: [12]  # the last two epochs at a tenth of the rate
momentum: 0.9
weight_decay: 0.0001
calib_weight: 0.0
# standard LiDAR augmentation: mirror, rotation about the sensor, scaling, point and beam dropout
augment: {rotation: 0.39, scale: [0.95, 1.05], point_dropout: 0.1, beam_dropout: 4, beam_step_deg: 0.4,
          reflectance_gain: 0.1, reflectance_noise: 0.02}
# per-epoch validation on the recal half of val (disjoint from eval, which the reports score): val[:100]
# held 50 eval frames, so choices made by validation AP touched the frames the kitti64 figures come from
val_split: recal
val_frames: 100
workers: 1
threads: 2  # the loader worker takes ~7 % of a core: 2 torch threads train 1.45x faster here (1.18 -> 1.72 it/s)
seed: 0
