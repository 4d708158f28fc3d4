"""/v1/recalibrate over HTTP: versions, activation rule, rollback, restart, workers, domain shift."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from calibrators import CalibrationSamples, CalibratorSet, samples_from_detections
from calibrators.methods import RECOMMENDED
from detector.bundle import load_bundle
from detector.evaluation import calibration_gt
from detector.runtime import DetectorRuntime
from detector.sim.generate import simulate_frame
from service.engine import VARIABLES, judge
from service.launch import ServiceProcess
from service.schemas import DetectResponse
from service.store import FileStore

from .helpers import AUTH, recal_payload, recalibrate

TABLE_COLUMN_INV = {"cls": "score", **{v: v for v in VARIABLES[1:]}}


@pytest.fixture(scope="module")
def nus_frames():
    return [simulate_frame("nuscenes32", 77, i) for i in range(48)]


def test_recalibrate_version_rollback_restart(default_bundle, tmp_path, nus_frames):
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state) as svc:
        assert httpx.get(svc.url + "/v1/calibration").json()["version"] == 0
        r = recalibrate(svc, nus_frames[:12], {"method": "temperature", "holdout": "0.25"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["version"] == 1 and body["parent"] == 0 and body["frames"] == 12
        assert body["n_fit"]["cls"] > 0 and body["n_holdout"]["reg"] > 0
        assert set(body["ece_before"]) == set(body["ece_after"]) >= {"cls", "dx", "dy", "avg"}
        assert body["activated"] == (body["ece_after"]["avg"] < body["ece_before"]["avg"])
        assert body["activated"] == any(d["taken"] == "new" for d in body["per_variable"].values())
        assert body["decision"] in (("new", "mixed") if body["activated"] else ("kept_current",))
        r = recalibrate(svc, nus_frames[12:20], {"method": "auto", "force": "true"}, kitti_labels=True)
        assert r.status_code == 200, r.text
        assert r.json()["version"] == 2 and r.json()["activated"] and r.json()["reason"] == "forced"
        assert r.json()["decision"] == "forced" and r.json()["ece_before"] is not None
        assert body["label_region"] == "all" and r.json()["label_region"] == "all"  # simulated: 360 deg
        cur = httpx.get(svc.url + "/v1/calibration").json()
        assert cur["version"] == 2 and cur["lineage"] == ([1, 0] if body["activated"] else [0])
        vers = httpx.get(svc.url + "/v1/calibration/versions").json()["versions"]
        assert [v["version"] for v in vers] == [0, 1, 2] and all(v["valid"] for v in vers)
        png = httpx.get(svc.url + "/v1/calibration/plot.png", params={"version": 1})
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        r = httpx.post(svc.url + "/v1/calibration/activate/1", headers=AUTH)
        assert r.status_code == 200 and httpx.get(svc.url + "/v1/calibration").json()["version"] == 1
        assert httpx.post(svc.url + "/v1/calibration/activate/9", headers=AUTH).status_code == 404
        det = httpx.post(
            svc.url + "/v1/detect",
            content=nus_frames[30].scan.points.tobytes(),
            headers={"Content-Type": "application/octet-stream"},
        )
        assert det.json()["calibration_version"] == 1
    with ServiceProcess(default_bundle, state) as svc:  # a restart keeps the active version
        assert httpx.get(svc.url + "/v1/calibration").json()["version"] == 1


def test_judge_per_variable_ties_and_force():
    cur = {"cls": 0.10, "cos_yaw": 0.05, "sin_yaw": 0.05, "dx": 0.2, "dy": 0.2, "log_w": 0.1, "log_l": 0.1}
    new = {**cur, "cls": 0.18, "dx": 0.1, "log_w": float("nan")}  # worse, better, incomparable; rest tie
    got = judge(cur, new, force=False)
    assert {v: d["taken"] for v, d in got.items()} == {
        **dict.fromkeys(VARIABLES, "current"),
        "dx": "new",
    }
    assert got["cls"] == {"ece_current": 0.1, "ece_new": 0.18, "taken": "current"}
    assert got["log_w"]["ece_new"] is None
    assert all(d["taken"] == "new" for d in judge(cur, new, force=True).values())
    assert all(
        d["taken"] == "current" and d["ece_current"] is None for d in judge(None, None, False).values()
    )


def _doc_part(doc: dict, var: str) -> dict:
    return doc["score"] if var == "cls" else doc["regressors"][var]


def test_refit_is_taken_per_variable_and_force_takes_all(default_bundle, tmp_path, nus_frames):
    """The active version is made good on cls / yaw (isotonic fitted on the very frames that will be
    the hold-out) and bad on dx, dy, log_w, log_l (intervals 30x too wide); a temperature refit on 4
    other frames is taken only where it is better on the hold-out (some of those four), the rest kept,
    and the active version's calibrators are that mix; force=true then takes the refit whole."""
    state = tmp_path / "state"
    hold, fit = nus_frames[20:24], nus_frames[24:28]
    bad = ("dx", "dy", "log_w", "log_l")
    bundle = load_bundle(default_bundle)
    with ServiceProcess(default_bundle, state) as svc:
        r = recalibrate(svc, hold, {"method": "isotonic", "holdout": "0", "force": "true"})
        assert r.status_code == 200 and r.json()["version"] == 1, r.text
        assert all(d["taken"] == "new" and d["ece_new"] is None for d in r.json()["per_variable"].values())
        # a version sharing the state directory, written the way another worker would
        store = FileStore(state, bundle.onnx_sha256, bundle.calibrators_path)
        doc = store.get(1).calibrators.to_dict()
        for n in bad:
            doc["regressors"][n] = {"method": "temperature", "scale": 30.0, "n_samples": 2}
        with store.transaction():
            store.add_version(CalibratorSet.from_dict(doc, bundle.onnx_sha256), 1, "test", {}, True, "test")
        deadline = time.time() + 10
        while httpx.get(svc.url + "/v1/calibration").json()["version"] != 2 and time.time() < deadline:
            time.sleep(0.1)
        # the engine's split (seed 0, holdout 0.5) puts exactly the `hold` frames in the hold-out
        order = np.random.default_rng(0).permutation(8)
        frames = [None] * 8
        for i, f in enumerate(hold + fit):
            frames[order[i]] = f
        form = {"method": "temperature", "holdout": "0.5", "seed": "0"}
        r = recalibrate(svc, frames, form)
        assert r.status_code == 200, r.text
        body = r.json()
        pv = body["per_variable"]
        assert set(pv) == set(VARIABLES) and body["holdout_frames"] == 4
        taken_new = {v for v, d in pv.items() if d["taken"] == "new"}
        # the refit never beats isotonic fitted on the hold-out itself; it beats 30x too wide intervals
        # on some of the four (how many depends on the model: on 4 frames it can be worse still)
        assert taken_new and taken_new <= set(bad), json.dumps(pv)
        assert body["activated"] and body["decision"] == "mixed" and body["stored"] == "combined"
        assert body["version"] == 3 and body["parent"] == 2 and "kept version 2" in body["reason"]
        for v, d in pv.items():
            assert d["ece_current"] == body["ece_before"][v] and d["ece_new"] == body["ece_refit"][v]
            assert (d["taken"] == "new") == (d["ece_new"] < d["ece_current"])
            assert body["ece_after"][v] == min(d["ece_new"], d["ece_current"])
        assert body["ece_after"]["avg"] < body["ece_before"]["avg"]
        assert body["ece_after"]["avg"] < body["ece_refit"]["avg"]
        cur = httpx.get(svc.url + "/v1/calibration").json()
        assert cur["version"] == 3 and cur["evaluation"]["per_variable"] == pv
        assert cur["evaluation"]["decision"] == "mixed" and cur["chosen"]["dx"] == "temperature"
        assert cur["chosen"]["score"] == "isotonic"

        r = recalibrate(svc, frames, {**form, "force": "true"})  # the same refit, forced
        assert r.status_code == 200, r.text
        forced = r.json()
        assert forced["version"] == 4 and forced["activated"] and forced["decision"] == "forced"
        assert forced["stored"] == "refit" and forced["ece_after"] == forced["ece_refit"]
        assert all(d["taken"] == "new" for d in forced["per_variable"].values())
        assert {v: d["ece_new"] for v, d in forced["per_variable"].items()} == {
            v: d["ece_new"] for v, d in pv.items()
        }
        docs = {v: httpx.get(svc.url + f"/v1/calibration/versions/{v}/calibrators").json() for v in (2, 3, 4)}
        for var, d in pv.items():
            want = docs[4] if d["taken"] == "new" else docs[2]
            assert _doc_part(docs[3], var) == _doc_part(want, var), var
            assert docs[3]["chosen"][TABLE_COLUMN_INV[var]] == want["chosen"][TABLE_COLUMN_INV[var]]
        assert docs[3]["model_sha256"] == bundle.onnx_sha256
        assert httpx.get(svc.url + "/v1/calibration").json()["version"] == 4
        r = recalibrate(svc, hold, {"method": "temperature", "holdout": "0"})  # nothing to judge on
        assert r.status_code == 200, r.text
        assert not r.json()["activated"] and r.json()["decision"] == "no_holdout"
        assert all(d["taken"] == "current" for d in r.json()["per_variable"].values())
        assert httpx.get(svc.url + "/v1/calibration").json()["version"] == 4


