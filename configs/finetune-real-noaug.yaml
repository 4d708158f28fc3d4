# Ablation (issue 12's augmentation, measured in the real fine-tune): configs/finetune-real.yaml with
# every augmentation off (no mirror, rotation, scaling, point or beam dropout; the simulated mix frames
# too). Out-of-fold figures only, from a candidate pre-training's checkpoint:
#   calidet adapt --config configs/finetune-real-noaug.yaml --init runs/candidate-glass/last.pt \
#       --real ../shared/data/real/kitti --out runs/candidate-glass-real-noaug --mix-data data/kitti64-glass \
#       --folds-only
# and compare its adapt.json's out_of_fold with the same command's on configs/finetune-real.yaml.
name: finetune-real-noaug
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
# the fine-tune's augmentation settings kept, switched off as a whole
augment: {enabled: false, rotation: 0.39, scale: [0.9, 1.1], point_dropout: 0.2, beam_dropout: 6,
          beam_step_deg: 0.4, reflectance_gain: 0.3, reflectance_noise: 0.05}
mix_split: train
mix_ratio: 2.0  # 0.5 cost 7 points of kitti64 AP after the 3 + 10-epoch pre-training (reports/default-mix05)
workers: 1
threads: 2  # as configs/default.yaml
seed: 0
