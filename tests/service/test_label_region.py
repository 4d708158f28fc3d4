"""Which labels cover only the camera image: KITTI label_2 files of real frames do, the simulator's do
not; a camera-only batch keeps its calibs, so that detections outside the image give no classification
sample (through /v1/recalibrate's parsing and `calidet evaluate`'s sample collection alike)."""

from __future__ import annotations

import numpy as np

from detector.evaluation import MIN_REGION_LABELS
from detector.kitti import KittiDataset
from detector.sim.generate import simulate_frame
from evaluation.evaluate import collect
from service.parsing import labels_from_json, labels_from_kitti


def _texts_sim(frames):
    return (
        ["".join(o.to_line() + "\n" for o in f.labels) for f in frames],
        [f.calib.to_text() for f in frames],
    )


def _texts(frames):
    return (
        ["".join(o.to_line() + "\n" for o in f.objects) for f in frames],
        [f.calib.to_text() for f in frames],
    )


def test_real_label_2_files_keep_their_calibs_and_simulated_ones_do_not(real_data):
    ds = KittiDataset(real_data / "kitti")
    real = [ds.read(i) for i in ds.frame_ids("dev")]
    out = labels_from_kitti(*_texts(real), len(real))
    assert all(cal is not None for _, _, cal in out) and sum(len(b) for b, _, _ in out) > 0
    few = labels_from_kitti(*_texts(real[:2]), 2)  # a handful of labels all in view proves nothing ...
    assert all(cal is None for _, _, cal in few)
    told = labels_from_kitti(*_texts(real[:2]), 2, region="camera")  # ... unless the client says so
    assert all(cal is not None for _, _, cal in told)
    sim = simulate_frame("kitti64", 7, 0)
    objs = "".join(o.to_line() + "\n" for o in sim.labels)
    assert not all(o.in_image for o in sim.labels)  # the simulator labels around the car
    assert labels_from_kitti([objs], [sim.calib.to_text()], 1)[0][2] is None
    # simulated frames whose labels all happen to lie in view (5 of these 20): the three with the fewest
    # hold fewer labels than auto needs to call them camera-only, and region "all" says so for any batch
    frames = [simulate_frame("kitti64", 7, i) for i in range(20)]
    in_view = [f for f in frames if all(o.in_image for o in f.labels if not o.is_dontcare)]
    n_labelled = [sum(not o.is_dontcare for o in f.labels) for f in in_view]
    few_in_view = [in_view[i] for i in np.argsort(n_labelled, kind="stable")[:3]]
    assert len(few_in_view) == 3 and sum(sorted(n_labelled)[:3]) < MIN_REGION_LABELS
    assert all(cal is None for _, _, cal in labels_from_kitti(*_texts_sim(few_in_view), 3))
    told = labels_from_kitti(*_texts_sim(in_view), len(in_view), region="all")
    assert all(cal is None for _, _, cal in told)
    assert labels_from_json('{"frames": [{"boxes": []}]}', 1)[0][2] is None


def test_evaluate_leaves_detections_outside_the_image_out_of_real_classification_samples(
    real_data, default_bundle
):
    from detector.bundle import load_bundle
    from detector.evaluation import outside_image

    ids = KittiDataset(real_data / "kitti").frame_ids("dev")  # 24 frames, 103 cars: auto can tell
    got = collect(load_bundle(default_bundle), real_data / "kitti", None, ids=ids, progress=False)
    assert got["label_region"] == "camera"
    n_out = n_kept = 0
    for (boxes, scores, _, _, calib), part in zip(got["results"], got["parts"], strict=True):
        off = outside_image(boxes, calib)
        n_out += int(off.sum())
        assert part.n_cls <= int((~off).sum())  # no sample from outside the image ...
        assert not np.isin(scores[off], scores[~off]).any()  # (scores tell the detections apart)
        assert not np.isin(scores[off], part.scores).any()  # ... not even as a false positive
        n_kept += part.n_cls
    assert n_out > 0 and n_kept > 0  # the shipped model does fire beside the car on these frames
