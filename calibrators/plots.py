"""Reliability diagrams like the paper's Fig. 3: the score, and the six regressors on one axes."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from detector.codec import REGRESSORS

from . import metrics


def reliability_png(
    scores: np.ndarray, correct: np.ndarray, pit: np.ndarray, title: str = "", path: str | Path | None = None
) -> bytes:
    """Two panels: score reliability (bars = counts) and regression calibration curves. Returns PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.6), dpi=100)
    curve = metrics.reliability_curve(scores, correct)
    centres = (np.arange(10) + 0.5) / 10
    ok = curve.count > 0
    ax1.plot([0, 1], [0, 1], "k--", lw=1, label="perfect")
    ax1.plot(curve.mean_score[ok], curve.fraction_correct[ok], "o-", color="C3", label="detector")
    tw = ax1.twinx()
    tw.bar(centres, curve.count, width=0.09, alpha=0.15, color="C0")
    tw.set_ylabel("detections per bin")
    ax1.set_xlim(0, 1)
    ax1.set_ylim(0, 1)
    ax1.set_xlabel("predicted probability (score)")
    ax1.set_ylabel("fraction correct (IoU >= 0.7)")
    ece = metrics.classification_ece(scores, correct) if len(scores) else float("nan")
    ax1.set_title(f"classification, ECE {ece:.3f}")
    ax1.legend(loc="upper left")
    ax2.plot([0, 1], [0, 1], "k--", lw=1)
    levels = np.linspace(0.01, 0.99, 50)
    u = np.asarray(pit).reshape(-1, len(REGRESSORS))
    for k, name in enumerate(REGRESSORS):
        if len(u) == 0:
            break
        p, obs = metrics.regression_calibration_curve(u[:, k], levels)
        ax2.plot(p, obs, label=f"{name} ({metrics.pit_ece(u[:, k]):.3f})")
    ax2.set_xlim(0, 1)
    ax2.set_ylim(0, 1)
    ax2.set_xlabel("confidence level p")
    ax2.set_ylabel("observed fraction u <= p")
    ax2.set_title("regression (ECE)")
    ax2.legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
    return data
