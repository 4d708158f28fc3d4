# Ablation (issue 12's input channel): configs/default.yaml with the last BEV channel the mean reflectance
# of a cell's points instead of their log-count density; everything else the same (world, schedule,
# augmentation with its reflectance gain and noise). Measured like the shipped pre-training:
#   bash scripts/pretrain_candidate.sh glass-refl configs/default-reflectance.yaml -- \
#       --set "building_setback=(0.0, 3.0)" --set yard_fence=0 --set "yard_bushes=(0, 0)" --set traffic=0.7
#   CONFIG=configs/finetune-real-reflectance.yaml bash scripts/adapt_candidate.sh glass-refl
base: default.yaml
name: default-reflectance
geometry: {intensity_channel: reflectance}
