"""Point readers: every format parses, and every malformed input is refused with a message naming it."""

from __future__ import annotations

import io

import numpy as np
import pytest

from detector.errors import DataFormatError
from detector.pointio import parse_npy, parse_pcd, parse_points_file, parse_raw, write_pcd


def _cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 50, (n, 3)), rng.uniform(0, 1, n)]).astype(np.float32)


def test_raw_kitti_roundtrip():
    pts = _cloud()
    np.testing.assert_array_equal(parse_raw(pts.tobytes(), "kitti"), pts)


def test_raw_xyz_adds_zero_reflectance():
    pts = _cloud()[:, :3].copy()
    out = parse_raw(pts.tobytes(), "xyz")
    assert out.shape == (50, 4) and not out[:, 3].any()


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_roundtrip(tmp_path, binary):
    pts = _cloud()
    write_pcd(tmp_path / "a.pcd", pts, binary=binary)
    out = parse_points_file((tmp_path / "a.pcd").read_bytes(), "a.pcd")
    np.testing.assert_allclose(out, pts, atol=1e-5)


def test_pcd_without_intensity():
    head = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
    out = parse_pcd(head + b"1 2 3\n4 5 6\n")
    np.testing.assert_allclose(out, [[1, 2, 3, 0], [4, 5, 6, 0]])


def test_npy_shapes():
    pts = _cloud()
    buf = io.BytesIO()
    np.save(buf, pts[:, :3])
    assert parse_npy(buf.getvalue()).shape == (50, 4)


def test_bin_size_not_multiple_of_16():
    with pytest.raises(DataFormatError, match="not a multiple of 16"):
        parse_raw(b"\0" * 20, "kitti", "x.bin")


def test_nan_rows_named():
    pts = _cloud()
    pts[7, 1] = np.nan
    with pytest.raises(DataFormatError, match=r"NaN.*row 7"):
        parse_raw(pts.tobytes(), "kitti")
    ring = np.column_stack([_cloud(), np.zeros(len(pts), np.float32)])
    ring[3, 4] = np.inf  # nuScenes' ring column is dropped, but an infinite value in it is still bad input
    with pytest.raises(DataFormatError, match=r"infinite.*row 3"):
        parse_raw(ring.tobytes(), "nuscenes")


def test_empty_file():
    with pytest.raises(DataFormatError, match="empty"):
        parse_points_file(b"", "x.bin")
    with pytest.raises(DataFormatError, match="empty"):
        parse_points_file(b"", "x.pcd")


