"""Rerun recording of one run: the table in 3D and every signal on one simulated-time timeline.

The file holds one timeline, "sim_time" (integer nanoseconds of simulated time), a default
blueprint (3D view, event log, signal panels) and a description document. Every signal is
sent as columns, in the unit of its SIGNALS entry (gaps and suspended motion in µm and µrad,
x travel in mm, the rest SI), at RECORDING_RATE_HZ unless another rate is asked for; the
description says which. Fault and power signals and their panels are there only for runs with
faults.

3D scene (entity "world", origin at the nominal levitated CoM with x = 0): the suspended
motion (y, z, alpha, beta, omega) and the gaps are drawn `exaggeration` times larger than
they are, so 0.3 mm gaps become visible; the x travel is drawn at true scale.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..model.geometry import build_geometry
from ..model.parameters import CHANNELS, LATERAL, VERTICAL, Parameters
from .files import staged_file

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

TIMELINE = "sim_time"
GAP_EXAGGERATION = 100.0
"""Default drawing scale of suspended motion and gaps in the 3D view (dimensionless)."""

RECORDING_RATE_HZ = 12_500.0
"""Default recorded sample rate (Hz of simulated time). The oscillating modes of Table 1 are
heave 2.94 kHz, roll 2.74 kHz and lateral 2.17 kHz (gain set B): 12.5 kHz keeps 4.2 samples a
heave period and puts the Nyquist frequency (6.25 kHz) above all of them, at about 5.6 MB per
simulated second (20 kHz would take 8.5). It is every 8th sample of the default 100 kHz log:
the first sample of each 1/rate interval is kept, no filtering."""


@dataclass(frozen=True)
class Signal:
    """One time-series entity: which time series, which columns, in which unit."""

    key: str
    """Key in timeseries.npz (SI units)."""
    unit: str
    """Unit recorded."""
    scale: float
    """Recorded value = scale x SI value."""
    columns: tuple[str, ...] | None
    """Columns shown (pose_names or the key itself), or None for the six channels."""
    title: str
    """Panel title (the unit is appended)."""
    panel: str | None = None
    """Entity path of the panel that shows it, if not its own."""
    faults_only: bool = False
    """Recorded (and given a panel) only for runs with faults."""


SIGNALS: dict[str, Signal] = {
    "signals/gap_magnet": Signal("gap_magnet", "µm", 1e6, None, "Gap at magnets"),
    "signals/gap_sensor": Signal("gap_sensor", "µm", 1e6, None, "Gap at sensors"),
    "signals/gap_read": Signal("gap_read", "µm", 1e6, None, "Gap as the sensors read it",
                               faults_only=True),
    "signals/sensor_voltage": Signal("sensor_voltage", "V", 1.0, None, "Sensor voltage"),
    "signals/controller_output": Signal("controller_output", "V", 1.0, None,
                                        "Controller output"),
    "signals/current": Signal("current", "A", 1.0, None, "Control current"),
    "signals/force": Signal("force", "N", 1.0, None, "Pair force"),
    "signals/pose/translation": Signal("pose", "µm", 1e6, ("y", "z"),
                                       "Suspended translation y, z"),
    "signals/pose/rotation": Signal("pose", "µrad", 1e6, ("alpha", "beta", "omega"),
                                    "Rotation alpha, beta, omega"),
    "signals/x_travel/x": Signal("pose", "mm", 1e3, ("x",), "x travel against its reference",
                                 panel="signals/x_travel"),
    "signals/x_travel/x_reference": Signal("x_reference", "mm", 1e3, ("x_reference",),
                                           "x reference", panel="signals/x_travel"),
    "signals/motor_force": Signal("motor_force", "N", 1.0, ("motor_force",),
                                  "Linear motor force"),
    "signals/fault_active": Signal("fault_active", "1", 1.0, None,
                                   "Fault active per channel (1 = yes)", faults_only=True),
    "signals/power_on": Signal("power_on", "1", 1.0, ("power_on",), "Power on (1 = yes)",
                               faults_only=True),
}
"""Every time-series entity and what it holds."""

PANEL_TABS: tuple[tuple[str, ...], ...] = (
    ("signals/gap_magnet", "signals/gap_sensor", "signals/gap_read", "signals/sensor_voltage"),
    ("signals/current", "signals/controller_output"),
    ("signals/force", "signals/motor_force"),
    ("signals/x_travel", "signals/pose/translation", "signals/pose/rotation"),
    ("signals/fault_active", "signals/power_on"),
)
"""The signal panels (entity path of each view's origin), one row of tabs per tuple."""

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


def signal_columns(signal: Signal, ts: Mapping[str, np.ndarray]) -> np.ndarray:
    """The (n, k) block one entity records: its columns of its time series, in its unit."""
    data = np.asarray(ts[signal.key], dtype=np.float64)
    if data.ndim == 1:
        data = data[:, None]
    elif signal.columns is not None:
        labels = [str(s) for s in ts["pose_names"]]
        data = data[:, [labels.index(name) for name in signal.columns]]
    return data * signal.scale


def has_faults(result: RunLike) -> bool:
    """True if the run's scenario has fault events (summary.json `faults`)."""
    return bool(result.summary.get("faults"))


def recorded_signals(result: RunLike) -> dict[str, Signal]:
    """The SIGNALS this run records: the fault and power ones only if it has faults."""
    faults = has_faults(result)
    return {path: sig for path, sig in SIGNALS.items() if faults or not sig.faults_only}


def sample_indices(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the samples recorded: the first sample in each 1/rate_hz interval (all of
    them for rate_hz = inf or any rate at or above the logging rate)."""
    if math.isnan(rate_hz) or rate_hz <= 0.0:
        raise ValueError(f"rate_hz: must be a positive number, got {rate_hz!r}")
    if math.isinf(rate_hz):
        return np.arange(len(t))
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


def _describe(result: RunLike, exaggeration: float, rate_hz: float, n_total: int,
              n_kept: int) -> str:
    p = result.params
    gains = p.control.channel_gains()
    rows = "\n".join(f"| {c} | {g.kp:g} | {g.ki:g} | {g.kd:g} | {g.td:g} |"
                     for c, g in zip(CHANNELS, gains, strict=True))
    signals = "\n".join(f"| `{path}` | `{sig.key}`{_columns_text(sig)} | {sig.unit} |"
                        for path, sig in recorded_signals(result).items())
    sampling = (f"all {n_total} samples of the run" if n_kept == n_total else
                f"thinned to {rate_hz:g} Hz: {n_kept} of {n_total} samples")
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

## Signals (the run's time series, in the unit given)
| entity | time series | unit |
|---|---|---|
{signals}

## Gains (PID, per channel)
| channel | Kp (V/V) | Ki (1/s) | Kd (s) | Td (s) |
|---|---|---|---|---|
{rows}
"""


def _columns_text(signal: Signal) -> str:
    return "" if signal.columns is None or signal.columns == (signal.key,) else (
        " (" + ", ".join(signal.columns) + ")")


def default_blueprint(exaggeration: float, faults: bool = False) -> rrb.Blueprint:
    """3D view and event log on the left, rows of tabbed signal panels (PANEL_TABS) on the
    right; the fault and power panels only if `faults`."""
    import rerun.blueprint as rrb

    titles: dict[str, str] = {}
    for path, sig in SIGNALS.items():
        if faults or not sig.faults_only:
            titles.setdefault(sig.panel or path, f"{sig.title} ({sig.unit})")
    rows = [rrb.Tabs(*[rrb.TimeSeriesView(origin=origin, name=titles[origin])
                       for origin in tabs if origin in titles])
            for tabs in PANEL_TABS if any(origin in titles for origin in tabs)]
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name=f"Table (gaps and suspended motion x"
                                                f"{exaggeration:g})"),
        rrb.Tabs(rrb.TextLogView(origin="events", name="Events"),
                 rrb.TextDocumentView(origin="description", name="About this run")),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Vertical(*rows), column_shares=[1, 1]),
                         rrb.TimePanel(state="expanded"), collapse_panels=False)


