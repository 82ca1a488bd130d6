"""Rerun recording of one run: the table in 3D and every signal on one simulated-time timeline.

The file holds one timeline, "sim_time" (integer nanoseconds of simulated time), a default
blueprint (3D view, event log, signal panels) and a description document. Every signal is
sent as columns, in SI units exactly as in the run's time series; nothing is decimated unless
`rate_hz` is given, and then the description says so.

3D scene (entity "world", origin at the nominal levitated CoM with x = 0): the suspended
motion (y, z, alpha, beta, omega) and the gaps are drawn `exaggeration` times larger than
they are, so 0.3 mm gaps become visible; the x travel is drawn at true scale.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from ..model.geometry import build_geometry
from ..model.parameters import CHANNELS, LATERAL, VERTICAL, Parameters
from ..sim.mjcf import RAIL_HALF_LENGTH
from .files import staged_file

TIMELINE = "sim_time"
GAP_EXAGGERATION = 100.0
"""Default drawing scale of suspended motion and gaps in the 3D view (dimensionless)."""

SIGNALS: dict[str, tuple[str, str, tuple[str, ...] | None]] = {
    # entity path: (time-series key, unit, column slice names or None for CHANNELS)
    "signals/gap_magnet": ("gap_magnet", "m", None),
    "signals/gap_sensor": ("gap_sensor", "m", None),
    "signals/gap_read": ("gap_read", "m", None),
    "signals/sensor_voltage": ("sensor_voltage", "V", None),
    "signals/controller_output": ("controller_output", "V", None),
    "signals/current": ("current", "A", None),
    "signals/force": ("force", "N", None),
    "signals/pose/translation": ("pose", "m", ("x", "y", "z")),
    "signals/pose/rotation": ("pose", "rad", ("alpha", "beta", "omega")),
    "signals/motor_force": ("motor_force", "N", ("motor_force",)),
    "signals/x_reference": ("x_reference", "m", ("x_reference",)),
    "signals/fault_active": ("fault_active", "1", None),
    "signals/power_on": ("power_on", "1", ("power_on",)),
}
"""Every time-series entity, the time-series key it holds and its unit."""

EVENT_LEVELS = {"touchdown": "WARN", "saturation_onset": "WARN", "fault": "ERROR",
                "divergence": "ERROR", "sensor_dropout": "ERROR", "sensor_stuck": "ERROR",
                "amplifier_fail": "ERROR", "power_loss": "ERROR", "sensor_bias": "WARN",
                "sensor_noise": "WARN", "amplifier_gain": "WARN", "current_limit": "WARN",
                "payload": "WARN"}
"""Text-log level of each event kind (any other kind is INFO)."""

_GREY = np.array([170.0, 170.0, 170.0])
_RED = np.array([220.0, 40.0, 40.0])
_BLUE = np.array([40.0, 90.0, 230.0])


class RunLike(Protocol):
    """What the recorder reads from a run (maglev_twin.twin.RunResult)."""

    summary: dict[str, Any]
    timeseries: Mapping[str, np.ndarray]
    scenario: Any
    params: Parameters


def signal_columns(key: str, names: tuple[str, ...] | None, ts: Mapping[str, np.ndarray]
                   ) -> np.ndarray:
    """The (n, k) block of time series `key` shown by one entity (columns `names`)."""
    data = np.asarray(ts[key], dtype=np.float64)
    if data.ndim == 1:
        return data[:, None]
    if names is None:
        return data
    labels = [str(s) for s in ts["pose_names"]]
    return data[:, [labels.index(name) for name in names]]


def sample_indices(t: np.ndarray, rate_hz: float | None) -> np.ndarray:
    """Indices of the samples recorded: all, or the first sample in each 1/rate_hz interval."""
    if rate_hz is None:
        return np.arange(len(t))
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz: must be a positive number, got {rate_hz!r}")
    bins = np.floor((t - t[0]) * rate_hz + 1e-9)
    return np.unique(bins, return_index=True)[1]


def current_colors(current: np.ndarray, params: Parameters) -> np.ndarray:
    """RGBA (n, 6, 4) uint8: grey at zero control current, red/blue at the upper/lower limit."""
    low, high = params.current_limits()
    s = np.where(current >= 0.0, current / high, -current / low)
    s = np.clip(s, -1.0, 1.0)[..., None]
    rgb = _GREY + np.where(s >= 0.0, s * (_RED - _GREY), -s * (_BLUE - _GREY))
    alpha = np.full((*rgb.shape[:-1], 1), 255.0)
    return np.concatenate([rgb, alpha], axis=-1).round().astype(np.uint8)


def scenario_name(result: RunLike) -> str:
    """The run's scenario name, for titles."""
    return str(result.scenario.name)


