# Few-shot real adaptation of the simulation-pretrained default model (configs/default.yaml: same grid,
# input channels and network, which --init checks) on the 24 real KITTI frames of ImageSets/dev.txt, read
# in place from ../shared/data/real/kitti and never copied into the project.
#   calidet adapt --init runs/default/last.pt --real ../shared/data/real/kitti --out runs/real \
#       --mix-data data/kitti64
# runs two cross-fitted fine-tunes (ids sorted; dev[12:] -> predicts dev[:12], dev[:12] -> predicts dev[12:])
# for out-of-fold AP and calibration, then the shipped one on all 24 (runs/real/all/last.pt). The split
# specs below are what a single `calidet train --config ... --init ...` uses.
# Weights, normalisation and decoding come from the checkpoint; the optimizer is fresh. Phase 2 (loss
# attenuation) only, at a low rate, 20 epochs with strong augmentation. label_fov: camera makes the output
# pixels outside the left camera's view an ignore region (KITTI labels exist only there). mix_ratio 2.0
# adds twice as many random simulated frames to every epoch, against forgetting the simulated domain.
name: finetune-real
geometry: {x_min: 0.0, x_max: 70.4, y_min: -32.0, y_max: 32.0, z_min: -2.5, z_max: 1.0,
           resolution: 0.2, z_resolution: 0.25, downsample: 4, intensity_channel: density}
width: 0.5
blocks: [2, 3, 3, 2]
train_split: "dev[:16]"
val_split: "dev[16:]"
recal_split: "dev[16:]"
val_frames: 8
batch_size: 2
epochs_plain: 0
epochs_attenuated: 20
lr_attenuated: 0.0005  # 0.001 kept real AP (58.2) but cost kitti64 4 points (83.7; reports/default-mix2-lr001)
warmup_iters: 16
momentum: 0.9
weight_decay: 0.0001
calib_weight: 0.0
label_fov: camera
# strong augmentation (reflectance jitter is moot with the density channel, kept for reflectance models)
augment: {rotation: 0.39, scale: [0.9, 1.1], point_dropout: 0.2, beam_dropout: 6, beam_step_deg: 0.4,
          reflectance_gain: 0.3, reflectance_noise: 0.05}
mix_split: train
mix_ratio: 2.0  # 0.5 cost 7 points of kitti64 AP after the 3 + 10-epoch pre-training (reports/default-mix05)
workers: 1
threads: 2  # as configs/default.yaml
seed: 0
