"""The BEV encoder: points to the PIXOR input tensor. Training and the service both call :func:`encode_bev`."""

from __future__ import annotations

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
