"""The /v1/detect hot path, rewritten for speed, answers exactly what the plain code answered: the BEV
tensor and the in-range count bit for bit, NMS the same indices, the vectorised rounding the same
floats as ``round``, and the engine's default answer the same JSON bytes, against reference copies of
the code it replaced (kept here, not in the package)."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from calibrators import CalibratorSet, compute_intervals
from detector import decode as decode_mod
from detector.bev import BatchBuffers, BEVEncoder, encode_bev
from detector.boxes import as_boxes, bev_corners, iou_from_corners
from detector.bundle import load_bundle
from detector.codec import REGRESSORS
from detector.errors import DataFormatError
from detector.geometry import BEVGeometry
from detector.nms import rotated_nms
from detector.pointio import parse_raw
from detector.runtime import DetectorRuntime
from detector.sim.generate import simulate_frame
from service.engine import IDENTITY, Engine, _r, rounded

# -- reference copies of the replaced code --------------------------------------------------------


def nms_reference(boxes, scores, iou_threshold=0.1, max_keep=100):
    """rotated_nms as it was: greedy, one kept box's row at a time."""
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = as_boxes(boxes)[order]
    c, s = np.abs(np.cos(b[:, 6])), np.abs(np.sin(b[:, 6]))
    hx = 0.5 * (b[:, 3] * c + b[:, 4] * s)
    hy = 0.5 * (b[:, 3] * s + b[:, 4] * c)
    touch = (np.abs(b[:, None, 0] - b[None, :, 0]) < hx[:, None] + hx[None, :]) & (
        np.abs(b[:, None, 1] - b[None, :, 1]) < hy[:, None] + hy[None, :]
    )
    corners = bev_corners(b)
    area = b[:, 3] * b[:, 4]
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) >= max_keep:
            break
        alive[i] = False
        near = np.flatnonzero(touch[i] & alive)
        if len(near):
            iou = iou_from_corners(
                np.broadcast_to(corners[i], (len(near), 4, 2)), corners[near], area[i], area[near]
            )
            alive[near[iou > iou_threshold]] = False
    return order[np.array(keep, dtype=np.int64)]


def corners_reference(boxes):
    """bev_corners as it was: local corners stacked, rotated by einsum."""
    b = as_boxes(boxes)
    half_l, half_w = b[:, 3] / 2, b[:, 4] / 2
    local = np.stack(
        [
            np.stack([half_l, -half_w], -1),
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
        ],
        axis=1,
    )
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)
    return np.einsum("nij,nkj->nki", rot, local) + b[:, None, 0:2]


def in_range_reference(pts, geom):
    return int(
        np.count_nonzero(
            (pts[:, 0] >= geom.x_min)
            & (pts[:, 0] < geom.x_max)
            & (pts[:, 1] >= geom.y_min)
            & (pts[:, 1] < geom.y_max)
            & (pts[:, 2] >= geom.z_min)
            & (pts[:, 2] < geom.z_max)
        )
    )


