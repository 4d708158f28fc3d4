"""The synthetic LiDAR world: KITTI-format round trip, plausibility, determinism, domains."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from detector.boxes import count_points_in_boxes, points_in_box_mask
from detector.kitti import KittiDataset
from detector.sim.generate import LABEL_REGION, annotated, generate_dataset, simulate_frame
from detector.sim.profiles import get_profile
from detector.sim.raycast import detection_probability


def test_roundtrip_through_kitti_reader(sim_kitti):
    ds = KittiDataset(sim_kitti)
    assert ds.frame_ids() == [f"{i:06d}" for i in range(10)]
    assert ds.frame_ids("train") == ["000000", "000002", "000004", "000006", "000008"]
    for fid in ds.frame_ids():
        sf = simulate_frame("kitti64", 7, int(fid))
        frame = ds.read(fid)
        np.testing.assert_array_equal(frame.points, sf.scan.points)
        assert [o.type for o in frame.objects] == [o.type for o in sf.labels]
        d = frame.boxes - sf.boxes
        d[:, 6] = np.angle(np.exp(1j * d[:, 6]))
        assert np.abs(d).max() < 1e-3


def test_deterministic_whatever_the_batch(tmp_path):
    generate_dataset("nuscenes32", 3, 11, tmp_path / "a", workers=1, progress=False)
    generate_dataset("nuscenes32", 5, 11, tmp_path / "b", workers=2, progress=False)
    for i in range(3):
        name = f"velodyne/{i:06d}.bin"
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (
        simulate_frame("kitti64", 11, 0).scan.points.shape
        != simulate_frame("nuscenes32", 11, 0).scan.points.shape
    )


@pytest.mark.parametrize(
    ("profile", "lo", "hi"), [("kitti64", 80_000, 140_000), ("nuscenes32", 20_000, 45_000)]
)
def test_point_counts_plausible(profile, lo, hi):
    counts = [len(simulate_frame(profile, 3, i).scan.points) for i in range(4)]
    assert all(lo <= n <= hi for n in counts), counts


def test_near_unoccluded_cars_get_hundreds_far_or_occluded_few():
    near, far, occluded = [], [], []
    for i in range(6):
        f = simulate_frame("kitti64", 5, i)
        for obj, box, n in zip(f.labels, f.boxes, count_points_in_boxes(f.scan.points, f.boxes), strict=True):
            if obj.type != "Car":
                continue
            dist = float(np.hypot(box[0], box[1]))
            if dist < 15 and obj.occluded == 0:
                near.append(n)
            elif dist > 50:
                far.append(n)
            if obj.occluded == 2 and dist > 15:
                occluded.append(n)
    assert near and far and occluded
    assert np.median(near) > 300
    assert np.median(far) < 60
    assert np.median(occluded) < 0.3 * np.median(near)


def test_no_point_inside_a_solid_object():
    for profile in ("kitti64", "nuscenes32"):
        f = simulate_frame(profile, 2, 1)
        pts = f.scan.points
        margin = 4 * 0.05 + 0.02  # range noise can push a return a little way in
        for (cx, cy, cz, l, w, h, yaw, _, _), cham in zip(f.scene.boxes, f.scene.chamfers, strict=True):
            # a chamfered box is solid inside the box without its cut edges
            l = l - 2 * max(cham[0], cham[2])
            if min(l, w, h) <= 2 * margin:
                continue
            shrunk = np.array([cx, cy, cz, l - 2 * margin, w - 2 * margin, h - 2 * margin, yaw])
            assert points_in_box_mask(pts, shrunk).sum() == 0


def test_chamfered_box_is_hit_on_its_slope():
    """A ray at the cut top-front edge of a box passes over it; one lower hits the slope, not a face."""
    from detector.sim.raycast import _convex_hit

    half = np.array([2.0, 1.0, 0.5])
    cham = np.array([1.0, 0.5, 0.0, 0.0])  # front run 1 m, drop 0.5 m
    o = np.array([10.0, 0.0, 0.45])  # in front of the box, just below its top
    dl = np.array([[-1.0, 0.0, 0.0]])
    t_near, t_far, _ = _convex_hit(o, dl, half, np.zeros(4))
    assert t_near[0] == pytest.approx(8.0)  # the plain box: its front face
    t_near, t_far, cosi = _convex_hit(o, dl, half, cham)
    # the slope z = 0.5 - 0.5 * (x - 1) / 1 meets z = 0.45 at x = 1.1
    assert t_near[0] == pytest.approx(8.9) and t_far[0] > t_near[0]
    assert cosi[0] == pytest.approx(0.5 / np.hypot(1.0, 0.5))
    o_high = np.array([10.0, 0.0, 0.49])
    t_near, _, _ = _convex_hit(o_high, dl, half, cham)
    assert t_near[0] == pytest.approx(10.0 - 1.02)


def test_labels_carry_kitti_attributes():
    f = simulate_frame("kitti64", 0, 2)
    levels = {o.occluded for o in f.labels}
    assert levels <= {0, 1, 2, 3} and len(levels) >= 2
    in_view = [o for o in f.labels if o.truncated < 0.5]
    assert in_view and all(o.bbox[3] > o.bbox[1] for o in in_view)
    assert any(o.difficulty() == 0 for o in f.labels)
    assert {o.type for o in f.labels} >= {"Car"}


def test_domains_differ_in_car_sizes():
    def lengths(profile):
        return [
            b[3]
            for i in range(5)
            for o, b in zip(
                simulate_frame(profile, 1, i).labels, simulate_frame(profile, 1, i).boxes, strict=True
            )
            if o.type == "Car"
        ]

    assert np.mean(lengths("nuscenes32")) > np.mean(lengths("kitti64")) + 0.4


def test_generate_resumes_and_refuses_another_world(tmp_path):
    from detector.sim.generate import generate_dataset

    out = tmp_path / "w"
    generate_dataset("nuscenes32", 2, 0, out, workers=1, progress=False)
    first = (out / "velodyne" / "000001.bin").read_bytes()
    (out / "calib" / "000001.txt").unlink()  # an interrupted frame: no calib yet
    (out / "velodyne" / "000001.bin").write_bytes(b"partial")
    generate_dataset("nuscenes32", 2, 0, out, workers=1, progress=False)
    assert (out / "velodyne" / "000001.bin").read_bytes() == first
    with pytest.raises(ValueError, match="another world"):
        generate_dataset("nuscenes32", 2, 1, out, workers=1, progress=False)


def test_kitti64_labels_like_kittis_annotators():
    """Cars too small in the image or with too few returns become DontCare (3D box kept), unseen ones
    get no label; nuscenes32 keeps labelling everything in its region."""
    prof = get_profile("kitti64")
    dontcare, cars = 0, 0
    for i in range(4):
        f = simulate_frame(prof, 5, i)
        returns = np.bincount(f.scan.hit_owner[f.scan.hit_owner >= 0], minlength=len(f.scene.objects))
        x0, x1, y0, y1 = LABEL_REGION
        in_region = [
            k for k, o in enumerate(f.scene.objects) if x0 <= o.box[0] <= x1 and y0 <= o.box[1] <= y1
        ]
        seen = [k for k in in_region if f.scan.rays_visible[k] > 0]
        assert len(f.labels) == len(seen)  # exactly the objects some ray reaches
        for k, lab, box in zip(seen, f.labels, f.boxes, strict=True):
            np.testing.assert_allclose(box, f.scene.objects[k].box)
            if lab.type == "DontCare":
                dontcare += 1
                assert returns[k] < prof.label_min_points or 0 < lab.bbox_height < prof.label_min_height_px
                assert (box[3:6] > 0).all()
            else:
                cars += lab.type == "Car"
                assert returns[k] >= prof.label_min_points
                assert lab.bbox_height == 0 or lab.bbox_height >= prof.label_min_height_px
                assert annotated(lab, int(returns[k]), prof)
    assert dontcare > 0 and cars > 0
    assert all(o.type != "DontCare" for i in range(2) for o in simulate_frame("nuscenes32", 5, i).labels)


def test_detection_threshold_loses_dark_far_returns_first():
    prof = get_profile("kitti64")
    t = np.array([5.0, 20.0, 35.0, 50.0, 70.0])
    ones = np.ones_like(t)
    paint = detection_probability(0.4 * ones, ones, t, prof, prof.vehicle_refl_scale * ones)
    road = detection_probability(0.12 * ones, 0.1 * ones, t, prof, None)
    assert np.all(np.diff(paint) < 0)  # farther: weaker
    assert paint[0] > 0.99 and paint[1] > 0.85 and paint[-1] < 0.5
    assert np.all(road[:-1] > 0.99) and road[-1] > 0.95  # bright diffuse surfaces barely lose any

    def far_object_returns(p) -> int:
        n = 0
        for i in range(3):
            f = simulate_frame(p, 2, i)
            far = np.hypot(f.scan.points[:, 0], f.scan.points[:, 1]) > 30
            n += int(((f.scan.hit_owner >= 0) & far).sum())
        return n

    # in whole frames: objects beyond 30 m keep fewer returns than without the threshold
    assert far_object_returns(prof) < 0.85 * far_object_returns(dataclasses.replace(prof, detect_power=0.0))


@pytest.mark.parametrize(
    ("index", "digest"),
    [
        (0, "eb04cb706bab20f5d511da6724459e8aebc8bb0540f84e2aea06c729ae924697"),
        (3, "c09c893c503b972ce90cc44776a1399806b98c81cc7cab7ddbf1e4d46e4dd6ad"),
    ],
)
def test_nuscenes32_world_is_pinned(tmp_path, index, digest):
    """nuscenes32 is the other domain: kitti64's realism changes must not move it (points and labels of
    two frames, as generated before those changes, byte for byte)."""
    assert _frame_digest(simulate_frame("nuscenes32", 7, index), tmp_path) == digest


def _frame_digest(frame, tmp_path) -> str:
    """sha256 of a frame as a dataset holds it: its velodyne bytes, then its label_2 file."""
    import hashlib

    from detector.kitti import write_labels

    h = hashlib.sha256(frame.scan.points.astype("<f4").tobytes())
    write_labels(tmp_path / "l.txt", frame.labels)
    h.update((tmp_path / "l.txt").read_bytes())
    return h.hexdigest()


def test_front_yards_put_a_fence_on_the_property_line_and_draw_nothing_when_off(monkeypatch):
    """kitti64's buildings stand 5-11 m behind the sidewalk with a fence or hedge on 60 % of property
    lines; a profile without yards (nuscenes32) draws nothing for them, so its scenes are unchanged."""
    from detector.sim import scene as scene_mod

    def boxes(prof, seed: int) -> np.ndarray:
        return scene_mod.make_scene(prof, np.random.default_rng(seed)).boxes

    nus = get_profile("nuscenes32")
    with_yards = boxes(nus, 3)
    monkeypatch.setattr(scene_mod, "_front_yard", lambda *a, **k: None)
    np.testing.assert_array_equal(boxes(nus, 3), with_yards)  # nothing drawn: the same scene
    monkeypatch.undo()

    prof = dataclasses.replace(
        get_profile("kitti64"), yard_fence=1.0, yard_bushes=(0, 0), parking_lot_share=0.0
    )
    fences = 0
    for seed in range(5):
        sc = scene_mod.make_scene(prof, np.random.default_rng(seed))
        road = sc.road
        b = sc.boxes
        s, t = road.to_road(b[:, 0], b[:, 1])
        # a fence: 0.25 m thick, 0.8-1.6 m tall, on the property line (0.15 m behind the sidewalk)
        thin = np.isclose(b[:, 4], 0.25) & (b[:, 5] >= 0.8) & (b[:, 5] <= 1.6)
        line = np.isclose(np.abs(t), road.half_width + road.sidewalk + 0.15, atol=1e-6)
        fences += int((thin & line).sum())
    assert fences > 0


def test_kerbside_cars_face_their_lanes_traffic():
    """kitti64's kerbside rows face their lane's direction of travel (right-hand traffic: along the road on
    the right kerb, against it on the left) 90 % of the time; the older rule, 70 % along the road on
    either kerb, stays where the profile leaves the field unset."""
    from detector.sim import scene as scene_mod

    def kerbside(prof) -> tuple[list[bool], list[bool]]:
        left, right = [], []
        for seed in range(12):
            sc = scene_mod.make_scene(prof, np.random.default_rng(seed))
            road = sc.road
            for o in sc.objects:
                if o.cls != "Car":
                    continue
                s, t = road.to_road(np.array(o.box[0]), np.array(o.box[1]))
                kerb = road.half_width - 1.45 <= abs(float(t)) <= road.half_width - 1.05
                if not kerb:
                    continue
                along = np.cos(o.box[6] - road.angle) > 0.9
                (left if t > 0 else right).append(bool(along))
        return left, right

    base = dataclasses.replace(
        get_profile("kitti64"), parking_lot_share=0.0, lane_traffic=0.0, cross_cars_max=0
    )
    left, right = kerbside(base)
    assert len(left) > 40 and len(right) > 40
    assert np.mean(left) < 0.2 and np.mean(right) > 0.8  # the left kerb's face the sensor's way back
    left, right = kerbside(dataclasses.replace(base, parked_with_traffic=None))
    assert 0.55 < np.mean(left) < 0.85 and 0.55 < np.mean(right) < 0.85


def test_parked_with_traffic_must_be_a_probability():
    with pytest.raises(ValueError, match="parked_with_traffic"):
        dataclasses.replace(get_profile("kitti64"), parked_with_traffic=1.5)


def _glass_scene(transmit: float, chamfer=(0.0, 0.0, 0.0, 0.0)):
    """A flat street: a 'car' whose only primitive is a glass box 10 m ahead, a wall 20 m ahead."""
    from detector.sim.scene import Ground, Road, Scene

    ground = Ground(-1.73, (0.0, 0.0), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    scene = Scene(ground, Road(0.0, 0.0, 6.0, 2.0))
    scene.add_object("Car", np.array([10.0, 0.0, -1.0, 2.0, 2.0, 1.46, 0.0]))
    scene.add_box(10.0, 0.0, -1.73, 2.0, 2.0, 1.46, 0.0, 0.5, 0, chamfer, transmit=transmit)
    scene.add_box(20.0, 0.0, -1.73, 0.5, 10.0, 4.0, 0.0, 0.5)  # the wall, no owner
    return scene


def test_glass_lets_rays_through_its_sides_but_not_its_roof_and_still_hides_what_is_behind():
    """A ray meeting a glass box's side passes with the box's ``transmit`` chance and returns from the
    wall behind it; rays meeting its roof (the top face) always return; and for the labels' occlusion
    the box is as visible as an opaque one, since a camera sees glass."""
    from detector.sim.raycast import cast

    prof = dataclasses.replace(
        get_profile("kitti64"), dropout=0.0, far_dropout=0.0, detect_power=0.0, range_noise=0.0
    )
    scans = {t: cast(_glass_scene(t), prof, np.random.default_rng(0)) for t in (0.0, 0.4, 1.0)}
    on_car = {t: s.points[s.hit_owner == 0] for t, s in scans.items()}
    on_top = {t: np.abs(p[:, 2] + 0.27) < 1e-4 for t, p in on_car.items()}  # the top face: z = -0.27
    side = {t: p[~on_top[t]] for t, p in on_car.items()}
    roof = {t: p[on_top[t]] for t, p in on_car.items()}
    assert len(side[0.0]) > 200 and len(roof[0.0]) > 20
    assert len(side[1.0]) == 0  # every side ray went through ...
    assert len(roof[1.0]) == len(roof[0.0])  # ... and no roof ray did
    assert len(side[0.4]) / len(side[0.0]) == pytest.approx(0.6, abs=0.06)
    # every ray that passed returned from farther on (the ground under and behind the box, the wall)
    behind = {t: ((s.points[:, 0] > 9.0) & (s.hit_owner != 0)).sum() for t, s in scans.items()}
    assert behind[1.0] - behind[0.0] == len(side[0.0])
    assert len(scans[1.0].points) == len(scans[0.0].points)
    seen = {t: int(s.rays_visible[0]) for t, s in scans.items()}
    assert seen[0.4] == seen[1.0] == seen[0.0] > 0
    assert scans[0.0].rays_alone[0] == scans[1.0].rays_alone[0]


def test_a_sloped_windscreen_passes_rays_too():
    """The windscreen and rear window (the chamfer cuts) are glass like the sides: with every window
    passing, none of them returns (this box's short roof meets no beam; the roof test is above)."""
    from detector.sim.raycast import cast

    prof = dataclasses.replace(get_profile("kitti64"), dropout=0.0, far_dropout=0.0, detect_power=0.0)
    prof = dataclasses.replace(prof, range_noise=0.0)
    cham = (0.6, 0.6, 0.4, 0.5)  # a windscreen facing the sensor, a rear window behind
    opaque = cast(_glass_scene(0.0, cham), prof, np.random.default_rng(0))
    glass = cast(_glass_scene(1.0, cham), prof, np.random.default_rng(0))
    top = -1.73 + 1.46
    on_slope = opaque.points[(opaque.hit_owner == 0) & (opaque.points[:, 2] > top - 0.55)]
    on_slope = on_slope[np.abs(on_slope[:, 2] - top) > 1e-4]
    assert len(on_slope) > 20  # the windscreen is hit when opaque
    left = glass.points[glass.hit_owner == 0]
    assert np.all(np.abs(left[:, 2] - top) < 1e-4)  # nothing but roof returns (none here)
    assert len(glass.points) == len(opaque.points)  # every ray that passed returned from farther on


def test_kitti64_windows_pass_rays_and_glass_transmit_must_be_a_probability():
    """kitti64's car windows let 40 % of the rays through (real cars' returns lie low on the body):
    every car's greenhouse is a glass box; nuscenes32's cars stay opaque (its world is pinned above)."""
    from detector.sim.generate import frame_rng
    from detector.sim.scene import make_scene

    assert get_profile("kitti64").glass_transmit == pytest.approx(0.4)
    for name, expected in (("kitti64", 0.4), ("nuscenes32", 0.0)):
        prof = get_profile(name)
        scene = make_scene(prof, frame_rng(prof, 0, 0))
        cars = [o for o in scene.objects if o.cls == "Car"]
        transmits = scene.transmits
        glass = [[transmits[p] for p in o.primitives if transmits[p] > 0] for o in cars]
        assert cars and all(g == ([expected] if expected else []) for g in glass)
        assert (transmits > 0).sum() == (len(cars) if expected else 0)
    with pytest.raises(ValueError, match="glass_transmit"):
        dataclasses.replace(get_profile("kitti64"), glass_transmit=-0.1)


def test_profile_fields_set_from_text_keep_their_types_and_refuse_the_rest():
    """``calidet simulate --set``: a field takes a literal of its own type (ints stay ints, tuples keep
    their length, None only where allowed); unknown fields, the profile's identity and wrong types fail."""
    from detector.sim.profiles import with_overrides

    base = get_profile("kitti64")
    p = with_overrides(
        base,
        {
            "glass_transmit": "0",
            "building_setback": "(0.5, 6)",
            "yard_bushes": "(0, 0)",
            "parked_with_traffic": "None",
        },
    )
    assert p.glass_transmit == 0.0 and isinstance(p.glass_transmit, float)
    assert p.building_setback == (0.5, 6.0) and p.yard_bushes == (0, 0) and p.parked_with_traffic is None
    assert with_overrides(base, {}) is base
    assert (
        with_overrides(get_profile("nuscenes32"), {"parked_with_traffic": "0.8"}).parked_with_traffic == 0.8
    )
    for key, text, why in (
        ("no_such_field", "1", "not a settable"),
        ("index", "3", "not a settable"),
        ("building_setback", "(1.0,)", "expected 2 values"),
        ("yard_bushes", "(0.5, 2)", "expected an integer"),
        ("glass_transmit", "None", "None is not allowed"),
        ("glass_transmit", "abc", "not a Python literal"),
        ("glass_transmit", "1.5", "glass_transmit must be in"),
        ("azimuth_steps", "True", "booleans"),
    ):
        with pytest.raises(ValueError, match=why):
            with_overrides(base, {key: text})


def test_a_world_with_fields_set_is_stamped_and_never_mixed(tmp_path):
    """The frames of ``generate_dataset(..., overrides=...)`` are the overridden profile's, the stamp names
    the fields, and the root refuses frames of another world (the plain one, or other values)."""
    from detector.kitti import KittiDataset
    from detector.sim.profiles import with_overrides

    over = {"glass_transmit": "0.0"}
    generate_dataset("kitti64", 2, 4, tmp_path / "w", workers=1, progress=False, overrides=over)
    assert "set=glass_transmit=0.0" in (tmp_path / "w" / "README.txt").read_text().splitlines()[0]
    expected = simulate_frame(with_overrides(get_profile("kitti64"), over), 4, 1).scan.points
    assert np.array_equal(KittiDataset(tmp_path / "w").read("000001").points, expected)
    assert not np.array_equal(simulate_frame("kitti64", 4, 1).scan.points, expected)  # the glass mattered
    for other in (None, {"glass_transmit": "0.2"}):
        with pytest.raises(ValueError, match="holds another world"):
            generate_dataset("kitti64", 2, 4, tmp_path / "w", workers=1, progress=False, overrides=other)


def test_laser_blocks_can_be_set_and_a_refused_world_keeps_its_splits(tmp_path):
    """elevation_blocks takes a tuple of (top, bottom, lasers) blocks, their counts integers; a run refused
    for being another world writes nothing, not even its split lists."""
    from detector.sim.profiles import with_overrides

    p = with_overrides(get_profile("kitti64"), {"elevation_blocks": "((2.0, -8.0, 32), (-8.5, -24.0, 32))"})
    assert p.elevation_blocks == ((2.0, -8.0, 32), (-8.5, -24.0, 32)) and len(p.elevations_deg()) == 64
    with pytest.raises(ValueError, match="expected an integer"):
        with_overrides(get_profile("kitti64"), {"elevation_blocks": "((2.0, -8.0, 32.0),)"})
    with pytest.raises(ValueError, match="empty"):
        with_overrides(get_profile("nuscenes32"), {"elevation_blocks": "((2.0, -8.0, 32),)"})
    with pytest.raises(ValueError, match="finite"):
        with_overrides(get_profile("kitti64"), {"traffic": "1e999"})
    generate_dataset("nuscenes32", 3, 0, tmp_path / "w", workers=1, progress=False)
    before = (tmp_path / "w" / "ImageSets" / "trainval.txt").read_text()
    with pytest.raises(ValueError, match="holds another world"):
        generate_dataset(
            "nuscenes32", 1, 0, tmp_path / "w", workers=1, progress=False, overrides={"traffic": "1.0"}
        )
    assert (tmp_path / "w" / "ImageSets" / "trainval.txt").read_text() == before


def test_a_world_names_its_simulator_and_refuses_another_version(tmp_path):
    """The stamp records the digest of the simulator's sources; resuming with other sources (a README
    that names another digest) is refused before anything is written, and a world stamped before the
    digest existed resumes as unrecorded, never as today's."""
    from detector.sim.generate import UNRECORDED, simulator_digest

    root = tmp_path / "w"
    generate_dataset("nuscenes32", 2, 0, root, workers=1, progress=False)
    readme = root / "README.txt"
    assert f"simulator={simulator_digest()}" in readme.read_text().splitlines()
    generate_dataset("nuscenes32", 2, 0, root, workers=1, progress=False)  # the same code resumes
    lines = readme.read_text().splitlines()
    readme.write_text(
        "\n".join(["simulator=0123456789abcdef" if x.startswith("simulator=") else x for x in lines])
    )
    before = readme.read_text(), (root / "ImageSets" / "trainval.txt").read_text()
    with pytest.raises(ValueError, match="begun by simulator 0123456789abcdef"):
        generate_dataset("nuscenes32", 3, 0, root, workers=1, progress=False)
    assert (readme.read_text(), (root / "ImageSets" / "trainval.txt").read_text()) == before
    assert not (root / "calib" / "000002.txt").exists()
    readme.write_text("\n".join(x for x in lines if not x.startswith("simulator=")) + "\n")  # an old stamp
    generate_dataset("nuscenes32", 3, 0, root, workers=1, progress=False)
    assert f"simulator={UNRECORDED}" in readme.read_text().splitlines()
    generate_dataset("nuscenes32", 3, 0, root, workers=1, progress=False)  # and stays unrecorded
    assert f"simulator={UNRECORDED}" in readme.read_text().splitlines()


def test_a_cars_own_paint_gain_scales_its_returns_and_kitti64_cars_differ():
    """``SceneObject.refl_gain`` scales that object's reflectance alone: of two cars alike but for it, side
    by side at 45 m, the brighter keeps more returns and reports more reflectance. kitti64 draws a
    log-normal gain per car (``vehicle_refl_spread``); nuscenes32's cars stay alike (pinned above)."""
    from detector.sim.generate import frame_rng
    from detector.sim.raycast import cast
    from detector.sim.scene import Ground, Road, Scene, make_scene

    prof = dataclasses.replace(get_profile("kitti64"), dropout=0.0, far_dropout=0.0, range_noise=0.0)
    ground = Ground(-1.73, (0.0, 0.0), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    scene = Scene(ground, Road(0.0, 0.0, 6.0, 2.0))
    for k, (y, gain) in enumerate(((3.0, 1.0), (-3.0, 6.0))):
        obj = scene.add_object("Car", np.array([45.0, y, -1.0, 4.0, 1.7, 1.5, 0.0]))
        obj.refl_gain = gain
        obj.primitives.append(scene.add_box(45.0, y, -1.73, 4.0, 1.7, 1.5, 0.0, 0.5, k))
    scene.add_object("Pedestrian", np.array([30.0, 6.0, -0.9, 0.8, 0.8, 1.7, 0.0]))
    scene.objects[-1].primitives.append(scene.add_box(30.0, 6.0, -1.73, 0.8, 0.8, 1.7, 0.0, 0.5, 2))
    scan = cast(scene, prof, np.random.default_rng(0))
    dim, bright = (scan.hit_owner == k for k in (0, 1))
    assert scan.rays_visible[0] == scan.rays_visible[1] > 20  # the same geometry
    assert bright.sum() > 1.3 * dim.sum()  # the dim one loses more of its returns
    assert scan.points[bright, 3].mean() > 2 * scan.points[dim, 3].mean() + 1e-6
    # the ground and the pedestrian read as with no vehicle scale and no gains at all: neither a car's
    # gain nor the vehicles' dark scale reaches a ray that no vehicle owns
    for obj in scene.objects:
        obj.refl_gain = 1.0
    plain = cast(scene, dataclasses.replace(prof, vehicle_refl_scale=1.0), np.random.default_rng(0))
    for owner in (-1, 2):
        got, ref = scan.points[scan.hit_owner == owner, 3], plain.points[plain.hit_owner == owner, 3]
        assert len(got) > 20 and got.mean() == pytest.approx(ref.mean(), rel=0.05)

    kitti = get_profile("kitti64")
    gains = [
        o.refl_gain
        for i in range(8)
        for o in make_scene(kitti, frame_rng(kitti, 0, i)).objects
        if o.cls == "Car"
    ]
    assert len(gains) > 40 and kitti.vehicle_refl_spread > 0
    assert np.std(np.log(gains)) == pytest.approx(kitti.vehicle_refl_spread, rel=0.3)
    nus = get_profile("nuscenes32")
    assert nus.vehicle_refl_spread == 0.0
    assert all(o.refl_gain == 1.0 for o in make_scene(nus, frame_rng(nus, 0, 0)).objects)
    with pytest.raises(ValueError, match="vehicle_refl_spread"):
        dataclasses.replace(kitti, vehicle_refl_spread=-0.5)


def test_the_shipped_defaults_world_comes_back_from_the_scripts_settings(tmp_path):
    """scripts/make_default_model.sh writes the world the shipped default trained on with today's code:
    frames 0-1 of kitti64 (seed 0) with the script's own ``--set`` words, byte for byte as that world's
    files were written then (points, then label_2)."""
    import re
    import shlex
    from pathlib import Path

    from detector.sim.profiles import with_overrides

    script = (Path(__file__).parents[2] / "scripts" / "make_default_model.sh").read_text()
    words = shlex.split(re.search(r"^WORLD=\((.*?)\)$", script, re.S | re.M).group(1))
    assert words[::2] == ["--set"] * (len(words) // 2)
    overrides = dict(w.split("=", 1) for w in words[1::2])
    assert len(overrides) == 7
    prof = with_overrides(get_profile("kitti64"), overrides)
    for index, digest in (
        (0, "da28344063e9184e41ae6171858fc1630abe076071585183585e335bfd57ee27"),
        (1, "1832f98c739f1568d633e4b85bc140cee8308caf527be62a155486990ba85f88"),
    ):
        assert _frame_digest(simulate_frame(prof, 0, index), tmp_path) == digest, index
