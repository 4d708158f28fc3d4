"""The BEV encoder: points to the PIXOR input tensor. Training and the service both call :func:`encode_bev`."""

from __future__ import annotations

import threading

import numpy as np

from .geometry import DENSITY_SATURATION, BEVGeometry


def encode_bev(points: np.ndarray, geom: BEVGeometry) -> np.ndarray:
    """Height-slice occupancy plus an intensity channel, float32 of shape ``geom.input_shape``.

    Channel ``k < n_slices`` is 1 where a point falls in slice ``k`` of a cell. The last channel, per
    ``geom.intensity_channel``, is the mean reflectance of the points of the cell's column within the z
    range, or their density ``min(1, log(1 + n) / log(64))``, (0 where it holds none), or absent.
    """
    nx, ny, nz = geom.nx, geom.ny, geom.n_slices
    out = np.zeros(geom.input_shape, dtype=np.float32)
    if len(points) == 0:
        return out
    p = np.asarray(points, dtype=np.float32)
    ix = np.floor((p[:, 0] - geom.x_min) / geom.resolution).astype(np.int64)
    iy = np.floor((p[:, 1] - geom.y_min) / geom.resolution).astype(np.int64)
    iz = np.floor((p[:, 2] - geom.z_min) / geom.z_resolution).astype(np.int64)
    keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
    ix, iy, iz = ix[keep], iy[keep], iz[keep]
    cell = ix * ny + iy
    out.reshape(len(out), -1)[iz, cell] = 1.0
    if geom.intensity_channel == "density":
        counts = np.bincount(cell, minlength=nx * ny)
        out[nz] = np.minimum(np.log1p(counts) / np.log(DENSITY_SATURATION), 1.0).reshape(nx, ny)
    elif geom.intensity_channel == "reflectance" and p.shape[1] > 3:
        counts = np.bincount(cell, minlength=nx * ny)
        sums = np.bincount(cell, weights=p[keep, 3], minlength=nx * ny)
        filled = counts > 0
        refl = out[nz].reshape(-1)
        refl[filled] = sums[filled] / counts[filled]
    return out


def encode_bev_naive(points: np.ndarray, geom: BEVGeometry) -> np.ndarray:
    """A per-point loop with the same result as :func:`encode_bev` (reflectance channel); the benchmark's
    reference."""
    nx, ny, nz = geom.nx, geom.ny, geom.n_slices
    out = np.zeros((nz + 1, nx, ny), dtype=np.float32)
    sums = np.zeros((nx, ny))
    counts = np.zeros((nx, ny))
    for x, y, z, r in np.asarray(points, dtype=np.float32)[:, :4]:
        i = int(np.floor((x - geom.x_min) / geom.resolution))
        j = int(np.floor((y - geom.y_min) / geom.resolution))
        k = int(np.floor((z - geom.z_min) / geom.z_resolution))
        if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
            out[k, i, j] = 1.0
            sums[i, j] += r
            counts[i, j] += 1
    filled = counts > 0
    out[nz][filled] = sums[filled] / counts[filled]
    return out


