# The calibration-loss twin of configs/default.yaml for Table I (paper Sec. III-C): same data, grid,
# network, augmentation, schedule and seed; phase 2 adds lambda * |sigma^2 - (y - u)^2| (Eq. 5). lambda = 5
# balances its gradient against the attenuation term's at the variances the earlier default reached
# (sigma^2 ~ 0.02-0.1 in normalised units); the paper does not publish its lambda.
base: default.yaml
name: calib
calib_weight: 5.0
