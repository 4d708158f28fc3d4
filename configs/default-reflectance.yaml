# Ablation (issue 12's input channel): configs/default.yaml with the last BEV channel the mean reflectance
# of a cell's points instead of their log-count density; everything else the same (world, schedule,
# augmentation with its reflectance gain and noise). Measured like the shipped pre-training, on the shipped
# default's world (data/kitti64 as scripts/make_default_model.sh writes it):
#   WORLD=data/kitti64 bash scripts/pretrain_candidate.sh glass-refl configs/default-reflectance.yaml
#   WORLD=data/kitti64 CONFIG=configs/finetune-real-reflectance.yaml bash scripts/adapt_candidate.sh glass-refl
base: default.yaml
name: default-reflectance
geometry: {intensity_channel: reflectance}
