"""Stable-region figures in the style of the paper's figs. 4 and 5 (plots only)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..analysis.stability import Bound
from .files import staged_file


def plot_region(mask: np.ndarray, kp: np.ndarray, kd: np.ndarray, path: str | Path, *,
                title: str, bounds: Mapping[str, Bound] | None = None,
                points: Mapping[str, tuple[float, float]] | None = None,
                paper_box: tuple[float, float, float, float] | None = None,
                zones: np.ndarray | None = None,
                twin_points: Sequence[Mapping[str, object]] | None = None) -> Path:
    """Shade the stable set mask[len(kd), len(kp)] and mark bounds, gain points, paper ranges.

    paper_box: (kp_min, kp_max, kd_min, kd_max) the paper states, drawn dashed.
    zones: peak sensitivity Ms on the same grid (NaN where unstable): the ISO 14839-3 zone
    limits (margins.ISO_ZONE_LIMITS) are drawn as contours inside the stable region.
    twin_points: verdict-sweep points (keys kp, kd, twin_stable, eig_stable, near_boundary),
    drawn as markers: filled circle twin stable, cross twin unstable, red where the twin and
    the eigenvalue verdict disagree.
    """
    fig, ax = plt.subplots(figsize=(7.0, 5.0), dpi=120)
    ax.contourf(kp, kd, mask.astype(float), levels=[0.5, 1.5], colors=["#9ecae1"])
    ax.contour(kp, kd, mask.astype(float), levels=[0.5], colors=["#08519c"], linewidths=1.2)
    if zones is not None:
        _draw_zones(ax, kp, kd, zones)
    if twin_points:
        _draw_twin_points(ax, twin_points)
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
    if paper_box is not None or twin_points:
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    path = Path(path)
    with staged_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _draw_zones(ax: plt.Axes, kp: np.ndarray, kd: np.ndarray, ms: np.ndarray) -> None:
    """ISO 14839-3 peak-sensitivity contours (zone limits Ms = 3, 4, 5) on a stability map."""
    from ..analysis.margins import ISO_ZONE_LIMITS

    levels = [limit for limit, _ in ISO_ZONE_LIMITS]
    data = np.where(np.isfinite(ms), ms, np.nan)
    if not np.isfinite(data).any():
        return
    cs = ax.contour(kp, kd, data, levels=levels, colors=["#1b9e77", "#d95f02", "#7570b3"],
                    linewidths=1.0, linestyles=["-", "--", ":"])
    names = {limit: f"A|B (Ms={limit:g})" if zone == "A" else f"{zone}|{chr(ord(zone) + 1)} "
             f"(Ms={limit:g})" for limit, zone in ISO_ZONE_LIMITS}
    ax.clabel(cs, fmt=names, fontsize=6)
    ax.contourf(kp, kd, np.where(data < levels[0], 1.0, np.nan), levels=[0.5, 1.5],
                colors=["#a1d99b"], alpha=0.6)


def _draw_twin_points(ax: plt.Axes, points: Sequence[Mapping[str, object]]) -> None:
    """Twin verdicts over the eigenvalue map: o stable, x unstable; red = disagreement."""
    shown: set[str] = set()
    for pt in points:
        stable = bool(pt["twin_stable"])
        agree = stable == bool(pt["eig_stable"])
        color = "#222222" if agree else "#e31a1c"
        label = ("twin stable" if stable else "twin unstable") + (
            "" if agree else " (disagrees)")
        if pt.get("near_boundary"):
            label += ", in band"
        ax.plot(pt["kp"], pt["kd"], "o" if stable else "x", ms=5, mfc="none" if
                pt.get("near_boundary") else color, color=color,
                label=None if label in shown else label)
        shown.add(label)
