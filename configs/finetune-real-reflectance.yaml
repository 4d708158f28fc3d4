# The real fine-tune (configs/finetune-real.yaml) of a reflectance-input pre-training
# (configs/default-reflectance.yaml): the same recipe, the geometry --init checks against the checkpoint.
base: finetune-real.yaml
name: finetune-real-reflectance
geometry: {intensity_channel: reflectance}