def test_one_percent_style_refit_lowers_heldout_ece(default_bundle, tmp_path, nus_frames):
    """Small-scale: refit on 6 of 48 nuscenes32 frames over HTTP, evaluate on the other 42."""
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state) as svc:
        # isotonic: temperature scaling cannot undo this domain shift (benchmarks/one_percent.py)
        r = recalibrate(svc, nus_frames[:6], {"method": "isotonic", "holdout": "0", "force": "true"})
        assert r.status_code == 200, r.text
        version = r.json()["version"]
    bundle = load_bundle(default_bundle)
    store = FileStore(state, bundle.onnx_sha256, bundle.calibrators_path)
    rt = DetectorRuntime(bundle, threads=2)
    parts = []
    for f in nus_frames[6:]:
        d = rt.detect(f.scan.points)
        gb, gi = calibration_gt(f.labels, f.boxes)
        parts.append(samples_from_detections(d, gb, gi))
    held = CalibrationSamples.concat(parts)
    before = store.get(0).calibrators.evaluate(held)["table"]["avg"]
    after = store.get(version).calibrators.evaluate(held)["table"]["avg"]
    assert after < before, (before, after)


def _held_out_samples(bundle, frames) -> CalibrationSamples:
    rt = DetectorRuntime(bundle, threads=2)
    parts = []
    for f in frames:
        gb, gi = calibration_gt(f.labels, f.boxes)
        parts.append(samples_from_detections(rt.detect(f.scan.points), gb, gi))
    return CalibrationSamples.concat(parts)


