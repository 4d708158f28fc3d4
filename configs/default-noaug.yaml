# Ablation (issue 12's augmentation, measured in the pre-training): configs/default.yaml with every
# augmentation off (no mirror, rotation, scaling, point or beam dropout, reflectance gain or noise);
# everything else the same (world, schedule, input channel). Measured like the shipped pre-training, on
# the shipped default's world (data/kitti64 as scripts/make_default_model.sh writes it), then the shipped
# real fine-tune (configs/finetune-real.yaml, its own augmentation on) from this checkpoint:
#   WORLD=data/kitti64 bash scripts/pretrain_candidate.sh glass-noaug configs/default-noaug.yaml
#   WORLD=data/kitti64 bash scripts/adapt_candidate.sh glass-noaug
base: default.yaml
name: default-noaug
augment: {enabled: false}