def frame_reference(det, cs, threshold, levels):
    """Engine._frame as it was: one _r call per field."""
    if len(det) == 0:
        return []
    scores = cs.calibrate_scores(det.scores)
    keep = scores >= threshold
    if not keep.any():
        return []
    idx = np.flatnonzero(keep)
    iv = compute_intervals(det.mean[idx], det.variance[idx], det.pixel_xy[idx], cs, levels)
    dist_names = {n: cs.regressors_[n].distribution for n in REGRESSORS}
    out = []
    for j, i in enumerate(idx):
        b = det.boxes[i]
        out.append(
            {
                "class": "Car",
                "score": _r(scores[i]),
                "raw_score": _r(det.scores[i]),
                "box": {
                    "x": _r(b[0], 4),
                    "y": _r(b[1], 4),
                    "z": _r(b[2], 4),
                    "l": _r(b[3], 4),
                    "w": _r(b[4], 4),
                    "h": _r(b[5], 4),
                    "yaw": _r(b[6], 5),
                },
                "pixel": {"x": _r(det.pixel_xy[i, 0], 3), "y": _r(det.pixel_xy[i, 1], 3)},
                "encoding": {
                    n: {
                        "mean": _r(det.mean[i, k], 6),
                        "variance_raw": _r(det.variance[i, k], 8),
                        "variance_calibrated": _r(iv.variance[j, k], 8),
                        "distribution": dist_names[n],
                    }
                    for k, n in enumerate(REGRESSORS)
                },
                "flip_probability": _r(iv.flip_probability[j], 5),
                "intervals": {
                    f"{p:g}": {
                        **{
                            m: [_r(iv.metric[m][p][0][j], 4), _r(iv.metric[m][p][1][j], 4)]
                            for m in ("x", "y", "l", "w")
                        },
                        "yaw": {
                            "center": _r(iv.estimate["yaw"][j], 5),
                            "half_width": _r(iv.yaw_half[p][j], 5),
                        },
                    }
                    for p in levels
                },
                "covariance": [[_r(v, 8) for v in row] for row in iv.covariance[j]],
            }
        )
    return out


# -- BEV -------------------------------------------------------------------------------------------


