"""Bode magnitude of a measured sensitivity against the analytic one, with the ISO 14839-3 zone
limits (matplotlib PNG; the measurement itself is in maglev_twin.sim.sensitivity).

Built with `matplotlib.figure.Figure` (Agg), never through pyplot.
"""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..analysis.margins import ISO_ZONE_LIMITS, decibels

_ZONE_COLORS = {"A": "#d9f0d3", "B": "#fff7bc", "C": "#fdd0a2", "D": "#fcbba1"}


def plot_sensitivity(path: Path, channel: str, frequency_hz: np.ndarray, measured: np.ndarray,
                     dense_hz: np.ndarray, analytic: np.ndarray | None, saturated: np.ndarray,
                     title: str, note: str = "") -> None:
    """One channel's |S| (dB) against frequency (Hz): measured points (saturated ones marked),
    the analytic curve on `dense_hz` (None: no analytic reference), and the zone limits."""
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    ax = fig.add_subplot()
    f_all = np.concatenate([frequency_hz, dense_hz])
    lo, hi = float(f_all.min()), float(f_all.max())
    bounds = [-np.inf, *(float(decibels(limit)) for limit, _ in ISO_ZONE_LIMITS), np.inf]
    zones = [zone for _, zone in ISO_ZONE_LIMITS] + ["D"]
    shown = measured if analytic is None else np.concatenate([measured, analytic])
    top = max(float(decibels(shown).max()), bounds[-2]) + 3.0
    bottom = float(decibels(shown).min()) - 3.0
    labels = [f"zone {z}: M_s < {lim:g} ({decibels(lim):.1f} dB)" for lim, z in ISO_ZONE_LIMITS]
    labels.append(f"zone D: M_s >= {ISO_ZONE_LIMITS[-1][0]:g}")
    for (b0, b1), zone, text in zip(pairwise(bounds), zones, labels, strict=True):
        lo_b, hi_b = max(b0, bottom), min(b1, top)
        if lo_b >= hi_b:
            continue
        ax.axhspan(lo_b, hi_b, color=_ZONE_COLORS[zone], zorder=0)
        ax.text(0.99, (min(hi_b, top) - bottom) / (top - bottom) - 0.01, text,
                transform=ax.transAxes, ha="right", va="top", fontsize=8, color="0.3")
    for b in bounds[1:-1]:
        ax.axhline(b, color="0.4", lw=0.8, ls="--", zorder=1)
    if analytic is not None:
        ax.semilogx(dense_hz, decibels(analytic), color="k", lw=1.4,
                    label="analytic (linear model)", zorder=2)
    ok = ~saturated
    ax.semilogx(frequency_hz[ok], decibels(measured[ok]), "o", ms=3.5, color="#1f77b4",
                label="measured (twin)", zorder=3)
    if saturated.any():
        ax.semilogx(frequency_hz[saturated], decibels(measured[saturated]), "x", ms=6,
                    color="#d62728", label="measured, current at its limit", zorder=4)
    ax.set_xlim(lo, hi)
    ax.set_ylim(bottom, top)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel(f"|S| of {channel} (dB)")
    ax.set_title(title, fontsize=10)
    if note:
        ax.text(0.01, 0.02, note, transform=ax.transAxes, fontsize=8, va="bottom")
    ax.grid(True, which="both", lw=0.3, color="0.7")
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, dpi=110)


__all__ = ["plot_sensitivity"]
