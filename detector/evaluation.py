"""Car AP by the official KITTI object-detection protocol: 2D, BEV and 3D, R40 and R11.

The rules are those of the KITTI devkit as ``kitti_object_eval_python/eval.py`` (OpenPCDet,
mmdetection3d) runs them, re-implemented here in numpy and re-derived from its documented behaviour:

* **clean_data**, per difficulty level ``l`` (0 easy, 1 moderate, 2 hard). A GT ``Car`` is *counted*
  (``ignored_gt = 0``) unless its occlusion ``> MAX_OCCLUSION[l]``, its truncation
  ``> MAX_TRUNCATION[l]`` or its 2D box height ``<= MIN_HEIGHT[l]`` (``<=``: a 40 px car is not easy),
  in which case it is *ignored* (``1``); a ``Van`` (similar class) is always ignored (``1``); every
  other class is *not considered* (``-1``: it neither matches nor is missed). ``DontCare`` 2D boxes are
  collected. A detection whose 2D box height is ``< MIN_HEIGHT[l]`` is ignored (``ignored_det = 1``),
  otherwise valid (``0``). A detection's 2D box is its 3D box's corners projected through the frame's
  ``P2`` and clipped to the image (:func:`detector.kitti.project_boxes_to_image`; 1242 x 375 unless
  ``image_size`` says otherwise); one behind the camera or outside the image gets an empty box
  (height 0: ignored at every level). **Without the frame's calib** (a 4-tuple result) there is no 2D
  box and the detection height rule is skipped: every detection is valid.
* **Matching** (compute_statistics), per frame, GT-driven in label order, at overlap
  ``> min_overlap`` (strictly: IoU exactly 0.7 does not match). First pass, no score threshold: each
  considered GT takes the highest-scored unassigned detection (ignored or not) above the overlap; the
  scores of the true positives (valid GT, valid detection) are the candidate thresholds. Second pass,
  at each sampled threshold (only detections scoring ``>=`` it take part): each considered GT takes
  the best-overlapping unassigned *valid* detection, else the first unassigned ignored one. A match
  with an ignored GT or ignored detection is neither TP nor FP; an unmatched counted GT is a FN; an
  unassigned valid detection is a FP.
* **DontCare**: only the 2D-bbox metric uses it (the devkit's ``if metric == 0``): an otherwise-FP
  detection whose 2D box has intersection / own area ``> min_overlap`` with a DontCare box is dropped.
  BEV and 3D ignore DontCare regions entirely (a detection there is a FP). (The C++ devkit, not
  followed here, drops them for every metric at 0.5.)
* **Recall sampling** (get_thresholds): the TP scores sorted descending; walking them, a score is kept
  when its recall is at least as near the current target as the next score's (and the lowest TP
  score is always kept), the target then moving by 1/40. Precision ``tp / (tp + fp)`` at each kept
  threshold fills the first slots of a 41-slot array (the rest stay 0), each slot then takes the max
  precision at or after it. R40 = mean of slots 1..40, R11 = mean of slots 0, 4, .., 40, in %. With
  few GT cars (fewer than ~80) the slots do not sit at even recall steps: that is the devkit's
  behaviour and is kept.
* **Overlaps**: 2D IoU of image boxes; rotated BEV IoU; 3D IoU = BEV intersection x height overlap /
  union volume. IoU is frame-independent, so BEV and 3D are computed on LiDAR-frame boxes
  ``[x, y, z, l, w, h, yaw]`` (z the gravity centre).
* **No range rule**: GT cars outside the detector's BEV range count, as in the official figure.
  ``in_range=True`` (the ``ap_bev_in_range`` figure, not official) additionally ignores (``1``) GT cars
  and detections whose centre lies outside the BEV geometry.

Results are per frame ``(det_boxes, det_scores, objects, gt_boxes[, calib])``: ``gt_boxes`` one
LiDAR-frame box per label object, ``calib`` the frame's :class:`KittiCalib`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .boxes import _intersection_area, as_boxes, bev_corners, bev_iou_matrix
from .geometry import BEVGeometry
from .kitti import (
    DIFFICULTY_NAMES,
    DONTCARE,
    IMAGE_SIZE,
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT,
    KittiCalib,
    KittiObject,
    has_box3d,
    project_boxes_to_image,
)

IGNORED_CLASSES = ("Van",)
METRICS = ("bbox", "bev", "3d")
N_SAMPLE_PTS = 41


@dataclass
class APResult:
    ap40: float
    ap11: float
    n_gt: int
    precision: np.ndarray  # (41,) interpolated, devkit layout
    recall: np.ndarray  # (41,)
    thresholds: np.ndarray = field(default_factory=lambda: np.zeros(0))


# --------------------------------------------------------------------------- overlaps


def _pair_overlaps(a: np.ndarray, b: np.ndarray, ii: np.ndarray, jj: np.ndarray, metric: str) -> np.ndarray:
    """BEV or 3D IoU of the pairs ``a[ii]``, ``b[jj]`` (one vectorised polygon clip for all)."""
    if len(ii) == 0:
        return np.zeros(0)
    pa, pb = a[ii], b[jj]
    inter = _intersection_area(bev_corners(pa), bev_corners(pb))
    if metric == "bev":
        union = pa[:, 3] * pa[:, 4] + pb[:, 3] * pb[:, 4] - inter
    else:
        dz = np.minimum(pa[:, 2] + pa[:, 5] / 2, pb[:, 2] + pb[:, 5] / 2) - np.maximum(
            pa[:, 2] - pa[:, 5] / 2, pb[:, 2] - pb[:, 5] / 2
        )
        inter = inter * np.maximum(dz, 0.0)
        union = pa[:, 3] * pa[:, 4] * pa[:, 5] + pb[:, 3] * pb[:, 4] * pb[:, 5] - inter
    return np.where((inter > 0) & (union > 0), inter / np.maximum(union, 1e-12), 0.0)


def _near_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs whose circumscribed BEV circles touch (the only ones that can overlap)."""
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    return np.nonzero(dist < ra[:, None] + rb[None, :])


