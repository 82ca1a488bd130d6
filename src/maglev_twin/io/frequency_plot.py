"""Figures of the frequency views (matplotlib Figure, Agg; no pyplot state).

- ``loops.png``: one row per loop: Bode (|L| dB, phase) and Nyquist of L, with the critical
  point -1, the circle of radius 1/M_s about it (the loop's closest approach) and the zone
  circles (radius 1/3, 1/4, 1/5: M_s = 3, 4, 5);
- ``sensitivity.png``: |S| (dB) of every loop with the ISO 14839-3 zone limits;
- ``compliance.png``: the closed-loop compliance of each rigid-body DOF, peak marked;
- ``stiffness.png``: each pair's dynamic stiffness k(ω) and damping c(ω).

Identical curves (z1..z4 of a symmetric table) are drawn once with a joint label. For a
digital controller every title says which sampled loop it is, and the frequency axis ends at
the Nyquist frequency 1/(2T), stated in the titles.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator

from ..analysis.frequency import COMPLIANCE_UNITS, FrequencyViews
from ..analysis.margins import ISO_ZONE_LIMITS, decibels
from ..model.parameters import CHANNELS
from .figures import save_png

DPI = 110
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf", "#393b79")
_ZONE_COLORS = {"A": "#2ca02c", "B": "#bcbd22", "C": "#ff7f0e", "D": "#d62728"}
NYQUIST_HALF_WIDTH = 3.0
"""Half-width of the Nyquist window about -1 (the part that decides the margins)."""


def _grouped(curves: Mapping[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """(joint label, curve) for each set of curves equal to 1e-9 relative."""
    out: list[tuple[list[str], np.ndarray]] = []
    for name, y in curves.items():
        for names, ref in out:
            if np.allclose(y, ref, rtol=1e-9, atol=0.0):
                names.append(name)
                break
        else:
            out.append(([name], y))
    return [(", ".join(names), y) for names, y in out]


_PLAIN = FuncFormatter(lambda v, _pos: f"{v / 1000:g}k" if v >= 1000 else f"{v:g}")
"""Frequency tick labels as plain numbers, kHz as "10k" (mathtext powers of ten cost most of
a log figure's time; "10000" and "100000" ran into each other)."""


def _loop_note(views: FrequencyViews) -> str:
    """'' for a continuous loop; for a sampled one which loop, and the grid's Nyquist end."""
    if not views.dt:
        return ""
    return f" [{views.loop}; up to the Nyquist frequency {views.nyquist_hz:g} Hz]"


def _hz_axis(ax: Axes, views: FrequencyViews) -> None:
    ax.set_xscale("log")
    f = views.omega / (2 * np.pi)
    ax.set_xlim(f[0], f[-1])
    ax.xaxis.set_major_formatter(_PLAIN)
    ax.xaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))  # a third of the ticks' cost
    ax.grid(True, alpha=0.3)


def _loop_row(views: FrequencyViews, label: str, lw: np.ndarray,
              axes: tuple[Axes, Axes, Axes], legend: bool) -> None:
    """Bode magnitude, phase and Nyquist of one loop (`label`: its name or joint names), with
    the Nyquist legend if `legend`."""
    mag, phase, nyq = axes
    m = views.margins[label.split(", ")[0]]
    f = views.omega / (2 * np.pi)
    mag.semilogx(f, decibels(lw), color=_COLORS[0])
    mag.axhline(0.0, color="k", lw=0.8)
    mag.set_ylabel("|L| (dB)")
    ph = np.degrees(np.unwrap(np.angle(lw)))
    phase.semilogx(f, ph, color=_COLORS[0])
    for k in range(int(np.floor((ph.min() + 180) / 360)), int(np.ceil((ph.max() + 180) / 360))):
        phase.axhline(-180.0 + 360.0 * k, color="k", lw=0.6, ls=":")  # the -180° lines
    phase.set_ylabel("phase of L (deg)")
    for ax in (mag, phase):
        _hz_axis(ax, views)
        ax.set_xlabel("frequency (Hz)")
        if np.isfinite(m.pm_frequency_hz):
            ax.axvline(m.pm_frequency_hz, color="0.4", lw=0.8, ls="--")
    gm = "none" if not np.isfinite(m.gm_high) else f"{m.gm_high:.3g}"
    cut = "amplifier input" if label.split(", ")[0] in CHANNELS else "mode command"
    mag.set_title(f"loop {label} (cut at its {cut}): crossover {m.pm_frequency_hz:.4g} Hz, "
                  f"PM {m.pm_deg:.1f}°, GM up {gm}, down {m.gm_low:.3g}", fontsize=9,
                  loc="left")
    theta = np.linspace(0, 2 * np.pi, 400)
    nyq.plot(lw.real, lw.imag, color=_COLORS[0],
             label="L(e^{jωT}), 0 < ω ≤ π/T" if views.dt else "L(jω), ω > 0")
    nyq.plot(lw.real, -lw.imag, color=_COLORS[0], ls=":", lw=0.8, label="ω < 0")
    for limit, zone in ISO_ZONE_LIMITS:
        nyq.plot(-1 + np.cos(theta) / limit, np.sin(theta) / limit, lw=0.8,
                 color=_ZONE_COLORS[zone], label=f"M_s = {limit:g} (zone {zone} edge)")
    nyq.plot(-1 + np.cos(theta) / m.ms, np.sin(theta) / m.ms, color="k", ls="--", lw=0.8,
             label="radius 1/M_s")
    nyq.plot([-1], [0], "k+", ms=12, mew=1.5)
    nyq.set_xlim(-1 - NYQUIST_HALF_WIDTH, -1 + NYQUIST_HALF_WIDTH)
    nyq.set_ylim(-NYQUIST_HALF_WIDTH, NYQUIST_HALF_WIDTH)
    nyq.set_aspect("equal")
    nyq.grid(True, alpha=0.3)
    nyq.set_xlabel("Re L")
    nyq.set_ylabel("Im L")
    if legend:
        nyq.legend(loc="upper left", fontsize=7, framealpha=0.85)
    nyq.set_title(f"M_s {m.ms:.3f} ({m.ms_db:.1f} dB) at {m.ms_frequency_hz:.4g} Hz, "
                  f"zone {m.zone}", fontsize=9)