def _describe(result: RunLike, exaggeration: float, rate_hz: float | None, n_total: int,
              n_kept: int) -> str:
    p = result.params
    gains = p.control.channel_gains()
    rows = "\n".join(f"| {c} | {g.kp:g} | {g.ki:g} | {g.kd:g} | {g.td:g} |"
                     for c, g in zip(CHANNELS, gains, strict=True))
    signals = "\n".join(f"| `{path}` | `{key}` | {unit} |"
                        for path, (key, unit, _) in SIGNALS.items())
    sampling = (f"all {n_total} samples of the run" if rate_hz is None else
                f"decimated on request to {rate_hz:g} Hz: {n_kept} of {n_total} samples")
    verdict = result.summary.get("verdict", "n/a")
    return f"""# maglev_twin run: {scenario_name(result)}

Verdict: **{verdict}**. Timeline `{TIMELINE}`: simulated time, integer nanoseconds.
Recorded: {sampling}.

## 3D view
Gaps and suspended motion (y, z, alpha, beta, omega) are drawn **x{exaggeration:g}**
(gap exaggeration factor {exaggeration:g}; the nominal gaps are
{p.magnet.vertical_gap * 1e3:g} mm vertical, {p.magnet.lateral_gap * 1e3:g} mm lateral).
The x travel is drawn at true scale. Grey lines: stator rail faces on both sides of each
pair, over the twin's rail length. Orange line: the x travel covered. Arrows: each magnet's
gap to its upper core (+z for z1-z4, +y for y1-y2). Magnets are coloured by control
current: grey 0, red at the upper limit, blue at the lower limit.

## Signals (SI units, exactly the run's time series)
| entity | time series | unit |
|---|---|---|
{signals}

## Gains (PID, per channel)
| channel | Kp (V/V) | Ki (1/s) | Kd (s) | Td (s) |
|---|---|---|---|---|
{rows}
"""


def default_blueprint(exaggeration: float) -> rrb.Blueprint:
    """3D view and event log on the left, tabbed signal panels on the right."""
    def series(path: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=path, name=name)

    right = rrb.Vertical(
        rrb.Tabs(series("signals/gap_magnet", "Gap at magnets (m)"),
                 series("signals/gap_sensor", "Gap at sensors (m)"),
                 series("signals/gap_read", "Gap as the sensors read it (m)"),
                 series("signals/fault_active", "Fault active per channel (1 = yes)"),
                 series("signals/power_on", "Power on (1 = yes)"),
                 series("signals/sensor_voltage", "Sensor voltage (V)")),
        rrb.Tabs(series("signals/current", "Control current (A)"),
                 series("signals/controller_output", "Controller output (V)")),
        rrb.Tabs(series("signals/force", "Pair force (N)"),
                 series("signals/motor_force", "Linear motor force (N)")),
        rrb.Tabs(series("signals/pose/translation", "Pose translation (m)"),
                 series("signals/pose/rotation", "Pose rotation (rad)"),
                 rrb.TimeSeriesView(name="x travel (m)",
                                    contents=["signals/x_reference",
                                              "signals/pose/translation"])),
    )
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name=f"Table (gaps and suspended motion x"
                                                f"{exaggeration:g})"),
        rrb.Tabs(rrb.TextLogView(origin="events", name="Events"),
                 rrb.TextDocumentView(origin="description", name="About this run")),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]),
                         rrb.TimePanel(state="expanded"), collapse_panels=False)