def _log_scene(rec: rr.RecordingStream, result: RunLike, exaggeration: float,
               rows: np.ndarray, times: rr.TimeColumn) -> None:
    import rerun as rr
    from scipy.spatial.transform import Rotation

    from ..sim.mjcf import RAIL_HALF_LENGTH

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
    """Every recorded signal (recorded_signals) of `ts` at path + suffix, names + tag.

    Default: the run's own time series, all of them (a missing key is an error); a given `ts`
    (a prediction) may hold only some of the keys, and blocks it leaves NaN are skipped.
    """
    import rerun as rr

    partial = ts is not None
    ts = result.timeseries if ts is None else ts
    for base, sig in recorded_signals(result).items():
        if partial and sig.key not in ts:
            continue
        block = signal_columns(sig, ts)[rows]
        if partial and not np.isfinite(block).any():
            continue
        path = base + suffix
        labels = sig.columns if sig.columns is not None else CHANNELS
        rec.log(path, rr.SeriesLines(names=[f"{s}{tag} ({sig.unit})" for s in labels]),
                static=True)
        rec.send_columns(path, indexes=[times],
                         columns=rr.Scalars.columns(scalars=block.reshape(-1)).partition(
                             np.full(len(rows), block.shape[1])))


def _log_events(rec: rr.RecordingStream, events: list[dict[str, Any]]) -> None:
    import rerun as rr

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
    import rerun as rr

    return rr.TimeColumn(TIMELINE, duration=to_nanoseconds(t).astype("timedelta64[ns]"))


