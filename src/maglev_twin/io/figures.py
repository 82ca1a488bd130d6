"""Figures engineers look at (matplotlib PNG): plots of finished runs, no simulation here.

Figures are built with `matplotlib.figure.Figure` (rendered by Agg), never through pyplot, so
no global backend or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..model.parameters import CHANNELS
from .files import staged_file
from .recording import RunLike, scenario_name

QUANTITIES: dict[str, tuple[str, str, float]] = {
    # time-series key: (axis label, unit shown, factor from SI)
    "gap_magnet": ("air gap at the magnet", "mm", 1e3),
    "gap_sensor": ("air gap at the sensor", "mm", 1e3),
    "u_magnet": ("displacement at the magnet", "mm", 1e3),
    "current": ("control current", "A", 1.0),
    "force": ("pair force", "N", 1.0),
}
"""Per-channel quantities plot_liftoff can show."""


def _gains_text(result: RunLike, channel: str) -> str:
    g = result.params.control.channel_gains()[CHANNELS.index(channel)]
    return f"$K_p$ = {g.kp:g} V/V, $K_i$ = {g.ki:g} 1/s, $K_d$ = {g.kd:g} s, $T_d$ = {g.td:g} s"


def _settings_text(results: Mapping[str, RunLike]) -> str:
    """The settings the panels share (or each distinct value): force law, rate, lags, dt."""
    def values(fn: Callable[[RunLike], str]) -> str:
        return " / ".join(dict.fromkeys(fn(r) for r in results.values()))

    return ("force law " + values(lambda r: str(r.summary.get("force_law", "n/a")))
            + ", controller " + values(lambda r: str(r.summary.get("controller_rate", "n/a")))
            + ", dt " + values(lambda r: f"{r.summary.get('dt_s', float('nan')):g} s")
            + ", I0 " + values(lambda r: f"{r.params.magnet.bias_current:g} A")
            + ", T_s " + values(lambda r: f"{r.params.electronics.sensor_time_constant:g} s")
            + ", T_a " + values(lambda r: f"{r.params.electronics.amplifier_time_constant:g} s")
            + ", m " + values(lambda r: f"{r.params.table.mass:g} kg"))


def plot_liftoff(results: Mapping[str, RunLike], path: str | Path, channel: str = "z1",
                 quantity: str = "gap_magnet") -> Path:
    """Lift-off responses (paper fig. 6): one panel per gain set, same axes; writes a PNG.

    `results` maps a gain-set label (e.g. "A".."D") to its run. Time in ms, the quantity of
    `channel` in the unit of QUANTITIES; gap plots span the physical range 0..2 x nominal gap.
    """
    if channel not in CHANNELS:
        raise ValueError(f"channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
    if quantity not in QUANTITIES:
        raise ValueError(f"quantity: expected one of {', '.join(QUANTITIES)}, got {quantity!r}")
    if not results:
        raise ValueError("results: no runs to plot")
    label, unit, factor = QUANTITIES[quantity]
    k = CHANNELS.index(channel)
    fig = Figure(figsize=(8.0, 2.2 * len(results) + 1.0))
    axes = fig.subplots(len(results), 1, sharex=True, sharey=True, squeeze=False)
    for ax, (name, result) in zip(axes[:, 0], results.items(), strict=True):
        ts = result.timeseries
        ax.plot(np.asarray(ts["t"]) * 1e3, np.asarray(ts[quantity])[:, k] * factor, lw=1.0)
        if quantity.startswith("gap"):
            m = result.params.magnet
            nominal = m.vertical_gap if k < 4 else m.lateral_gap
            ax.axhline(nominal * factor, color="0.5", ls="--", lw=0.8, label="nominal gap")
            ax.set_ylim(0.0, 2.0 * nominal * factor)
            ax.legend(loc="upper right", fontsize=8)
        verdict = result.summary.get("verdict", "n/a")
        ax.set_title(f"{name}: {_gains_text(result, channel)} ({verdict})", fontsize=9)
        ax.set_ylabel(f"{channel} {label}\n({unit})", fontsize=8)
        ax.grid(True, lw=0.3)
    axes[-1, 0].set_xlabel("simulated time (ms)")
    scenarios = ", ".join(scenario_name(r) for r in results.values())
    fig.suptitle(f"Lift-off response of {channel}: {scenarios}", fontsize=10)
    fig.text(0.01, 0.005, _settings_text(results), fontsize=7, color="0.3", va="bottom")
    fig.set_layout_engine("tight", rect=(0.0, 0.03, 1.0, 1.0))
    path = Path(path)
    with staged_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path
