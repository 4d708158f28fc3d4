"""``calidet realism``: sim-vs-real statistics and gates, on a tiny simulated dataset and the real sample."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from detector.kitti import KittiFrame
from detector.sim.realism import compare, parse_sim_args, write_report


@pytest.fixture(scope="module")
def tiny_sim(tmp_path_factory) -> Path:
    """6 kitti64 frames (train = 3 of them); ``dev`` lists the same 3, so as "real" it reads the same frames."""
    from detector.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("realism_sim")
    generate_dataset("kitti64", 6, 3, root, workers=1, progress=False)
    shutil.copy(root / "ImageSets" / "train.txt", root / "ImageSets" / "dev.txt")
    return root


@pytest.fixture(scope="module")
def dim_sim(tiny_sim, tmp_path_factory) -> Path:
    """A copy of ``tiny_sim`` with every reflectance halved."""
    root = tmp_path_factory.mktemp("realism_dim") / "kitti"
    shutil.copytree(tiny_sim, root)
    for f in (root / "velodyne").glob("*.bin"):
        pts = np.fromfile(f, dtype="<f4").reshape(-1, 4)
        pts[:, 3] *= np.float32(0.5)
        pts.tofile(f)
    return root


def _strip(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if k != "root"}


def test_self_compare_passes_and_matches(tiny_sim, tmp_path):
    res = compare({"a": str(tiny_sim), "b": str(tiny_sim)}, str(tiny_sim), frames=200)
    assert res["real"]["frames"] == res["sim"]["a"]["frames"] == 3
    assert _strip(res["sim"]["a"]) == _strip(res["real"]) == _strip(res["sim"]["b"])
    for label in ("a", "b"):
        assert all(g["pass"] for g in res["gates"][label].values()), res["gates"][label]
        assert res["gates"][label]["reflectance_median"]["ratio"] == pytest.approx(1.0)
    cars = res["real"]["cars"]
    assert cars["n"] > 0 and sum(cars["n_per_band"]) <= cars["n"]
    assert sum(cars["occlusion_mix"]) == pytest.approx(1.0)
    assert sum(cars["truncation_mix"]) == pytest.approx(1.0)
    assert 0.0 < res["real"]["ground_fraction"] < 1.0
    assert sum(res["real"]["reflectance"]["hist"]) == pytest.approx(1.0)

    out = write_report(res, tmp_path / "report")
    for name in ("README.md", "realism.json", "reflectance.png", "elevation.png", "points_per_car.png",
                 "car_sizes.png", "range_bands.png"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    text = (out / "README.md").read_text()
    assert "| statistic | real | sim a | sim b |" in text and "FAIL" not in text
    assert json.loads((out / "realism.json").read_text())["gates"]["a"]["elevation_median"]["pass"]


def test_scaled_reflectance_fails_its_gate(tiny_sim, dim_sim):
    res = compare({"dim": str(dim_sim)}, str(tiny_sim))
    g = res["gates"]["dim"]
    assert not g["reflectance_median"]["pass"]
    assert g["reflectance_median"]["ratio"] == pytest.approx(0.5, rel=1e-5)
    assert res["sim"]["dim"]["reflectance"]["mean"] == pytest.approx(
        0.5 * res["real"]["reflectance"]["mean"], rel=1e-5
    )
    # geometry and labels are untouched: every other gate still passes
    assert all(g[k]["pass"] for k in g if k != "reflectance_median")


def test_sim_args():
    assert parse_sim_args(["before=/a", "after=/b/c"]) == {"before": "/a", "after": "/b/c"}
    assert parse_sim_args(["/x/sim_new"]) == {"sim_new": "/x/sim_new"}
    with pytest.raises(ValueError):
        parse_sim_args(["a=/x", "a=/y"])


def test_against_real_kitti(real_data, tiny_sim):
    res = compare({"sim": str(tiny_sim)}, str(real_data / "kitti"), frames=2, real_frames=4)
    real = res["real"]
    assert real["frames"] == 4 and res["sim"]["sim"]["frames"] == 2
    assert 0.0 < real["reflectance"]["median"] < 1.0
    assert -20.0 < real["elevation"]["median"] < 0.0
    assert real["range_bands"]["points_per_frame_mean"] > 50_000
    assert set(res["gates"]["sim"]) == {
        "reflectance_median",
        "reflectance_zero_fraction",
        "elevation_median",
        "points_per_car",
        "car_height_std",
        "car_view",
    }


def _stats(points_by_range: dict[float, list[int]], view_cos: np.ndarray | None = None) -> dict:
    """Realism stats whose only content is cars at the given ranges with the given point counts (and
    |cos(heading - bearing)|, end-on by default)."""
    from detector.sim.realism import car_stats

    rng = np.concatenate([np.full(len(v), r) for r, v in points_by_range.items()])
    pts = np.concatenate([np.asarray(v) for v in points_by_range.values()])
    n = len(pts)
    cars = {"range": rng, "points": pts, "l": np.full(n, 4.0), "w": np.full(n, 1.6), "h": np.full(n, 1.5)}
    cars |= {"occluded": np.zeros(n, int), "truncated": np.zeros(n)}
    cars["view_cos"] = np.ones(n) if view_cos is None else np.asarray(view_cos, dtype=float)
    return {
        "reflectance": {"median": 0.3, "zero_fraction": 0.1},
        "elevation": {"median": -7.0},
        "cars": car_stats(cars, 10),
    }


def test_points_per_car_gate_holds_big_bands_to_25_percent_and_small_ones_to_their_interval():
    from detector.sim.realism import gates

    # 12 real cars at 35 m (a big band) and 4 at 55 m (a small one, widely spread)
    real = _stats({35.0: [40] * 6 + [44] * 6, 55.0: [10, 14, 21, 24]})
    real_ci = real["cars"]["points_median_ci90_per_band"][5]
    assert real_ci[0] <= 17.5 <= real_ci[1] and real_ci[1] - real_ci[0] > 5
    good = gates(_stats({35.0: [45] * 20, 55.0: [12] * 20}), real)["points_per_car"]
    assert good["pass"] and good["inside_real_ci90"] == {"50-60": True}
    assert good["ratio_per_band"]["30-40"] == pytest.approx(45 / 42)
    # the small band far outside its interval and 25 %: fails
    assert not gates(_stats({35.0: [45] * 20, 55.0: [4] * 20}), real)["points_per_car"]["pass"]
    # a big band 40 % off fails, whatever the interval (none is granted to bands of >= 10 real cars)
    off = gates(_stats({35.0: [59] * 20, 55.0: [12] * 20}), real)["points_per_car"]
    assert not off["pass"] and "30-40" not in off["inside_real_ci90"]


def test_view_cos_is_one_end_on_and_zero_side_on():
    from detector.kitti import KittiObject
    from detector.sim.camera import synthetic_calib
    from detector.sim.realism import car_records

    # LiDAR boxes [x y z l w h yaw]: ahead pointing away, ahead broadside, diagonal along its bearing
    boxes = np.array(
        [
            [20, 0, -1, 4, 1.6, 1.5, 0.0],
            [20, 0, -1, 4, 1.6, 1.5, np.pi / 2],
            [10, 10, -1, 4, 1.6, 1.5, -3 * np.pi / 4],
        ]
    )
    car = KittiObject("Car", 0.0, 0, 0.0, (0, 0, 10, 20), (1.5, 1.6, 4.0), (0, 1, 20), 0.0)
    frame = KittiFrame("x", np.zeros((0, 4), np.float32), [car] * 3, synthetic_calib(), boxes)
    assert car_records(frame)["view_cos"] == pytest.approx([1.0, 0.0, 1.0], abs=1e-12)


def test_view_gate_holds_each_band_with_enough_real_cars_to_the_tolerance():
    from detector.sim.realism import gates

    real = _stats({30.0: [40] * 20, 70.0: [10] * 4}, view_cos=[0.95] * 20 + [0.1] * 4)
    assert real["cars"]["end_on_share_per_band"] == [None, 1.0, 0.0]
    near = gates(_stats({30.0: [40] * 20, 70.0: [10] * 4}, view_cos=[0.95] * 18 + [0.2] * 6), real)
    assert near["car_view"]["pass"] and near["car_view"]["diff_per_band"] == {"20-40": pytest.approx(-0.1)}
    # half the cars side-on where real ones are all end-on: fails; the 4-car band is not judged
    far = gates(_stats({30.0: [40] * 20, 70.0: [10] * 4}, view_cos=[0.95] * 10 + [0.2] * 14), real)
    assert not far["car_view"]["pass"] and set(far["car_view"]["diff_per_band"]) == {"20-40"}


def test_view_cos_agrees_with_the_annotators_observation_angle(real_data):
    """Through the real labels' own conversion: KITTI's alpha is the angle between the line of sight and
    the car's heading, so a car seen end-on has |sin(alpha)| = 1, as |cos(heading - bearing)| does."""
    from detector.kitti import KittiDataset
    from detector.sim.realism import car_records, frame_ids, in_camera_fov

    ds = KittiDataset(real_data / "kitti")
    got, want = [], []
    for fid in frame_ids(real_data / "kitti", "dev", 8):
        frame = ds.read(fid)
        got.extend(car_records(frame)["view_cos"])
        want.extend(abs(np.sin(frame.objects[i].alpha)) for i in in_camera_fov(frame))
    assert len(got) > 10
    assert np.allclose(got, want, atol=0.02)  # alpha is rounded to 0.01 rad in label_2


