"""Augmentation moves points and boxes together; the intensity-channel options of the geometry; the camera
field-of-view ignore region of real KITTI frames; split specs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from detector.bev import encode_bev
from detector.boxes import bev_iou_matrix, count_points_in_boxes
from detector.geometry import BEVGeometry
from detector.kitti import KittiDataset

pytest.importorskip("torch")

from training.augment import (  # noqa: E402
    AugmentConfig,
    CarDatabase,
    Transform,
    beam_index,
    draw_transform,
    paste_cars,
    sensor_noise,
)
from training.config import TrainConfig  # noqa: E402
from training.data import BEVDataset, parse_split, split_ids, stage_splits, staged_name  # noqa: E402
from training.targets import build_targets, camera_fov_grid, output_pixel_centres  # noqa: E402

GEOM = BEVGeometry(x_max=70.4, y_min=-32.0, y_max=32.0)  # configs/default.yaml's grid
TRANSFORMS = [
    Transform(flip=True),
    Transform(angle=0.39),
    Transform(angle=-0.3, scale=1.05),
    Transform(flip=True, angle=0.2, scale=0.95),
]


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.column_stack(
        [
            rng.uniform(8, 50, 6),
            rng.uniform(-15, 15, 6),
            np.full(6, -0.9),
            rng.uniform(3.5, 4.5, 6),
            rng.uniform(1.5, 1.8, 6),
            rng.uniform(1.4, 1.6, 6),
            rng.uniform(-np.pi, np.pi, 6),
        ]
    )
    clutter = np.column_stack([rng.uniform(0, 70, (4000, 2)) - [0, 35], rng.uniform(-2, 1, 4000)])
    local = rng.uniform(-0.5, 0.5, (6, 50, 3)) * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    inside = np.stack(
        [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]], -1
    )
    inside = (inside + boxes[:, None, :3]).reshape(-1, 3)
    pts = np.vstack([clutter, inside])
    return np.column_stack([pts, rng.uniform(0, 1, len(pts))]), boxes


@pytest.mark.parametrize("tf", TRANSFORMS)
def test_points_inside_boxes_stay_inside(tf):
    pts, boxes = _scene(np.random.default_rng(0))
    before = count_points_in_boxes(pts, boxes)
    after = count_points_in_boxes(tf.points(pts), tf.boxes(boxes))
    np.testing.assert_array_equal(before, after)
    assert (before >= 50).all()


def test_points_inside_real_cars_stay_inside(real_data):
    f = KittiDataset(real_data / "kitti").read("000002")
    cars = f.boxes_of("Car")
    pts = f.points.astype(np.float64)
    before = count_points_in_boxes(pts, cars)
    assert before.sum() > 0
    for tf in TRANSFORMS:
        np.testing.assert_array_equal(count_points_in_boxes(tf.points(pts), tf.boxes(cars)), before)


@pytest.mark.parametrize("tf", TRANSFORMS)
def test_yaw_and_size_follow_the_transform(tf):
    box = np.array([[20.0, 5.0, -0.9, 4.0, 1.6, 1.5, 2.9]])
    front = box[:, :3] + np.array([[np.cos(2.9), np.sin(2.9), 0.0]]) * 2.0  # middle of the front face
    moved = tf.boxes(box)[0]
    want = tf.points(front)[0]
    np.testing.assert_allclose(
        moved[:3] + [np.cos(moved[6]) * moved[3] / 2, np.sin(moved[6]) * moved[3] / 2, 0], want
    )
    np.testing.assert_allclose(moved[3:6], box[0, 3:6] * tf.scale)
    assert -np.pi <= moved[6] < np.pi
    np.testing.assert_allclose(tf.inverse_xy(tf.points(front)[:, :2]), front[:, :2])


def test_flip_negates_y_and_yaw():
    b = Transform(flip=True).boxes(np.array([[10.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.4]]))[0]
    np.testing.assert_allclose(b, [10.0, -3.0, -1.0, 4.0, 1.7, 1.5, -0.4])


def test_draws_stay_in_their_ranges():
    cfg = AugmentConfig(rotation=0.39, scale=(0.95, 1.05))
    rng = np.random.default_rng(0)
    tfs = [draw_transform(cfg, rng) for _ in range(200)]
    assert all(abs(t.angle) <= 0.39 and 0.95 <= t.scale <= 1.05 for t in tfs)
    assert 50 < sum(t.flip for t in tfs) < 150
    assert not any(t.flip for t in (draw_transform(cfg, rng, allow_flip=False) for _ in range(20)))


def test_sensor_noise_drops_points_and_whole_beams_and_clips_reflectance():
    rng = np.random.default_rng(1)
    n = 20000
    elev = np.radians(rng.choice(np.arange(-24.0, 2.0, 0.4), n) + 0.2)  # 65 beams, mid-bin
    rng_xy = rng.uniform(5, 60, n)
    az = rng.uniform(-np.pi, np.pi, n)
    pts = np.column_stack(
        [rng_xy * np.cos(az), rng_xy * np.sin(az), rng_xy * np.tan(elev), rng.uniform(0, 1, n)]
    )
    cfg = AugmentConfig(point_dropout=0.0, beam_dropout=8, reflectance_gain=0.5, reflectance_noise=0.3)
    beams = set(np.unique(beam_index(pts, 0.4)))
    lost = []
    for seed in range(6):
        out = sensor_noise(pts, cfg, np.random.default_rng(seed))
        left = set(np.unique(beam_index(out, 0.4)))
        gone = beams - left
        lost.append(len(gone))
        # a dropped beam loses all its points, a kept one none
        assert len(out) == int(np.isin(beam_index(pts, 0.4), sorted(left)).sum())
        assert out[:, 3].min() >= 0 and out[:, 3].max() <= 1
    assert max(lost) > 0 and max(lost) <= 8
    out = sensor_noise(pts, AugmentConfig(point_dropout=0.3, reflectance_gain=0, reflectance_noise=0), rng)
    assert 0.7 * n <= len(out) <= n
    np.testing.assert_array_equal(pts[:, 3].min() <= out[:, 3], True)  # reflectance untouched


def test_augment_config_roundtrips_and_validates():
    cfg = TrainConfig.from_dict({"augment": {"rotation": 0.2, "scale": [0.9, 1.1], "beam_dropout": 4}})
    assert cfg.augment.scale == (0.9, 1.1) and cfg.augment.point_dropout == 0.1
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert TrainConfig.from_dict({"augment": False}).augment.enabled is False
    with pytest.raises(ValueError, match="unknown keys"):
        TrainConfig.from_dict({"augment": {"rotate": 1}})
    with pytest.raises(ValueError, match="label_fov"):
        TrainConfig.from_dict({"label_fov": "left"})


# --- the intensity channel -------------------------------------------------------------------------------


def test_intensity_channel_roundtrips_and_old_manifests_load():
    for mode in ("reflectance", "density", "none"):
        g = BEVGeometry(intensity_channel=mode)
        assert BEVGeometry.from_json(g.to_json()) == g
    old = {k: v for k, v in BEVGeometry().to_dict().items() if k != "intensity_channel"}
    assert BEVGeometry.from_dict(old).intensity_channel == "reflectance"
    assert BEVGeometry(intensity_channel="none").channels == BEVGeometry().channels - 1
    with pytest.raises(ValueError, match="intensity_channel"):
        BEVGeometry(intensity_channel="colour")


def test_density_and_none_channels():
    kw = dict(x_max=8.0, y_min=-4.0, y_max=4.0, z_min=-2.0, z_max=0.0, resolution=0.5, z_resolution=0.5)
    cells = [(0.1, -3.9)] * 1 + [(2.1, 0.1)] * 7 + [(7.9, 3.9)] * 200
    pts = np.array([[x, y, -1.0, 0.3] for x, y in cells], np.float32)
    ref = encode_bev(pts, BEVGeometry(**kw))
    dens = encode_bev(pts, BEVGeometry(**kw, intensity_channel="density"))
    none = encode_bev(pts, BEVGeometry(**kw, intensity_channel="none"))
    assert dens.shape == ref.shape == (5, 16, 16) and none.shape == (4, 16, 16)
    np.testing.assert_array_equal(dens[:4], ref[:4])
    np.testing.assert_array_equal(none, ref[:4])
    assert dens[4, 0, 0] == pytest.approx(np.log(2) / np.log(64))
    assert dens[4, 4, 8] == pytest.approx(np.log(8) / np.log(64)) == pytest.approx(0.5)
    assert dens[4, 15, 15] == 1.0 and dens[4].sum() == pytest.approx(1 / 6 + 0.5 + 1.0)
    assert ref[4, 0, 0] == pytest.approx(0.3)


# --- the camera field of view --------------------------------------------------------------------------------


def _pixel(geom: BEVGeometry, x: float, y: float) -> tuple[int, int]:
    r = geom.output_resolution
    return int((x - geom.x_min) // r), int((y - geom.y_min) // r)


def test_camera_fov_ignores_what_the_camera_cannot_see(real_data):
    f = KittiDataset(real_data / "kitti").read("000002")
    seen = camera_fov_grid(f.calib, GEOM)
    assert seen.shape == GEOM.output_shape and camera_fov_grid(f.calib, GEOM) is seen  # cached per calib
    for x in (5.0, 20.0, 60.0):
        assert seen[_pixel(GEOM, x, 0.0)]
    for x, y in ((5.0, 30.0), (5.0, -30.0), (0.5, 0.0), (30.0, 31.0)):
        assert not seen[_pixel(GEOM, x, y)], (x, y)
    assert 0.25 < seen.mean() < 0.75
    # the horizontal field of view is a wedge of ~ +-40 degrees
    xy = output_pixel_centres(GEOM)
    ang = np.degrees(np.arctan2(xy[..., 1], xy[..., 0]))
    assert seen[np.abs(ang) < 35].all() and not seen[np.abs(ang) > 45].any()
    # under augmentation the region moves with the scene: a mirrored scene sees the mirrored wedge
    flipped = camera_fov_grid(f.calib, GEOM, to_recorded=Transform(flip=True).inverse_xy)
    assert (flipped != seen[:, ::-1]).mean() < 0.01
    rot = camera_fov_grid(f.calib, GEOM, to_recorded=Transform(angle=0.3).inverse_xy)
    assert rot[_pixel(GEOM, 20.0, 20.0 * np.tan(0.9))] and not seen[_pixel(GEOM, 20.0, 20.0 * np.tan(0.9))]


def test_fov_targets_keep_positives(real_data):
    f = KittiDataset(real_data / "kitti").read("000002")
    seen = camera_fov_grid(f.calib, GEOM)
    car = np.array([[10.0, 12.0, -0.9, 4.0, 1.7, 1.5, 0.0]])  # outside the view, yet labelled
    t = build_targets(car, np.zeros((0, 7)), GEOM, seen)
    assert t.cls.sum() > 0 and not t.ignore[t.cls > 0].any()
    assert (t.ignore | (t.cls > 0) == ~seen | (t.cls > 0)).all()


def test_dataset_with_camera_fov_and_augmentation(real_data):
    ds = BEVDataset(str(real_data / "kitti"), "dev[:4]", GEOM, augment=AugmentConfig(), label_fov="camera")
    assert ds.ids == sorted(KittiDataset(real_data / "kitti").frame_ids("dev"))[:4]
    import torch

    torch.manual_seed(0)
    bev, cls, ignore, reg = ds[2]
    assert bev.shape == GEOM.input_shape and cls.shape == ignore.shape == GEOM.output_shape
    assert cls.sum() > 0 and not ignore[cls > 0].any() and 0.2 < float(ignore.float().mean()) < 0.8
    norm, z, h = ds.estimate_statistics()
    assert z is not None and -2 < z < 0 and 1 < h < 2


# --- split specs -----------------------------------------------------------------------------------------


def test_split_specs(real_data, tmp_path):
    assert parse_split("dev") == ("dev", None) and parse_split("dev[16:]") == ("dev", slice(16, None))
    with pytest.raises(ValueError):
        parse_split("dev[1]")
    ds = KittiDataset(real_data / "kitti")
    ids = sorted(ds.frame_ids("dev"))
    assert split_ids(ds, "dev[:16]") == ids[:16] and split_ids(ds, "dev[16:]") == ids[16:]
    assert split_ids(ds, "dev[-8:]") == ids[16:]
    root = stage_splits(real_data / "kitti", {staged_name("dev[16:]"): "dev[16:]"}, tmp_path / "stage")
    staged = KittiDataset(root)
    assert staged.frame_ids(staged_name("dev[16:]")) == ids[16:] and staged_name("dev[16:]") == "dev_16_"
    assert len(staged.read(ids[16]).points) == len(ds.read(ids[16]).points)
    # the same stage from another root links that root's frames (it kept the first root's: review)
    other = tmp_path / "other"
    for sub in ("velodyne", "label_2", "calib"):
        (other / sub).mkdir(parents=True)
        for f in (ds.root / sub).glob(f"{ids[0]}.*"):
            (other / sub / f.name).write_bytes(f.read_bytes())
    root = stage_splits(other, {"one": [ids[0]]}, tmp_path / "stage")
    assert (Path(root) / "velodyne").resolve() == (other / "velodyne").resolve()
    assert KittiDataset(root).frame_ids("one") == [ids[0]]
    (tmp_path / "plain" / "velodyne").mkdir(parents=True)  # a real folder where a link would go
    with pytest.raises(ValueError, match="is not a link"):
        stage_splits(other, {"one": [ids[0]]}, tmp_path / "plain")


# --- ground-truth sampling --------------------------------------------------------------------------------


def test_paste_cars_avoids_collisions_and_brings_their_points():
    rng = np.random.default_rng(3)
    pts, boxes = _scene(rng)
    db = CarDatabase.build([(pts, boxes)], min_points=20)
    assert len(db) == 6 and db.offsets[-1] == len(db.points)
    scene, occupied = _scene(np.random.default_rng(4))
    out, pasted = paste_cars(scene, occupied, db, 6, np.random.default_rng(0))
    assert 0 < len(pasted) <= 6
    assert (bev_iou_matrix(pasted, occupied) <= 0).all()
    iou = bev_iou_matrix(pasted, pasted)
    assert (iou[~np.eye(len(pasted), dtype=bool)] <= 0).all()
    assert (count_points_in_boxes(out, pasted) >= 50).all()  # its own cluster, the scene's points removed
    before = count_points_in_boxes(scene, occupied)
    np.testing.assert_array_equal(count_points_in_boxes(out, occupied), before)  # the scene's cars untouched
    assert paste_cars(scene, occupied, db, 0, rng)[0] is scene


def test_paste_cars_needs_free_space_not_only_free_labels():
    """A car is not pasted where the scene stands in its box above the ground (a wall, a hedge): only
    labelled boxes would not stop it there."""
    rng = np.random.default_rng(3)
    pts, boxes = _scene(rng)
    db = CarDatabase.build([(pts, boxes)], min_points=20)
    n_ground = 20000
    ground = np.column_stack(
        [rng.uniform(0, 70, n_ground), rng.uniform(-35, 35, n_ground), np.full(n_ground, -1.65)]
    )
    ground = np.column_stack([ground, np.full(n_ground, 0.3)])
    _, on_ground = paste_cars(ground, np.zeros((0, 7)), db, 6, np.random.default_rng(0))
    assert len(on_ground) >= 2  # ground returns alone do not block a car
    wall_box = on_ground[0]
    local = rng.uniform(-0.5, 0.5, (300, 3)) * [wall_box[3], 0.1, wall_box[5]]
    c, s_ = np.cos(wall_box[6]), np.sin(wall_box[6])
    wall = np.column_stack(
        [c * local[:, 0] - s_ * local[:, 1], s_ * local[:, 0] + c * local[:, 1], local[:, 2]]
    )
    scene = np.vstack([ground, np.column_stack([wall + wall_box[:3], np.full(300, 0.3)])])
    _, beside_wall = paste_cars(scene, np.zeros((0, 7)), db, 6, np.random.default_rng(0))
    assert not any(np.allclose(b, wall_box) for b in beside_wall)
    np.testing.assert_array_equal(beside_wall, on_ground[1:])  # every other car still pasted


def test_dataset_gt_sampling_adds_positives(real_data):
    aug = AugmentConfig.mirror_only()
    aug = AugmentConfig.from_dict(
        {**aug.to_dict(), "flip": False, "gt_sampling": 8, "gt_database_frames": 24}
    )
    ds = BEVDataset(str(real_data / "kitti"), "dev", GEOM, augment=aug)
    assert ds.cars is not None and len(ds.cars) > 10
    rng = np.random.default_rng(0)
    plain = BEVDataset(str(real_data / "kitti"), "dev", GEOM)
    more = sum(len(ds.raw(i, rng)[1]) - len(plain.raw(i)[1]) for i in range(4))
    assert more > 0


def test_a_car_blocked_by_structure_does_not_keep_out_the_car_overlapping_it():
    """Free space is checked before overlaps are resolved: a candidate that cannot be placed (a wall in
    its box) must not suppress an overlapping candidate that can."""
    rng = np.random.default_rng(0)
    a = np.array([20.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0])
    b = np.array([21.0, 0.8, -0.9, 4.0, 1.7, 1.5, 0.0])  # overlaps a in BEV
    cluster = [box[:3] + rng.uniform(-0.4, 0.4, (60, 3)) * box[3:6] for box in (a, b)]
    db = CarDatabase.build([(np.column_stack([np.vstack(cluster), np.full(120, 0.3)]), np.stack([a, b]))])
    ground = np.column_stack(
        [rng.uniform(0, 60, (20000, 2)) - [0, 30], np.full(20000, -1.65), np.full(20000, 0.3)]
    )
    # a wall in a's box only, beyond b's footprint
    wall = np.column_stack(
        [np.full(200, 18.6), rng.uniform(-0.8, -0.2, 200), rng.uniform(-1.2, -0.3, 200), np.full(200, 0.3)]
    )
    assert count_points_in_boxes(wall, b[None])[0] == 0 and count_points_in_boxes(wall, a[None])[0] == 200
    scene = np.vstack([ground, wall])
    for seed in range(6):  # either order of the two candidates
        _, pasted = paste_cars(scene, np.zeros((0, 7)), db, 2, np.random.default_rng(seed))
        np.testing.assert_allclose(pasted, b[None])


def test_gt_database_holds_only_cars_on_the_grid(sim_kitti):
    """360-degree simulated labels: cars behind the sensor or beside the grid stay out of the database."""
    aug = AugmentConfig.from_dict(
        {**AugmentConfig.mirror_only().to_dict(), "gt_sampling": 4, "gt_min_points": 1}
    )
    ds = BEVDataset(str(sim_kitti), None, GEOM, augment=aug)
    every = np.concatenate([ds.ds.read(fid).boxes_of("Car").reshape(-1, 7) for fid in ds.ids])
    off = (every[:, 0] < GEOM.x_min) | (every[:, 0] >= GEOM.x_max) | (np.abs(every[:, 1]) >= GEOM.y_max)
    assert off.any() and len(ds.cars) > 0
    b = ds.cars.boxes
    assert (
        (b[:, 0] >= GEOM.x_min) & (b[:, 0] < GEOM.x_max) & (b[:, 1] >= GEOM.y_min) & (b[:, 1] < GEOM.y_max)
    ).all()


def test_normalisation_follows_the_augmented_targets(real_data):
    plain = BEVDataset(str(real_data / "kitti"), "dev[:8]", GEOM).estimate_statistics()
    rot = BEVDataset(str(real_data / "kitti"), "dev[:8]", GEOM, augment=AugmentConfig()).estimate_statistics()
    assert rot[0] != plain[0] and rot[1:] == plain[1:]  # the decoding heights are the recorded cars'
    none = AugmentConfig.from_dict({**AugmentConfig.mirror_only().to_dict(), "flip": False})
    assert BEVDataset(str(real_data / "kitti"), "dev[:8]", GEOM, augment=none).estimate_statistics() == plain


def test_simulated_dontcare_boxes_are_ignore_regions_not_background(sim_kitti):
    """A DontCare with a 3D box (the simulator writes them) is ignored by the score loss, like a car with
    too few returns."""
    from training.data import dontcare_boxes

    ds = BEVDataset(str(sim_kitti), None, GEOM, augment=False)
    inside = 0
    for i, fid in enumerate(ds.ids):
        dc = dontcare_boxes(ds.ds.read(fid))
        _, _, ign, _ = ds.raw(i)
        for box in dc:
            assert any(np.allclose(box, b) for b in ign)
            in_grid = GEOM.x_min + 2 < box[0] < GEOM.x_max - 2 and GEOM.y_min + 2 < box[1] < GEOM.y_max - 2
            if in_grid and box[3] > 2.5:  # a vehicle: covers output pixels (a pedestrian may not)
                t = build_targets(np.zeros((0, 7)), box[None], GEOM)
                assert t.ignore.any() and t.cls.sum() == 0
                inside += 1
    assert inside > 0


def test_simulated_dontcare_boxes_move_with_the_augmentation(sim_kitti):
    """Augmented frames keep every DontCare region, rotated, mirrored and scaled with the points: the
    same scale s multiplies its size and its distance from the sensor (rotation and mirror keep it)."""
    from training.data import dontcare_boxes

    aug = AugmentConfig(rotation=0.39, scale=(0.9, 1.1), point_dropout=0.0, reflectance_gain=0.0)
    ds = BEVDataset(str(sim_kitti), None, GEOM, augment=aug)
    moved = 0
    for i, fid in enumerate(ds.ids):
        dc = dontcare_boxes(ds.ds.read(fid))
        if not len(dc):
            continue
        _, _, ign, _ = ds.raw(i, np.random.default_rng(i))
        for box in dc:
            s = ign[:, 3:6] / box[3:6]
            same = (np.ptp(s, axis=1) < 1e-6) & (s[:, 0] >= 0.9 - 1e-9) & (s[:, 0] <= 1.1 + 1e-9)
            r = np.hypot(ign[:, 0], ign[:, 1]) / np.hypot(box[0], box[1])
            hit = same & np.isclose(r, s[:, 0], rtol=1e-6)
            assert hit.any(), f"frame {fid}: DontCare {box} lost by the augmentation"
            moved += int(not np.allclose(ign[hit][0], box))
    assert moved > 0  # the transform did act


def test_real_dontcare_regions_carry_no_3d_box(real_data):
    """Real KITTI's DontCare labels are 2D only (``-1`` sizes): they add no ignore box to training."""
    from training.data import dontcare_boxes

    real = KittiDataset(real_data / "kitti")
    frames = [real.read(fid) for fid in real.frame_ids("dev")[:6]]
    assert any(o.type == "DontCare" for f in frames for o in f.objects)
    assert all(len(dontcare_boxes(f)) == 0 for f in frames)