def loops_figure(views: FrequencyViews) -> Figure:
    """One row per distinct loop: Bode (|L|, phase) and Nyquist about -1."""
    rows = _grouped(views.loops)
    height = 3.6 * len(rows) + 0.6
    fig = Figure(figsize=(15, height))
    axes = fig.subplots(len(rows), 3, squeeze=False,
                        gridspec_kw={"width_ratios": (1.3, 1.3, 1)})
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.55 / height, top=1 - 0.75 / height,
                        wspace=0.22, hspace=0.5)
    for n, ((label, lw), row) in enumerate(zip(rows, axes, strict=True)):
        _loop_row(views, label, lw, tuple(row), legend=n == 0)
    fig.suptitle(f"{views.scenario}: loop at a time, L = -(controller output)/(injected "
                 f"signal), the other loops closed"
                 + (f"\n{_loop_note(views).strip()}" if views.dt else ""), y=1 - 0.12 / height)
    return fig


def sensitivity_figure(views: FrequencyViews) -> Figure:
    """|S| of every loop (dB) with the ISO 14839-3 zone limits."""
    fig = Figure(figsize=(11, 5.5))
    ax = fig.add_subplot()
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=0.93)
    f = views.omega / (2 * np.pi)
    sens = {k: decibels(v) for k, v in views.sensitivity.items()}
    for n, (label, y) in enumerate(_grouped(sens)):
        first = label.split(", ")[0]
        ax.semilogx(f, y, color=_COLORS[n % len(_COLORS)],
                    label=f"{label}: M_s {views.margins[first].ms:.2f}")
    top = max(16.0, max(float(y.max()) for y in sens.values()) + 1.0)
    low = 0.0
    for limit, zone in ISO_ZONE_LIMITS:
        db = float(decibels(limit))
        ax.axhspan(low, db, color=_ZONE_COLORS[zone], alpha=0.08)
        ax.axhline(db, color=_ZONE_COLORS[zone], lw=1.0, ls="--")
        ax.text(f[0] * 1.2, (low + db) / 2, f"zone {zone}", va="center", fontsize=9,
                color=_ZONE_COLORS[zone])
        low = db
    ax.axhspan(low, top, color=_ZONE_COLORS["D"], alpha=0.08)
    ax.text(f[0] * 1.2, (low + top) / 2, "zone D", va="center", fontsize=9,
            color=_ZONE_COLORS["D"])
    _hz_axis(ax, views)
    ax.set_ylim(min(-30.0, float(min(y.min() for y in sens.values()))), top)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("|S| (dB)")
    ax.legend(loc="upper left", bbox_to_anchor=(0.08, 1.0), fontsize=9)
    ax.set_title(f"{views.scenario}: sensitivity S = 1/(1 + L) of each loop; ISO 14839-3 "
                 f"limits M_s = 3, 4, 5 (9.5, 12.0, 14.0 dB)"
                 + (f"\n{_loop_note(views).strip()}" if views.dt else ""),
                 fontsize=10 if views.dt else None)
    return fig