def test_view_gate_fails_an_empty_sim_band_and_passes_when_no_band_has_enough_real_cars():
    from detector.sim.realism import gates

    real = _stats({30.0: [40] * 20})
    empty = gates(_stats({10.0: [400] * 20}), real)["car_view"]  # no sim car at 20-40 m
    assert not empty["pass"] and empty["diff_per_band"] == {"20-40": None}
    few = gates(_stats({30.0: [40] * 20}, view_cos=[0.1] * 20), _stats({30.0: [40] * 9}))["car_view"]
    assert few["pass"] and few["diff_per_band"] == {}  # 9 real cars: too few to judge the band


def test_near_inset_is_the_depth_of_the_nearest_return_inside_the_box():
    from detector.sim.realism import near_inset

    box = np.array([20.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0])  # ahead, end-on: 2 m of box towards the sensor
    face = np.array([[18.1, y, z, 0.0] for y in (-0.5, 0.0, 0.5) for z in (-0.9, -0.6, -0.3)])
    ground = np.array([[18.01, 0.0, -1.7, 0.0]])  # inside the box, but at its bottom: not counted
    assert near_inset(np.vstack([face, ground]), box) == pytest.approx(0.1)
    side = box.copy()
    side[6] = np.pi / 2  # broadside: 0.8 m of box towards the sensor
    assert near_inset(face + [1.2, 0, 0, 0], side) == pytest.approx(0.8 - (20 - 19.3))
    assert np.isnan(near_inset(face[:4], box))  # too few returns


