"""The BEV geometry config and the one BEV encoder."""

from __future__ import annotations

import numpy as np
import pytest

from detector.bev import encode_bev, encode_bev_naive
from detector.geometry import BEVGeometry


def test_geometry_json_roundtrip_and_shapes():
    g = BEVGeometry()
    assert BEVGeometry.from_json(g.to_json()) == g
    assert g.input_shape == (15, 352, 400) and g.output_shape == (88, 100)
    with pytest.raises(ValueError, match="unknown keys"):
        BEVGeometry.from_dict({**g.to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="divisible|whole number"):
        BEVGeometry(x_max=70.8)


def test_encoder_matches_naive_loop():
    g = BEVGeometry(x_max=20.0, y_min=-10.0, y_max=10.0)
    rng = np.random.default_rng(1)
    pts = np.column_stack(
        [
            rng.uniform(-2, 22, 3000),
            rng.uniform(-12, 12, 3000),
            rng.uniform(-3, 1.5, 3000),
            rng.uniform(0, 1, 3000),
        ]
    ).astype(np.float32)
    np.testing.assert_allclose(encode_bev(pts, g), encode_bev_naive(pts, g), atol=1e-6)


def test_encoder_cells():
    g = BEVGeometry(x_max=8.0, y_min=-4.0, y_max=4.0, z_min=-2.0, z_max=0.0, resolution=0.5, z_resolution=0.5)
    pts = np.array([[0.1, -3.9, -1.9, 0.2], [0.2, -3.8, -0.1, 0.6], [7.9, 3.9, -0.6, 1.0]], np.float32)
    bev = encode_bev(pts, g)
    assert bev.shape == (5, 16, 16)
    assert bev[0, 0, 0] == 1 and bev[3, 0, 0] == 1 and bev[2, 15, 15] == 1
    assert bev[4, 0, 0] == pytest.approx(0.4) and bev[4, 15, 15] == pytest.approx(1.0)
    assert bev[:4].sum() == 3
    # outside the ranges: dropped, not clipped onto the border
    out = encode_bev(
        np.array([[8.0, 0, -1, 1], [1, 4.0, -1, 1], [1, 0, 0.0, 1], [-0.01, 0, -1, 1]], np.float32), g
    )
    assert out.sum() == 0


def test_the_compiled_encoder_refuses_what_its_kernel_would_overrun():
    """The kernel checks no bounds: a tensor of another shape, dtype or layout, or points with fewer
    than three columns, are refused before it runs."""
    from detector.bev import BEVEncoder

    g = BEVGeometry(x_max=8.0, y_min=-4.0, y_max=4.0)
    enc = BEVEncoder(g)
    pts = np.array([[1.0, 0.0, -1.0, 0.5]], np.float32)
    for out in (
        np.zeros((g.input_shape[0], 4, 4), np.float32),
        np.zeros(g.input_shape, np.float64),
        np.zeros(g.input_shape[::-1], np.float32).T,
    ):
        with pytest.raises(ValueError, match="C-contiguous float32"):
            enc.encode(pts, out, None)
    with pytest.raises(ValueError, match=r"shape \(N, >= 3\)"):
        enc.encode(pts[:, :2], np.zeros(g.input_shape, np.float32), None)
    out = np.zeros(g.input_shape, np.float32)
    assert enc.encode(pts, out, None)[0] == 1 and out.sum() > 0
    with pytest.raises(ValueError, match="too large"):
        BEVEncoder(BEVGeometry(x_max=(2**24 + 4) * 0.25, y_min=-0.5, y_max=0.5, resolution=0.25))
