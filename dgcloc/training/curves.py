"""The training curves: smoothed training losses beside the validation loss and AUCs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_path


def plot_curves(history: list[dict], val_history: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    ax1, ax2 = fig.subplots(1, 2)
    if history:
        steps = [h["step"] for h in history]
        for key in ("loss", "ot_loss", "cls_loss"):
            values = np.array([h[key] for h in history])
            k = max(1, len(values) // 50)
            smooth = np.convolve(values, np.ones(k) / k, mode="valid")
            ax1.plot(steps[k - 1:], smooth, label=key)
    val = [v for v in val_history if "loss" in v and math.isfinite(v["loss"])]
    if val:
        ax1.plot([v["step"] for v in val], [v["loss"] for v in val], "o-", label="val loss")
        for key in ("auc@1", "auc@5", "auc@10"):
            ax2.plot([v["step"] for v in val], [v[key] for v in val], "o-", label=key)
    for ax, ylabel in ((ax1, "loss"), (ax2, "val reprojection AUC (%)")):
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