def test_height_in_box_is_the_median_return_height_as_a_fraction_of_the_box():
    from detector.boxes import points_in_box_mask
    from detector.sim.realism import height_in_box

    box = np.array([20.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0])  # bottom at z = -1.75, top at -0.25
    low = np.array([[18.5, y, -1.45, 0.0] for y in np.linspace(-0.5, 0.5, 8)])  # 0.2 of h
    roof = np.array([[20.0, y, -0.4, 0.0] for y in np.linspace(-0.5, 0.5, 5)])  # 0.9 of h
    pts = np.vstack([low, roof])
    assert height_in_box(pts, box, points_in_box_mask(pts, box)) == pytest.approx(0.2)
    pts = np.vstack([low[:3], roof, roof + [0.5, 0, 0, 0]])
    assert height_in_box(pts, box, points_in_box_mask(pts, box)) == pytest.approx(0.9)
    assert np.isnan(height_in_box(low, box, points_in_box_mask(low, box)))  # 8 returns: too few


def _cars(ranges: list[float], points: list[int], **extra: np.ndarray) -> dict[str, np.ndarray]:
    """car_stats' input for end-on 4 x 1.6 x 1.5 m cars at ``ranges`` (visible unless ``occluded`` given)."""
    n = len(ranges)
    cars = {
        "range": np.array(ranges),
        "points": np.array(points),
        "occluded": np.zeros(n, dtype=int),
        "l": np.full(n, 4.0),
        "w": np.full(n, 1.6),
        "h": np.full(n, 1.5),
        "truncated": np.zeros(n),
        "view_cos": np.ones(n),
    }
    return {**cars, **extra}


def test_occlusion_per_band_counts_levels_1_and_2_and_visible_cars_keep_their_own_median():
    from detector.sim.realism import car_stats

    # 0-20 m: two visible cars (100 points at 5 m, 300 at 8 m) and one partly occluded (10); 20-40 m: one largely
    # occluded and one of unknown occlusion (level 3: left out of the share); nothing beyond 40 m
    cars = _cars([5.0, 8.0, 12.0, 25.0, 30.0], [100, 300, 10, 7, 3], occluded=np.array([0, 0, 1, 2, 3]))
    got = car_stats(cars, 1)
    assert got["occluded_share_per_band"] == [pytest.approx(1 / 3), 1.0, None]
    assert got["n_occlusion_per_band"] == [3, 1, 0]
    # scaled to 30 m: 100 (5/30)^2 and 300 (8/30)^2, their median
    want = (100 * (5 / 30) ** 2 + 300 * (8 / 30) ** 2) / 2
    assert got["visible_points_30m_median_per_band"] == [pytest.approx(want), None, None]
    assert got["n_visible_per_band"] == [2, 0, 0]


