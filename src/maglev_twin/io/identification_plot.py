"""The identification figure: measured against calibrated (and starting) response per signal.

Time series: one panel per fitted signal in display units (µm, mV, mA, µrad) against time in
ms. Frequency responses: |S| per channel on log axes. The title lists the estimates.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..sim.calibration import Calibration
from .figures import save_png
from .measurements import TimeSeriesData, signal_unit

_DISPLAY = {"m": (1e6, "µm"), "V": (1e3, "mV"), "A": (1e3, "mA"), "rad": (1e6, "µrad"),
            "1": (1.0, "")}


def identification_figure(cal: Calibration) -> Figure:
    """Measured (grey), start (dashed) and calibrated (blue) response of every fitted signal."""
    names = list(cal.measured)
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig = Figure(figsize=(4.6 * ncol, 2.4 * nrow + 0.9))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    ident = cal.identification
    time = isinstance(cal.data, TimeSeriesData)
    for ax, name in zip(axes, names, strict=False):
        curves = (cal.measured[name], ident.start_prediction[name], ident.prediction[name])
        if time:
            scale, unit = _DISPLAY[signal_unit(name)]
            x = cal.axis * 1e3
            for y, style in zip(curves, _STYLES, strict=True):
                ax.plot(x, np.asarray(y) * scale, **style)
            ax.set_ylabel(f"{name} ({unit})")
            ax.set_xlabel("time (ms)")
        else:
            for y, style in zip(curves, _STYLES, strict=True):
                y = np.asarray(y)
                ax.loglog(cal.axis, np.hypot(y[0], y[1]), **style)
            ax.set_ylabel(f"|{name}|")
            ax.set_xlabel("frequency (Hz)")
        ax.set_title(f"{name}: residual RMS {ident.residual_rms[name]:.3g} "
                     f"{signal_unit(name)}", fontsize=8)
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="best")
    fitted = "; ".join(
        f"{k} = {e.value:.5g}" + (f" ± {e.ci95[1] - e.value:.2g}" if e.ci95 else " (held)")
        for k, e in ident.estimates.items())
    flag = (f"\nnot identifiable: {', '.join('+'.join(g) for g in ident.not_identifiable)}"
            if ident.not_identifiable else "")
    fig.suptitle(f"{cal.data.source} against {cal.scenario.name} (95 % intervals)\n{fitted}"
                 f"{flag}", fontsize=9)
    fig.set_layout_engine("tight")
    return fig


_STYLES = ({"color": "0.55", "lw": 0.8, "label": "measured"},
           {"color": "#d62728", "lw": 0.8, "ls": "--", "label": "start"},
           {"color": "#1f77b4", "lw": 1.0, "label": "calibrated"})


def plot_identification(cal: Calibration, path: str | Path) -> Path:
    """Write identification_figure(cal) as a PNG at `path` (atomically)."""
    return save_png(identification_figure(cal), path, dpi=100)


__all__ = ["identification_figure", "plot_identification"]
