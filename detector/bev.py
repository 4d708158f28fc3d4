"""The BEV encoder: points to the PIXOR input tensor. Training and the service both call :func:`encode_bev`."""

from __future__ import annotations

import threading

import numpy as np

from .geometry import DENSITY_SATURATION, BEVGeometry
from .jit import kernel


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


_NONE, _DENSITY, _REFLECTANCE = 0, 1, 2  # the kernel's intensity modes


@kernel
def _encode_kernel(points, out, dirty, f, ok, idx, cells, counts, sums, table, lo, hi, res, dims, mode):  # noqa: ANN001, ANN202
    """The BEV pass of :class:`BEVEncoder` over ``points`` (float32 (N, >= 3), C-contiguous) into the
    flat tensor ``out``, clearing the flat indices ``dirty`` first. ``f``, ``idx``, ``cells`` are scratch
    of N or more (``idx`` and ``cells`` int32); ``counts`` (int32) and ``sums`` (float64) one per cell, all zero, and zero again on
    return. Returns (points in the box, kept points: ``idx[:kept]`` are the indices set to 1)."""
    n = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    nxy = nx * ny
    ny32, nxy32 = np.int32(ny), np.int32(nxy)
    for j in range(dirty.shape[0]):
        out[dirty[j]] = 0.0
    x, y, z = f[0], f[1], f[2]
    for i in range(n):  # one transposing copy: every loop below runs on contiguous rows (SIMD)
        x[i] = points[i, 0]
        y[i] = points[i, 1]
        z[i] = points[i, 2]
    in_box = 0  # x_min <= x < x_max, and so for y and z: the points the service reports in range
    for i in range(n):
        in_x = (x[i] >= lo[0]) & (x[i] < hi[0])
        in_box += in_x & (y[i] >= lo[1]) & (y[i] < hi[1]) & (z[i] >= lo[2]) & (z[i] < hi[2])
    # the cell coordinates in float32, as encode_bev computes them: (v - min) / resolution
    for i in range(n):
        x[i] = (x[i] - lo[0]) / res[0]
    for i in range(n):
        y[i] = (y[i] - lo[1]) / res[1]
    for i in range(n):
        z[i] = (z[i] - lo[2]) / res[2]
    fx, fy, fz = np.float32(nx), np.float32(ny), np.float32(nz)
    top_x, top_y, top_z = np.float32(nx - 1), np.float32(ny - 1), np.float32(nz - 1)
    for i in range(n):  # floor(v) in [0, n) is v in [0, n), where the truncating cast is the floor
        u, v, w = x[i], y[i], z[i]
        ok[i] = (u >= 0) & (u < fx) & (v >= 0) & (v < fy) & (w >= 0) & (w < fz)
        # clamped (NaN to 0) before the cast, so a dropped row casts a defined value; int32 (the
        # tensor's size is checked to fit) keeps this loop in SIMD registers
        cell = np.int32(min(u if u > 0 else np.float32(0), top_x)) * ny32 + np.int32(
            min(v if v > 0 else np.float32(0), top_y)
        )
        cells[i] = cell
        idx[i] = np.int32(min(w if w > 0 else np.float32(0), top_z)) * nxy32 + cell
    kept = 0
    for i in range(n):
        if ok[i]:
            out[idx[i]] = 1.0
            counts[cells[i]] += 1
            idx[kept] = idx[i]
            kept += 1
    base = nz * nxy
    if mode == 1:  # density: through the table of its values, counts past its end clipped to the last
        last = table.shape[0] - 1
        for c in range(nxy):
            out[base + c] = table[min(counts[c], last)]
            counts[c] = 0
    elif mode == 2:  # reflectance: the cell's mean, summed in float64 in point order (as np.bincount)
        has_refl = points.shape[1] > 3
        if has_refl:
            for i in range(n):
                if ok[i]:
                    sums[cells[i]] += np.float64(points[i, 3])
        for c in range(nxy):
            k = counts[c]
            out[base + c] = np.float32(sums[c] / k) if (k > 0) & has_refl else np.float32(0)
            counts[c] = 0
            sums[c] = 0.0
    else:
        for i in range(n):
            if ok[i]:
                counts[cells[i]] = 0
    return in_box, kept


