"""PCD through pypcd4: ascii, binary and binary_compressed (PCL's LZF, column by column) all read the
same points; the point limit and the decompressed-size limit hold before anything is decoded; broken
compressed data is a DataFormatError."""

from __future__ import annotations

import struct

import lzf
import numpy as np
import pytest

from detector.errors import DataFormatError, PointLimitExceeded
from detector.pointio import parse_pcd, parse_points_file, write_pcd


def _cloud(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-40, 40, (n, 3)), rng.uniform(0, 1, n)]).astype(np.float32)


def _head(
    n, fields="x y z intensity", size="4 4 4 4", typ="F F F F", count="1 1 1 1", data="binary_compressed"
):
    return (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {typ}\n"
        f"COUNT {count}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def _pcl_compressed(columns: list[np.ndarray]) -> bytes:
    """binary_compressed as PCL writes it: the columns one after the other, LZF, then the two sizes."""
    raw = b"".join(np.ascontiguousarray(c).tobytes() for c in columns)
    packed = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)  # incompressible data grows a little
    return struct.pack("<II", len(packed), len(raw)) + packed


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_every_encoding_reads_the_same_points(tmp_path, mode):
    pts = np.round(_cloud() * 2) / 2  # compressible (pypcd4 writes binary when LZF would not shrink it)
    write_pcd(tmp_path / "a.pcd", pts, binary=mode != "ascii", compressed=mode == "binary_compressed")
    data = (tmp_path / "a.pcd").read_bytes()
    assert f"DATA {mode}".encode() in data
    np.testing.assert_allclose(parse_points_file(data, "a.pcd", max_points=200), pts, atol=1e-6)


def test_a_pcl_style_compressed_file_in_another_field_order_with_padding_and_doubles():
    pts = _cloud(64)
    n = len(pts)
    cols = [
        (pts[:, 3] * 255).astype(np.float32),  # intensity 0-255, first
        np.zeros((n, 3), np.float32),  # normal, COUNT 3
        pts[:, 2].astype(np.float64),
        pts[:, 0].astype(np.float64),
        np.zeros(n, np.uint8),  # padding
        pts[:, 1].astype(np.float64),
    ]
    # PCL keeps a COUNT 3 field's values together per point: column-wise they are one (n, 3) block
    head = _head(n, "intensity normal z x _ y", "4 4 8 8 1 8", "F F F F U F", "1 3 1 1 1 1")
    out = parse_pcd(head + _pcl_compressed(cols), "pcl.pcd", max_points=n)
    np.testing.assert_allclose(out, pts, atol=1e-5)


def test_limits_hold_before_decompression():
    pts = _cloud(100)
    body = _head(100) + _pcl_compressed([pts[:, i].copy() for i in range(4)])
    with pytest.raises(PointLimitExceeded, match="the limit is 99"):
        parse_pcd(body, "a.pcd", max_points=99)
    with pytest.raises(PointLimitExceeded, match="at most 1000 bytes decompressed.*the limit is 62"):
        parse_pcd(body, "a.pcd", max_bytes=1000)  # 100 points of 16 bytes decode to 1600
    assert len(parse_pcd(body, "a.pcd", max_points=100, max_bytes=1600)) == 100


@pytest.mark.parametrize(
    ("tail", "message"),
    [
        (b"", "misses its sizes"),
        (struct.pack("<II", 10, 10**9) + b"x" * 10, "decompresses to 1000000000 bytes, header promises 32"),
        (struct.pack("<II", 1000, 32) + b"x" * 10, "holds 10 bytes, says 1000"),
        (struct.pack("<II", 7, 32) + b"garbage", "cannot be decoded"),
        (struct.pack("<II", 4, 32) + b"\x00abc", "cannot be decoded"),  # decodes short of 32 bytes
    ],
)
def test_broken_compressed_data(tail, message):
    with pytest.raises(DataFormatError, match=message):
        parse_pcd(_head(2) + tail, "b.pcd")


def test_header_without_count_or_width_and_unknown_encodings():
    pts = _cloud(5)
    head = b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 5\nDATA binary\n"
    np.testing.assert_allclose(parse_pcd(head + pts.tobytes()), pts)
    with pytest.raises(DataFormatError, match="got 'lzf'"):
        parse_pcd(head.replace(b"DATA binary", b"DATA lzf") + pts.tobytes())
    with pytest.raises(DataFormatError, match="COUNT 2"):
        parse_pcd(_head(1, "x y z", "4 4 4", "F F F", "2 1 1", "binary") + b"\0" * 16)
    with pytest.raises(DataFormatError, match="unsupported field type F2"):
        parse_pcd(_head(1, "x y z", "2 4 4", "F F F", "1 1 1", "binary") + b"\0" * 10)