def compliance_figure(views: FrequencyViews) -> Figure:
    """|compliance| of each rigid-body DOF with its peak."""
    fig = Figure(figsize=(12, 7))
    axes = fig.subplots(2, 3).ravel()
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.91, wspace=0.35,
                        hspace=0.35)
    f = views.omega / (2 * np.pi)
    for n, (dof, h) in enumerate(views.compliance.items()):
        ax = axes[n]
        peak = views.compliance_peaks[dof]
        ax.loglog(f, np.abs(h), color=_COLORS[n])
        ax.yaxis.set_major_formatter(_PLAIN)
        ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))  # 1.13 -> 0.69 s a figure
        ax.plot(peak.frequency_hz, peak.value, "kv")
        ax.annotate(f"peak {peak.value:.3g} at {peak.frequency_hz:.3g} Hz",
                    (peak.frequency_hz, peak.value), xytext=(-4, 8),
                    textcoords="offset points", ha="left", fontsize=8)
        _hz_axis(ax, views)
        ax.set_ylim(top=peak.value * 3)
        ax.set_title(f"{dof}", fontsize=10)
        ax.set_ylabel(f"|compliance| ({COMPLIANCE_UNITS[dof]})")
        ax.set_xlabel("frequency (Hz)")
    axes[-1].axis("off")
    text = ("displacement of each DOF per force\n(torque) on that DOF, closed loop;\n"
            "with integral action it falls to 0 at DC")
    if views.dt:
        text += ("\n\nsampled loop: the component at ω of\nthe continuous displacement for a\n"
                 "sinusoidal force (fundamental harmonic)")
    axes[-1].text(0.0, 0.5, text, fontsize=9, va="center")
    fig.suptitle(f"{views.scenario}: closed-loop compliance of each rigid-body DOF"
                 f"{_loop_note(views)}", fontsize=11 if views.dt else None)
    return fig


def stiffness_figure(views: FrequencyViews) -> Figure:
    """k(ω) and c(ω) of each pair."""
    fig = Figure(figsize=(11, 7))
    k_ax, c_ax = fig.subplots(2, 1, sharex=True)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.95, hspace=0.08)
    f = views.omega / (2 * np.pi)
    ks = {ch: kw.real / 1e6 for ch, kw in views.stiffness.items()}
    cs = {ch: kw.imag / views.omega for ch, kw in views.stiffness.items()}
    for n, (label, y) in enumerate(_grouped(ks)):
        k_ax.semilogx(f, y, color=_COLORS[n], label=label)
    for n, (label, y) in enumerate(_grouped(cs)):
        c_ax.loglog(f, np.where(y > 0, y, np.nan), color=_COLORS[n], label=f"{label}, c > 0")
        c_ax.loglog(f, np.where(y < 0, -y, np.nan), color=_COLORS[n], ls="--",
                    label=f"{label}, c < 0 (drawn as -c)")
    k_ax.axhline(0.0, color="k", lw=0.8)
    k_ax.set_ylabel("stiffness k (N/µm)")
    c_ax.set_ylabel("|damping c| (N s/m)")
    c_ax.yaxis.set_major_formatter(_PLAIN)
    c_ax.set_xlabel("frequency (Hz)")
    for ax in (k_ax, c_ax):
        _hz_axis(ax, views)
        ax.legend(fontsize=9)
    law = ("G(e^{jωT}) e^{-jωT} H0(ω)" if views.delay
           else "G(e^{jωT}) H0(ω)" if views.dt else "G(jω)")
    hold = (f"\nH0(ω) = e^{{-jωT/2}} sinc(ωT/2): the hold's fundamental{_loop_note(views)}"
            if views.dt else "")
    k_ax.set_title(f"{views.scenario}: dynamic stiffness of each pair, k + jωc = k_i A_a A_s "
                   f"{law}/((1 + jωT_s)(1 + jωT_a)) − k_s (sensor collocated){hold}",
                   fontsize=10 if not views.dt else 9)
    return fig


def write_figures(views: FrequencyViews, folder: str | Path, names: Sequence[str],
                  done: Callable[[], None] = lambda: None) -> list[Path]:
    """Write the loops, sensitivity, compliance and stiffness PNGs of `views` into `folder`
    under `names` (in that order), calling done() after each."""
    folder = Path(folder)
    paths = []
    for make, name in zip((loops_figure, sensitivity_figure, compliance_figure,
                           stiffness_figure), names, strict=True):
        paths.append(save_png(make(views), folder / name, DPI))
        done()
    return paths


__all__ = ["write_figures"]