def test_the_recommended_small_batch_refit_over_http_beats_uncalibrated_on_held_out_frames(
    default_bundle, tmp_path, nus_frames
):
    """The 1 % refit at small scale, the way a user runs it: 16 labelled simulated nuscenes32 frames
    posted to /v1/recalibrate with the recommended method and a hold-out (no force), so the per-variable
    judgement decides; the version it activates, read back over HTTP, is judged on 32 frames it never
    saw: its avg ECE must be well under the uncalibrated detector's and the kitti64 calibrators'. Its
    detections name their distributions, and a pure shift-and-scale refit serves "gaussian (shifted)"."""
    bundle = load_bundle(default_bundle)
    with ServiceProcess(default_bundle, tmp_path / "state") as svc:
        form = {"method": RECOMMENDED, "holdout": "0.25", "seed": "0"}
        r = recalibrate(svc, nus_frames[:16], form, kitti_labels=True)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["activated"] and body["method"] == RECOMMENDED, body["reason"]
        active = httpx.get(svc.url + "/v1/calibration").json()
        assert active["version"] == body["version"]
        doc = httpx.get(svc.url + f"/v1/calibration/versions/{body['version']}/calibrators").json()
        refit = CalibratorSet.from_dict(doc, bundle.onnx_sha256)
        v0 = CalibratorSet.from_dict(httpx.get(svc.url + "/v1/calibration/versions/0/calibrators").json())
        det = httpx.post(
            svc.url + "/v1/detect",
            content=nus_frames[40].scan.points.tobytes(),
            params={"score_threshold": 0.1},
            headers={"Content-Type": "application/octet-stream"},
        )
        assert det.status_code == 200, det.text
        DetectResponse.model_validate(det.json())
        dets = [x for f in det.json()["frames"] for x in f["detections"]]
        assert dets
        for name in ("dx", "log_l"):
            want = refit.regressors_[name].distribution
            assert all(x["encoding"][name]["distribution"] == want for x in dets)
        r = recalibrate(svc, nus_frames[:16], {"method": "affine", "holdout": "0", "force": "true"})
        assert r.status_code == 200, r.text
        affine = CalibratorSet.from_dict(
            httpx.get(svc.url + f"/v1/calibration/versions/{r.json()['version']}/calibrators").json()
        )
        det = httpx.post(
            svc.url + "/v1/detect",
            content=nus_frames[40].scan.points.tobytes(),
            params={"score_threshold": 0.1},
            headers={"Content-Type": "application/octet-stream"},
        )
        DetectResponse.model_validate(det.json())
        x = next(x for f in det.json()["frames"] for x in f["detections"])
        assert affine.regressors_["log_l"].shift_ != 0.0  # nuscenes32 cars are longer than predicted
        assert x["encoding"]["log_l"]["distribution"] == "gaussian (shifted)"
        lo, hi = x["intervals"]["0.95"]["l"]  # centred on exp(mean + shift sd), not on the served box
        centre = x["encoding"]["log_l"]["mean"] + affine.regressors_["log_l"].shift_ * np.sqrt(
            x["encoding"]["log_l"]["variance_raw"]
        )
        assert np.log(lo * hi) / 2 == pytest.approx(centre, abs=1e-3)
    held = _held_out_samples(bundle, nus_frames[16:])
    uncal = CalibratorSet.identity().evaluate(held)["table"]["avg"]
    kitti = v0.evaluate(held)["table"]["avg"]
    after = refit.evaluate(held)["table"]["avg"]
    assert after < 0.5 * uncal and after < 0.5 * kitti, (uncal, kitti, after)


