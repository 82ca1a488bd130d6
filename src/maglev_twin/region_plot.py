"""Stable-region figures in the style of the paper's figs. 4 and 5 (plots only)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .files import staged_file
from .stability import Bound


def plot_region(mask: np.ndarray, kp: np.ndarray, kd: np.ndarray, path: str | Path, *,
                title: str, bounds: Mapping[str, Bound] | None = None,
                points: Mapping[str, tuple[float, float]] | None = None,
                paper_box: tuple[float, float, float, float] | None = None) -> Path:
    """Shade the stable set mask[len(kd), len(kp)] and mark bounds, gain points, paper ranges.

    paper_box: (kp_min, kp_max, kd_min, kd_max) the paper states, drawn dashed.
    """
    fig, ax = plt.subplots(figsize=(7.0, 5.0), dpi=120)
    ax.contourf(kp, kd, mask.astype(float), levels=[0.5, 1.5], colors=["#9ecae1"])
    ax.contour(kp, kd, mask.astype(float), levels=[0.5], colors=["#08519c"], linewidths=1.2)
    if paper_box is not None:
        x0, x1, y0, y1 = paper_box
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "k--", lw=1,
                label="paper's stated ranges")
    offsets = {"kp_min": (-60, -22), "kp_max": (6, 4), "kd_min": (6, 6), "kd_max": (6, 6)}
    for bound in (bounds or {}).values():
        ax.plot(bound.at_kp, bound.at_kd, "o", ms=4, color="#d95f02")
        ax.annotate(f"{bound.name} = {bound.value:.4g}\n({bound.limiting_mode})",
                    (bound.at_kp, bound.at_kd), fontsize=7, xytext=offsets.get(bound.name, (4, 4)),
                    textcoords="offset points")
    for name, (x, y) in (points or {}).items():
        ax.plot(x, y, "s", ms=6, color="#e7298a")
        ax.annotate(name, (x, y), fontsize=9, xytext=(5, -10), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("K_p (V/V)")
    ax.set_ylabel("K_d (s)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    if paper_box is not None:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with staged_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
