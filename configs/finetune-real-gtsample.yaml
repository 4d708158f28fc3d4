# Ablation (issue 12's ground-truth sampling, measured in the real fine-tune): configs/finetune-real.yaml
# with ground-truth sampling on (training/augment.py: up to 8 cars pasted per frame at their recorded pose,
# never overlapping a labelled or DontCare box; each dataset pastes from its own frames, so a fold's real
# frames take cars only from that fold's real training frames). Out-of-fold figures only:
#   calidet adapt --config configs/finetune-real-gtsample.yaml --init runs/default/last.pt \
#       --real ../shared/data/real/kitti --out runs/real-gtsample --mix-data data/kitti64 --folds-only
# and compare runs/real-gtsample/adapt.json's out_of_fold with runs/real/adapt.json's.
name: finetune-real-gtsample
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
          reflectance_gain: 0.3, reflectance_noise: 0.05,
          gt_sampling: 8, gt_database_frames: 200, gt_min_points: 20}
mix_split: train
mix_ratio: 2.0  # 0.5 cost 7 points of kitti64 AP after the 3 + 10-epoch pre-training (reports/default-mix05)
workers: 1
threads: 2  # as configs/default.yaml
seed: 0
