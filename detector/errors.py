"""Errors of the core. Each names the problem, so callers (CLI, service) can show it as it is."""


class DataFormatError(ValueError):
    """A point cloud, label or calibration file is malformed."""