def _edge_cloud(geom: BEVGeometry, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random points, a third of them on or one float32 step either side of a cell or range edge."""
    lo = np.array([geom.x_min, geom.y_min, geom.z_min]) - 2
    hi = np.array([geom.x_max, geom.y_max, geom.z_max]) + 2
    pts = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    edges = [
        np.r_[geom.x_min, geom.x_max, geom.x_min + geom.resolution * rng.integers(0, geom.nx, 8)],
        np.r_[geom.y_min, geom.y_max, geom.y_min + geom.resolution * rng.integers(0, geom.ny, 8)],
        np.r_[geom.z_min, geom.z_max, geom.z_min + geom.z_resolution * rng.integers(0, geom.n_slices, 8)],
    ]
    k = n // 3
    for axis in range(3):
        rows = rng.integers(0, n, k)
        v = rng.choice(edges[axis], k).astype(np.float32)
        step = rng.integers(-2, 3, k)  # float32 steps off the edge
        for _ in range(2):
            up, down = step > 0, step < 0
            v[up] = np.nextafter(v[up], np.float32(np.inf))
            v[down] = np.nextafter(v[down], np.float32(-np.inf))
            step -= np.sign(step)
        pts[rows, axis] = v
    refl = rng.uniform(0, 1, (n, 1)).astype(np.float32)
    return np.ascontiguousarray(np.concatenate([pts, refl], axis=1))


@pytest.mark.parametrize("channel", ["density", "reflectance", "none"])
def test_bev_encoder_is_encode_bev_bit_for_bit(channel):
    geom = BEVGeometry(
        x_min=0.0, x_max=25.6, y_min=-12.8, y_max=12.8, z_min=-2.5, z_max=1.0, intensity_channel=channel
    )
    enc, bufs = BEVEncoder(geom), BatchBuffers(geom.input_shape)
    rng = np.random.default_rng(7)
    for trial in range(12):
        n = int(rng.choice([0, 1, 5, 3000, 40_000]))
        pts = _edge_cloud(geom, rng, n) if n else np.zeros((0, 4), np.float32)
        if trial % 4 == 1:
            pts = np.repeat(pts[:50], 80, axis=0)  # dense cells: the density table's saturated end
        batch, dirty = bufs.take(1)  # reused from the trial before: the old cells are cleared
        was, dirty[0] = dirty[0], True
        in_range, dirty[0] = enc.encode(pts, batch[0], was)
        bufs.give(batch, dirty)
        np.testing.assert_array_equal(batch[0], encode_bev(pts, geom))
        assert in_range == in_range_reference(pts, geom)
        out = np.full(geom.input_shape, 7.0, np.float32)  # dirty=True clears a tensor whatever it holds
        enc.encode(pts, out, True)
        np.testing.assert_array_equal(out, encode_bev(pts, geom))


def test_bev_encoder_on_the_shipped_geometry(default_bundle):
    geom = load_bundle(default_bundle).geometry
    enc = BEVEncoder(geom)
    for i in range(3):
        pts = simulate_frame("kitti64", 11, i).scan.points
        out = np.zeros(geom.input_shape, np.float32)
        in_range, _ = enc.encode(pts, out, None)
        np.testing.assert_array_equal(out, encode_bev(pts, geom))
        assert in_range == in_range_reference(pts, geom)


def test_parse_still_refuses_non_finite_points_and_keeps_large_finite_ones():
    good = np.array([[1e38, 1e38, 1e38, 1.0], [1e38, 2.0, 3.0, 0.5]], np.float32)  # sums to inf
    np.testing.assert_array_equal(parse_raw(good.tobytes(), "kitti"), good)
    for bad_value in (np.nan, np.inf, -np.inf):
        bad = np.ones((5, 4), np.float32)
        bad[3, 2] = bad_value
        with pytest.raises(
            DataFormatError, match=r"1 point\(s\) hold NaN or infinite values \(first at row 3\)"
        ):
            parse_raw(bad.tobytes(), "kitti")


# -- NMS -------------------------------------------------------------------------------------------


def test_wave_nms_keeps_what_the_box_by_box_loop_kept():
    rng = np.random.default_rng(3)
    for trial in range(150):
        n = int(rng.integers(1, 400))
        centres = rng.uniform(0, 60, (int(rng.integers(1, 25)), 2))
        xy = centres[rng.integers(0, len(centres), n)] + rng.normal(0, rng.choice([0.3, 1.0, 2.5]), (n, 2))
        boxes = np.column_stack(
            [
                xy,
                np.full(n, -1.0),
                rng.uniform(3, 5, n),
                rng.uniform(1.4, 2.0, n),
                np.full(n, 1.5),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
        scores = rng.random(n)
        if trial % 3 == 0:
            scores = np.round(scores, 1)  # ties: the stable order decides
        thr, keep = (0.0, 0.1, 0.3, 0.7)[trial % 4], (100, 3)[trial % 2]
        np.testing.assert_array_equal(
            rotated_nms(boxes, scores, thr, keep), nms_reference(boxes, scores, thr, keep)
        )


# -- rounding and the engine's answer ----------------------------------------------------------------


def test_vectorised_rounding_is_round_to_the_bit():
    rng = np.random.default_rng(5)
    for nd in (3, 4, 5, 6, 8):
        ties = (rng.integers(-(10**6), 10**6, 2000) + 0.5) / 10.0**nd  # decimal ties, as near as binary gets
        vals = np.concatenate(
            [
                rng.normal(0, 10, 4000),
                rng.normal(0, 1e-4, 1000),
                ties,
                np.nextafter(ties, np.inf),
                np.nextafter(ties, -np.inf),
                [0.0, -0.0, 1e-12, -1e-12, 5e-9, 2.675, 1.0005, 0.125, 1e17, -3e20, 1e300, 4.5e15],
                [np.nan, np.inf, -np.inf],
            ]
        )
        want = [_r(v, nd) for v in vals]
        got = rounded(vals, nd)
        assert json.dumps(got) == json.dumps(want)  # json tells -0.0 from 0.0
        mat = vals[:3000].reshape(-1, 6)
        assert json.dumps(rounded(mat, nd)) == json.dumps([[_r(v, nd) for v in row] for row in mat])
    assert all(math.isfinite(v) for v in rounded(np.array([1.5, 2.5]), 0))


def test_rounding_several_groups_at_once_is_each_groups_rounding():
    """rounded_many (the engine's one pass over an answer's numbers) keeps each group's decimals and
    shape, with and without values that _r must round itself (ties, huge, non-finite)."""
    from service.engine import rounded_many

    rng = np.random.default_rng(6)
    plain = [(rng.normal(0, 10, (7, 3)), 3), (rng.normal(0, 1, 5), 8), (rng.normal(0, 1, (0, 4)), 4)]
    odd = [(np.array([[2.675, np.nan], [1e300, 0.125]]), 2), (np.array([1.0005, -np.inf, 0.5]), 3)]
    for groups in (plain, odd + plain, plain[:1] + odd):
        got = rounded_many(groups)
        want = [
            [_r(v, nd) for v in a] if a.ndim == 1 else [[_r(v, nd) for v in row] for row in a]
            for a, nd in groups
        ]
        assert json.dumps(got) == json.dumps(want)


def test_engine_answers_the_same_json_bytes(default_bundle):
    """The default answer (everything but the timings) of the rewritten engine against the reference
    pipeline: encode_bev + stack, the box-by-box NMS, the in-range count and _frame as they were."""
    from types import SimpleNamespace

    bundle = load_bundle(default_bundle)
    cs = CalibratorSet.load(bundle.calibrators_path, expected_model_sha256=bundle.onnx_sha256)
    rt = DetectorRuntime(bundle, threads=1)
    store = SimpleNamespace(active=lambda: SimpleNamespace(version=3, calibrators=cs))
    engine = Engine(bundle, rt, store)
    clouds = [simulate_frame(p, 21, i).scan.points for p in ("kitti64", "nuscenes32") for i in range(2)]
    cases = [(0.1, (0.68, 0.95), True), (0.0, (0.5, 0.9, 0.99), True), (0.3, (0.68,), False)]
    for thr, levels, calibrated in cases:
        got = engine.detect(clouds, thr, levels, calibrated)
        again = engine.detect(clouds, thr, levels, calibrated)  # the cached cutoff answers the same
        use = cs if calibrated else IDENTITY
        frames = []
        for pts in clouds:
            score, reg, logvar = rt.infer(np.stack([encode_bev(pts, bundle.geometry)]))
            plain = decode_mod.rotated_nms
            decode_mod.rotated_nms = nms_reference
            try:
                det = decode_mod.decode_output(
                    score[0, 0],
                    reg[0],
                    logvar[0],
                    bundle.geometry,
                    bundle.normalisation,
                    bundle.decode,
                    use.raw_score_cutoff(thr),
                )
            finally:
                decode_mod.rotated_nms = plain
            frames.append(
                {
                    "points": len(pts),
                    "points_in_range": in_range_reference(pts, bundle.geometry),
                    "detections": frame_reference(det, use, thr, levels),
                }
            )
        want = {
            "calibration_version": 3,
            "calibrated": calibrated,
            "covariance": {
                "variables": ["x", "y", "l", "w", "yaw"],
                "correlation": [[_r(v, 6) for v in row] for row in use.correlation_.matrix_],
                "source": use.correlation_.source_,
            },
            "frames": frames,
        }
        for doc in (got, again):
            for f in doc["frames"]:
                f.pop("timing_ms")
            assert json.dumps(doc, separators=(",", ":")) == json.dumps(want, separators=(",", ":"))
        assert sum(len(f["detections"]) for f in want["frames"]) > 0


def test_an_interval_is_its_two_quantiles_to_the_bit():
    """RegressorCalibrator.interval computes both bounds in one broadcast ppf call."""
    from calibrators.methods import METHODS
    from calibrators.regression import RegressorCalibrator, interval_quantiles

    rng = np.random.default_rng(9)
    mean, var = rng.normal(0, 1, 400), rng.uniform(0.01, 2, 400)
    target = mean + rng.normal(0, 1.3, 400) * np.sqrt(var)
    names = [n for n, m in METHODS.items() if m.kind == "location-scale"]
    assert {"temperature", "isotonic"} <= set(names)
    for name in names:
        cal = RegressorCalibrator(name).fit(mean, var, target)
        for level in (0.5, 0.68, 0.95, 0.999):
            lo, hi = interval_quantiles(level)
            got = cal.interval(mean[:50], var[:50], level)
            np.testing.assert_array_equal(got[0], cal.ppf(mean[:50], var[:50], lo))
            np.testing.assert_array_equal(got[1], cal.ppf(mean[:50], var[:50], hi))
            one = cal.interval(mean[3], var[3], level)
            assert one[0] == cal.ppf(mean[3], var[3], lo) and one[1] == cal.ppf(mean[3], var[3], hi)


def test_intervals_at_several_levels_are_each_levels_interval_to_the_bit():
    """compute_intervals asks each regressor for all levels at once (``intervals``, which ``interval``
    also calls): each end is ppf of its quantile level to the bit, for every method, conformal ones with
    their distance bands too."""
    from calibrators.conformal import ConformalRegressorCalibrator
    from calibrators.methods import METHODS
    from calibrators.regression import RegressorCalibrator, interval_quantiles

    rng = np.random.default_rng(11)
    n = 600
    mean, var = rng.normal(0, 1, n), rng.uniform(0.01, 2, n)
    dist = rng.uniform(0, 70, n)
    target = mean + rng.normal(0, 1.0 + dist / 40, n) * np.sqrt(var)  # wider far away: bands differ
    cals = [
        RegressorCalibrator(m).fit(mean, var, target)
        for m, s in METHODS.items()
        if s.kind == "location-scale"
    ]
    conformal = ConformalRegressorCalibrator(min_band=50).fit(mean, var, target, dist)
    assert len(np.unique(conformal.group_)) > 1  # several band groups, so the band lookup is exercised
    cals.append(conformal)
    levels = (0.5, 0.68, 0.95, 0.999)
    for cal in cals:
        for d in (dist[:80], None):
            got = cal.intervals(mean[:80], var[:80], levels, d)
            assert list(got) == list(levels)
            for level in levels:
                lo, hi = interval_quantiles(level)
                np.testing.assert_array_equal(got[level][0], cal.ppf(mean[:80], var[:80], lo, d))
                np.testing.assert_array_equal(got[level][1], cal.ppf(mean[:80], var[:80], hi, d))


def test_box_corners_are_the_einsum_rotation_to_the_bit():
    """bev_corners (no np.stack / einsum) gives the stacked-and-rotated corners of before, signed zeros
    included, for any yaw and size."""
    rng = np.random.default_rng(13)
    n = 500
    boxes = np.column_stack(
        [
            rng.uniform(-40, 40, (n, 2)),
            rng.normal(-1, 0.3, n),
            rng.uniform(0.5, 6, n),
            rng.uniform(0.5, 3, n),
            rng.uniform(1, 2, n),
            np.r_[rng.uniform(-7, 7, n - 6), 0.0, -0.0, np.pi / 2, np.pi, -np.pi, 2 * np.pi],
        ]
    )
    got, want = bev_corners(boxes), corners_reference(boxes)
    assert got.shape == want.shape == (n, 4, 2)
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_a_run_queued_behind_another_reports_its_wait_apart_from_its_inference(default_bundle):
    rt = DetectorRuntime(load_bundle(default_bundle), threads=1)
    cloud = simulate_frame("kitti64", 0, 0).scan.points
    alone = rt.detect_batch([cloud])[1][0]
    assert alone.session_wait_ms < 50.0  # nobody else held the session
    got: list = []
    with rt._run_lock:  # another request's run holds the session
        t = threading.Thread(target=lambda: got.append(rt.detect_batch([cloud])[1][0]))
        t.start()
        time.sleep(0.8)
    t.join(30)
    queued = got[0]
    assert queued.session_wait_ms >= 300.0  # the 0.8 s the session was held, less its BEV pass
    # the run itself is timed from when the session was free: as long as the run alone, not the wait
    assert queued.inference_ms < queued.session_wait_ms
    assert queued.inference_ms < 4 * alone.inference_ms + 50.0