def test_pasted_cars_stand_on_the_scenes_ground():
    """A car recorded on ground 0.2 m lower is lifted onto the scene's ground, its points with it; with
    no ground seen around it, it stays at its recorded height."""
    rng = np.random.default_rng(0)
    car = np.array([20.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.3])  # bottom at -1.65
    local = rng.uniform(-0.45, 0.45, (80, 3)) * car[3:6]
    c, s_ = np.cos(car[6]), np.sin(car[6])
    xyz = np.column_stack(
        [c * local[:, 0] - s_ * local[:, 1], s_ * local[:, 0] + c * local[:, 1], local[:, 2]]
    )
    db = CarDatabase.build([(np.column_stack([xyz + car[:3], np.full(80, 0.3)]), car[None])])
    n = 40000
    ground = np.column_stack([rng.uniform(0, 60, (n, 2)) - [0, 30], np.full(n, -1.45), np.full(n, 0.3)])
    ground[:, 2] += rng.normal(0, 0.02, n)
    # a neighbour's body beside it, in the ring but above the ground: the low percentile ignores it
    side = np.column_stack([rng.uniform(18.5, 21.5, 300), rng.uniform(1.7, 2.0, 300)])
    bodies = np.column_stack([side, rng.uniform(-1.27, -0.9, 300), np.full(300, 0.3)])
    out, pasted = paste_cars(np.vstack([ground, bodies]), np.zeros((0, 7)), db, 1, np.random.default_rng(0))
    assert len(pasted) == 1 and abs(pasted[0, 2] - pasted[0, 5] / 2 - (-1.45)) < 0.05  # on the ground
    np.testing.assert_allclose(pasted[0, [0, 1, 3, 4, 5, 6]], car[[0, 1, 3, 4, 5, 6]])
    moved = out[-80:, 2] - (xyz[:, 2] + car[2]).astype(np.float32)
    np.testing.assert_allclose(moved, pasted[0, 2] - car[2], atol=1e-5)  # its points moved with it
    far = np.column_stack([rng.uniform(40, 60, (n, 2)), np.full(n, -1.45), np.full(n, 0.3)])
    _, kept = paste_cars(far, np.zeros((0, 7)), db, 1, np.random.default_rng(0))
    np.testing.assert_allclose(kept, car[None])  # nothing around it to stand on: unchanged