def _log_scene(rec: rr.RecordingStream, result: RunLike, exaggeration: float,
               rows: np.ndarray, times: rr.TimeColumn) -> None:
    p, ts = result.params, result.timeseries
    geo = build_geometry(p)
    e = exaggeration
    n = len(rows)
    pose = np.asarray(ts["pose"], dtype=np.float64)[rows]

    # Stator rail faces (static, world frame): both sides of every pair, the twin's rail length.
    span = (-RAIL_HALF_LENGTH, RAIL_HALF_LENGTH)
    z0, y0 = p.magnet.vertical_gap, p.magnet.lateral_gap
    strips = []
    for r in geo.magnet_positions[VERTICAL][:: 2]:  # one rail per row of vertical pairs
        for side in (1.0, -1.0):
            strips.append([[span[0], r[1], r[2] + side * e * z0],
                           [span[1], r[1], r[2] + side * e * z0]])
    for r in geo.magnet_positions[LATERAL][:1]:
        for side in (1.0, -1.0):
            strips.append([[span[0], r[1] + side * e * y0, r[2]],
                           [span[1], r[1] + side * e * y0, r[2]]])
    rec.log("world/stator/rails", rr.LineStrips3D(strips, colors=[90, 90, 90]), static=True)
    x_all = np.concatenate([pose[:, 0], np.asarray(ts["x_reference"])[rows]])
    top = geo.half_extents[2]
    rec.log("world/travel", rr.LineStrips3D([[[x_all.min(), 0.0, top], [x_all.max(), 0.0, top]]],
                                            colors=[200, 160, 40], labels=["x travel"]),
            static=True)

    # The table: exaggerated pose over time, equivalent box, magnets, sensors, gap arrows.
    translation = np.column_stack([pose[:, 0], e * pose[:, 1], e * pose[:, 2]])
    quaternion = Rotation.from_rotvec(e * pose[:, 3:6]).as_quat()  # xyzw
    rec.send_columns("world/table", indexes=[times],
                     columns=rr.Transform3D.columns(translation=translation,
                                                    quaternion=quaternion))
    rec.log("world/table/body", rr.Boxes3D(half_sizes=[geo.half_extents],
                                           colors=[[120, 160, 200, 80]]), static=True)
    rec.log("world/table/sensors", rr.Points3D(geo.sensor_positions, radii=0.003,
                                               colors=[40, 170, 90],
                                               labels=[f"s_{c}" for c in CHANNELS]),
            static=True)
    rec.log("world/table/magnets", rr.Points3D(geo.magnet_positions, radii=0.006,
                                               labels=list(CHANNELS)), static=True)
    colors = current_colors(np.asarray(ts["current"], dtype=np.float64)[rows], p)
    rec.send_columns("world/table/magnets", indexes=[times],
                     columns=rr.Points3D.columns(colors=colors.reshape(-1, 4)).partition(
                         np.full(n, 6)))
    rec.log("world/table/gaps", rr.Arrows3D.from_fields(origins=geo.magnet_positions,
                                                        colors=[230, 130, 30], radii=0.001),
            static=True)  # vectors are temporal only: static data would shadow them
    gaps = np.asarray(ts["gap_magnet"], dtype=np.float64)[rows]
    vectors = e * gaps[:, :, None] * geo.axes[None, :, :]
    rec.send_columns("world/table/gaps", indexes=[times],
                     columns=rr.Arrows3D.columns(vectors=vectors.reshape(-1, 3)).partition(
                         np.full(n, 6)))


def _log_signals(rec: rr.RecordingStream, result: RunLike, rows: np.ndarray,
                 times: rr.TimeColumn, ts: Mapping[str, np.ndarray] | None = None,
                 suffix: str = "", tag: str = "") -> None:
    """Every SIGNALS entity of `ts` at path + suffix, names + tag.

    Default: the run's own time series, all of them (a missing key is an error); a given `ts`
    (a prediction) may hold only some of the keys.
    """
    partial = ts is not None
    ts = result.timeseries if ts is None else ts
    for base, (key, unit, names) in SIGNALS.items():
        if partial and key not in ts:
            continue
        path = base + suffix
        block = signal_columns(key, names, ts)[rows]
        labels = names if names is not None else CHANNELS
        rec.log(path, rr.SeriesLines(names=[f"{s}{tag} ({unit})" for s in labels]),
                static=True)
        rec.send_columns(path, indexes=[times],
                         columns=rr.Scalars.columns(scalars=block.reshape(-1)).partition(
                             np.full(len(rows), block.shape[1])))


