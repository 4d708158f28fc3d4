"""Point-cloud readers. Every reader returns float32 ``(N, 4)``: x, y, z, reflectance (0-1),
in the KITTI LiDAR frame, and raises :class:`DataFormatError` naming what is wrong with the input.
"""

from __future__ import annotations

import io
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import DataFormatError, PointLimitExceeded

if TYPE_CHECKING:
    from pypcd4 import MetaData

_FLOATS_PER_POINT = {"kitti": 4, "nuscenes": 5, "xyz": 3}
RAW_FORMATS = tuple(_FLOATS_PER_POINT)  # raw float32 layouts a body may be sent in
MAX_FLOATS_PER_POINT = max(_FLOATS_PER_POINT.values())


def _finish(points: np.ndarray, where: str) -> np.ndarray:
    if points.shape[0] == 0:
        raise DataFormatError(f"{where}: the point cloud is empty")
    # a finite sum proves every value finite (a NaN or an infinity never sums to a finite number):
    # one pass, against ~25x that for the per-row test, which only a cloud failing it pays for
    with np.errstate(over="ignore", invalid="ignore"):
        finite = bool(np.isfinite(np.add.reduce(points, axis=None)))
    if finite:
        return np.ascontiguousarray(points, dtype=np.float32)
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
        pts = nuscenes_to_kitti(_finish(arr, where))  # the ring column too: it is not read, but no NaN passes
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


def _pcd():  # noqa: ANN202 - the pypcd4 module, imported when a PCD is first read (the serve extra)
    import pypcd4.pypcd4

    return pypcd4.pypcd4


_PCD_HEADER_LINES = 10  # pypcd4 reads the header from the first ten lines that are not comments
_PCD_MAX_LINE = 8192  # bytes of one header line
_PCD_MAX_FIELDS = 64  # as a PointCloud2 body: a real sensor's record has a handful
_PCD_MAX_VALUES = 1024  # values per point (COUNT summed): a 308-bin VFH descriptor fits, a sensor has ~10
_PCD_INTENSITY = ("intensity", "reflectance", "i")


def _pcd_header(data: bytes, where: str) -> tuple[list[str], int]:
    """The header lines (comments left out) up to DATA, and the offset of the data after it; a line is
    at most ``_PCD_MAX_LINE`` bytes (64 fields fit many times over), so no header costs more to split."""
    lines: list[str] = []
    offset = 0
    while True:
        end = data.find(b"\n", offset, offset + _PCD_MAX_LINE + 1)
        if end < 0:
            if data.find(b"\n", offset) < 0 and len(data) - offset <= _PCD_MAX_LINE:
                raise DataFormatError(f"{where}: header ends before a DATA line")
            raise DataFormatError(f"{where}: a header line is longer than {_PCD_MAX_LINE} bytes")
        try:
            line = data[offset:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataFormatError(f"{where}: header is not ASCII") from None
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        lines.append(line)
        if line.startswith("DATA"):  # as pypcd4 ends the header
            if line.split()[0] != "DATA":
                raise DataFormatError(f"{where}: header ends on {line.split()[0]!r}, not on a DATA line")
            return lines, offset
        if len(lines) >= _PCD_HEADER_LINES:
            raise DataFormatError(
                f"{where}: header has no DATA line within its first {_PCD_HEADER_LINES} lines"
            )


def _pcd_metadata(lines: list[str], where: str) -> tuple[MetaData, bool]:
    """pypcd4's header model, with COUNT (all 1), WIDTH (= POINTS) and HEIGHT (1) filled in when absent
    as PCL does (and whether it was), every problem a :class:`DataFormatError`."""
    keys = {ln.split()[0].upper(): ln.split()[1:] for ln in lines}
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS"):
        if key not in keys:
            raise DataFormatError(f"{where}: header misses {key}")
    fields = keys["FIELDS"]
    if len(fields) > _PCD_MAX_FIELDS:
        raise DataFormatError(f"{where}: FIELDS names {len(fields)} fields, at most {_PCD_MAX_FIELDS}")
    extra = []
    if "COUNT" not in keys:
        extra.append("COUNT " + " ".join(["1"] * len(fields)))
    if "WIDTH" not in keys:
        extra.append("WIDTH " + " ".join(keys["POINTS"][:1]))
    if not (len(keys["SIZE"]) == len(keys["TYPE"]) == len(keys.get("COUNT", fields)) == len(fields)):
        raise DataFormatError(f"{where}: FIELDS, SIZE, TYPE and COUNT disagree in length")
    mode = (keys["DATA"] or [""])[0]
    lib = _pcd()
    if mode not in {e.value for e in lib.Encoding}:
        raise DataFormatError(f"{where}: DATA must be ascii or binary (or binary_compressed), got {mode!r}")
    try:
        meta = lib.MetaData.parse_header([*lines[:-1], *extra, lines[-1]])
    except (ValueError, IndexError) as exc:  # pydantic's ValidationError is a ValueError
        if not hasattr(exc, "errors"):
            raise DataFormatError(
                f"{where}: POINTS, WIDTH, HEIGHT, SIZE and COUNT must be integers"
            ) from None
        why = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:3])
        raise DataFormatError(f"{where}: invalid PCD header ({why})") from None
    # the fields as pypcd4 read them (the first FIELDS line, where ``keys`` holds the last); "_" pads a
    # record, as often as it likes
    dup = sorted(f for f, k in Counter(f for f in meta.fields if f != "_").items() if k > 1)
    if dup:
        raise DataFormatError(f"{where}: FIELDS names {', '.join(dup)} more than once")
    for name in ("x", "y", "z"):
        if name not in meta.fields:
            raise DataFormatError(f"{where}: FIELDS has no {name!r}")
    if sum(meta.count) > _PCD_MAX_VALUES:  # before a record type of that many fields is built
        raise DataFormatError(
            f"{where}: COUNT sums to {sum(meta.count)} values a point, at most {_PCD_MAX_VALUES}"
        )
    return meta, bool(extra)


