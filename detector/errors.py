"""Errors of the core. Each names the problem, so callers (CLI, service) can show it as it is."""


class DataFormatError(ValueError):
    """A point cloud, label or calibration file is malformed."""


class PointLimitExceeded(DataFormatError):
    """A point cloud declares or holds more points than the reader was allowed (found before parsing)."""

    def __init__(self, where: str, count: int | str, limit: int) -> None:
        super().__init__(f"{where}: {count} points, the limit is {limit}")
        self.limit = limit
