# The calibration-loss twin of sweep.yaml (lambda 5, seed 0): with it, `calidet reproduce --baseline
# configs/sweep.yaml --calib configs/sweep-calib.yaml --runs runs/sweep` reuses two of the sweep's runs.
base: sweep.yaml
name: sweep-calib
calib_weight: 5.0