@pytest.mark.parametrize(
    ("header", "message"),
    [
        (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "disagree"),
        (b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z'"),
        (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "DATA"),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 5\nDATA binary\n" + b"\0" * 12,
            "promises",
        ),
        (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA lzf\n", "ascii or binary"),
        (b"VERSION 0.7\nFIELDS x y z\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "SIZE"),
        (  # a repeated field name (numpy refuses the record dtype: it was a 500)
            b"VERSION 0.7\nFIELDS x y z x\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 16,
            "x more than once",
        ),
        (  # a line that only starts like DATA ends the header too (a KeyError: a 500)
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATAX ascii\n1 2 3\n",
            "'DATAX', not on a DATA line",
        ),
    ],
)
def test_broken_pcd_headers(header, message):
    with pytest.raises(DataFormatError, match=message):
        parse_pcd(header)


def _wide_pcd(n_extra: int, count: int = 1, data: bytes = b"\0" * 80) -> bytes:
    fields = ["x", "y", "z", *(f"a{i}" for i in range(n_extra))]
    counts = ["1", "1", "1", *([str(count)] * n_extra)]
    return (
        f"VERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(['4'] * len(fields))}\n"
        f"TYPE {' '.join(['F'] * len(fields))}\nCOUNT {' '.join(counts)}\nWIDTH 5\nHEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\nDATA binary\n"
    ).encode() + data


def test_pcd_header_sizes_are_bounded_before_the_record_type_is_built():
    """A 200-byte header promising a 100-million-value field, or a 100 000-field FIELDS line, is refused
    from its header alone: numpy building that record type held a worker for minutes and grew without
    bound (a denial of service), and the repeated-name check was quadratic in the fields."""
    with pytest.raises(DataFormatError, match="a0 more than once"):
        parse_pcd(_wide_pcd(1).replace(b"FIELDS x y z a0", b"FIELDS x a0 z a0"))
    with pytest.raises(DataFormatError, match="COUNT sums to 100000003 values a point, at most 1024"):
        parse_pcd(_wide_pcd(1, count=100_000_000))
    with pytest.raises(DataFormatError, match="FIELDS names 1003 fields, at most 64"):
        parse_pcd(_wide_pcd(1000))
    with pytest.raises(DataFormatError, match="a header line is longer than 8192 bytes"):
        parse_pcd(_wide_pcd(100_000))
    with pytest.raises(DataFormatError, match="binary data holds 80 bytes, header promises 8060"):
        parse_pcd(_wide_pcd(1, count=400))  # within the limits: the body is measured before decoding
    ok = _wide_pcd(2, count=300, data=np.zeros((5, 603), "<f4").tobytes())  # a descriptor's width reads
    assert parse_pcd(ok).shape == (5, 4)


def test_pcd_header_lines_and_names_that_fooled_the_checks():
    """A 16 MB VIEWPOINT line (seconds and a gigabyte to split), a COUNT field whose values pypcd4 names
    like another field, and a second FIELDS line that pypcd4 skips: each a clear DataFormatError (the
    last two were numpy's ValueError, a 500)."""
    long_line = _wide_pcd(0).replace(b"VIEWPOINT 0 0 0 1 0 0 0", b"VIEWPOINT " + b"00 " * 5_000_000)
    with pytest.raises(DataFormatError, match="a header line is longer than 8192 bytes"):
        parse_pcd(long_line)
    clash = (
        b"VERSION 0.7\nFIELDS x y z a a__0000\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 2 1\nWIDTH 1\n"
        b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA binary\n" + b"\0" * 24
    )
    with pytest.raises(DataFormatError, match="the same name"):
        parse_pcd(clash)
    twice = (
        b"FIELDS x y z a a\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\nFIELDS !x y z b c\nPOINTS 1\n"
        b"DATA binary\n" + b"\0" * 20
    )
    with pytest.raises(DataFormatError, match="a more than once"):
        parse_pcd(twice)


def test_npy_refuses_object_arrays_and_bad_shapes():
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataFormatError):
        parse_npy(buf.getvalue())
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 7), np.float32))
    with pytest.raises(DataFormatError, match=r"\(N, 3\) or \(N, 4\)"):
        parse_npy(buf.getvalue())
    with pytest.raises(DataFormatError):
        parse_npy(b"garbage that is not npy")


def test_unknown_extension_and_format():
    with pytest.raises(DataFormatError, match="unknown point file type"):
        parse_points_file(b"1234", "x.las")
    with pytest.raises(DataFormatError, match="unknown raw format"):
        parse_raw(b"\0" * 16, "velodyne")


def test_point_limit_is_checked_before_decoding():
    from detector.errors import PointLimitExceeded

    pts = _cloud()
    n = len(pts)
    npy = io.BytesIO()
    np.save(npy, pts)
    head = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT 1\nPOINTS {n}\n"
        "DATA {mode}\n"
    )
    fine = [
        (pts.tobytes(), "a.bin"),
        (npy.getvalue(), "a.npy"),
        (head.format(w=n, n=n, mode="binary").encode() + pts[:, :3].tobytes(), "a.pcd"),
    ]
    for data, name in fine:
        assert len(parse_points_file(data, name, max_points=n)) == n
    refused = [
        *fine,
        (head.format(w=1, n=1, mode="ascii").encode() + b"0 0 0\n" * n, "a.pcd"),  # its rows, not POINTS
        (head.format(w=10**9, n=10**9, mode="ascii").encode(), "a.pcd"),  # POINTS, before any row
    ]
    for data, name in refused:
        with pytest.raises(PointLimitExceeded, match=f"the limit is {n - 1}"):
            parse_points_file(data, name, max_points=n - 1)
    with pytest.raises(DataFormatError, match="WIDTH x HEIGHT is 4, POINTS says 2"):
        parse_pcd(head.format(w=4, n=2, mode="ascii").encode() + b"0 0 0\n0 0 0\n")


def test_ascii_pcd_parsed_in_pieces_matches_the_whole(tmp_path):
    pts = np.random.default_rng(3).uniform(-50, 50, (80_000, 4)).astype(np.float32)  # ~3 MiB of text
    write_pcd(tmp_path / "a.pcd", pts, binary=False)
    data = (tmp_path / "a.pcd").read_bytes()
    out = parse_pcd(data, "a.pcd", max_points=80_000)
    np.testing.assert_allclose(out[:, :3], pts[:, :3], atol=1e-5)
    fewer = data.replace(b"POINTS 80000", b"POINTS 79999").replace(b"WIDTH 80000", b"WIDTH 79999")
    with pytest.raises(DataFormatError, match="more than 79999"):
        parse_pcd(fewer)
