"""Torch-free tools over a model bundle: evaluate a split (AP by the KITTI protocol, ECE, coverage),
quantise to int8, write the model card. Training, the service's tests and the benchmarks share them."""
