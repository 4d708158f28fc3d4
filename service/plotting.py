"""The reliability PNG of a calibration version (``/v1/calibration/plot.png``), drawn once per version."""

from __future__ import annotations

import threading

from .store import ActiveCalibration, CalibrationStore

_KEEP = 8


class PlotCache:
    """PNGs by version, valid while the store hands out the same (immutable) calibrator object."""

    def __init__(self) -> None:
        self._pngs: dict[int, tuple[ActiveCalibration, bytes]] = {}
        self._lock = threading.Lock()

    def png(self, what: ActiveCalibration | int, store: CalibrationStore) -> bytes:
        got = what if isinstance(what, ActiveCalibration) else store.get(what)
        hit = self._pngs.get(got.version)
        if hit is not None and hit[0] is got:
            return hit[1]
        png = _plot(got)
        with self._lock:
            self._pngs.pop(got.version, None)
            self._pngs[got.version] = (got, png)
            while len(self._pngs) > _KEEP:
                self._pngs.pop(next(iter(self._pngs)))
        return png


def _plot(got: ActiveCalibration) -> bytes:
    """Hold-out reliability curves (before and after) where the version has them; else its calibration maps."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from scipy.special import ndtri

    from detector.codec import REGRESSORS

    cs = got.calibrators
    curves = (got.record.get("evaluation") or {}).get("curves")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.4), dpi=90)
    a1.plot([0, 1], [0, 1], "k--", lw=1)
    a2.plot([0, 1], [0, 1], "k--", lw=1)
    if curves:
        for tag, style in (("before", ":"), ("after", "-")):
            c = curves[tag]["score"]
            pts = [
                (m, f) for m, f in zip(c["mean_score"], c["fraction_correct"], strict=True) if m is not None
            ]
            if pts:
                a1.plot(*zip(*pts, strict=True), style, marker="o", label=f"{tag} (hold-out)")
            for k, name in enumerate(REGRESSORS):
                if name in curves[tag]:
                    a2.plot(
                        curves[tag][name]["levels"],
                        curves[tag][name]["observed"],
                        style,
                        color=f"C{k}",
                        label=name if tag == "after" else None,
                    )
        a1.set_xlabel("predicted probability")
        a1.set_ylabel("fraction correct")
        a2.set_xlabel("confidence level p")
        a2.set_ylabel("observed fraction u <= p (dotted: before)")
        a1.set_title("classification reliability")
        a2.set_title("regression calibration curves")
    else:  # no hold-out curves (the bundle's version 0): draw the calibration maps themselves
        grid = np.linspace(0.0, 1.0, 201)
        a1.plot(grid, cs.calibrate_scores(grid), color="C3", label=cs.chosen_["score"])
        u = np.linspace(0.005, 0.995, 199)
        z = ndtri(u)
        for name in REGRESSORS:
            reg = cs.regressors_[name]
            a2.plot(u, reg.cdf(np.zeros_like(z), np.ones_like(z), z), label=f"{name} ({reg.method})")
        a1.set_xlabel("raw score")
        a1.set_ylabel("calibrated score")
        a1.set_title("score calibration map")
        a2.set_xlabel("raw PIT F(y)")
        a2.set_ylabel("calibrated PIT F'(y)")
        a2.set_title("regression calibration maps")
    a1.legend(fontsize=8)
    a2.legend(fontsize=7)
    fig.suptitle(f"calibration version {got.version}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