def test_bad_labels_refused_and_state_untouched(default_bundle, tmp_path, nus_frames):
    with ServiceProcess(default_bundle, tmp_path / "state") as svc:
        files, labels = recal_payload(nus_frames[:2])
        cases = [
            ({"labels": "{not json"}, "not valid JSON"),
            ({"labels": json.dumps({"frames": [{"boxes": []}]})}, "2 were sent"),
            (
                {
                    "labels": json.dumps(
                        {"frames": [{"boxes": [{"class": "Car", "box": [1, 2, 3]}]}, {"boxes": []}]}
                    )
                },
                "box",
            ),
            (
                {
                    "labels": '{"frames": [{"boxes": [{"class": "Car", "box": [1, 2, 3, 4, 2, 1.5, NaN]}]}, {"boxes": []}]}'
                },
                "finite",
            ),
            ({}, "send labels"),
            # no cars to match: refused before any inference (400 one-point frames held a slot 33 s)
            ({"labels": json.dumps({"frames": [{"boxes": []}, {"boxes": []}]})}, "hold 0 Car boxes"),
            ({"labels": labels, "method": "magic"}, "method"),
            ({"labels": labels, "force": "perhaps"}, "force"),
            ({"labels": labels, "holdout": "1.5"}, "holdout"),
        ]
        for form, needle in cases:
            r = httpx.post(svc.url + "/v1/recalibrate", files=files, data=form, headers=AUTH, timeout=60)
            assert 400 <= r.status_code < 500 and needle in r.text, (form, r.status_code, r.text)
        bad_kitti = [
            ("frames", ("a.bin", nus_frames[0].scan.points.tobytes())),
            ("label_2", ("a.txt", b"Car 0 0\n")),
            ("calib", ("a.txt", nus_frames[0].calib.to_text().encode())),
        ]
        r = httpx.post(svc.url + "/v1/recalibrate", files=bad_kitti, headers=AUTH, timeout=60)
        assert r.status_code == 422 and "15 or 16 fields" in r.text
        kitti, _ = recal_payload(nus_frames[:1], kitti_labels=True)
        zero_calib = "".join(
            f"{k}: {' '.join(['0'] * n)}\n"
            for k, n in [*[(f"P{i}", 12) for i in range(4)], ("R0_rect", 9), ("Tr_velo_to_cam", 12)]
        )
        singular = [*kitti[:2], ("calib", ("a.txt", zero_calib.encode()))]  # was a 500 (LinAlgError)
        r = httpx.post(svc.url + "/v1/recalibrate", files=singular, headers=AUTH, timeout=60)
        assert r.status_code == 422 and "singular" in r.json()["detail"], r.text
        r = httpx.post(svc.url + "/v1/recalibrate", files=kitti[1:], headers=AUTH, timeout=60)  # no frames
        assert r.status_code == 400 and "'frames'" in r.json()["detail"], r.text
        not_utf8 = [*kitti[:2], ("calib", ("a.txt", b"\xff\xfe"))]
        r = httpx.post(svc.url + "/v1/recalibrate", files=not_utf8, headers=AUTH, timeout=60)
        assert r.status_code == 422 and r.json()["error"] == "invalid_calib", r.text
        form = {"labels": labels, "label_region": "camera"}  # JSON boxes carry no camera
        r = httpx.post(svc.url + "/v1/recalibrate", files=files, data=form, headers=AUTH, timeout=60)
        assert r.status_code == 422 and "label_2 + calib" in r.json()["detail"], r.text
        r = httpx.post(
            svc.url + "/v1/recalibrate",
            files=files,
            data={"labels": labels, "label_region": "x"},
            headers=AUTH,
            timeout=60,
        )
        assert r.status_code == 400 and "label_region" in r.json()["detail"], r.text
        r = httpx.post(
            svc.url + "/v1/recalibrate",
            content=b"\0" * 16,
            headers={**AUTH, "Content-Type": "application/octet-stream"},
        )
        assert r.status_code == 415
        assert [v["version"] for v in httpx.get(svc.url + "/v1/calibration/versions").json()["versions"]] == [
            0
        ]


