"""calidet: calibrated probabilistic LiDAR object detection (the command-line entry point)."""

__version__ = "0.1.0"
