"""KITTI devkit protocol on hand-built cases; expected numbers worked out by hand in the comments.

Devkit arithmetic used throughout: the TP scores pick the thresholds (get_thresholds); the precision
at the k-th threshold fills slot k of a 41-slot array (the rest stay 0), interpolated as the max at or
after it; R40 = sum(slots 1..40) / 40 * 100, R11 = sum(slots 0, 4, .., 40) / 11 * 100. With few GT
cars every TP gets its own slot, so 3 perfect TPs give slots 0..2 = 1: R40 = 2/40 = 5.0, R11 = 1/11.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibrators.samples import samples_from_frame
from detector.evaluation import (
    _assign,
    calibration_gt,
    evaluate_prepared,
    get_thresholds,
    iou3d_matrix,
    kitti_ap,
    kitti_bev_ap,
    kitti_official,
    labels_camera_only,
    outside_image,
    prepare,
)
from detector.geometry import BEVGeometry
from detector.kitti import (
    KittiObject,
    camera_to_lidar_boxes,
    project_boxes_to_image,
    read_labels,
)
from detector.sim.camera import make_label, synthetic_calib

R11_ONE = 100 / 11  # R11 with only slot 0 at precision 1


def _obj(cls="Car", height=60.0, occ=0, trunc=0.0):
    return KittiObject(cls, trunc, occ, 0.0, (0, 0, 50, height), (1.5, 1.7, 4.0), (0, 0, 10), 0.0)


CARS = np.array(
    [[10, 0, -1, 4, 1.7, 1.5, 0.0], [20, 5, -1, 4, 1.7, 1.5, 0.5], [30, -5, -1, 4, 1.7, 1.5, -0.3]]
)
# In the synthetic camera's view, tall enough for easy (>= 54 px), apart in the image.
NEAR = np.array(
    [[10, 3, -1, 4, 1.7, 1.5, 0.0], [15, -3, -1, 4, 1.7, 1.5, 0.2], [20, 0, -1, 4, 1.7, 1.5, -0.2]]
)
S3 = np.array([0.9, 0.8, 0.7])


def test_perfect_detections_follow_devkit_slots():
    # 3 GT, 3 TPs: get_thresholds keeps all three scores -> slots 0..2 at precision 1.
    # R40 = 2/40 * 100 = 5.0, R11 = 1/11 * 100 (the old first-recall-at-or-above sampling gave 100).
    ap = kitti_bev_ap([(CARS, S3, [_obj(), _obj(), _obj()], CARS)])
    for level in ("easy", "moderate", "hard"):
        assert ap[level]["ap40"] == pytest.approx(5.0)
        assert ap[level]["ap11"] == pytest.approx(R11_ONE)


def test_threshold_sampling_puts_precision_in_threshold_slots():
    # 4 GT; detections TP 0.9, TP 0.8, FP 0.75, TP 0.7, TP 0.6. Thresholds = the 4 TP scores.
    # precision at them: 1/1, 2/2, 3/4, 4/5 -> interpolated slots 1, 1, 0.8, 0.8.
    # R40 = (1 + 0.8 + 0.8) / 40 * 100 = 6.5; R11 = slot 0 = 1 -> 100/11.
    # (Interpolating at the first recall >= each of 40 even recall points would give
    # (20 * 1 + 20 * 0.8) / 40 = 90.)
    gt = np.array([[10 * (k + 1), 0, -1, 4, 1.7, 1.5, 0.0] for k in range(4)])
    fp = np.array([[5, 20, -1, 4, 1.7, 1.5, 0.0]])
    det = np.concatenate([gt[:2], fp, gt[2:]])
    scores = np.array([0.9, 0.8, 0.75, 0.7, 0.6])
    res = evaluate_prepared(prepare([(det, scores, [_obj()] * 4, gt)]), "bev", 0.7, 2)
    np.testing.assert_allclose(res.thresholds, [0.9, 0.8, 0.7, 0.6])
    np.testing.assert_allclose(res.precision[:5], [1, 1, 0.8, 0.8, 0])
    assert res.ap40 == pytest.approx(6.5)
    assert res.ap11 == pytest.approx(R11_ONE)


def test_get_thresholds_nearest_recall_walk():
    # 80 GT, 80 TP scores. Recall of the i-th score is (i+1)/80; the target moves by 1/40 per kept score.
    # i=0 kept (target 0 -> 1/40); i=1: recall 2/80 = target -> kept (target 2/40);
    # i=2: next recall 4/80 is exactly the target, nearer than 3/80 -> skipped; i=3 kept; ...
    # kept: 0, 1, 3, 5, .., 79 (41 scores).
    scores = np.linspace(1.0, 0.2, 80)
    thr = get_thresholds(scores.copy(), 80)
    np.testing.assert_allclose(thr, scores[[0, *range(1, 80, 2)]])
    # the lowest TP score is always kept, even when the recall target is already passed
    assert get_thresholds(np.array([0.9, 0.8, 0.1]), 2)[-1] == 0.1


def test_range_rule_official_counts_far_cars_in_range_ignores_them():
    # 40 frames: one detected car in range and one undetected car at x = 75 m (range ends at 70.4).
    # Official: 80 GT, 40 TPs; thresholds at TP indices 0, 1, 3, .., 39 (as above) = 21 slots at
    # precision 1: R40 = 20/40 = 50.0, R11 = slots 0, 4, .., 20 = 6/11 -> 54.545.
    # In range: 40 GT, every TP kept -> slots 0..39: R40 = 39/40 = 97.5, R11 = slots 0..36 = 10/11.
    geom = BEVGeometry()
    frames = []
    for k in range(40):
        gt = np.array([[20, 0, -1, 4, 1.7, 1.5, 0.0], [75, 0, -1, 4, 1.7, 1.5, 0.0]])
        frames.append((gt[:1], np.array([0.5 + k / 100]), [_obj(), _obj()], gt))
    off = kitti_bev_ap(frames, geom)
    inr = kitti_bev_ap(frames, geom, in_range=True)
    assert off["moderate"]["n_gt"] == 80 and inr["moderate"]["n_gt"] == 40
    assert off["moderate"]["ap40"] == pytest.approx(50.0)
    assert off["moderate"]["ap11"] == pytest.approx(600 / 11)
    assert inr["moderate"]["ap40"] == pytest.approx(97.5)
    assert inr["moderate"]["ap11"] == pytest.approx(1000 / 11)
    assert kitti_official(frames, geom)["ap_bev_in_range"] == inr


def test_small_detection_ignored_by_2d_height_with_calib():
    # 3 perfect TPs plus a top-scored (0.95) detection on empty road at 68 m: its projected 2D box
    # is ~16 px tall (< 25), so with the calib it is ignored at every level -> 5.0 / 100/11 as above.
    # Without calib the rule is skipped and it is a FP above all TPs: precision 1/2, 2/3, 3/4 ->
    # interpolated 0.75 in slots 0..2: R40 = 2 * 0.75 / 40 = 3.75, R11 = 0.75/11 -> 6.818.
    calib = synthetic_calib()
    far = np.array([[68, 0, -1, 4, 1.7, 1.5, 0.0]])
    h = project_boxes_to_image(far, calib)
    assert 0 < h[0, 3] - h[0, 1] < 25
    objs = [make_label("Car", b, calib, 0) for b in NEAR]
    det, scores = np.concatenate([far, NEAR]), np.array([0.95, *S3])
    with_calib = kitti_bev_ap([(det, scores, objs, NEAR, calib)])
    no_calib = kitti_bev_ap([(det, scores, objs, NEAR)])
    for level in ("easy", "moderate", "hard"):
        assert with_calib[level]["ap40"] == pytest.approx(5.0)
        assert no_calib[level]["ap40"] == pytest.approx(3.75)
        assert no_calib[level]["ap11"] == pytest.approx(75 / 11)
    # behind the camera: an empty 2D box (height 0), ignored the same way
    behind = np.array([[-10, 0, -1, 4, 1.7, 1.5, 0.0]])
    assert np.all(project_boxes_to_image(behind, calib) == 0)
    det_b = np.concatenate([behind, NEAR])
    assert kitti_bev_ap([(det_b, scores, objs, NEAR, calib)])["hard"]["ap40"] == pytest.approx(5.0)


def test_van_is_ignored_other_classes_are_not_considered():
    # A 0.95 detection on a Van: ignored GT (1), the match is neither TP nor FP -> 5.0.
    # The same object labelled Truck is not considered (-1): the detection is a FP -> 3.75 (as above).
    gt = np.concatenate([CARS, [[40, 0, -1, 5, 2.0, 2.0, 0.0]]])
    det, scores = gt, np.array([*S3, 0.95])
    van = kitti_bev_ap([(det, scores, [_obj(), _obj(), _obj(), _obj("Van")], gt)])
    truck = kitti_bev_ap([(det, scores, [_obj(), _obj(), _obj(), _obj("Truck")], gt)])
    assert van["hard"]["ap40"] == pytest.approx(5.0) and van["hard"]["n_gt"] == 3
    assert truck["hard"]["ap40"] == pytest.approx(3.75)


def test_calibration_samples_leave_out_detections_on_simulated_dontcare_boxes():
    """A DontCare with a 3D box (a simulated car too small or too sparse to label) is an ignored GT for
    calibration samples: a detection on it is neither correct nor incorrect. Real KITTI's DontCare, 2D
    only with -1 sizes, stays out of the GT (a detection there stays incorrect, as in the devkit's BEV)."""
    dc_box = np.array([[40, 0, -1, 4, 1.7, 1.5, 0.0]])
    real_dc = np.array([[-1000, -1000, -1000, -1, -1, -1, -10]], dtype=float)
    objects = [_obj(), _obj(), _obj(), _obj("DontCare"), _obj("DontCare")]
    gt_b, gt_i = calibration_gt(objects, np.concatenate([CARS, dc_box, real_dc]))
    assert len(gt_b) == 4 and gt_i.tolist() == [False, False, False, True]
    det = np.concatenate([CARS, dc_box])
    n = len(det)
    s = samples_from_frame(
        det, np.array([0.9, 0.8, 0.7, 0.6]), np.zeros((n, 6)), np.ones((n, 6)), det[:, :2], gt_b, gt_i
    )
    assert s.n_cls == 3 and s.correct.all() and 0.6 not in s.scores
    # without the 3D box (real KITTI) the same detection is a false positive
    gt_b, gt_i = calibration_gt(objects[:4], np.concatenate([CARS, real_dc]))
    s = samples_from_frame(
        det, np.array([0.9, 0.8, 0.7, 0.6]), np.zeros((n, 6)), np.ones((n, 6)), det[:, :2], gt_b, gt_i
    )
    assert s.n_cls == 4 and s.correct.tolist() == [True, True, True, False]


def test_detections_outside_a_camera_labelled_image_give_no_classification_sample():
    """Real KITTI labels exist only inside the camera image: a detection beside the car (empty 2D box) is
    neither right nor wrong there, so it gives no classification sample; one inside the image that
    matches nothing stays a false positive. Regression samples (matches) are unaffected."""
    calib = synthetic_calib()
    beside = np.array([[10, 25, -1, 4, 1.7, 1.5, 0.0]])  # 68 deg to the left: outside the image
    det = np.concatenate([CARS, beside, [[15, -2, -1, 4, 1.7, 1.5, 0.0]]])  # the last: a false positive
    n = len(det)
    assert outside_image(det, calib).tolist() == [False, False, False, True, False]
    objects = [_obj(), _obj(), _obj()]
    gt_b, gt_i = calibration_gt(objects, CARS)
    args = (
        det,
        np.array([0.9, 0.8, 0.7, 0.6, 0.5]),
        np.zeros((n, 6)),
        np.ones((n, 6)),
        det[:, :2],
        gt_b,
        gt_i,
    )
    s = samples_from_frame(*args, det_ignore=outside_image(det, calib))
    assert s.scores.tolist() == [0.9, 0.8, 0.7, 0.5] and s.correct.tolist() == [True, True, True, False]
    assert s.n_reg == samples_from_frame(*args).n_reg == 3
    assert samples_from_frame(*args).n_cls == 5  # 360 deg labels: the car beside is a false positive
    # a labelled car right beside the sensor has a corner behind the camera (an empty 2D box): a
    # detection on it keeps its verdict, since the label is known
    side = np.array([[1.0, -3.0, -1, 4, 1.7, 1.5, 0.0]])
    assert outside_image(side, calib)[0]
    one = (np.array([0.9]), np.zeros((1, 6)), np.ones((1, 6)), side[:, :2])
    s = samples_from_frame(side, *one, side, det_ignore=outside_image(side, calib))
    assert s.n_cls == 1 and s.correct.tolist() == [True]
    # which kind of labels a set of frames has: real KITTI's lie in the image, the simulator's all around
    assert labels_camera_only([objects, objects[:1]], min_labels=4)
    assert not labels_camera_only([objects, objects[:1]])  # 4 labels: too few to tell (20)
    around = make_label("Car", beside[0], calib, 0)
    assert not around.in_image and not labels_camera_only([objects, [around]], min_labels=1)
    assert labels_camera_only(
        [
            [
                *objects,
                KittiObject("DontCare", -1, -1, -10, (0, 0, 0, 0), (-1, -1, -1), (-1000, -1000, -1000), -10),
            ]
        ],
        min_labels=3,
    )


def test_gt_height_at_min_height_is_not_counted():
    # devkit: a GT is ignored at level l when height <= MIN_HEIGHT[l]; a 40 px car is not easy
    # (KittiObject.difficulty() calls it easy). Its TP becomes a match with an ignored GT.
    objs = [_obj(), _obj(), _obj(height=40.0)]
    ap = kitti_bev_ap([(CARS, S3, objs, CARS)])
    assert [ap[k]["n_gt"] for k in ("easy", "moderate", "hard")] == [2, 3, 3]
    # easy: TPs 0.9, 0.8 -> slots 0, 1 -> R40 = 1/40 = 2.5; moderate: all three -> 5.0
    assert ap["easy"]["ap40"] == pytest.approx(2.5)
    assert ap["moderate"]["ap40"] == pytest.approx(5.0)


def test_difficulty_levels_count_different_cars():
    objs = [_obj(), _obj(occ=1), _obj(occ=2, height=30)]
    ap = kitti_bev_ap([(CARS, S3, objs, CARS)])
    assert [ap[k]["n_gt"] for k in ("easy", "moderate", "hard")] == [1, 2, 3]


def test_iou_exactly_at_threshold_does_not_match():
    # GT 5 x 2 m, a 3.5 x 2 m detection inside it: IoU = 7/10 = 0.7 exactly; the devkit needs > 0.7.
    # Scored 0.95 it is a FP above two perfect TPs: precision 1/2, 2/3 -> interpolated 2/3 in
    # slots 0, 1: R40 = (2/3)/40 -> 1.667, R11 = (2/3)/11 -> 6.061. A 3.52 m one (IoU 0.704)
    # matches: three TPs -> 5.0 / 100/11. The same holds in 3D (equal z and h).
    big = np.array([[40, 0, 0, 5.0, 2.0, 1.0, 0.0]])
    gt = np.concatenate([CARS[:2], big])
    for metric in ("bev", "3d"):
        for length, ap40, ap11 in ((3.5, 100 / 60, 200 / 33), (3.52, 5.0, R11_ONE)):
            small = big.copy()
            small[0, 3] = length
            det = np.concatenate([CARS[:2], small])
            ap = kitti_ap([(det, S3[:2].tolist() + [0.95], [_obj()] * 3, gt)], metric, 0.7)
            assert ap["hard"]["ap40"] == pytest.approx(ap40), (metric, length)
            assert ap["hard"]["ap11"] == pytest.approx(ap11), (metric, length)


def test_matching_is_gt_driven_best_overlap():
    # Two overlapping GTs A (x=0) and B (x=0.4), 4 x 1.7 m; d2 (0.95) at x=-0.5, d1 (0.9) at x=0.3.
    # IoU(d1, A) = 3.7/4.3 = 0.86, IoU(d1, B) = 3.9/4.1 = 0.95, IoU(d2, A) = 3.5/4.5 = 0.78,
    # IoU(d2, B) = 3.1/4.9 = 0.63.
    # Pass 1 (highest score): A takes d2, B takes d1 -> thresholds 0.95, 0.9.
    # At 0.95: A takes d2 (TP), B misses -> p 1, r 1/2.
    # At 0.9: A takes its best overlap d1, B finds only d2 (0.63) -> FN; d2 is a FP -> p 1/2, r 1/2.
    # Slots 1, 0.5: R40 = 0.5/40 = 1.25, R11 = 100/11. (Score-greedy matching: two TPs.)
    gt = np.array([[0, 0, -1, 4, 1.7, 1.5, 0.0], [0.4, 0, -1, 4, 1.7, 1.5, 0.0]])
    det = np.array([[-0.5, 0, -1, 4, 1.7, 1.5, 0.0], [0.3, 0, -1, 4, 1.7, 1.5, 0.0]])
    res = evaluate_prepared(prepare([(det, np.array([0.95, 0.9]), [_obj(), _obj()], gt)]), "bev", 0.7, 2)
    np.testing.assert_allclose(res.precision[:3], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(res.recall[:2], [0.5, 0.5])
    assert res.ap40 == pytest.approx(1.25) and res.ap11 == pytest.approx(R11_ONE)


def test_dontcare_only_in_2d_metric():
    # A 0.95 detection inside a DontCare region (its own projected 2D box), on no car:
    # 2D bbox metric: dropped (intersection / own area 1 > 0.7) -> 5.0; BEV and 3D: a FP -> 3.75.
    calib = synthetic_calib()
    fp = np.array([[12, 6, -1, 4, 1.7, 1.5, 0.0]])
    dc_box = tuple(float(v) for v in project_boxes_to_image(fp, calib)[0])
    dontcare = KittiObject("DontCare", -1, -1, -10, dc_box, (-1, -1, -1), (-1000, -1000, -1000), -10)
    objs = [make_label("Car", b, calib, 0) for b in NEAR]
    det, scores = np.concatenate([fp, NEAR]), np.array([0.95, *S3])
    gt = np.concatenate([NEAR, np.zeros((1, 7))])
    frames = [(det, scores, [*objs, dontcare], gt, calib)]
    res = kitti_official(frames)
    assert res["ap_2d"]["moderate"]["ap40"] == pytest.approx(5.0)
    assert res["ap_bev"]["moderate"]["ap40"] == pytest.approx(3.75)
    assert res["ap_3d"]["moderate"]["ap40"] == pytest.approx(3.75)
    no_dc = kitti_ap([(det, scores, objs, NEAR, calib)], "bbox", 0.7)
    assert no_dc["moderate"]["ap40"] == pytest.approx(3.75)


def test_3d_iou_and_iou05_figures():
    a = np.array([[0.0, 0, 0, 4, 1.7, 1.5, 0.0]])
    b = a.copy()
    b[0, 0] += 1.0  # BEV IoU 3/5 = 0.6
    b[0, 2] += 0.5  # z overlap 1.0 of 1.5: 3D IoU = 5.1 / (2 * 10.2 - 5.1) = 1/3
    assert iou3d_matrix(b, a)[0, 0] == pytest.approx(1 / 3)
    rot = np.array([[0.3, 0.2, 0.4, 4, 1.8, 1.5, 0.3]])
    # rotated: BEV intersection (from the BEV IoU) x 1.1 m z overlap / union volume
    from detector.boxes import bev_iou_pairs

    iou = bev_iou_pairs(rot, np.array([[0.0, 0, 0, 4, 1.8, 1.5, 0]]))[0]
    inter = iou * 2 * 7.2 / (1 + iou) * 1.1
    assert iou3d_matrix(rot, np.array([[0.0, 0, 0, 4, 1.8, 1.5, 0]]))[0, 0] == pytest.approx(
        inter / (2 * 10.8 - inter)
    )
    # 3 GT: two perfect, one found by b-like box (BEV 0.6, 3D 1/3), all scored above the rest:
    # BEV@0.5 matches it (5.0), BEV@0.7 and 3D@0.5 do not (FP at 0.95 -> 1.667 as in the IoU test).
    gt = np.concatenate([CARS[:2], a + [40, 0, 0, 0, 0, 0, 0]])
    det = np.concatenate([CARS[:2], b + [40, 0, 0, 0, 0, 0, 0]])
    res = kitti_official([(det, np.array([0.9, 0.8, 0.95]), [_obj()] * 3, gt)])
    assert res["ap_bev_iou05"]["hard"]["ap40"] == pytest.approx(5.0)
    assert res["ap_bev"]["hard"]["ap40"] == pytest.approx(100 / 60)
    assert res["ap_3d_iou05"]["hard"]["ap40"] == pytest.approx(100 / 60)
    assert "ap_2d" not in res and "ap_bev_in_range" not in res  # no calib, no geometry


def test_projection_helper_matches_the_synthetic_camera():
    calib = synthetic_calib()
    rng = np.random.default_rng(0)
    boxes = np.column_stack(
        [
            rng.uniform(-5, 70, 200),
            rng.uniform(-30, 30, 200),
            rng.uniform(-1.5, 0, 200),
            rng.uniform(3, 5, 200),
            rng.uniform(1.5, 2, 200),
            rng.uniform(1.3, 1.8, 200),
            rng.uniform(-np.pi, np.pi, 200),
        ]
    )
    got = project_boxes_to_image(boxes, calib)
    want = np.array([make_label("Car", b, calib, 0).bbox for b in boxes])
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (want[:, 3] == 0).any() and (want[:, 3] > 0).any()


def _naive(results, metric, min_overlap, level):
    """The devkit loop on whole frames at every threshold (no decomposition), for cross-checking."""
    frames = prepare(results)
    flags = [f.flags(level, False) for f in frames]
    n_valid = sum(int((ig == 0).sum()) for ig, _ in flags)
    tps = []
    for f, (ig, idt) in zip(frames, flags, strict=True):
        ov = f.overlaps(metric).tolist()
        tps += _assign(
            ov, f.scores.tolist(), ig.tolist(), idt.tolist(), min_overlap, [True] * len(f.scores), False
        )[3]
    thr = get_thresholds(np.array(tps), n_valid)
    prec = np.zeros(41)
    for k, t in enumerate(thr):
        tp = fp = 0
        for f, (ig, idt) in zip(frames, flags, strict=True):
            act = (f.scores >= t).tolist()
            a, b, _, _ = _assign(
                f.overlaps(metric).tolist(),
                f.scores.tolist(),
                ig.tolist(),
                idt.tolist(),
                min_overlap,
                act,
                True,
            )
            tp, fp = tp + a, fp + b
        prec[k] = tp / (tp + fp) if tp + fp else 0.0
    for k in range(len(thr)):
        prec[k] = prec[k:].max()
    return prec[1:].sum() / 40 * 100, prec[0::4].sum() / 11 * 100


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_decomposed_evaluation_equals_the_plain_devkit_loop(seed):
    # crowded random frames (duplicates, overlapping GTs, Vans, hard cars) so that the one-to-one fast
    # path and the general connected parts are both exercised
    rng = np.random.default_rng(seed)
    calib = synthetic_calib()
    results = []
    for _ in range(25):
        n = int(rng.integers(0, 7))
        gt = np.column_stack(
            [
                rng.uniform(5, 30, n),
                rng.uniform(-6, 6, n),
                np.full(n, -1.0),
                rng.uniform(3.5, 4.5, n),
                np.full(n, 1.7),
                np.full(n, 1.5),
                rng.uniform(-0.3, 0.3, n),
            ]
        )
        objs = []
        for b in gt:
            o = make_label(
                str(rng.choice(["Car", "Car", "Car", "Van", "Truck"])), b, calib, int(rng.integers(0, 3))
            )
            objs.append(o)
        src = gt[rng.integers(0, n, int(rng.integers(0, 2 * n + 1)))] if n else np.zeros((0, 7))
        det = src + rng.normal(0, 0.25, src.shape) * [1, 1, 0.2, 0.3, 0.1, 0.1, 0.1]
        extra = np.column_stack(
            [rng.uniform(5, 30, 2), rng.uniform(-6, 6, 2), [-1, -1], [4, 4], [1.7, 1.7], [1.5, 1.5], [0, 0]]
        )
        det = np.concatenate([det, extra])
        results.append((det, np.round(rng.uniform(0, 1, len(det)), 2), objs, gt, calib))
    frames = prepare(results)
    for metric in ("bev", "3d", "bbox"):
        for mo in (0.5, 0.7):
            for level in (0, 2):
                res = evaluate_prepared(frames, metric, mo, level)
                want = _naive(results, metric, mo, level)
                assert (res.ap40, res.ap11) == pytest.approx(want), (metric, mo, level)


def test_results_files_round_trip(tmp_path):
    from evaluation.evaluate import write_results

    calib = synthetic_calib()
    det = np.concatenate([NEAR, [[-10, 0, -1, 4, 1.7, 1.5, 1.0]]])
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    objs = [make_label("Car", b, calib, 0) for b in NEAR]
    write_results(tmp_path, ["000007"], [(det, scores, objs, NEAR, calib)])
    back = read_labels(tmp_path / "000007.txt")
    assert [o.type for o in back] == ["Car"] * 4
    assert all(o.truncated == -1 and o.occluded == -1 for o in back)
    np.testing.assert_allclose([o.score for o in back], scores)
    np.testing.assert_allclose([o.bbox for o in back], project_boxes_to_image(det, calib), atol=0.006)
    assert back[3].bbox == (0, 0, 0, 0)  # behind the camera
    boxes = camera_to_lidar_boxes(back, calib)
    d = boxes - det
    d[:, 6] = (d[:, 6] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(d, 0, atol=2e-5)
    for o in back:  # alpha = rotation_y - atan2(x, z)
        assert o.alpha == pytest.approx(
            (o.rotation_y - np.arctan2(o.location[0], o.location[2]) + np.pi) % (2 * np.pi) - np.pi, abs=1e-5
        )
    # the parsed results evaluate as the originals
    assert kitti_official([(boxes, scores, objs, NEAR, calib)]) == kitti_official(
        [(det, scores, objs, NEAR, calib)]
    )
