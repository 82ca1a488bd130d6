"""Figures engineers look at (matplotlib PNG): plots of finished runs, no simulation here.

Figures are built with `matplotlib.figure.Figure` (rendered by Agg), never through pyplot, so
no global backend or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..model.parameters import CHANNELS, LATERAL, VERTICAL
from .files import staged_file

if TYPE_CHECKING:  # the recorder's protocol; importing it at run time would load Rerun
    from .recording import RunLike

UM = 1e6
"""Metres to micrometres."""
MS = 1e3
"""Seconds to milliseconds."""
LIFTOFF_ZOOM_S = 1e-3
"""Length of the end-of-run window in the lift-off figure's zoom column (s)."""

MIN_SPANS = (2.0, 0.2, 2.0, 0.2, 1.0, 1.0, 1.0, 0.1)
"""Smallest y range of each plot_run panel, row by row (µm, A, µm, A, N, N, N, mm)."""

_CHANNEL_COLORS = dict(zip(CHANNELS, ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                                      "#8c564b"), strict=True))
_EVENT_COLORS = {"lift_off": "#2ca02c", "touchdown": "#d62728", "saturation_onset": "#ff7f0e",
                 "divergence": "#000000", "force": "#17becf", "torque": "#bcbd22"}
_FAULT_COLOR = "#e31a1c"
_POWER_OFF_COLOR = "0.55"
_LIMIT_COLOR = "#7f0000"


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