def parse_pcd(
    data: bytes, where: str = "pcd", max_points: int | None = None, max_bytes: int | None = None
) -> np.ndarray:
    """PCD v0.7, ``ascii``, ``binary`` or ``binary_compressed`` (PCL's LZF) data, read with pypcd4;
    fields x y z and intensity (or reflectance, i) when present, other fields ignored.

    Limits hold before anything is decoded: a header whose POINTS or WIDTH x HEIGHT is over
    ``max_points`` (or ascii data of more lines) is refused with :class:`PointLimitExceeded`, and so is
    compressed data that would decode to more than ``max_bytes`` (the body limit: a compressed file may
    not expand past what could be sent plain). Ascii rows are parsed a piece at a time with the header's
    record type, so a large file never holds the interpreter for long, and rows past POINTS stop it."""
    if len(data) == 0:
        raise DataFormatError(f"{where}: the file is empty")
    lines, offset = _pcd_header(data, where)
    meta, completed = _pcd_metadata(lines, where)
    n = meta.points
    _check_limit(meta.width * meta.height, where, max_points)
    if meta.width * meta.height != n:
        raise DataFormatError(f"{where}: WIDTH x HEIGHT is {meta.width * meta.height}, POINTS says {n}")
    _check_limit(n, where, max_points)
    body = memoryview(data)[offset:]
    record = sum(z * c for z, c in zip(meta.size, meta.count, strict=True))
    if meta.data.value == "binary" and len(body) < n * record:  # before the record type is built
        raise DataFormatError(f"{where}: binary data holds {len(body)} bytes, header promises {n * record}")
    try:
        dtype = meta.build_dtype()
    except ValueError:  # names numpy finds repeated: a COUNT field's a__0000 beside a field of that name
        raise DataFormatError(f"{where}: FIELDS and COUNT give two values the same name") from None
    except KeyError:
        bad = next(
            f"{t}{s} for {f!r}"
            for f, t, s in zip(meta.fields, meta.type, meta.size, strict=True)
            if (t, s) not in _pcd().PCD_TYPE_TO_NUMPY_TYPE
        )
        raise DataFormatError(f"{where}: unsupported field type {bad}") from None
    inten = next((f for f in _PCD_INTENSITY if f in meta.fields), None)
    for name in ("x", "y", "z", inten):
        if name is not None and meta.count[meta.fields.index(name)] != 1:
            raise DataFormatError(
                f"{where}: field {name!r} has COUNT {meta.count[meta.fields.index(name)]}, not 1"
            )
    mode = meta.data.value
    if mode == "ascii":
        rec = _parse_ascii(body, n, dtype, where, max_points)
    elif mode == "binary":
        if len(body) < n * dtype.itemsize:
            raise DataFormatError(
                f"{where}: binary data holds {len(body)} bytes, header promises {n * dtype.itemsize}"
            )
        rec = _pypcd4_data(meta, data, offset, completed, where)
    elif mode in ("binary_compressed", "binaryscompressed"):
        if len(body) < 8:
            raise DataFormatError(f"{where}: binary_compressed data misses its sizes")
        packed, unpacked = struct.unpack("<II", body[:8])
        if unpacked != n * dtype.itemsize:
            raise DataFormatError(
                f"{where}: binary_compressed data decompresses to {unpacked} bytes, header promises "
                f"{n * dtype.itemsize}"
            )
        if packed > len(body) - 8:
            raise DataFormatError(
                f"{where}: binary_compressed data holds {len(body) - 8} bytes, says {packed}"
            )
        if max_bytes is not None and unpacked > max_bytes:
            raise PointLimitExceeded(
                f"{where} ({dtype.itemsize}-byte points, at most {max_bytes} bytes decompressed)",
                n,
                max_bytes // dtype.itemsize,
            )
        rec = _pypcd4_data(meta, data, offset, completed, where)
    else:  # pragma: no cover - pypcd4's Encoding admits no other value
        raise DataFormatError(f"{where}: DATA must be ascii or binary (or binary_compressed)")
    cols = [rec[name].astype(np.float32) for name in ("x", "y", "z")]
    value = rec[inten].astype(np.float32) if inten else np.zeros(n, np.float32)
    if inten and len(value) and float(np.nanmax(value)) > 1.0:
        value = value / 255.0
    return _finish(np.column_stack([*cols, value]).astype(np.float32), where)