def test_the_lift_follows_a_slope_decides_free_space_and_leaves_the_database_alone():
    """On a 5 % slope a car recorded at the right height stays there (the plane at its centre, not the
    downhill side's heights); ground 0.45 m higher than the recorded car is free space only for the lifted
    box, whose scene points are removed; the database's own arrays never move."""
    from training.augment import ground_offset

    rng = np.random.default_rng(1)
    car = np.array([20.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0])  # bottom at -1.65
    n = 40000
    xy = rng.uniform(0, 60, (n, 2)) - [0, 30]
    slope = np.column_stack([xy, -1.65 + 0.05 * (xy[:, 0] - 20.0), np.full(n, 0.3)])
    assert abs(ground_offset(slope, car)) < 0.01
    xyz = car[:3] + rng.uniform(-0.45, 0.45, (80, 3)) * car[3:6]
    db = CarDatabase.build([(np.column_stack([xyz, np.full(80, 0.3)]), car[None])])
    kept = db.points.copy(), db.boxes.copy()
    high = np.column_stack([xy, np.full(n, -1.2) + rng.normal(0, 0.02, n), np.full(n, 0.3)])
    out, pasted = paste_cars(high, np.zeros((0, 7)), db, 1, np.random.default_rng(0))
    assert len(pasted) == 1 and abs(pasted[0, 2] - pasted[0, 5] / 2 - (-1.2)) < 0.05
    assert count_points_in_boxes(out, pasted)[0] == 80  # only the car's own returns inside it
    np.testing.assert_array_equal(db.points, kept[0])
    np.testing.assert_array_equal(db.boxes, kept[1])
