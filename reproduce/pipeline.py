"""``calidet reproduce``: the paper's experiments on the two synthetic domains, end to end.

Runs (reused by config key, or trained) -> ONNX bundles -> detections on kitti64 recal / eval and on
nuscenes32 -> Tables I-III, Figs. 3, 4, 6, 7, interval coverage, distance bands and the real frames ->
``results.json``, PNGs and ``README.md`` under ``--out``. Table III's refits go through the running
service's ``/v1/recalibrate`` over HTTP.
"""

from __future__ import annotations

import json
import math
import secrets
import shlex
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from calibrators import CalibrationSamples, CalibratorSet
from calibrators.methods import RECOMMENDED
from calibrators.plots import reliability_png
from detector.bundle import CALIBRATORS_NAME, load_bundle
from detector.evaluation import kitti_bev_ap
from detector.kitti import KittiDataset
from evaluation.evaluate import collect
from training.config import TrainConfig

from . import experiments as ex
from . import figures
from .report import write_readme
from .runs import config_key, ensure_bundle, ensure_run, same_schedule

ROOT = Path(__file__).resolve().parents[1]
QUICK_FRAMES = {"kitti64": 48, "nuscenes32": 40}


@dataclass
class ReproduceOptions:
    out: Path
    quick: bool = False
    baseline: Path = ROOT / "configs" / "default.yaml"
    calib: Path = ROOT / "configs" / "calib.yaml"
    kitti: Path = ROOT / "data" / "kitti64"
    nuscenes: Path = ROOT / "data" / "nuscenes32"
    runs: Path = ROOT / "runs"
    real: Path | None = ROOT.parent / "shared" / "data" / "real" / "kitti" / "training"
    fraction: float = 0.01  # of nuscenes32 frames sent to /v1/recalibrate (Table III)
    seeds: int = 10  # draws per size in Fig. 6
    seed: int = 0
    threads: int = 2
    train: bool = True  # train missing runs (else fail)
    log: Any = field(default=print)


class Stopwatch:
    def __init__(self, log) -> None:
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.stages: dict[str, float] = {}
        self.log = log

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = round(now - self.last, 1)
        self.last = now
        self.log(f"[{now - self.t0:7.1f} s] {name} done ({self.stages[name]:.1f} s)")

    @property
    def total(self) -> float:
        return round(time.perf_counter() - self.t0, 1)


def _quick_inputs(opts: ReproduceOptions) -> None:
    """The smoke-test world: a few simulated frames of each domain and the tiny configs."""
    from detector.sim.generate import generate_dataset

    work = opts.runs / "quick-data"
    for profile, n in QUICK_FRAMES.items():
        root = work / profile
        if not (root / "ImageSets" / "trainval.txt").is_file():
            generate_dataset(profile, n, opts.seed, root, workers=1, progress=False)
    opts.kitti, opts.nuscenes = work / "kitti64", work / "nuscenes32"
    opts.baseline = ROOT / "configs" / "tiny.yaml"
    opts.calib = ROOT / "configs" / "tiny-calib.yaml"
    opts.seeds = min(opts.seeds, 3)
    opts.fraction = max(opts.fraction, 0.5)  # 1 % of 40 frames is one frame: too few cars for the tiny model


def _ap_table(ap: dict[str, dict[str, float]]) -> dict[str, float]:
    return {k: float(v["ap40"]) for k, v in ap.items()} | {
        f"{k}_ap11": float(v["ap11"]) for k, v in ap.items()
    }