def _pypcd4_data(meta: MetaData, data: bytes, offset: int, completed: bool, where: str) -> np.ndarray:
    """The structured records of a binary or binary_compressed PCD (its sizes checked already), decoded
    by pypcd4; a header we completed (no COUNT or WIDTH) is handed over as pypcd4 writes it."""
    doc = meta.compose_header().encode() + data[offset:] if completed else data
    try:
        return _pcd().PointCloud.from_fileobj(io.BytesIO(doc)).pc_data  # type: ignore[arg-type]
    except (ValueError, TypeError, RuntimeError, struct.error) as exc:
        raise DataFormatError(f"{where}: the PCD data cannot be decoded ({exc})") from None


_ASCII_PIECE = 1 << 20  # bytes of ascii rows handed to numpy at once
_ASCII_MAX_LINE = 1 << 16  # no row of numbers is longer


def _parse_ascii(body: memoryview, n: int, dtype: np.dtype, where: str, max_points: int | None) -> np.ndarray:
    """The ``n`` records of ascii PCD data (the header's record type, as pypcd4 reads it): lines counted
    first (against ``max_points``), then parsed in pieces of about 1 MiB at line boundaries, stopping at
    the first row past ``n``."""
    raw = bytes(body)
    end = len(raw.rstrip())
    if max_points is not None and end:
        lines = raw.count(b"\n", 0, end) + 1
        if lines > max_points:
            raise PointLimitExceeded(where, f"{lines} lines of ascii data, so up to {lines}", max_points)
    pieces, got, start = [], 0, 0
    while start < end:
        cut = min(start + _ASCII_PIECE, end)
        stop = raw.find(b"\n", cut, end) if cut < end else end
        stop = end if stop < 0 else stop
        if stop - cut > _ASCII_MAX_LINE:
            raise DataFormatError(f"{where}: ascii data has a line longer than {_ASCII_MAX_LINE} bytes")
        piece, start = raw[start:stop], stop + 1
        try:
            text = piece.decode("ascii")
            table = np.loadtxt(io.StringIO(text), dtype=dtype, ndmin=1) if text.strip() else None
        except (ValueError, UnicodeDecodeError) as exc:
            raise DataFormatError(
                f"{where}: ascii data does not match the header's {len(dtype.names or ())} values per row ({exc})"
            ) from None
        if table is None or table.size == 0:
            continue
        got += len(table)
        if got > n:
            raise DataFormatError(f"{where}: ascii data has more than {n} rows, header promises {n}")
        pieces.append(table)
    if got != n:
        raise DataFormatError(f"{where}: ascii data has {got} rows, header promises {n}")
    return np.concatenate(pieces) if pieces else np.zeros(0, dtype)


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True, compressed: bool = False) -> None:
    """Write x y z intensity as PCD v0.7 with pypcd4: ``binary`` (default), ``binary_compressed`` with
    ``compressed``, else ``ascii`` (for tests and tooling)."""
    pts = np.asarray(points[:, :4], dtype=np.float32)
    lib = _pcd()
    pc = lib.PointCloud.from_points(pts, ("x", "y", "z", "intensity"), (np.float32,) * 4)
    encoding = lib.Encoding("binary_compressed" if compressed else "binary" if binary else "ascii")
    with open(path, "wb") as fp:
        pc.save(fp, encoding=encoding)