def test_concurrent_recalibrations_are_serialized(default_bundle, tmp_path, nus_frames):
    with ServiceProcess(default_bundle, tmp_path / "state") as svc:
        results = []

        def run(frames):
            results.append(recalibrate(svc, frames, {"method": "temperature", "force": "true"}))

        threads = [threading.Thread(target=run, args=(nus_frames[i * 6 : i * 6 + 6],)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(r.json()["version"] for r in results) == [1, 2]
        vers = httpx.get(svc.url + "/v1/calibration/versions").json()["versions"]
        assert all(v["valid"] for v in vers) and len(vers) == 3


def test_two_workers_agree_after_recalibration(default_bundle, tmp_path, nus_frames):
    with ServiceProcess(default_bundle, tmp_path / "state", workers=2) as svc:
        r = recalibrate(svc, nus_frames[:6], {"method": "temperature", "force": "true"})
        assert r.status_code == 200, r.text
        t_done = time.time()
        time.sleep(1.0)
        seen: dict[int, set[int]] = {}
        deadline = time.time() + 20

        def ask() -> dict:
            with httpx.Client() as c:  # a fresh connection each time, so either worker may answer
                return c.get(svc.url + "/readyz").json()

        with ThreadPoolExecutor(8) as pool:  # bursts of concurrent connections reach both workers
            while time.time() < deadline and len(seen) < 2:
                for body in pool.map(lambda _: ask(), range(16)):
                    seen.setdefault(body["worker_pid"], set()).add(body["calibration_version"])
        assert len(seen) == 2, "only one worker answered"
        assert all(v == {r.json()["version"]} for v in seen.values()), seen
        assert time.time() - t_done < 25


def test_admin_refused_without_configured_token(default_bundle, tmp_path):
    with ServiceProcess(default_bundle, tmp_path / "state", token=None) as svc:
        r = httpx.post(svc.url + "/v1/calibration/activate/0", headers=AUTH)
        assert r.status_code == 403 and "CALIDET_ADMIN_TOKEN" in r.text


def test_overload_answers_503_with_retry_after(default_bundle, tmp_path):
    pts = simulate_frame("kitti64", 5, 0).scan.points.tobytes()
    with ServiceProcess(default_bundle, tmp_path / "state", max_concurrency="1", max_queue="0") as svc:
        codes, retry = [], []

        def hit():
            r = httpx.post(
                svc.url + "/v1/detect",
                content=pts,
                headers={"Content-Type": "application/octet-stream"},
                timeout=60,
            )
            codes.append(r.status_code)
            retry.append(r.headers.get("retry-after"))

        threads = [threading.Thread(target=hit) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert 200 in codes and 503 in codes and set(codes) <= {200, 503}
        assert all(r == "1" for c, r in zip(codes, retry, strict=True) if c == 503)


def test_a_conformal_refit_serves_per_band_intervals(default_bundle, tmp_path, nus_frames):
    with ServiceProcess(default_bundle, tmp_path / "state") as svc:
        r = recalibrate(svc, nus_frames[:16], {"method": "conformal", "force": "true", "holdout": "0.25"})
        assert r.status_code == 200, r.text
        assert r.json()["activated"] and set(r.json()["chosen"].values()) >= {"conformal"}
        doc = httpx.get(svc.url + f"/v1/calibration/versions/{r.json()['version']}/calibrators").json()
        assert (
            doc["regressors"]["dx"]["method"] == "conformal"
            and len(doc["regressors"]["dx"]["quantiles"]) == 3
        )
        d = httpx.post(
            svc.url + "/v1/detect",
            content=nus_frames[40].scan.points.tobytes(),
            params={"format": "kitti", "score_threshold": 0.2},
            headers={"Content-Type": "application/octet-stream"},
        )
        assert d.status_code == 200, d.text
        dets = [x for f in d.json()["frames"] for x in f["detections"]]
        assert dets and all(x["encoding"]["dx"]["distribution"] == "non-gaussian (conformal)" for x in dets)
        for x in dets:
            lo, hi = x["intervals"]["0.95"]["x"]
            assert lo < x["box"]["x"] < hi


def test_judge_takes_the_heading_pair_together_by_its_summed_ece():
    """The heading calibrator is fitted on both yaw regressors of its set: a refit's sin_yaw beside the
    current set's cos_yaw (and heading) served yaw widths that neither fit had seen (review)."""
    cur = {"cls": 0.10, "cos_yaw": 0.198, "sin_yaw": 0.100, "dx": 0.2, "dy": 0.2, "log_w": 0.1, "log_l": 0.1}
    new = {
        **cur,
        "cos_yaw": 0.199,
        "sin_yaw": 0.085,
    }  # the shipped default's cross-fit: cos worse, sin better
    got = judge(cur, new, force=False)
    assert got["cos_yaw"]["taken"] == got["sin_yaw"]["taken"] == "new"
    new = {**cur, "cos_yaw": 0.150, "sin_yaw": 0.160}  # summed: 0.310 against 0.298
    got = judge(cur, new, force=False)
    assert got["cos_yaw"]["taken"] == got["sin_yaw"]["taken"] == "current"
    assert got["cos_yaw"]["ece_new"] == 0.15  # each still reports its own figure
    new = {**cur, "cos_yaw": float("nan"), "sin_yaw": 0.01}
    assert judge(cur, new, force=False)["sin_yaw"]["taken"] == "current"  # incomparable: kept