def _finite(o: Any) -> Any:
    """``o`` with every non-finite float (and numpy scalar or array element) replaced by None."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _served_bundle(bundle_dir: Path, calset: CalibratorSet, dest: Path) -> Path:
    """A copy of the bundle whose calibrators.json is ``calset`` (version 0 of the service's store)."""
    shutil.copytree(bundle_dir, dest)
    calset.model_sha256_ = load_bundle(dest).onnx_sha256
    calset.save(dest / CALIBRATORS_NAME)
    return dest


def _recalibrate_over_http(
    bundle_dir: Path,
    data_root: Path,
    fit_ids: list[str],
    methods: tuple[str, ...],
    threads: int,
    region: str = "auto",
) -> dict[str, Any]:
    """Start ``calidet serve``, POST the frames + KITTI labels to /v1/recalibrate once per method and
    download each new version's calibrators over HTTP; ``region``: the form's label_region."""
    from service.launch import ServiceProcess, kitti_recalibration_files

    files = kitti_recalibration_files(Path(data_root), fit_ids)
    token = secrets.token_hex(16)
    sha = load_bundle(bundle_dir).onnx_sha256
    out: dict[str, Any] = {"methods": {}}
    with tempfile.TemporaryDirectory() as state:
        with ServiceProcess(bundle_dir, Path(state), token=token, threads=str(threads)) as svc:
            with httpx.Client(base_url=svc.url, timeout=600) as client:
                v0 = client.get("/v1/calibration").raise_for_status().json()["version"]
                out["version0"] = CalibratorSet.from_dict(
                    client.get(f"/v1/calibration/versions/{v0}/calibrators").raise_for_status().json(), sha
                )
                for method in methods:
                    t = time.perf_counter()
                    r = client.post(
                        "/v1/recalibrate",
                        files=files,
                        data={"method": method, "holdout": "0", "force": "true", "label_region": region},
                        headers={"Authorization": f"Bearer {token}"},
                    )
                    seconds = time.perf_counter() - t
                    if r.status_code != 200:
                        raise RuntimeError(
                            f"/v1/recalibrate ({method}) answered {r.status_code}: {r.text[:500]}"
                        )
                    body = r.json()
                    doc = client.get(f"/v1/calibration/versions/{body['version']}/calibrators")
                    out["methods"][method] = {
                        "calset": CalibratorSet.from_dict(doc.raise_for_status().json(), sha),
                        "version": body["version"],
                        "seconds": round(seconds, 2),
                        "n_fit": body["n_fit"],
                    }
    return out


# Table III's rows: a stable key (what the report and the claims read), the label shown, the data that
# fitted the calibrators. ``{pct}`` is the refit fraction.
TABLE3_ROWS = (
    ("uncalibrated", "Uncalibrated (Baseline)", "none"),
    ("ts_kitti64", "Temp. Scaling (kitti64 recal 100%)", "kitti64"),
    ("ir_kitti64", "Isotonic Regr. (kitti64 recal 100%)", "kitti64"),
    ("auto_kitti64_v0", "auto (kitti64 recal 100%, service version 0)", "kitti64"),
    ("ts_nuscenes32", "Temp. Scaling (nuscenes32 {pct}, HTTP)", "nuscenes32"),
    ("ir_nuscenes32", "Isotonic Regr. (nuscenes32 {pct}, HTTP)", "nuscenes32"),
    ("auto_nuscenes32", "auto (nuscenes32 {pct}, HTTP)", "nuscenes32"),
    ("asi_nuscenes32", RECOMMENDED + " (nuscenes32 {pct}, HTTP; recommended)", "nuscenes32"),
    ("cp_nuscenes32", "conformal (nuscenes32 {pct}, HTTP)", "nuscenes32"),
)
HTTP_METHODS = ("temperature", "isotonic", "auto", RECOMMENDED, "conformal")
DRAW_METHODS = ("temperature", "isotonic", RECOMMENDED, "auto")
BAND_METHODS = ("temperature", "isotonic", "conformal")  # per-band coverage over the refit draws


@dataclass
class Kitti64:
    """What the later stages take from the kitti64 stage."""

    bundles: dict[str, Path]  # baseline, calib_loss
    geom: Any
    recal_parts: list[CalibrationSamples]  # the baseline's, per frame
    eval_samples: CalibrationSamples  # the baseline's
    fitted: dict[str, CalibratorSet]  # Table II's calibrators, by row
    served: CalibratorSet  # auto on kitti64 recal: what the service starts with


def reproduce(opts: ReproduceOptions) -> dict[str, Any]:
    """Every stage in order; ``results.json`` and ``README.md`` under ``opts.out``."""
    if opts.quick:
        _quick_inputs(opts)
    sw = Stopwatch(opts.log)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {
        "command": _command_line(),
        "mode": "quick" if opts.quick else "full",
        "nuscenes_fraction": opts.fraction,
    }
    res["runs"], bundles = stage_runs(opts, sw)
    sections, k64 = stage_kitti64(opts, bundles, out, sw)
    res.update(sections)
    nus = stage_nuscenes(opts, k64, sw)
    for key in ("coverage95", "distance_bands", "band_coverage"):
        res[key].update(nus.pop(key))
    res.update(nus)
    res.update(stage_real(opts, k64, sw))
    res["lambda_sweep"] = _sweep_results(out / "lambda_sweep.json", opts.log)
    res["served_refit"] = _sweep_results(out / "recal_nuscenes.json", opts.log)
    res["seconds"] = {"total": sw.total, **sw.stages}
    # strict JSON: a NaN or infinity (an empty bin, an undefined ECE) is written as null
    (out / "results.json").write_text(
        json.dumps(_finite(res), indent=1, default=_json_default, allow_nan=False)
    )
    write_readme(res, out / "README.md")
    opts.log(f"reproduce ({res['mode']}) took {sw.total:.0f} s; report in {out / 'README.md'}")
    return res


def _command_line() -> str | None:
    """How this run was started, when it was started as ``calidet reproduce ...``."""
    args = sys.argv[1:]
    if not args or args[0] != "reproduce":
        return None
    return "calidet " + " ".join(shlex.quote(a) for a in args)


def _sweep_results(path: Path, log) -> dict[str, Any] | None:
    """A benchmark's results when it wrote them into the report directory (benchmarks/lambda_sweep.py,
    benchmarks/recal_nuscenes.py --json); None if absent or unreadable: the report then has no such
    section."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log(f"{path}: not read ({exc}); the report has no section for it")
        return None


def _configs(opts: ReproduceOptions) -> tuple[TrainConfig, TrainConfig]:
    """The baseline and its calibration-loss twin, checked to differ in calib_weight only."""
    base_cfg, calib_cfg = TrainConfig.from_yaml(opts.baseline), TrainConfig.from_yaml(opts.calib)
    diff = same_schedule(base_cfg, calib_cfg)
    if diff:
        raise ValueError(
            f"{opts.baseline} and {opts.calib} must differ only in calib_weight; they differ in {diff}"
        )
    if base_cfg.calib_weight != 0 or calib_cfg.calib_weight <= 0:
        raise ValueError(
            "the baseline config needs calib_weight 0 and the calibration-loss config calib_weight > 0"
        )
    return base_cfg, calib_cfg


def stage_runs(opts: ReproduceOptions, sw: Stopwatch) -> tuple[dict[str, Any], dict[str, Path]]:
    """The two runs (reused by config key, resumed or trained) and their ONNX bundles."""
    base_cfg, calib_cfg = _configs(opts)
    runs: dict[str, Any] = {}
    ckpts = {}
    for tag, cfg, path in (("baseline", base_cfg, opts.baseline), ("calib_loss", calib_cfg, opts.calib)):
        if not opts.train:
            from .runs import find_run

            run, done = find_run(cfg, opts.runs)
            if not done:
                raise FileNotFoundError(
                    f"no finished run for {path} (config {config_key(cfg)}) under {opts.runs}"
                )
        ckpt, how = ensure_run(cfg, opts.kitti, opts.runs, log=opts.log)
        ckpts[tag] = ckpt
        runs[tag] = {"config": str(path), "key": config_key(cfg), "checkpoint": str(ckpt), "obtained": how}
    sw.lap("runs")
    bundles = {t: ensure_bundle(c, c.parent / "bundle") for t, c in ckpts.items()}
    for t, b in bundles.items():
        hist = load_bundle(b).manifest["training"]
        runs[t].update(
            onnx_sha256=load_bundle(b).onnx_sha256,
            epochs=len(hist["history"]),
            train_seconds=round(sum(h.get("epoch_seconds", 0.0) for h in hist["history"]), 1),
            calib_weight=hist["config"]["calib_weight"],
        )
    sw.lap("bundles")
    return runs, bundles


def stage_kitti64(
    opts: ReproduceOptions, bundles: dict[str, Path], out: Path, sw: Stopwatch
) -> tuple[dict[str, Any], Kitti64]:
    """Tables I and II, Figs. 3, 4, 6 and 7, coverage and distance bands on kitti64."""
    got = {}
    for tag, b in bundles.items():
        bd = load_bundle(b)
        for split in ("recal", "eval"):
            got[tag, split] = collect(bd, opts.kitti, split, threads=opts.threads, progress=False)
    sw.lap("kitti64 detections")
    geom = load_bundle(bundles["baseline"]).geometry
    s = {k: v["samples"] for k, v in got.items()}
    sec: dict[str, Any] = {
        "grid": f"{geom.x_max - geom.x_min:g} m x {geom.y_max - geom.y_min:g} m",
        "data": {
            "kitti64": str(opts.kitti),
            "nuscenes32": str(opts.nuscenes),
            "kitti64_frames": {sp: got["baseline", sp]["frames"] for sp in ("recal", "eval")},
            "kitti64_samples": {
                sp: {"scored": s["baseline", sp].n_cls, "matched": s["baseline", sp].n_reg}
                for sp in ("recal", "eval")
            },
        },
        # Table I: AP on the whole val split (recal + eval): calibrators do not move boxes.
        "table1": {
            tag: _ap_table(kitti_bev_ap(got[tag, "recal"]["results"] + got[tag, "eval"]["results"], geom))
            for tag in bundles
        },
        # the same with ground truth outside the detector's grid ignored (not official): what a grid
        # smaller than KITTI's labelled range (the sweep's) can be judged on
        "table1_in_range": {
            tag: _ap_table(
                kitti_bev_ap(got[tag, "recal"]["results"] + got[tag, "eval"]["results"], geom, in_range=True)
            )
            for tag in bundles
        },
    }
    rows, fitted = ex.table2(
        s["baseline", "recal"], s["baseline", "eval"], s["calib_loss", "recal"], s["calib_loss", "eval"]
    )
    served = fitted["auto (ours, served)"]
    sec["table2"], sec["table2_chosen"] = rows, served.chosen_
    be = s["baseline", "eval"]
    _fig3(be, served, out)
    sec["fig4"] = _fig4(bundles, out)
    sw.lap("tables I, II, figs 3, 4")
    sec["fig6"] = ex.recal_size_study(got["baseline", "recal"]["parts"], be, seeds=opts.seeds)
    figures.fig6_sizes(sec["fig6"], out / "fig6_recal_size.png")
    sw.lap("fig 6")
    sec["fig7"] = _fig7(be, out)
    ident = CalibratorSet.identity()
    sec["coverage95"] = {
        "kitti64 eval": {
            "uncalibrated": ex.metric_coverage(be, ident),
            "auto (kitti64 recal)": ex.metric_coverage(be, served),
        }
    }
    sec["distance_bands"] = {
        "kitti64 eval": {
            "uncalibrated": ex.distance_bands(ident, be),
            "auto (kitti64 recal)": ex.distance_bands(served, be),
        }
    }
    sec["band_coverage"] = {
        "kitti64 eval": {
            "temperature": ex.band_coverage(fitted["Temp. Scaling"], be),
            "isotonic": ex.band_coverage(fitted["Isotonic Regr."], be),
            "conformal": ex.band_coverage(CalibratorSet("conformal").fit(s["baseline", "recal"]), be),
        }
    }
    sw.lap("fig 7, coverage, bands")
    return sec, Kitti64(bundles, geom, got["baseline", "recal"]["parts"], be, fitted, served)


def _fig3(be: CalibrationSamples, served: CalibratorSet, out: Path) -> None:
    """The uncalibrated detector on kitti64 eval, and beside it after the served calibrators."""
    ident = CalibratorSet.identity()
    reliability_png(
        be.scores,
        be.correct,
        ident.pit(be.mean, be.variance, be.target, be.reg_distance),
        "Fig. 3: uncalibrated, kitti64 eval",
        out / "fig3_uncalibrated.png",
    )
    reliability_png(
        served.calibrate_scores(be.scores),
        be.correct,
        served.pit(be.mean, be.variance, be.target, be.reg_distance),
        "after calibrators fitted on kitti64 recal (auto)",
        out / "fig3_calibrated.png",
    )


def _fig4(bundles: dict[str, Path], out: Path) -> dict[str, list[dict[str, Any]]]:
    """The validation curves logged during training."""
    histories = {  # the epochs that were validated (a config with val_frames 0 logs none)
        name: [h for h in load_bundle(bundles[tag]).manifest["training"]["history"] if "val" in h]
        for name, tag in (("baseline", "baseline"), ("calib. loss", "calib_loss"))
    }
    figures.fig4_training(histories, out / "fig4_training.png")
    return {
        name: [
            {
                "epoch": h["epoch"],
                "phase": h["phase"],
                "ece_dy": h["val"]["ece"].get("dy"),
                "ece_dx": h["val"]["ece"].get("dx"),
                "ece_avg": h["val"]["ece"].get("avg"),
                "l2_dy": h["val"].get("dy_l2"),
                "ap_moderate": h["val"]["ap"]["moderate"]["ap40"],
            }
            for h in hist
        ]
        for name, hist in histories.items()
    }


def _fig7(be: CalibrationSamples, out: Path) -> dict[str, Any]:
    mask = ex.straight_ahead(be)
    corr = ex.error_correlation(be, mask)
    corr_all = ex.error_correlation(be)
    figures.fig7_correlation(corr, out / "fig7_error_correlation.png")
    keys = ("n", "pearson_long_length", "pearson_lat_length")
    return {"straight_ahead": {k: corr[k] for k in keys}, "all_matched": {k: corr_all[k] for k in keys}}


def stage_nuscenes(opts: ReproduceOptions, k64: Kitti64, sw: Stopwatch) -> dict[str, Any]:
    """Table III: refits on a fraction of nuscenes32 through the running service, the rest to judge."""
    nds = KittiDataset(opts.nuscenes)
    ids = nds.frame_ids("trainval")
    order = np.random.default_rng(opts.seed).permutation(len(ids))
    k = max(1, int(round(opts.fraction * len(ids))))
    fit_ids, rest_ids = sorted(ids[i] for i in order[:k]), sorted(ids[i] for i in order[k:])
    with tempfile.TemporaryDirectory() as tmp:
        served_dir = _served_bundle(
            k64.bundles["baseline"], CalibratorSet.from_dict(k64.served.to_dict()), Path(tmp) / "bundle"
        )
        http = _recalibrate_over_http(served_dir, opts.nuscenes, fit_ids, HTTP_METHODS, opts.threads)
    sw.lap("recalibration over HTTP")
    nus = collect(
        load_bundle(k64.bundles["baseline"]),
        opts.nuscenes,
        None,
        threads=opts.threads,
        progress=False,
        ids=rest_ids,
    )
    ns = nus["samples"]
    sw.lap("nuscenes32 detections")
    m = http["methods"]
    calsets = {
        "uncalibrated": CalibratorSet.identity(),
        "ts_kitti64": k64.fitted["Temp. Scaling"],
        "ir_kitti64": k64.fitted["Isotonic Regr."],
        "auto_kitti64_v0": http["version0"],
        "ts_nuscenes32": m["temperature"]["calset"],
        "ir_nuscenes32": m["isotonic"]["calset"],
        "auto_nuscenes32": m["auto"]["calset"],
        "asi_nuscenes32": m[RECOMMENDED]["calset"],
        "cp_nuscenes32": m["conformal"]["calset"],
    }
    pct = f"{100 * opts.fraction:g}%"
    sec: dict[str, Any] = {
        "table3": {
            key: {"label": label.format(pct=pct), "fitted_on": fitted_on, **ex.ece_row(calsets[key], ns)}
            for key, label, fitted_on in TABLE3_ROWS
        },
        "table3_info": {
            "fit_frames": len(fit_ids),
            "eval_frames": len(rest_ids),
            "eval_samples": {"scored": ns.n_cls, "matched": ns.n_reg},
            "recalibrate": {meth: {k2: v for k2, v in d.items() if k2 != "calset"} for meth, d in m.items()},
            "auto_chosen": m["auto"]["calset"].chosen_,
            "version0_matches_kitti_fit": http["version0"].to_dict()["regressors"]
            == k64.served.to_dict()["regressors"],
            "ap_bev": _ap_table(kitti_bev_ap(nus["results"], k64.geom)),
        },
    }
    ident, nus_auto = calsets["uncalibrated"], calsets["auto_nuscenes32"]
    sec["coverage95"] = {
        "nuscenes32 rest": {
            "uncalibrated": ex.metric_coverage(ns, ident),
            "auto (kitti64 recal)": ex.metric_coverage(ns, k64.served),
            f"auto (nuscenes32 {pct})": ex.metric_coverage(ns, nus_auto),
        }
    }
    sec["distance_bands"] = {
        "nuscenes32 rest": {
            "uncalibrated": ex.distance_bands(ident, ns),
            "auto (kitti64 recal)": ex.distance_bands(k64.served, ns),
            f"auto (nuscenes32 {pct})": ex.distance_bands(nus_auto, ns),
        }
    }
    sec["band_coverage"] = {
        f"nuscenes32 rest ({pct} refit, HTTP)": {
            name: ex.band_coverage(m[name]["calset"], ns) for name in ("temperature", "isotonic", "conformal")
        }
    }
    if len(nus["parts"]) > 2 * len(fit_ids):  # the same small refit, many draws from the other frames
        sec["refit_draws"] = ex.refit_draws(
            nus["parts"],
            DRAW_METHODS,
            len(fit_ids),
            draws=2 * opts.seeds,
            seed=opts.seed,
            band_methods=BAND_METHODS,
        )
    sw.lap("table III")
    return sec


def stage_real(opts: ReproduceOptions, k64: Kitti64, sw: Stopwatch) -> dict[str, Any]:
    """The real KITTI frames: the served calibrators on them, then a refit on half over HTTP."""
    if opts.real is None or not (Path(opts.real) / "velodyne").is_dir():
        return {"real": None, "real_refit": None}
    sec = {
        "real": _real_frames(load_bundle(k64.bundles["baseline"]), Path(opts.real), k64.served, opts.threads)
    }
    sw.lap("real frames")
    with tempfile.TemporaryDirectory() as tmp:
        served_dir = _served_bundle(
            k64.bundles["baseline"], CalibratorSet.from_dict(k64.served.to_dict()), Path(tmp) / "bundle"
        )
        sec["real_refit"] = real_refit_over_http(served_dir, Path(opts.real), opts.threads)
    sw.lap("real frames refit over HTTP")
    return sec


def real_refit_over_http(
    bundle_dir: Path,
    root: Path,
    threads: int = 1,
    methods: tuple[str, ...] = ("temperature", "isotonic", "conformal", "auto"),
    fit_half: int = 0,
    ids: list[str] | None = None,
    keep_calibrated: bool = False,
) -> dict[str, Any]:
    """The real frames before and after a refit on half of them through the running service's
    /v1/recalibrate: AP (official protocol), ECE, 95 % coverage per variable and ECE per distance band on
    the other half (``ids``, all frames by default, sorted; ``fit_half`` 0 fits the first half, 1 the
    second). ``keep_calibrated`` adds ``calibrated``: per row, the held-out calibrated scores, their
    correctness and the regressors' PIT values (arrays, for pooling several runs' held-out frames)."""
    if fit_half not in (0, 1):
        raise ValueError(f"fit_half must be 0 (the first half fits) or 1 (the second), got {fit_half!r}")
    ids = sorted(KittiDataset(root).frame_ids() if ids is None else ids)
    if len(ids) < 2:
        raise ValueError(f"a refit and a judgement need at least 2 frames, got {len(ids)}")
    half = len(ids) // 2
    fit_ids, eval_ids = (ids[:half], ids[half:]) if fit_half == 0 else (ids[half:], ids[:half])
    http = _recalibrate_over_http(Path(bundle_dir), Path(root), fit_ids, methods, threads, "camera")
    bundle = load_bundle(bundle_dir)
    got = collect(bundle, root, None, threads=threads, progress=False, ids=eval_ids, region="camera")
    smp: CalibrationSamples = got["samples"]
    rows = {
        "uncalibrated": CalibratorSet.identity(),
        "bundle calibrators (service version 0)": http["version0"],
        **{
            f"{m} refit on {len(fit_ids)} real frames (HTTP)": d["calset"] for m, d in http["methods"].items()
        },
    }
    calibrated = (
        {
            name: {
                "scores": cs.calibrate_scores(smp.scores),
                "correct": smp.correct,
                "pit": cs.pit(smp.mean, smp.variance, smp.target, smp.reg_distance),
            }
            for name, cs in rows.items()
        }
        if keep_calibrated
        else None
    )
    return {
        **({"calibrated": calibrated} if calibrated is not None else {}),
        "fit_frames": fit_ids,
        "eval_frames": eval_ids,
        "eval_samples": {"scored": smp.n_cls, "matched": smp.n_reg},
        "ap_bev": _ap_table(kitti_bev_ap(got["results"], bundle.geometry)),
        "ece": {name: ex.ece_row(cs, smp) for name, cs in rows.items()},
        "coverage95": {name: ex.metric_coverage(smp, cs) for name, cs in rows.items()},
        "distance_bands": {name: ex.distance_bands(cs, smp) for name, cs in rows.items()},
        "recalibrate": {m: {k: v for k, v in d.items() if k != "calset"} for m, d in http["methods"].items()},
    }


def _real_frames(bundle, root: Path, served: CalibratorSet, threads: int) -> dict[str, Any]:
    """The same measurements on the real labelled frames: too few cars for an ECE, so per car too."""
    got = collect(bundle, root, None, threads=threads, progress=False, region="camera")
    smp: CalibrationSamples = got["samples"]
    ident = CalibratorSet.identity()
    cars = []
    for fid, part in zip(KittiDataset(root).frame_ids(), got["parts"], strict=True):
        truth = ex.metric_truth(part) if part.n_reg else {}
        for j in range(part.n_reg):
            one = part.subset(np.zeros(0, int), np.array([j]))
            cars.append(
                {
                    "frame": fid,
                    "x": float(truth["x"][j]),
                    "y": float(truth["y"][j]),
                    "error_x": float(one.target[0, 2] - one.mean[0, 2]),
                    "error_y": float(one.target[0, 3] - one.mean[0, 3]),
                    "inside95_uncalibrated": ex.metric_coverage(one, ident),
                    "inside95_calibrated": ex.metric_coverage(one, served),
                }
            )
    gt_cars = sum(sum(o.type == "Car" for o in r[2]) for r in got["results"])
    return {
        "root": str(root),
        "frames": got["frames"],
        "gt_cars": int(gt_cars),
        "detections_scored": smp.n_cls,
        "detections_correct": int(smp.correct.sum()),
        "matched_cars": smp.n_reg,
        "ap_bev": _ap_table(kitti_bev_ap(got["results"], bundle.geometry)),
        "ece_uncalibrated": ex.ece_row(ident, smp) if smp.n_cls else None,
        "ece_calibrated": ex.ece_row(served, smp) if smp.n_cls else None,
        "cars": cars,
    }