# sensor_msgs/PointField datatypes
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass(frozen=True)
class PointField:
    """One field of a ROS ``sensor_msgs/PointField``: where a value lies in each point's record."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def _point_field(f: Any) -> PointField:
    get = f.get if isinstance(f, dict) else lambda k, d=None: getattr(f, k, d)
    return PointField(str(get("name")), int(get("offset")), int(get("datatype")), int(get("count", 1)))


def parse_pointcloud2(
    fields: Sequence[Any],
    data: bytes | memoryview | np.ndarray,
    width: int,
    height: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool = False,
    where: str = "pointcloud2",
    max_points: int | None = None,
) -> np.ndarray:
    """A ROS ``sensor_msgs/PointCloud2`` (its fields, layout and data bytes) -> ``(N, 4)`` x y z
    intensity. Fields in any order and at any offsets, float32 or float64 (or integer) coordinates,
    intensity (or ``i``, ``reflectance``; 0-255 scaled to 0-1) when present, else 0. Points holding a
    non-finite coordinate (the "no return" points of organised clouds) are dropped. ``fields`` are
    :class:`PointField`, dicts or message objects with ``name offset datatype count``.

    ``max_points`` is checked against width x height before the data is read."""
    try:
        fs = [_point_field(f) for f in fields]
    except (TypeError, ValueError):
        raise DataFormatError(f"{where}: each field needs name, offset, datatype (and count)") from None
    if min(width, height) < 0 or point_step <= 0 or row_step < 0:
        raise DataFormatError(
            f"{where}: width, height and row_step must be >= 0 and point_step > 0 "
            f"(got {width}, {height}, {row_step}, {point_step})"
        )
    _check_limit(width * height, where, max_points)
    if width * height == 0:
        raise DataFormatError(f"{where}: the point cloud is empty")
    by_name = {f.name: f for f in fs}
    if len(by_name) != len(fs):
        raise DataFormatError(f"{where}: a field name appears more than once")
    for name in ("x", "y", "z"):
        if name not in by_name:
            raise DataFormatError(f"{where}: no field {name!r} (fields: {', '.join(by_name) or 'none'})")
    inten = next((n for n in ("intensity", "i", "reflectance") if n in by_name), None)
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", inten):
        if name is None:
            continue
        f = by_name[name]
        if f.datatype not in POINTFIELD_TYPES:
            raise DataFormatError(f"{where}: field {name!r} has datatype {f.datatype} (expected 1 to 8)")
        dt = np.dtype(order + POINTFIELD_TYPES[f.datatype])
        if f.count != 1:
            raise DataFormatError(f"{where}: field {name!r} has count {f.count}, not 1")
        if f.offset < 0 or f.offset + dt.itemsize > point_step:
            raise DataFormatError(
                f"{where}: field {name!r} at offset {f.offset} ({dt.itemsize} bytes) lies outside the "
                f"{point_step}-byte point"
            )
        names.append(name)
        formats.append(dt)
        offsets.append(f.offset)
    if row_step < width * point_step:
        raise DataFormatError(
            f"{where}: row_step {row_step} is less than width x point_step ({width * point_step})"
        )
    buf = (
        np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    )
    if len(buf) < row_step * (height - 1) + width * point_step:
        raise DataFormatError(
            f"{where}: data holds {len(buf)} bytes, {height} rows of {width} points (row_step {row_step}, "
            f"point_step {point_step}) need {row_step * (height - 1) + width * point_step}"
        )
    record = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    stride = row_step if height > 1 else width * point_step  # one row: its stride is never taken
    rec = np.ndarray((height, width), record, buffer=buf, strides=(stride, point_step)).reshape(-1)
    cols = [rec[n].astype(np.float32) for n in ("x", "y", "z")]
    value = rec[inten].astype(np.float32) if inten else np.zeros(len(rec), np.float32)
    pts = np.column_stack([*cols, value])
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    if inten and len(pts) and float(np.nanmax(pts[:, 3])) > 1.0:
        pts[:, 3] /= 255.0
    return _finish(pts, where)


def read_points(path: str | Path) -> np.ndarray:
    """Read any supported point file, choosing the reader by its name."""
    path = Path(path)
    return parse_points_file(path.read_bytes(), path.name)


def parse_points_file(
    data: bytes, filename: str, max_points: int | None = None, max_bytes: int | None = None
) -> np.ndarray:
    """Parse an uploaded point file by its name: ``.pcd.bin``, ``.bin``, ``.pcd``, ``.npy``; refuse one
    of more than ``max_points`` points, or compressed PCD data decoding to more than ``max_bytes``
    (:class:`PointLimitExceeded`), before decoding it."""
    name = filename.lower()
    if name.endswith(".pcd.bin"):
        return parse_raw(data, "nuscenes", filename, max_points)
    if name.endswith(".bin"):
        return parse_raw(data, "kitti", filename, max_points)
    if name.endswith(".pcd"):
        return parse_pcd(data, filename, max_points, max_bytes)
    if name.endswith(".npy"):
        return parse_npy(data, filename, max_points)
    raise DataFormatError(f"{filename}: unknown point file type (expected .bin, .pcd.bin, .pcd or .npy)")