def iou3d_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU of every box of ``a`` with every box of ``b``: rotated BEV intersection x z overlap
    over the union volume, shape ``(len(a), len(b))``."""
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    a, b = as_boxes(a), as_boxes(b)
    ii, jj = _near_pairs(a, b)
    out[ii, jj] = _pair_overlaps(a, b, ii, jj, "3d")
    return out


def image_box_overlap(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """2D overlap of boxes ``(l, t, r, b)``: IoU (-1) or intersection over ``a``'s area (0)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]))[:, None]
    area_b = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None, :]
    denom = area_a + area_b - inter if criterion == -1 else np.broadcast_to(area_a, inter.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inter > 0, inter / denom, 0.0)


# --------------------------------------------------------------------------- devkit pieces


def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """The devkit's score thresholds for ``num_sample_pts`` recall samples from the TP scores."""
    s = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    current, out = 0.0, []
    for i, score in enumerate(s):
        last = i == len(s) - 1
        l_recall = (i + 1) / num_gt
        r_recall = l_recall if last else (i + 2) / num_gt
        if (r_recall - current) < (current - l_recall) and not last:
            continue
        out.append(score)
        current += 1 / (num_sample_pts - 1.0)
    return np.array(out[:num_sample_pts], dtype=np.float64)


def _assign(ov, scores, ig, idt, min_overlap, active, compute_fp, dc_hit=None):
    """compute_statistics on one frame (or one connected part of it): (tp, fp, fn, tp_scores)."""
    n_det, n_gt = len(scores), len(ig)
    assigned = [False] * n_det
    tp = fn = 0
    tp_scores = []
    for i in range(n_gt):
        if ig[i] == -1:
            continue
        det_idx, found, best_score, max_ov, took_ignored = -1, False, 0.0, 0.0, False
        for j in range(n_det):
            if idt[j] == -1 or assigned[j] or not active[j]:
                continue
            o = ov[j][i]
            if not o > min_overlap:
                continue
            if not compute_fp:
                if not found or scores[j] > best_score:
                    det_idx, found, best_score = j, True, scores[j]
            elif idt[j] == 0 and (o > max_ov or took_ignored):
                det_idx, found, max_ov, took_ignored = j, True, o, False
            elif not found and idt[j] == 1:
                det_idx, found, took_ignored = j, True, True
        if not found:
            fn += ig[i] == 0
        elif ig[i] == 1 or idt[det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            tp_scores.append(scores[det_idx])
            assigned[det_idx] = True
    fp = 0
    if compute_fp:
        fp = sum(
            1
            for j in range(n_det)
            if active[j] and idt[j] == 0 and not assigned[j] and not (dc_hit is not None and dc_hit[j])
        )
    return tp, fp, int(fn), tp_scores


def _components(cand: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Connected parts of the (det, gt) candidate graph: one-to-one pairs, and the rest."""
    dd, gg = np.nonzero(cand)
    if len(dd) == 0:
        return np.zeros(0, int), np.zeros(0, int), []
    n_det = cand.shape[0]
    parent = list(range(n_det + cand.shape[1]))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for d, g in zip(dd.tolist(), gg.tolist(), strict=True):
        ra, rb = find(d), find(n_det + g)
        if ra != rb:
            parent[ra] = rb
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for d in sorted(set(dd.tolist())):
        groups.setdefault(find(d), ([], []))[0].append(d)
    for g in sorted(set(gg.tolist())):
        groups.setdefault(find(n_det + g), ([], []))[1].append(g)
    one_d, one_g, rest = [], [], []
    for ds, gs in groups.values():
        if len(ds) == 1 and len(gs) == 1:
            one_d.append(ds[0])
            one_g.append(gs[0])
        else:
            rest.append((np.array(ds), np.array(gs)))
    return np.array(one_d, int), np.array(one_g, int), rest


# --------------------------------------------------------------------------- prepared frames


@dataclass
class _Frame:
    det_boxes: np.ndarray  # (D, 7)
    scores: np.ndarray  # (D,)
    det_bbox: np.ndarray | None  # (D, 4) image boxes, None without calib
    det_in_range: np.ndarray  # (D,) bool
    gt_boxes: np.ndarray  # (G, 7): the Car and Van objects, in label order
    gt_is_car: np.ndarray
    gt_bbox: np.ndarray  # (G, 4)
    gt_occ: np.ndarray
    gt_trunc: np.ndarray
    gt_in_range: np.ndarray
    dc_bbox: np.ndarray  # (K, 4) DontCare image boxes
    cache: dict = field(default_factory=dict)

    def flags(self, level: int, in_range: bool) -> tuple[np.ndarray, np.ndarray]:
        height = self.gt_bbox[:, 3] - self.gt_bbox[:, 1]
        hard = (
            (self.gt_occ > MAX_OCCLUSION[level])
            | (self.gt_trunc > MAX_TRUNCATION[level])
            | (height <= MIN_HEIGHT[level])
        )
        if in_range:
            hard = hard | ~self.gt_in_range
        ig = np.where(self.gt_is_car & ~hard, 0, 1)
        idt = np.zeros(len(self.scores), dtype=int)
        if self.det_bbox is not None:
            idt[np.abs(self.det_bbox[:, 3] - self.det_bbox[:, 1]) < MIN_HEIGHT[level]] = 1
        if in_range:
            idt[~self.det_in_range] = 1
        return ig, idt

    def overlaps(self, metric: str) -> np.ndarray:
        key = ("ov", metric)
        if key not in self.cache:  # (prepare() fills bev and 3d for all frames at once)
            if metric == "bev":
                ov = bev_iou_matrix(self.det_boxes, self.gt_boxes)
            elif metric == "3d":
                ov = iou3d_matrix(self.det_boxes, self.gt_boxes)
            elif metric == "bbox":
                if self.det_bbox is None:
                    raise ValueError("the 2D-bbox metric needs every frame's calib (5-tuple results)")
                ov = image_box_overlap(self.det_bbox, self.gt_bbox)
            else:
                raise ValueError(f"unknown metric {metric!r} (one of {METRICS})")
            self.cache[key] = ov
        return self.cache[key]

    def parts(self, metric: str, min_overlap: float):
        key = ("parts", metric, min_overlap)
        if key not in self.cache:
            ov = self.overlaps(metric)
            cand = ov > min_overlap
            one_d, one_g, rest = _components(cand)
            in_det, in_gt = cand.any(1), cand.any(0)
            rest = [(d, g, ov[np.ix_(d, g)].tolist()) for d, g in rest]
            dc_hit = np.zeros(len(self.scores), dtype=bool)
            if metric == "bbox" and len(self.dc_bbox):
                dc_hit = (image_box_overlap(self.det_bbox, self.dc_bbox, 0) > min_overlap).any(1)
            self.cache[key] = (one_d, one_g, rest, in_det, in_gt, dc_hit)
        return self.cache[key]


def _in_geom(boxes: np.ndarray, geom: BEVGeometry | None) -> np.ndarray:
    if geom is None:
        return np.ones(len(boxes), dtype=bool)
    return geom.holds_centres(np.asarray(boxes).reshape(-1, 7))


def prepare(
    results: Sequence[tuple],
    geom: BEVGeometry | None = None,
    image_size: tuple[float, float] = IMAGE_SIZE,
    metrics: Sequence[str] = ("bev", "3d"),
) -> list[_Frame]:
    """Per-frame data for :func:`evaluate_prepared`; the ``metrics``' overlaps are computed for all
    frames at once and cached on them (others on first use)."""
    frames = []
    for r in results:
        det_boxes, det_scores, objects, gt_boxes = r[:4]
        calib: KittiCalib | None = r[4] if len(r) > 4 else None
        det = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)
        gtb = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
        if len(gtb) != len(objects):
            raise ValueError(f"{len(objects)} label objects but {len(gtb)} GT boxes")
        keep = [i for i, o in enumerate(objects) if o.type == "Car" or o.type in IGNORED_CLASSES]
        objs: list[KittiObject] = [objects[i] for i in keep]
        g = gtb[keep] if keep else np.zeros((0, 7))
        frames.append(
            _Frame(
                det_boxes=det,
                scores=np.asarray(det_scores, dtype=np.float64).reshape(-1),
                det_bbox=None if calib is None else project_boxes_to_image(det, calib, image_size),
                det_in_range=_in_geom(det, geom),
                gt_boxes=g,
                gt_is_car=np.array([o.type == "Car" for o in objs], dtype=bool),
                gt_bbox=np.array([o.bbox for o in objs], dtype=np.float64).reshape(-1, 4),
                gt_occ=np.array([o.occluded for o in objs], dtype=np.float64),
                gt_trunc=np.array([o.truncated for o in objs], dtype=np.float64),
                gt_in_range=_in_geom(g, geom),
                dc_bbox=np.array([o.bbox for o in objects if o.is_dontcare], dtype=np.float64).reshape(-1, 4),
            )
        )
    _batch_overlaps(frames, [m for m in metrics if m in ("bev", "3d")])
    return frames


def _batch_overlaps(frames: list[_Frame], metrics: Sequence[str]) -> None:
    """BEV and 3D overlaps of every frame, with one polygon clip over all frames' near pairs."""
    ii, jj, owner = [], [], []
    d_off = g_off = 0
    for k, f in enumerate(frames):
        if len(f.det_boxes) and len(f.gt_boxes):
            i, j = _near_pairs(f.det_boxes, f.gt_boxes)
            ii.append(i + d_off)
            jj.append(j + g_off)
            owner.append(np.full(len(i), k))
        d_off += len(f.det_boxes)
        g_off += len(f.gt_boxes)
    all_det = np.concatenate([f.det_boxes for f in frames]) if frames else np.zeros((0, 7))
    all_gt = np.concatenate([f.gt_boxes for f in frames]) if frames else np.zeros((0, 7))
    ii_a = np.concatenate(ii) if ii else np.zeros(0, int)
    jj_a = np.concatenate(jj) if jj else np.zeros(0, int)
    own = np.concatenate(owner) if owner else np.zeros(0, int)
    d_start = np.cumsum([0] + [len(f.det_boxes) for f in frames])
    g_start = np.cumsum([0] + [len(f.gt_boxes) for f in frames])
    split = np.searchsorted(own, np.arange(len(frames) + 1))
    for metric in metrics:
        vals = _pair_overlaps(all_det, all_gt, ii_a, jj_a, metric)
        for k, f in enumerate(frames):
            ov = np.zeros((len(f.det_boxes), len(f.gt_boxes)))
            sl = slice(split[k], split[k + 1])
            ov[ii_a[sl] - d_start[k], jj_a[sl] - g_start[k]] = vals[sl]
            f.cache[("ov", metric)] = ov


def _count_at_least(values: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    s = np.sort(values)
    return len(s) - np.searchsorted(s, thresholds, side="left")


def evaluate_prepared(
    frames: list[_Frame],
    metric: str = "bev",
    min_overlap: float = 0.7,
    level: int = 2,
    in_range: bool = False,
) -> APResult:
    """The devkit's eval_class for Car at one difficulty level and one minimum overlap."""
    n_valid = 0
    tp_scores: list[np.ndarray] = []
    one_s, one_ok, one_ig0, free_s = [], [], [], []
    fn_const = 0
    tables = []  # (unique scores desc, tp, fp, fn per state)
    for fr in frames:
        ig, idt = fr.flags(level, in_range)
        n_valid += int((ig == 0).sum())
        one_d, one_g, rest, in_det, in_gt, dc_hit = fr.parts(metric, min_overlap)
        fn_const += int(((ig == 0) & ~in_gt).sum())
        free_s.append(fr.scores[~in_det & (idt == 0) & ~dc_hit])
        ok = (ig[one_g] == 0) & (idt[one_d] == 0)
        one_s.append(fr.scores[one_d])
        one_ok.append(ok)
        one_ig0.append(ig[one_g] == 0)
        tp_scores.append(fr.scores[one_d][ok])
        for d, g, ov in rest:
            sc = fr.scores[d].tolist()
            gi, di, hit = ig[g].tolist(), idt[d].tolist(), dc_hit[d].tolist()
            _, _, _, tps = _assign(ov, sc, gi, di, min_overlap, [True] * len(sc), False)
            tp_scores.append(np.array(tps, dtype=np.float64))
            uniq = np.unique(fr.scores[d])[::-1]
            states = [_assign(ov, sc, gi, di, min_overlap, [False] * len(sc), True, hit)[:3]]
            for u in uniq:
                states.append(_assign(ov, sc, gi, di, min_overlap, [s >= u for s in sc], True, hit)[:3])
            tables.append((uniq, np.array(states, dtype=np.int64)))
    if n_valid == 0:
        nan = float("nan")
        return APResult(nan, nan, 0, np.zeros(N_SAMPLE_PTS), np.zeros(N_SAMPLE_PTS))
    thr = get_thresholds(np.concatenate(tp_scores) if tp_scores else np.zeros(0), n_valid)
    s1, ok1, ig01 = (np.concatenate(x) if x else np.zeros(0) for x in (one_s, one_ok, one_ig0))
    ok1, ig01 = ok1.astype(bool), ig01.astype(bool)
    tp = _count_at_least(s1[ok1], thr).astype(np.int64)
    fp = _count_at_least(np.concatenate(free_s) if free_s else np.zeros(0), thr).astype(np.int64)
    fn = fn_const + int(ig01.sum()) - _count_at_least(s1[ig01], thr)
    for uniq, states in tables:
        k = (uniq[:, None] >= thr[None, :]).sum(0)
        tp += states[k, 0]
        fp += states[k, 1]
        fn += states[k, 2]
    prec, rec = np.zeros(N_SAMPLE_PTS), np.zeros(N_SAMPLE_PTS)
    n = len(thr)
    with np.errstate(divide="ignore", invalid="ignore"):
        prec[:n] = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        rec[:n] = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
    prec[:n] = np.maximum.accumulate(prec[:n][::-1])[::-1]
    rec[:n] = np.maximum.accumulate(rec[:n][::-1])[::-1]
    ap11 = float(prec[0::4].sum() / 11 * 100)
    ap40 = float(prec[1:].sum() / 40 * 100)
    return APResult(ap40, ap11, n_valid, prec, rec, thr)


# --------------------------------------------------------------------------- public API


def kitti_ap(
    results: Sequence[tuple] | list[_Frame],
    metric: str = "bev",
    iou_threshold: float = 0.7,
    geom: BEVGeometry | None = None,
    in_range: bool = False,
    image_size: tuple[float, float] = IMAGE_SIZE,
) -> dict[str, dict[str, float]]:
    """Car AP (%) for easy / moderate / hard: ``{level: {ap40, ap11, n_gt}}``, devkit protocol.

    ``results`` per frame ``(det_boxes, det_scores, objects, gt_boxes[, calib])`` (or :func:`prepare`'s
    frames); ``geom`` is used only with ``in_range=True``.
    """
    if in_range and geom is None:
        raise ValueError("in_range needs the BEV geometry")
    if results and isinstance(results[0], _Frame):
        frames = results
    else:
        frames = prepare(results, geom, image_size, metrics=(metric,))
    out = {}
    for level, name in enumerate(DIFFICULTY_NAMES):
        res = evaluate_prepared(frames, metric, iou_threshold, level, in_range)
        out[name] = {"ap40": res.ap40, "ap11": res.ap11, "n_gt": res.n_gt}
    return out


def kitti_bev_ap(
    results: Sequence[tuple],
    geom: BEVGeometry | None = None,
    iou_threshold: float = 0.7,
    in_range: bool = False,
) -> dict[str, dict[str, float]]:
    """Official Car BEV AP per level from ``(det_boxes, det_scores, objects, gt_boxes[, calib])`` frames.

    GT outside ``geom`` counts (official); ``in_range=True`` ignores it instead.
    """
    return kitti_ap(results, "bev", iou_threshold, geom, in_range)


def kitti_official(
    results: Sequence[tuple], geom: BEVGeometry | None = None, image_size: tuple[float, float] = IMAGE_SIZE
) -> dict[str, dict[str, dict[str, float]]]:
    """The official Car figures: ``ap_bev``/``ap_3d`` at IoU 0.7, ``ap_bev_iou05``/``ap_3d_iou05`` at 0.5,
    ``ap_2d`` (0.7, only when every frame has its calib) and, with ``geom``, ``ap_bev_in_range``
    (IoU 0.7, GT outside the BEV range ignored: not an official figure)."""
    frames = prepare(results, geom, image_size)
    out = {
        "ap_bev": kitti_ap(frames, "bev", 0.7),
        "ap_3d": kitti_ap(frames, "3d", 0.7),
        "ap_bev_iou05": kitti_ap(frames, "bev", 0.5),
        "ap_3d_iou05": kitti_ap(frames, "3d", 0.5),
    }
    if frames and all(f.det_bbox is not None for f in frames):
        out["ap_2d"] = kitti_ap(frames, "bbox", 0.7)
    if geom is not None:
        out["ap_bev_in_range"] = kitti_ap(frames, "bev", 0.7, geom, in_range=True)
    return out


# One frame's labels for calibration samples: GT boxes (LiDAR frame), which of them are ignored, and the
# frame's calib when its labels cover only the camera image (real KITTI label_2 files): detections outside
# the image then give no classification sample. None: labelled 360 deg.
FrameGT = tuple[np.ndarray, np.ndarray, KittiCalib | None]


LABEL_REGIONS = ("auto", "camera", "all")
MIN_REGION_LABELS = 20  # labelled objects, all in the image, before "auto" calls a set camera-only


def labels_camera_only(
    frames_objects: Iterable[list[KittiObject]], min_labels: int = MIN_REGION_LABELS
) -> bool:
    """True when these frames hold at least ``min_labels`` labelled objects and none lies outside the
    camera image, as in real KITTI (whose labels exist only there); calidet's simulator labels 360 deg, but
    a third of its frames hold only objects in view, so one or two frames prove nothing."""
    labelled = [o.in_image for objs in frames_objects for o in objs if not o.is_dontcare]
    return len(labelled) >= min_labels and all(labelled)


def label_region(region: str, frames_objects: Iterable[list[KittiObject]]) -> str:
    """``camera`` or ``all``: ``region`` itself unless ``auto``, which asks :func:`labels_camera_only`."""
    if region not in LABEL_REGIONS:
        raise ValueError(f"label region must be one of {', '.join(LABEL_REGIONS)}, got {region!r}")
    if region != "auto":
        return region
    return "camera" if labels_camera_only(frames_objects) else "all"


def outside_image(boxes: np.ndarray, calib: KittiCalib) -> np.ndarray:
    """Boxes (LiDAR frame) whose projection misses the camera image (an empty 2D box): where a real
    KITTI frame has no labels, so a detection there is neither right nor wrong."""
    b2d = project_boxes_to_image(boxes, calib)
    return (b2d[:, 3] - b2d[:, 1]) <= 0


def calibration_gt(
    objects: list[KittiObject], boxes: np.ndarray, target: str = "Car"
) -> tuple[np.ndarray, np.ndarray]:
    """GT for calibration samples: every ``target`` counts; Vans, and DontCare regions that carry a 3D box
    (the simulator's unlabelled-looking cars), are ignored (DESIGN.md matching rules)."""
    return calibration_gt_by_class([o.type for o in objects], boxes, target)


def calibration_gt_by_class(
    classes: list[str], boxes: np.ndarray, target: str = "Car"
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`calibration_gt` for boxes named by class only (the service's JSON labels)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    region = has_box3d(boxes)
    keep = [
        i
        for i, c in enumerate(classes)
        if c == target or c in IGNORED_CLASSES or (c == DONTCARE and region[i])
    ]
    ign = np.array([classes[i] != target for i in keep], dtype=bool)
    return (boxes[keep] if keep else np.zeros((0, 7))), ign