def limit_steps(summary: Mapping[str, Any], channel: str, t_end: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(t s, low A, high A) step curves of a channel's current limits, from summary.json's
    `current_limits_A` schedule, drawn to t_end; None if the run did not record them."""
    schedule = summary.get("current_limits_A", {}).get(channel)
    if not schedule:
        return None
    rows = np.asarray(schedule, dtype=float)
    t = np.append(rows[:, 0], t_end)
    return t, np.append(rows[:, 1], rows[-1, 1]), np.append(rows[:, 2], rows[-1, 2])


def _draw_limits(ax: Axes, summary: Mapping[str, Any], channels: Sequence[str],
                 t_end: float) -> bool:
    """Dashed limit lines of `channels` (one pair when they share them); False if unrecorded."""
    steps = {c: limit_steps(summary, c, t_end) for c in channels}
    if any(s is None for s in steps.values()):
        return False
    distinct = {c: s for c, s in steps.items()
                if not any(np.array_equal(np.concatenate(s), np.concatenate(steps[d]))
                           for d in channels[:channels.index(c)])}
    for c, (t, low, high) in distinct.items():
        color = _LIMIT_COLOR if len(distinct) == 1 else _CHANNEL_COLORS[c]
        name = "current limits" if len(distinct) == 1 else f"{c} limits"
        ax.step(t * MS, high, where="post", color=color, ls="--", lw=1.0, label=name)
        ax.step(t * MS, low, where="post", color=color, ls="--", lw=1.0)
    return True


def _fault_spans(summary: Mapping[str, Any], ts: Mapping[str, np.ndarray]
                 ) -> list[tuple[float, float, str, str]]:
    """(start s, end s, label, colour) of every fault and power-off interval of the run."""
    t = np.asarray(ts["t"])
    spans = []
    for rec in summary.get("faults", []):
        if rec["kind"] in ("power_loss", "power_restore"):
            continue
        end = t[-1] if rec.get("end_s") is None else min(float(rec["end_s"]), float(t[-1]))
        channels = ", ".join(rec.get("channels") or [])
        spans.append((float(rec["time_s"]), end,
                      rec["kind"] + (f" ({channels})" if channels else ""), _FAULT_COLOR))
    if "power_on" in ts:
        off = ~np.asarray(ts["power_on"], dtype=bool)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], off.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            spans.append((float(t[a]), float(t[min(b, t.size - 1)]), "power off",
                          _POWER_OFF_COLOR))
    return spans


def _marker_events(summary: Mapping[str, Any]) -> dict[str, list[float]]:
    """Event times (s) by kind, fault starts and ends left to the fault spans."""
    fault_kinds = {rec["kind"] for rec in summary.get("faults", [])}
    out: dict[str, list[float]] = {}
    for ev in summary.get("events", []):
        kind = str(ev["kind"])
        if kind in fault_kinds or kind in ("fault_cleared", "fault_ends", "power_restore"):
            continue
        times = out.setdefault(kind, [])
        if not any(abs(float(ev["time_s"]) - s) < 1e-9 for s in times):
            times.append(float(ev["time_s"]))
    return out


def _times_text(times: Sequence[float]) -> str:
    shown = ", ".join(f"{s * MS:.3g}" for s in times[:4])
    return shown + (f" and {len(times) - 4} more" if len(times) > 4 else "") + " ms"


def _draw_markers(axes: Sequence[Axes], summary: Mapping[str, Any],
                  ts: Mapping[str, np.ndarray]) -> list[Any]:
    """Event lines and fault spans on every axis; returns legend handles describing them."""
    handles: list[Any] = []
    spans = _fault_spans(summary, ts)
    for start, end, label, color in spans:
        for ax in axes:
            ax.axvspan(start * MS, end * MS, color=color, alpha=0.12, lw=0)
            ax.axvline(start * MS, color=color, lw=0.8)
        handles.append(Patch(color=color, alpha=0.3,
                             label=f"{label}, {start * MS:.3g} to {end * MS:.3g} ms"))
    for k, (kind, times) in enumerate(_marker_events(summary).items()):
        color = _EVENT_COLORS.get(kind, f"C{k % 10}")
        for ax in axes:
            for s in times:
                ax.axvline(s * MS, color=color, ls=":", lw=1.0)
        handles.append(Line2D([], [], color=color, ls=":", label=f"{kind} at {_times_text(times)}"))
    return handles


def _run_title(summary: Mapping[str, Any], t0: float) -> str:
    """Scenario, verdict and settling time of a run, for a figure title."""
    settling = summary.get("settling_time_s")
    if settling is None:
        settled = ", not settled"
    elif settling <= t0:
        settled = ", within the settling band throughout"
    else:
        settled = f", settled at {settling * MS:.3g} ms"
    return f"{summary.get('scenario', 'run')}: {summary.get('verdict', 'n/a')}{settled}"


def _at_least(ax: Axes, span: float) -> None:
    """Widen the y range to `span` about its centre, so round-off is not drawn as a signal."""
    low, high = ax.get_ylim()
    if high - low < span:
        mid = 0.5 * (low + high)
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)


def save_png(fig: Figure, path: str | Path, dpi: int) -> Path:
    """Render `fig` to a PNG at `path` (dots per inch `dpi`), staged then renamed."""
    path = Path(path)
    with staged_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def plot_run(summary: Mapping[str, Any], ts: Mapping[str, np.ndarray], path: str | Path,
             *, title: str | None = None) -> Path:
    """Write run_figure(summary, ts, title) as a PNG at `path` (atomically)."""
    return save_png(run_figure(summary, ts, title=title), path, dpi=100)


def run_figure(summary: Mapping[str, Any], ts: Mapping[str, np.ndarray], *,
               title: str | None = None) -> Figure:
    """One run (summary.json and timeseries.npz contents) on eight panels.

    Gaps in µm against the nominal gap; currents in A against the limits recorded in the
    summary (`current_limits_A`); pair forces in N; the motor force in N and x against its
    reference in mm. Every panel carries the run's events (dotted lines) and fault and
    power-off intervals (shaded); the legend at the bottom names them with their times.
    """
    t = np.asarray(ts["t"], dtype=float)
    t_ms = t * MS
    nominal = np.median(np.asarray(ts["gap_magnet"]) + np.asarray(ts["u_magnet"]), axis=0)
    fig = Figure(figsize=(13.0, 11.0))
    axes = fig.subplots(4, 2, sharex=True)
    groups = (("vertical", VERTICAL, 0), ("lateral", LATERAL, 1))
    for name, cols, row in groups:
        names = list(CHANNELS[cols])
        gap_ax, cur_ax = axes[row, 0], axes[row, 1]
        for k, c in zip(range(len(CHANNELS))[cols], names, strict=True):
            gap_ax.plot(t_ms, np.asarray(ts["gap_magnet"])[:, k] * UM, lw=0.9,
                        color=_CHANNEL_COLORS[c], label=c)
            cur_ax.plot(t_ms, np.asarray(ts["current"])[:, k], lw=0.9,
                        color=_CHANNEL_COLORS[c], label=c)
            axes[2, row].plot(t_ms, np.asarray(ts["force"])[:, k], lw=0.9,
                              color=_CHANNEL_COLORS[c], label=c)
        for g0 in dict.fromkeys(np.round(nominal[cols] * UM, 6)):
            gap_ax.axhline(g0, color="0.4", ls="--", lw=0.8, label=f"nominal {g0:g} µm")
        gap_ax.set_ylabel("air gap at the magnet (µm)")
        gap_ax.set_title(f"{name} gaps", fontsize=10)
        recorded = _draw_limits(cur_ax, summary, names, float(t[-1]))
        cur_ax.set_ylabel("control current (A)")
        cur_ax.set_title(f"{name} currents" + ("" if recorded else
                                               " (limits not recorded in summary.json)"),
                         fontsize=10)
        axes[2, row].set_ylabel("pair force (N)")
        axes[2, row].set_title(f"{name} pair forces", fontsize=10)
    axes[3, 0].plot(t_ms, np.asarray(ts["motor_force"]).reshape(t.size, -1)[:, 0], lw=0.9,
                    color="#444444", label="motor force")
    axes[3, 0].set_ylabel("motor force (N)")
    axes[3, 0].set_title("linear motor force", fontsize=10)
    pose_names = [str(s) for s in ts["pose_names"]]
    x = np.asarray(ts["pose"])[:, pose_names.index("x")]
    axes[3, 1].plot(t_ms, np.asarray(ts["x_reference"]).reshape(-1) * MS, lw=1.2, ls="--",
                    color="#7f7f7f", label="x reference")
    axes[3, 1].plot(t_ms, x * MS, lw=0.9, color="#1f77b4", label="x (CoM)")
    axes[3, 1].set_ylabel("x (mm)")
    axes[3, 1].set_title("x travel against its reference", fontsize=10)
    for ax, span in zip(axes.flat, MIN_SPANS, strict=True):
        _at_least(ax, span)
    handles = _draw_markers(list(axes.flat), summary, ts)
    for ax in axes.flat:
        ax.grid(True, lw=0.3)
        # "best" scans every vertex: only for the x panel, whose curve may end anywhere
        ax.legend(loc="best" if ax is axes[3, 1] else "upper right", fontsize=7, ncols=2)
    for ax in axes[-1]:
        ax.set_xlabel("simulated time (ms)")
    fig.suptitle(title or _run_title(summary, float(t[0])), fontsize=12)
    legend_inches = 0.0
    if handles:
        fig.legend(handles=handles, loc="lower center", ncols=min(3, len(handles)),
                   fontsize=8, title="events and faults", title_fontsize=8)
        legend_inches = 0.3 + 0.2 * -(-len(handles) // 3)
    fig.set_layout_engine("tight", rect=(0.0, legend_inches / fig.get_figheight(), 1.0, 1.0))
    return fig


def plot_liftoff(results: Mapping[str, RunLike], path: str | Path, channel: str = "z1"
                 ) -> Path:
    """Write liftoff_figure(results, channel) as a PNG at `path` (atomically)."""
    return save_png(liftoff_figure(results, channel), path, dpi=100)


def liftoff_figure(results: Mapping[str, RunLike], channel: str = "z1") -> Figure:
    """Lift-off responses (paper fig. 6): one row per gain set.

    `results` maps a gain-set label (e.g. "A".."D") to its run. Each row shows `channel`'s
    gap (µm, the physical range 0..2 x nominal gap), its control current (A) against its
    limits, and the last LIFTOFF_ZOOM_S of the gap's deviation from nominal (µm, the same
    scale in every row), where a saturated limit cycle shows. Time in ms.
    """
    if channel not in CHANNELS:
        raise ValueError(f"channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
    if not results:
        raise ValueError("results: no runs to plot")
    k = CHANNELS.index(channel)
    fig = Figure(figsize=(14.0, 2.4 * len(results) + 1.2))
    axes = fig.subplots(len(results), 3, squeeze=False, sharex="col",
                        gridspec_kw={"width_ratios": [2.2, 2.2, 1.2]})
    for row, (name, result) in enumerate(results.items()):
        ts = result.timeseries
        t = np.asarray(ts["t"], dtype=float)
        gap = np.asarray(ts["gap_magnet"])[:, k]
        nominal = float(np.median(gap + np.asarray(ts["u_magnet"])[:, k]))
        gap_ax, cur_ax, zoom_ax = axes[row]
        gap_ax.plot(t * MS, gap * UM, lw=1.0, color=_CHANNEL_COLORS[channel],
                    label=f"{channel} gap")
        gap_ax.axhline(nominal * UM, color="0.5", ls="--", lw=0.8, label="nominal gap")
        gap_ax.set_ylim(0.0, 2.0 * nominal * UM)
        gap_ax.set_ylabel(f"{name}: {channel} gap (µm)", fontsize=9)
        cur_ax.plot(t * MS, np.asarray(ts["current"])[:, k], lw=0.6,
                    color=_CHANNEL_COLORS[channel], label=f"{channel} current")
        _draw_limits(cur_ax, result.summary, [channel], float(t[-1]))
        cur_ax.set_ylabel("current (A)", fontsize=9)
        last = t >= t[-1] - LIFTOFF_ZOOM_S
        zoom_ax.plot((t[last] - t[-1]) * MS, (gap[last] - nominal) * UM, lw=1.0,
                     color=_CHANNEL_COLORS[channel])
        zoom_ax.set_ylabel("gap − nominal (µm)", fontsize=9)
        verdict = result.summary.get("verdict", "n/a")
        gap_ax.set_title(f"{name}: {_gains_text(result, channel)}", fontsize=9, loc="left")
        cur_ax.set_title(f"{name}: {verdict}", fontsize=9, loc="left")
        zoom_ax.set_title(f"{name}: last {LIFTOFF_ZOOM_S * MS:g} ms, peak to peak "
                          f"{np.ptp(gap[last]) * UM:.2g} µm", fontsize=9, loc="left")
        cur_ax.margins(y=0.08)
        if row:
            zoom_ax.sharey(axes[0, 2])
        for ax in axes[row]:
            ax.grid(True, lw=0.3)
    axes[-1, 0].set_xlabel("simulated time (ms)")
    axes[-1, 1].set_xlabel("simulated time (ms)")
    axes[-1, 2].set_xlabel("time before the end of the run (ms)")
    scenarios = ", ".join(str(r.scenario.name) for r in results.values())
    fig.suptitle(f"Lift-off of {channel}: gap, current and the end of the run ({scenarios})",
                 fontsize=11, x=0.01, ha="left")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    more = axes[0, 1].get_legend_handles_labels()
    fig.legend(handles + more[0], labels + more[1], loc="upper right", ncols=4, fontsize=8,
               frameon=False)
    fig.text(0.01, 0.005, _settings_text(results), fontsize=7, color="0.3", va="bottom")
    fig.set_layout_engine("tight", rect=(0.0, 0.03, 1.0, 1.0))  # title left, legend right
    return fig