class BEVEncoder:
    """:func:`encode_bev` for the service's hot path, with the same result bit for bit: one transposing
    copy of x y z into reused scratch, then every step on contiguous rows; the cell tests in float32
    with the same operations (``floor(v) in [0, n)`` tested as ``v in [0, n)``, the cast truncating,
    which is the floor there), written into a tensor the caller owns (a batch row that goes to
    onnxruntime as is: no stack, no fresh pages), the density channel through a table of its possible
    values. Scratch comes from a small free-list, so concurrent calls (the service's worker threads)
    never share it. :meth:`encode` also counts the points in the geometry's box, as the service reports
    them, from the same copy."""

    def __init__(self, geom: BEVGeometry) -> None:
        self.geom = geom
        self.nx, self.ny, self.nz = geom.nx, geom.ny, geom.n_slices
        counts = np.arange(DENSITY_SATURATION + 2)  # 0 .. 65: min(1, .) is 1 from 63 on
        self._density = np.minimum(np.log1p(counts) / np.log(DENSITY_SATURATION), 1.0).astype(np.float32)
        self._scratch: list[dict[str, np.ndarray]] = []
        self._lock = threading.Lock()

    def _take(self, n: int) -> dict[str, np.ndarray]:
        with self._lock:
            for i, s in enumerate(self._scratch):
                if s["f"].shape[1] >= n:
                    return self._scratch.pop(i)
        size = max(n, 1 << 17)
        return {
            "f": np.empty((3, size), np.float32),
            "i": np.empty((3, size), np.int64),
            "m": np.empty((2, size), bool),
        }

    def _give(self, s: dict[str, np.ndarray]) -> None:
        with self._lock:
            if len(self._scratch) < 4:
                self._scratch.append(s)

    def encode(
        self, points: np.ndarray, out: np.ndarray, dirty: np.ndarray | bool | None = True
    ) -> tuple[int, np.ndarray]:
        """Encode ``points`` (float32 (N, >= 3), finite) into ``out`` (float32 ``geom.input_shape``,
        C-contiguous). ``dirty``: what ``out`` holds from before: ``None`` (all zeros), ``True``
        (anything: cleared whole) or the flat indices a previous call returned (only those cleared).
        Returns the number of points with ``x_min <= x < x_max`` (and so for y, z), as the service
        counts them, and the flat indices of ``out`` set to 1 (for the next ``dirty``)."""
        g = self.geom
        nx, ny, nz = self.nx, self.ny, self.nz
        flat_out = out.reshape(-1)
        if dirty is True:
            out[:nz].fill(0.0)
        elif dirty is not None and dirty is not False:
            flat_out[dirty] = 0.0
        n = len(points)
        if n == 0:
            if g.intensity_channel != "none":
                out[nz].fill(0.0)
            return 0, np.zeros(0, np.int64)
        p = points if points.dtype == np.float32 else np.asarray(points, np.float32)
        s = self._take(n)
        try:
            f, ints, m = s["f"][:, :n], s["i"][:, :n], s["m"][:, :n]
            np.copyto(f, p[:, :3].T)
            keep, tmp = m
            # points in the box, compared as the service always counted them
            np.greater_equal(f[0], g.x_min, out=keep)
            for k, lo, hi in ((0, None, g.x_max), (1, g.y_min, g.y_max), (2, g.z_min, g.z_max)):
                if lo is not None:
                    np.greater_equal(f[k], lo, out=tmp)
                    keep &= tmp
                np.less(f[k], hi, out=tmp)
                keep &= tmp
            in_range = int(np.count_nonzero(keep))
            # cell coordinates as encode_bev computes them: (v - min) / resolution in float32
            for k, lo, res, lim in (
                (0, g.x_min, g.resolution, nx),
                (1, g.y_min, g.resolution, ny),
                (2, g.z_min, g.z_resolution, nz),
            ):
                np.subtract(f[k], lo, out=f[k])
                np.divide(f[k], res, out=f[k])
                np.greater_equal(f[k], 0, out=tmp)
                if k == 0:
                    keep[:] = tmp
                else:
                    keep &= tmp
                np.less(f[k], lim, out=tmp)
                keep &= tmp
            with np.errstate(invalid="ignore"):  # rows outside the grid cast to garbage, then dropped
                np.copyto(ints, f, casting="unsafe")
            ix, iy, iz = ints
            ix *= ny
            ix += iy  # the cell, x-major
            iz *= nx * ny
            iz += ix  # the flat index into (slice, x, y)
            flat = iz[keep]
            flat_out[flat] = 1.0
            if g.intensity_channel == "density":  # counts past the table's end clip to its last (1.0)
                counts = np.bincount(ix[keep], minlength=nx * ny)
                self._density.take(counts, out=out[nz].reshape(-1), mode="clip")
            elif g.intensity_channel == "reflectance":
                refl = out[nz].reshape(-1)
                refl.fill(0.0)
                if p.shape[1] > 3:
                    cell = ix[keep]
                    counts = np.bincount(cell, minlength=nx * ny)
                    sums = np.bincount(cell, weights=p[keep, 3], minlength=nx * ny)
                    filled = counts > 0
                    refl[filled] = sums[filled] / counts[filled]
        finally:
            self._give(s)
        return in_range, flat


class BatchBuffers:
    """Reused input tensors for onnxruntime, ``(B, *shape)`` float32, each with what its rows hold
    (``dirty`` for :meth:`BEVEncoder.encode`: None for a fresh, all-zero row): a reused tensor keeps
    its pages (a fresh 6.7 MB np.zeros pays a page fault on every first touch, and a stack a copy). At
    most ``keep`` of each batch size up to ``max_batch`` are kept."""

    def __init__(self, shape: tuple[int, ...], keep: int = 2, max_batch: int = 2) -> None:
        self.shape = tuple(shape)
        self.keep, self.max_batch = keep, max_batch
        self._free: dict[int, list[tuple[np.ndarray, list]]] = {}
        self._lock = threading.Lock()

    def take(self, batch: int) -> tuple[np.ndarray, list]:
        with self._lock:
            free = self._free.get(batch)
            if free:
                return free.pop()
        return np.zeros((batch, *self.shape), np.float32), [None] * batch

    def give(self, arr: np.ndarray, dirty: list) -> None:
        if len(arr) > self.max_batch:
            return
        with self._lock:
            free = self._free.setdefault(len(arr), [])
            if len(free) < self.keep:
                free.append((arr, dirty))