def test_blocked_share_counts_the_azimuth_bins_where_a_closer_return_hides_the_car():
    from detector.boxes import points_in_box_mask
    from detector.sim.realism import blocked_share

    box = np.array([30.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0])  # end-on at 30 m: 1.6 m wide, ~3.1 deg of azimuth

    def polar(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = np.hypot(p[:, 0], p[:, 1])
        return r, np.arctan2(p[:, 1], p[:, 0]), np.arctan2(p[:, 2], r)

    assert blocked_share(*polar(np.zeros((0, 3))), box) == 0.0
    # a wall of returns at 20 m covering the left half of the car's azimuth span, at its height
    ys = np.linspace(0.0, 0.8 * 20 / 28, 40)
    wall = np.array([[20.0, y, z] for y in ys for z in (-1.2, -0.6)])
    assert blocked_share(*polar(wall), box) == pytest.approx(0.5, abs=0.1)
    # the same returns on the ground (below the car's elevation window), or behind the car: nothing hidden
    assert blocked_share(*polar(wall * [1, 1, 0] + [0, 0, -1.73]), box) == 0.0
    assert blocked_share(*polar(wall * [2, 2, 1]), box) == 0.0
    # the whole span blocked
    full = np.array([[20.0, y, -0.8] for y in np.linspace(-0.6, 0.6, 80)])
    assert blocked_share(*polar(full), box) == 1.0
    # a car side-on straight ahead at 6 m: its own near face lies closer than its nearest corner
    side = np.array([6.0, 0.0, -0.97, 4.4, 1.8, 1.5, np.pi / 2])
    face = np.array([[5.1, y, z] for y in np.linspace(-2.1, 2.1, 600) for z in (-1.2, -0.8, -0.5)])
    assert blocked_share(*polar(face), side) > 0.5  # counted as its own blocker
    own = points_in_box_mask(face, side, 0.4)
    assert own.all() and blocked_share(*polar(face), side, own) == 0.0


def test_car_stats_report_the_blocked_share_per_view_band():
    from detector.sim.realism import car_stats

    cars = _cars([5.0, 8.0, 25.0, 45.0], [100, 300, 10, 7], blocked=np.array([0.0, 0.6, 0.2, 0.9]))
    got = car_stats(cars, 1)
    assert got["blocked_share_mean_per_band"] == [pytest.approx(0.3), pytest.approx(0.2), pytest.approx(0.9)]
    assert got["blocked_half_share_per_band"] == [0.5, 0.0, 1.0]
    assert got["n_blocked_per_band"] == [2, 1, 1]


def test_structure_offsets_find_the_near_edge_of_each_side_s_structure():
    from detector.sim.realism import structure_offsets

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (4000, 2)), np.full(4000, -1.73), np.zeros(4000)]
    xs = np.linspace(-14, 14, 60)
    left = np.array([[x, 15.0 + d, -1.73 + h, 0.0] for x in xs for d in (0.0, 0.5) for h in (2.3, 2.7)])
    right = np.array([[x, -8.0, -1.73 + h, 0.0] for x in xs for h in (2.2, 2.8)])
    low = np.array([[x, -4.0, -1.73 + 1.2, 0.0] for x in xs])  # a parked car's height: not structure
    got = structure_offsets(np.vstack([ground, left, right, low]))
    assert got[0] == pytest.approx(15.0, abs=0.01) and got[1] == pytest.approx(8.0, abs=0.01)
    only_left = structure_offsets(np.vstack([ground, left]))
    assert only_left[0] == pytest.approx(15.0, abs=0.01) and np.isnan(only_left[1])


def test_car_stats_report_which_way_the_cars_face_on_each_side():
    """Left (y > 2.5 m) and right (y < -2.5 m) of the sensor, the share of cars heading against its +x;
    cars ahead (|y| <= 2.5 m) count on neither side."""
    from detector.sim.realism import car_stats

    cars = _cars(
        [10.0, 12.0, 15.0, 20.0, 25.0, 30.0],
        [100] * 6,
        y=np.array([6.0, 7.0, 8.0, -6.0, -7.0, 1.0]),
        facing_sensor=np.array([1, 1, 0, 0, 0, 1]),
    )
    got = car_stats(cars, 1)
    assert got["facing_sensor_share_by_side"] == {"left": pytest.approx(2 / 3), "right": 0.0}
    assert got["n_by_side"] == {"left": 3, "right": 2}
    no_side = car_stats(_cars([10.0], [100]), 1)  # records of an older report: no side figures
    assert no_side["facing_sensor_share_by_side"] == {}