class BEVEncoder:
    """:func:`encode_bev` for the service's hot path, with the same result bit for bit, as one compiled
    pass (numba; :func:`_encode_kernel`): the cell coordinates in float32 with the same operations,
    written into a tensor the caller owns (a batch row that goes to onnxruntime as is: no stack, no
    fresh pages), clearing only the cells a previous call set. Scratch comes from a small free-list,
    so concurrent calls (the service's worker threads; the kernel releases the GIL) never share it.
    :meth:`encode` also counts the points in the geometry's box, as the service reports them."""

    def __init__(self, geom: BEVGeometry) -> None:
        self.geom = geom
        self.nx, self.ny, self.nz = geom.nx, geom.ny, geom.n_slices
        counts = np.arange(DENSITY_SATURATION + 2)  # 0 .. 65: min(1, .) is 1 from 63 on
        self._density = np.minimum(np.log1p(counts) / np.log(DENSITY_SATURATION), 1.0).astype(np.float32)
        self._lo = np.array([geom.x_min, geom.y_min, geom.z_min], np.float32)
        self._hi = np.array([geom.x_max, geom.y_max, geom.z_max], np.float32)
        self._res = np.array([geom.resolution, geom.resolution, geom.z_resolution], np.float32)
        self._dims = np.array([self.nx, self.ny, self.nz], np.int64)
        if geom.channels * self.nx * self.ny >= 2**31 or max(self.nx, self.ny, self.nz) > 2**24:
            # int32 flat indices, and cell counts that float32 holds exactly (the cell tests compare in it)
            raise ValueError(f"geometry: a {geom.input_shape} grid is too large for the compiled BEV pass")
        self._mode = {"none": _NONE, "density": _DENSITY, "reflectance": _REFLECTANCE}[geom.intensity_channel]
        self._scratch: list[dict[str, np.ndarray]] = []
        self._lock = threading.Lock()

    def _take(self, n: int) -> dict[str, np.ndarray]:
        with self._lock:
            for i, s in enumerate(self._scratch):
                if len(s["idx"]) >= n:
                    return self._scratch.pop(i)
        size, cells = max(n, 1 << 17), self.nx * self.ny
        return {
            "f": np.empty((3, size), np.float32),
            "ok": np.empty(size, np.bool_),
            "idx": np.empty(size, np.int32),
            "cells": np.empty(size, np.int32),
            "counts": np.zeros(cells, np.int32),
            "sums": np.zeros(cells, np.float64),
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
        nz = self.nz
        # the kernel checks no bounds: what it is handed must be what it assumes
        if out.shape != self.geom.input_shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {self.geom.input_shape}")
        if points.ndim != 2 or points.shape[1] < 3:
            raise ValueError(f"points must have shape (N, >= 3), got {points.shape}")
        flat_out = out.reshape(-1)
        if dirty is True:
            out[:nz].fill(0.0)
        if dirty is None or dirty is True or dirty is False:
            dirty = _NO_INDICES
        n = len(points)
        if n == 0:
            flat_out[dirty] = 0.0
            if self._mode != _NONE:
                out[nz].fill(0.0)
            return 0, np.zeros(0, np.int64)
        p = np.ascontiguousarray(points, np.float32)
        s = self._take(n)
        try:
            in_box, kept = _encode_kernel(
                p, flat_out, np.asarray(dirty, np.int64), s["f"], s["ok"], s["idx"], s["cells"], s["counts"],
                s["sums"], self._density, self._lo, self._hi, self._res, self._dims, self._mode,
            )  # fmt: skip
            flat = s["idx"][:kept].astype(np.int64)
        except BaseException:
            s = None  # a kernel stopped half-way may leave counts or sums non-zero: drop them
            raise
        finally:
            if s is not None:
                self._give(s)
        return int(in_box), flat


_NO_INDICES = np.zeros(0, np.int64)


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