def _log_events(rec: rr.RecordingStream, events: list[dict[str, Any]]) -> None:
    if not events:
        return
    text = [f"{ev['kind']}: {ev.get('detail', '')}" for ev in events]
    level = [EVENT_LEVELS.get(str(ev["kind"]), "INFO") for ev in events]
    rec.send_columns("events", indexes=[time_column(np.array([ev["time_s"] for ev in events]))],
                     columns=rr.TextLog.columns(text=text, level=level))


def to_nanoseconds(t: np.ndarray) -> np.ndarray:
    """Simulated time (s) as int64 nanoseconds, rounded (not truncated)."""
    return np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def time_column(t: np.ndarray) -> rr.TimeColumn:
    """The "sim_time" index for times `t` (s), exact in nanoseconds.

    Rerun reads plain numbers given as `duration` as seconds (floats truncate to whole ns), so
    the nanoseconds are handed over as numpy timedelta64[ns].
    """
    return rr.TimeColumn(TIMELINE, duration=to_nanoseconds(t).astype("timedelta64[ns]"))


def write_recording(result: RunLike, path: str | Path, rate_hz: float | None = None, *,
                    exaggeration: float = GAP_EXAGGERATION) -> Path:
    """Write the run as a Rerun .rrd file at `path`, atomically; returns the path.

    `rate_hz` (Hz) decimates the recorded samples on request; None keeps every sample.
    `exaggeration` scales the drawn gaps and suspended motion in the 3D view only.
    """
    ts = result.timeseries
    t = np.asarray(ts["t"], dtype=np.float64)
    rows = sample_indices(t, rate_hz)
    path = Path(path)
    with staged_file(path) as tmp:
        rec = rr.RecordingStream("maglev_twin")
        rec.save(tmp, default_blueprint=default_blueprint(exaggeration))
        rec.send_recording_name(scenario_name(result))
        times = time_column(t[rows])
        rec.log("description", rr.TextDocument(
            _describe(result, exaggeration, rate_hz, len(t), len(rows)),
            media_type=rr.MediaType.MARKDOWN), static=True)
        _log_scene(rec, result, exaggeration, rows, times)
        _log_signals(rec, result, rows, times)
        _log_events(rec, list(result.summary.get("events", [])))
        rec.flush()
        rec.disconnect()
    return path


# ---- comparison recording (maglev-twin compare --rrd): the twin run and the linear model's
# prediction on the same panels

LINEAR_SUFFIX = "/linear"
"""Child entity of each signal that holds the linear prediction: every signal panel's origin
covers its children, so both curves share a panel."""


def write_comparison_recording(result: RunLike, linear: Mapping[str, np.ndarray],
                               path: str | Path, rate_hz: float | None = None, *,
                               exaggeration: float = GAP_EXAGGERATION,
                               note: str = "") -> Path:
    """The run's recording (as write_recording) plus the linear model's prediction `linear`
    (time series with the run's keys and times) under `<signal>/linear`, same panels."""
    ts = result.timeseries
    t = np.asarray(ts["t"], dtype=np.float64)
    if len(linear["t"]) != len(t) or not np.allclose(linear["t"], t):
        raise ValueError("linear prediction must be sampled at the run's times")
    rows = sample_indices(t, rate_hz)
    path = Path(path)
    with staged_file(path) as tmp:
        rec = rr.RecordingStream("maglev_twin")
        rec.save(tmp, default_blueprint=default_blueprint(exaggeration))
        rec.send_recording_name(f"{scenario_name(result)}: twin vs linear")
        times = time_column(t[rows])
        text = _describe(result, exaggeration, rate_hz, len(t), len(rows))
        text += (f"\n## Twin against the linear model\nEach signal panel also shows the linear "
                 f"model's prediction from the same initial state and loads, as the child entity "
                 f"`<signal>{LINEAR_SUFFIX}` (names end in `linear`); the linear model has no "
                 f"travel DOF, so its x is not drawn (NaN).\n{note}\n")
        rec.log("description", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN),
                static=True)
        _log_scene(rec, result, exaggeration, rows, times)
        _log_signals(rec, result, rows, times)
        _log_signals(rec, result, rows, times, ts=linear, suffix=LINEAR_SUFFIX, tag=" linear")
        _log_events(rec, list(result.summary.get("events", [])))
        rec.flush()
        rec.disconnect()
    return path