def test_car_records_mark_a_car_heading_against_the_sensor_as_facing_it(real_data):
    from detector.kitti import KittiDataset
    from detector.sim.realism import car_records, in_camera_fov

    frame = KittiDataset(real_data / "kitti").read("000129")  # a row parked on the left, facing the camera
    rec = car_records(frame)
    boxes = frame.boxes[in_camera_fov(frame)]
    np.testing.assert_array_equal(rec["facing_sensor"], (np.cos(boxes[:, 6]) < 0).astype(int))
    np.testing.assert_array_equal(rec["y"], boxes[:, 1])
    ry = np.array([o.rotation_y for o in frame.objects if o.type == "Car"])
    assert (ry > 0).all() and rec["facing_sensor"].all()  # KITTI's rotation_y > 0: facing the camera


def test_an_earlier_reports_columns_are_kept_first_and_must_match(tiny_sim, dim_sim, tmp_path):
    """``--keep``: an earlier report's simulated columns come first, as stored, gates recomputed; a report
    of other real frames, or one that measured other statistics, is refused, and so is a label twice."""
    from detector.sim.realism import _same, keep_columns

    earlier = json.loads(json.dumps(compare({"dim": str(dim_sim)}, str(tiny_sim))))  # as read back
    res = keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), earlier)
    assert list(res["sim"]) == ["dim", "a"] and list(res["gates"]) == ["dim", "a"]
    assert res["sim"]["dim"] == earlier["sim"]["dim"]
    assert (
        not res["gates"]["dim"]["reflectance_median"]["pass"]
        and res["gates"]["a"]["reflectance_median"]["pass"]
    )
    assert (
        "| statistic | real | sim dim | sim a |"
        in (write_report(res, tmp_path, figures=False) / "README.md").read_text()
    )
    with pytest.raises(ValueError, match="both kept and measured"):
        keep_columns(compare({"dim": str(tiny_sim)}, str(tiny_sim)), earlier)
    other_real = json.loads(json.dumps(earlier))
    other_real["real"]["frames"] += 1
    with pytest.raises(ValueError, match="other real frames"):
        keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), other_real)
    nudged = json.loads(json.dumps(earlier))  # a last-digit difference in a stored median still keeps
    nudged["real"]["reflectance"]["median"] *= 1 + 1e-12
    nudged["real"]["elevation"]["p10"] *= 1 + 1e-7  # a float32 statistic's last digit
    assert list(keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), nudged)["sim"]) == ["dim", "a"]
    with pytest.raises(ValueError, match="no simulated column"):
        keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), {**earlier, "sim": {}})
    old_code = json.loads(json.dumps(earlier))
    del old_code["sim"]["dim"]["structure_offset"]
    with pytest.raises(ValueError, match="lacks statistics"):
        keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), old_code)
    # a figure added inside a statistic since the earlier report: kept columns show it blank
    before_rows = json.loads(json.dumps(earlier))
    for col in (before_rows["real"], before_rows["sim"]["dim"]):
        for key in ("refl_nonzero_median_per_band", "refl_nonzero_p90_per_band", "n_refl_nonzero_per_band"):
            del col["cars"][key]
        del col["_car_arrays"]["refl_nonzero"]
    kept = keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), before_rows)
    assert kept["sim"]["dim"] == before_rows["sim"]["dim"]
    report = (write_report(kept, tmp_path / "rows", figures=False) / "README.md").read_text()
    row = next(
        line
        for line in report.splitlines()
        if line.startswith("| share of a car's returns with nonzero reflectance 0-20 m (median")
    )
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "– (0)" and cells[1] != "– (0)" and cells[3] == cells[1]  # real, dim (kept), a
    changed = json.loads(json.dumps(before_rows))
    changed["real"]["cars"]["points_median_per_band"][2] += 1  # a figure both hold must still match
    with pytest.raises(ValueError, match="other real frames"):
        keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), changed)
    assert not _same(2901622, 2901624) and _same(2901622, 2901622)  # counts exactly, at any size ...
    assert _same(-16.131079483032227, -16.13107795715332)  # ... float32 statistics to their last digit
    counted = json.loads(json.dumps(earlier))
    counted["real"]["reflectance"]["n"] += 2  # a count is exact: two points more are other frames
    with pytest.raises(ValueError, match="other real frames"):
        keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), counted)
    for path in (("elevation", "p10"), ("ground_fraction",)):  # missing outside the per-car rows: refused
        cut = json.loads(json.dumps(earlier))
        del (cut["real"][path[0]] if len(path) == 2 else cut["real"])[path[-1]]
        with pytest.raises(ValueError, match="other real frames"):
            keep_columns(compare({"a": str(tiny_sim)}, str(tiny_sim)), cut)
