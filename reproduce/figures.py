"""The report's figures (PNG, matplotlib Agg): Fig. 4 training curves, Fig. 6 recalibration-set size,
Fig. 7 error correlation. Fig. 3 is :func:`calibrators.plots.reliability_png`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig4_training(histories: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Val ECE of dy and dx, and the L2 error of dy, per epoch from the last plain epoch on."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.8), dpi=100)
    ax2 = ax.twinx()
    epochs: list[int] = []
    for k, (name, hist) in enumerate(histories.items()):
        first = next((i for i, h in enumerate(hist) if h.get("phase") == 2), None)
        if first is None:
            continue
        rows = hist[max(0, first - 1) :]
        epochs += [h["epoch"] for h in rows]
        ep = [h["epoch"] + 0.12 * k for h in rows]  # runs side by side, not on top of each other
        style = "-" if k == 0 else "--"
        ax.plot(
            ep,
            [h["val"]["ece"].get("dy", np.nan) for h in rows],
            style + "o",
            color="C0",
            label=f"{name}: ECE dy",
        )
        ax.plot(
            ep,
            [h["val"]["ece"].get("dx", np.nan) for h in rows],
            style + "s",
            color="C2",
            label=f"{name}: ECE dx",
        )
        l2 = [h["val"].get("dy_l2") for h in rows]
        ax2.plot(
            ep, [np.nan if v is None else v for v in l2], style + "^", color="C3", label=f"{name}: L2 dy"
        )
        ax.axvline(hist[first]["epoch"] - 0.5, color="grey", lw=0.8, ls=":")
    if epochs:  # whole epochs, with room either side so a run of one or two epochs stays readable
        lo, hi = min(epochs), max(epochs)
        ax.set_xlim(lo - 0.6, hi + 0.6)
        ax.set_xticks(range(lo, hi + 1))
    ax.set_xlabel("epoch (dotted: loss attenuation starts)")
    ax.set_ylabel("ECE on val")
    ax2.set_ylabel("L2 error of dy on val (m^2)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2_ = ax2.get_legend_handles_labels()
    # below the axes, so it never hides a point
    ax.legend(h1 + h2, l1 + l2_, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    ax.set_title("Fig. 4: calibration error and L2 loss over training")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def fig6_sizes(study: dict[str, Any], path: Path) -> None:
    """Eval avg ECE against the recal fraction, one panel per method, mean with min-max and +-1 sd."""
    plt = _plt()
    methods = list(study["methods"])
    fig, axes = plt.subplots(1, len(methods), figsize=(5 * len(methods), 4), dpi=100, squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        per = study["methods"][method]
        fr = np.array([float(f) for f in per]) * 100
        mean = np.array([per[f]["mean"] for f in per])
        sd = np.array([per[f]["std"] for f in per])
        lo = np.array([per[f]["min"] for f in per])
        hi = np.array([per[f]["max"] for f in per])
        ax.fill_between(fr, lo, hi, color="C0", alpha=0.15, label="min-max over draws")
        ax.errorbar(fr, mean, yerr=sd, fmt="o-", color="C0", capsize=3, label="mean +- 1 sd")
        ax.set_xscale("log")
        ax.invert_xaxis()
        ax.set_xlabel("recalibration set (% of recal frames)")
        ax.set_ylabel("avg ECE on eval")
        ax.set_title({"temperature": "Temp. Scaling", "isotonic": "Isotonic Regr."}.get(method, method))
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 6: robustness to the recalibration set size")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def fig7_correlation(corr: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=100)
    x, y = np.asarray(corr["e_long"], float), np.asarray(corr["e_len"], float)
    ax.scatter(x, y, s=12 if len(x) < 50 else 6, alpha=0.6)
    ax.axhline(0, color="grey", lw=0.6)
    ax.axvline(0, color="grey", lw=0.6)
    # symmetric about zero and at least +-0.5 m: the sign of the errors is what the figure is about
    lim = max(0.5, 1.1 * float(np.nanmax(np.abs(np.r_[x, y])))) if len(x) else 0.5
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("error of the longitudinal offset dx (m)")
    ax.set_ylabel("error of the length l (m)")
    pcc = corr["pearson_long_length"]
    what = f"PCC={pcc:.2f}" if corr["n"] >= 3 and np.isfinite(pcc) else "too few cars for a PCC"
    ax.set_title(f"Fig. 7: cars straight ahead, n={corr['n']}, {what}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
