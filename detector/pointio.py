"""Point-cloud readers. Every reader returns float32 ``(N, 4)``: x, y, z, reflectance (0-1),
in the KITTI LiDAR frame, and raises :class:`DataFormatError` naming what is wrong with the input.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .errors import DataFormatError, PointLimitExceeded

_FLOATS_PER_POINT = {"kitti": 4, "nuscenes": 5, "xyz": 3}
RAW_FORMATS = tuple(_FLOATS_PER_POINT)  # raw float32 layouts a body may be sent in


def _finish(points: np.ndarray, where: str) -> np.ndarray:
    if points.shape[0] == 0:
        raise DataFormatError(f"{where}: the point cloud is empty")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DataFormatError(
            f"{where}: {int(bad.sum())} point(s) hold NaN or infinite values (first at row {int(np.argmax(bad))})"
        )
    return np.ascontiguousarray(points, dtype=np.float32)


def _check_limit(count: int, where: str, max_points: int | None) -> None:
    if max_points is not None and count > max_points:
        raise PointLimitExceeded(where, count, max_points)


def parse_raw(data: bytes, fmt: str, where: str = "body", max_points: int | None = None) -> np.ndarray:
    """Raw little-endian float32 rows: ``kitti`` (x y z r), ``nuscenes`` (x y z i ring), ``xyz``.

    ``max_points``: refuse (:class:`PointLimitExceeded`) a body of more points, before decoding it."""
    if fmt not in _FLOATS_PER_POINT:
        raise DataFormatError(f"{where}: unknown raw format {fmt!r} (expected one of kitti, nuscenes, xyz)")
    k = _FLOATS_PER_POINT[fmt]
    if len(data) == 0:
        raise DataFormatError(f"{where}: the point cloud is empty")
    if len(data) % (4 * k):
        raise DataFormatError(
            f"{where}: {len(data)} bytes is not a multiple of {4 * k} ({k} float32 per point for {fmt!r})"
        )
    _check_limit(len(data) // (4 * k), where, max_points)
    arr = np.frombuffer(data, dtype="<f4").reshape(-1, k)
    if fmt == "kitti":
        pts = arr
    elif fmt == "nuscenes":
        pts = nuscenes_to_kitti(arr)
    else:
        pts = np.concatenate([arr, np.zeros((len(arr), 1), np.float32)], axis=1)
    return _finish(pts, where)


def nuscenes_to_kitti(arr: np.ndarray) -> np.ndarray:
    """nuScenes LIDAR_TOP (x right, y forward, intensity 0-255) into the KITTI frame (x forward, y left)."""
    out = np.empty((len(arr), 4), np.float32)
    out[:, 0] = arr[:, 1]
    out[:, 1] = -arr[:, 0]
    out[:, 2] = arr[:, 2]
    out[:, 3] = arr[:, 3] / 255.0
    return out


def read_kitti_bin(path: str | Path) -> np.ndarray:
    path = Path(path)
    return parse_raw(path.read_bytes(), "kitti", str(path))


def read_nuscenes_bin(path: str | Path) -> np.ndarray:
    path = Path(path)
    return parse_raw(path.read_bytes(), "nuscenes", str(path))


def parse_npy(data: bytes, where: str = "npy", max_points: int | None = None) -> np.ndarray:
    """A ``.npy`` array of shape (N, 3) or (N, 4); object arrays are refused (no pickle).
    ``max_points`` is checked against the shape in the header, before the array is read."""
    if len(data) == 0:
        raise DataFormatError(f"{where}: the file is empty")
    if max_points is not None:
        shape = _npy_shape(data)
        if shape is not None and len(shape) >= 1:
            _check_limit(int(shape[0]), where, max_points)
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        raise DataFormatError(f"{where}: not a plain numeric .npy array ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - numpy raises several types on garbage
        raise DataFormatError(f"{where}: not a valid .npy file ({type(exc).__name__})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise DataFormatError(f"{where}: .npy must hold a numeric array")
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise DataFormatError(f"{where}: .npy must have shape (N, 3) or (N, 4), got {arr.shape}")
    arr = arr.astype(np.float32)
    if arr.shape[1] == 3:
        arr = np.concatenate([arr, np.zeros((len(arr), 1), np.float32)], axis=1)
    return _finish(arr, where)


def _npy_shape(data: bytes) -> tuple[int, ...] | None:
    """The shape an .npy header declares, or None when the header cannot be read (np.load will say why)."""
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, _ = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, _ = np.lib.format.read_array_header_2_0(f)
    except Exception:  # noqa: BLE001 - numpy raises several types on garbage
        return None
    return tuple(shape)


_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
}


def parse_pcd(data: bytes, where: str = "pcd", max_points: int | None = None) -> np.ndarray:
    """PCD v0.7, ``ascii`` or ``binary`` data; fields x y z and intensity when present.

    ``max_points``: a file whose header (POINTS, WIDTH x HEIGHT) or ascii data (its number of lines,
    counted before parsing) says more points is refused with :class:`PointLimitExceeded`. Ascii data is
    parsed a piece at a time, so a large file never holds the interpreter for long nor doubles in memory
    as one string."""
    if len(data) == 0:
        raise DataFormatError(f"{where}: the file is empty")
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise DataFormatError(f"{where}: header ends before a DATA line")
        try:
            line = data[offset:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataFormatError(f"{where}: header is not ASCII") from None
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
        if len(header) > 20:
            raise DataFormatError(f"{where}: header has no DATA line")
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS"):
        if key not in header:
            raise DataFormatError(f"{where}: header misses {key}")
    fields = header["FIELDS"]
    count = header.get("COUNT", ["1"] * len(fields))
    if not (len(header["SIZE"]) == len(header["TYPE"]) == len(count) == len(fields)):
        raise DataFormatError(f"{where}: FIELDS, SIZE, TYPE and COUNT disagree in length")
    if len(set(fields)) != len(fields):
        dup = sorted({f for f in fields if fields.count(f) > 1})
        raise DataFormatError(f"{where}: FIELDS names {', '.join(dup)} more than once")
    if any(c != "1" for c in count):
        raise DataFormatError(f"{where}: fields with COUNT > 1 are not supported")
    for name in ("x", "y", "z"):
        if name not in fields:
            raise DataFormatError(f"{where}: FIELDS has no {name!r}")
    try:
        n = int(header["POINTS"][0])
        sizes = [int(s) for s in header["SIZE"]]
    except (ValueError, IndexError):
        raise DataFormatError(f"{where}: POINTS and SIZE must be integers") from None
    if n < 0:
        raise DataFormatError(f"{where}: negative POINTS")
    if "WIDTH" in header and "HEIGHT" in header:
        try:
            wh = int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        except (ValueError, IndexError):
            raise DataFormatError(f"{where}: WIDTH and HEIGHT must be integers") from None
        _check_limit(wh, where, max_points)
        if wh != n:
            raise DataFormatError(f"{where}: WIDTH x HEIGHT is {wh}, POINTS says {n}")
    _check_limit(n, where, max_points)
    dtypes = []
    for name, t, s in zip(fields, header["TYPE"], sizes, strict=True):
        key = (t.upper(), s)
        if key not in _PCD_TYPES:
            raise DataFormatError(f"{where}: unsupported field type {t}{s} for {name!r}")
        dtypes.append((name, _PCD_TYPES[key]))
    mode = (header["DATA"] or [""])[0].lower()
    body = data[offset:]
    if mode == "binary":
        dt = np.dtype(dtypes)
        if len(body) < n * dt.itemsize:
            raise DataFormatError(
                f"{where}: binary data holds {len(body)} bytes, header promises {n * dt.itemsize}"
            )
        rec = np.frombuffer(body[: n * dt.itemsize], dtype=dt)
        cols = {name: rec[name].astype(np.float32) for name in fields}
    elif mode == "ascii":
        table = _parse_ascii(body, n, len(fields), where, max_points)
        cols = {name: table[:, i].astype(np.float32) for i, name in enumerate(fields)}
    else:
        raise DataFormatError(f"{where}: DATA must be ascii or binary, got {mode!r}")
    inten_name = next((f for f in ("intensity", "reflectance", "i") if f in fields), None)
    inten = cols[inten_name] if inten_name else np.zeros(n, np.float32)
    if inten_name and len(inten) and float(np.nanmax(inten)) > 1.0:
        inten = inten / 255.0
    pts = np.column_stack([cols["x"], cols["y"], cols["z"], inten]).astype(np.float32)
    return _finish(pts, where)


_ASCII_PIECE = 1 << 20  # bytes of ascii rows handed to numpy at once
_ASCII_MAX_LINE = 1 << 16  # no row of numbers is longer


def _parse_ascii(body: bytes, n: int, n_fields: int, where: str, max_points: int | None) -> np.ndarray:
    """The ``(n, n_fields)`` table of ascii PCD data: lines counted first (against ``max_points``), then
    parsed in pieces of about 1 MiB at line boundaries, stopping at the first row past ``n``."""
    end = len(body.rstrip())
    if max_points is not None and end:
        lines = body.count(b"\n", 0, end) + 1
        if lines > max_points:
            raise PointLimitExceeded(where, f"{lines} lines of ascii data, so up to {lines}", max_points)
    pieces, got, start = [], 0, 0
    while start < end:
        cut = min(start + _ASCII_PIECE, end)
        stop = body.find(b"\n", cut, end) if cut < end else end
        stop = end if stop < 0 else stop
        if stop - cut > _ASCII_MAX_LINE:
            raise DataFormatError(f"{where}: ascii data has a line longer than {_ASCII_MAX_LINE} bytes")
        piece, start = body[start:stop], stop + 1
        try:
            text = piece.decode("ascii")
            table = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2) if text.strip() else None
        except (ValueError, UnicodeDecodeError) as exc:
            raise DataFormatError(f"{where}: ascii data is not numeric ({exc})") from None
        if table is None or table.size == 0:
            continue
        got += len(table)
        if table.shape[1] != n_fields:
            raise DataFormatError(
                f"{where}: ascii data has rows of {table.shape[1]} values, header promises ({n}, {n_fields})"
            )
        if got > n:
            raise DataFormatError(
                f"{where}: ascii data has more than {n} rows, header promises ({n}, {n_fields})"
            )
        pieces.append(table)
    if got != n:
        raise DataFormatError(
            f"{where}: ascii data has shape ({got}, {n_fields}), header promises ({n}, {n_fields})"
        )
    return np.concatenate(pieces) if pieces else np.zeros((0, n_fields))


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True) -> None:
    """Write x y z intensity as PCD v0.7 (for tests and tooling)."""
    n = len(points)
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        f"SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    pts = np.asarray(points[:, :4], dtype="<f4")
    if binary:
        payload = pts.tobytes()
    else:
        payload = "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in pts).encode()
    Path(path).write_bytes(head.encode() + payload)


def read_points(path: str | Path) -> np.ndarray:
    """Read any supported point file, choosing the reader by its name."""
    path = Path(path)
    return parse_points_file(path.read_bytes(), path.name)


def parse_points_file(data: bytes, filename: str, max_points: int | None = None) -> np.ndarray:
    """Parse an uploaded point file by its name: ``.pcd.bin``, ``.bin``, ``.pcd``, ``.npy``; refuse one
    of more than ``max_points`` points (:class:`PointLimitExceeded`) before decoding it."""
    name = filename.lower()
    if name.endswith(".pcd.bin"):
        return parse_raw(data, "nuscenes", filename, max_points)
    if name.endswith(".bin"):
        return parse_raw(data, "kitti", filename, max_points)
    if name.endswith(".pcd"):
        return parse_pcd(data, filename, max_points)
    if name.endswith(".npy"):
        return parse_npy(data, filename, max_points)
    raise DataFormatError(f"{filename}: unknown point file type (expected .bin, .pcd.bin, .pcd or .npy)")
