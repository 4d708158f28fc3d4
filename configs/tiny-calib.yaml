# The calibration-loss twin of tiny.yaml (calidet reproduce --quick): only name and calib_weight differ.
base: tiny.yaml
name: tiny-calib
calib_weight: 5.0