def _open(path: Path, result: RunLike, exaggeration: float, name: str) -> rr.RecordingStream:
    """A recording stream saving to `path` with the default blueprint, named `name`."""
    import rerun as rr

    rec = rr.RecordingStream("maglev_twin")
    rec.save(path, default_blueprint=default_blueprint(exaggeration, has_faults(result)))
    rec.send_recording_name(name)
    return rec


def write_recording(result: RunLike, path: str | Path, rate_hz: float | None = None, *,
                    exaggeration: float = GAP_EXAGGERATION) -> Path:
    """Write the run as a Rerun .rrd file at `path`, atomically; returns the path.

    `rate_hz`: samples recorded per simulated second (Hz); None is RECORDING_RATE_HZ, inf
    (or any rate at or above the logging rate) keeps every logged sample.
    `exaggeration` scales the drawn gaps and suspended motion in the 3D view only.
    """
    import rerun as rr

    ts = result.timeseries
    t = np.asarray(ts["t"], dtype=np.float64)
    rate_hz = RECORDING_RATE_HZ if rate_hz is None else rate_hz
    rows = sample_indices(t, rate_hz)
    path = Path(path)
    with staged_file(path) as tmp:
        rec = _open(tmp, result, exaggeration, scenario_name(result))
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


def _overlay_recording(result: RunLike, other: Mapping[str, np.ndarray], path: str | Path,
                       rate_hz: float, exaggeration: float, title: str, heading: str,
                       suffix: str, tag: str) -> Path:
    """The run's recording at `rate_hz` plus the signals of `other` (the run's keys and
    times) as child entities `<signal><suffix>` on the same panels; `heading` (Markdown) is
    appended to the description."""
    import rerun as rr

    t = np.asarray(result.timeseries["t"], dtype=np.float64)
    if len(other["t"]) != len(t) or not np.allclose(other["t"], t):
        raise ValueError(f"the{tag} signals must be sampled at the run's times")
    rows = sample_indices(t, rate_hz)
    path = Path(path)
    with staged_file(path) as tmp:
        rec = _open(tmp, result, exaggeration, f"{scenario_name(result)}: {title}")
        times = time_column(t[rows])
        text = _describe(result, exaggeration, rate_hz, len(t), len(rows)) + heading
        rec.log("description", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN),
                static=True)
        _log_scene(rec, result, exaggeration, rows, times)
        _log_signals(rec, result, rows, times)
        _log_signals(rec, result, rows, times, ts=other, suffix=suffix, tag=tag)
        _log_events(rec, list(result.summary.get("events", [])))
        rec.flush()
        rec.disconnect()
    return path


def write_comparison_recording(result: RunLike, linear: Mapping[str, np.ndarray],
                               path: str | Path, rate_hz: float | None = None, *,
                               exaggeration: float = GAP_EXAGGERATION,
                               note: str = "") -> Path:
    """The run's recording (as write_recording, same `rate_hz`) plus the linear model's
    prediction `linear` (time series with the run's keys and times) under `<signal>/linear`,
    same panels."""
    return _overlay_recording(
        result, linear, path, RECORDING_RATE_HZ if rate_hz is None else rate_hz, exaggeration,
        "twin vs linear",
        f"\n## Twin against the linear model\nEach signal panel also shows the linear model's "
        f"prediction from the same initial state and loads, as the child entity "
        f"`<signal>{LINEAR_SUFFIX}` (names end in `linear`); the linear model has no travel "
        f"DOF, so its x is not drawn (NaN).\n{note}\n", LINEAR_SUFFIX, " linear")


# ---- identification recording (maglev-twin identify --rrd): the calibrated twin and the
# measured signals on the same panels

MEASURED_SUFFIX = "/measured"
"""Child entity of each signal that holds the measurement (same panel as the twin's)."""


def write_identification_recording(result: RunLike, measured: Mapping[str, np.ndarray],
                                   path: str | Path, *, note: str = "") -> Path:
    """The calibrated run's recording (every logged sample) plus the measured signals
    `measured` (time-series keys of the run, at the run's times, NaN where not measured)
    under `<signal>/measured`, same panels."""
    return _overlay_recording(
        result, measured, path, math.inf, GAP_EXAGGERATION, "calibrated twin vs measured",
        f"\n## Calibrated twin against the measurement\nEach measured signal is the child "
        f"entity `<signal>{MEASURED_SUFFIX}` of the twin's signal (names end in `measured`), "
        f"on the same panel.\n{note}\n", MEASURED_SUFFIX, " measured")
