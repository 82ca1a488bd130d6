"""Faults: timed sensor, amplifier, power and payload events, turned into one step schedule.

A fault is a ``[[events]]`` entry of a scenario (validated here, see :func:`check_fault_event`)
that changes the machine from its start step to its end step (``time + duration``; no duration
means to the end of the run). Kinds, their value and what they model:

- ``sensor_dropout`` (channel; value "zero" | "last", default "zero"): the sensor's output
  drops out. "zero": it reads 0 V, which in this model (U_s = A_s u) reads as the nominal gap;
  "last": it holds its last reading.
- ``sensor_stuck`` (channel; value = the displacement it reads, m, or omitted: frozen at its
  last reading).
- ``sensor_bias`` (channel; value = offset b, m of displacement): the sensor reads u + b (a
  voltage offset of A_s b). The integrators drive the reading to zero, so a heave-symmetric
  bias on z1..z4 sinks the table by b (every magnet gap grows by b).
- ``sensor_noise`` (channel; value = RMS, m; ``seed``): white Gaussian noise added to the
  reading, a fresh sample every physics step (so its bandwidth is 1/(2 dt)), before the
  sensor lag. The sequence is drawn once per run from numpy's ``default_rng(seed)`` (one
  standard-normal block per event, steps x channels) and handed to both step paths.
- ``amplifier_fail`` (channel; no value): the pair is dead: both coils carry 0 A, so the pair
  force is 0 under either force law. The amplifier state is held at 0 (on clearing, the current
  restarts from 0 through the amplifier lag); the controller keeps running.
- ``amplifier_gain`` (channel; value = factor g >= 0 on A_a): the current loop's gain,
  T_a di/dt = g A_a U_out - i: it scales the commanded target of the first-order lag (not the
  delivered current), so the current limits stay where they are. Exact ZOH and step-mean
  matrices of the faulted channel are computed once per event.
- ``current_limit`` (channel; value = new |i| limit L, A > 0): the amplifier's saturation
  limit; the pair's own limit (coil currents >= 0) still applies: [max(-L, -(I0 + i_w)),
  min(L, I0 - i_w)]. Conditional integration uses the new limits.
- ``power_loss`` (no channel, no value) and ``power_restore``: all coils of all pairs carry
  0 A, so every pair force is set to 0 explicitly (the linear law F = k_i (i_w + i) + k_s u
  holds only about the biased operating point; with no bias there is no force). The controller
  electronics keep running (as on a separate supply); their outputs do nothing, and the
  amplifier states are held at 0, so on restore the currents start from 0. Integrator windup
  during the outage is bounded by the conditional-integration clamp (the command sits far
  past the limit with the table on the pads, so the integrators freeze). A power_loss with a
  duration restores power at its end.
- ``payload`` (no channel; value = [mass kg, x, y, z m] in the table frame, origin at the
  unloaded CoM; a negative mass removes mass): a point mass added to the table body. Its mass,
  CoM, inertia and principal frame are changed in the MjModel (mj_setConst recomputes the
  derived constants; the changed model bytes are copied in at the event step by both step
  paths). A twin with payload events gets its own copy of the model. The controller's weight
  feed-forward i_w stays at the nominal value (a real machine does not know the payload), so
  the integrators pick the extra weight up. With a duration the payload is removed again.

Overlapping faults combine by the rules of :func:`fault_state`; when an event ends, the state
is again the one the events still active make (nominal when none is).
"""

from __future__ import annotations

import copy
import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from ..model.parameters import CHANNELS, LATERAL, VERTICAL, ParameterError, Parameters, check_value

if TYPE_CHECKING:
    from ..io.scenario import Event

FAULT_UNITS: dict[str, str] = {
    "sensor_dropout": "", "sensor_stuck": "m", "sensor_bias": "m", "sensor_noise": "m RMS",
    "amplifier_fail": "", "amplifier_gain": "x A_a", "current_limit": "A",
    "power_loss": "", "power_restore": "", "payload": "kg, m",
}
FAULT_KINDS = tuple(FAULT_UNITS)
CHANNEL_KINDS = ("sensor_dropout", "sensor_stuck", "sensor_bias", "sensor_noise",
                 "amplifier_fail", "amplifier_gain", "current_limit")
CHANNEL_GROUPS: dict[str, tuple[int, ...]] = {
    **{c: (k,) for k, c in enumerate(CHANNELS)},
    "vertical": tuple(range(len(CHANNELS)))[VERTICAL],
    "lateral": tuple(range(len(CHANNELS)))[LATERAL], "all": tuple(range(len(CHANNELS))),
}

S_NORMAL, S_VALUE, S_HOLD = 0, 1, 2
"""Sensor modes (kernel.S_*): read the displacement, report a fixed value, hold a reading."""


def _suggest(name: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean '{close[0]}'?)" if close else f" (valid: {', '.join(options)})"


def _channels(key: str, raw: Any) -> tuple[int, ...]:
    names = raw if isinstance(raw, list) else [raw]
    if not names:
        raise ParameterError(f"{key}: expected a channel name or a list of them, got []")
    out: list[int] = []
    for name in names:
        if not isinstance(name, str) or name not in CHANNEL_GROUPS:
            raise ParameterError(f"{key}: unknown channel {name!r}"
                                 f"{_suggest(str(name), tuple(CHANNEL_GROUPS))}")
        out += [k for k in CHANNEL_GROUPS[name] if k not in out]
    return tuple(sorted(out))


def check_fault_event(key: str, kind: str, item: Mapping[str, Any], duration: float | None
                      ) -> tuple[tuple[float, ...], tuple[int, ...], str, int]:
    """(value, channels, mode, seed) of fault event `item` (at `key`), or ParameterError."""
    if kind in CHANNEL_KINDS:
        if "channel" not in item:
            raise ParameterError(f"{key}.channel: missing (z1..z4, y1, y2, vertical, lateral, "
                                 f"all or a list)")
        channels = _channels(f"{key}.channel", item["channel"])
    else:
        if "channel" in item:
            raise ParameterError(f"{key}.channel: not used by kind {kind!r}")
        channels = ()
    if "seed" in item and kind != "sensor_noise":
        raise ParameterError(f"{key}.seed: only for kind 'sensor_noise'")
    seed = item.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ParameterError(f"{key}.seed: expected an integer >= 0, got {seed!r}")
    if kind == "power_restore" and duration is not None:
        raise ParameterError(f"{key}.duration: not used by kind 'power_restore'")
    vkey = f"{key}.value"
    has = "value" in item
    raw = item.get("value")
    mode = ""
    value: tuple[float, ...] = ()
    if kind in ("amplifier_fail", "power_loss", "power_restore"):
        if has:
            raise ParameterError(f"{vkey}: not used by kind {kind!r}")
    elif kind == "sensor_dropout":
        mode = "zero" if raw is None else raw
        if mode not in ("zero", "last"):
            raise ParameterError(f"{vkey}: expected \"zero\" or \"last\", got {raw!r}")
    elif kind == "sensor_stuck":
        mode = "last" if raw is None else "value"
        value = () if raw is None else (_number(vkey, raw, "finite", "m"),)
    elif kind == "payload":
        if not has:
            raise ParameterError(f"{vkey}: missing ([mass kg, x, y, z m] in the table frame)")
        if not isinstance(raw, list) or len(raw) != 4:
            raise ParameterError(f"{vkey}: expected [mass kg, x, y, z m], got {raw!r}")
        value = tuple(check_value(f"{vkey}[{k}]", v, "finite") for k, v in enumerate(raw))
        if value[0] == 0.0:
            raise ParameterError(f"{vkey}[0]: payload mass must not be 0")
    else:
        if not has:
            raise ParameterError(f"{vkey}: missing ({FAULT_UNITS[kind]})")
        check = {"sensor_bias": "finite", "sensor_noise": "nonneg", "amplifier_gain": "nonneg",
                 "current_limit": "positive"}[kind]
        value = (_number(vkey, raw, check, FAULT_UNITS[kind]),)
    return value, channels, mode, seed


def _number(key: str, raw: Any, check: str, unit: str) -> float:
    if isinstance(raw, list):
        raise ParameterError(f"{key}: expected a number ({unit}), got {raw!r}")
    return check_value(key, raw, check)


# ---- payload: mass properties


def loaded_body(p: Parameters, payloads: Sequence[tuple[float, ...]]
                ) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass kg, CoM in the table frame m, inertia tensor about that CoM kg m^2) of the table
    with point masses `payloads` ([m, x, y, z] in the table frame) added."""
    t = p.table
    mass = t.mass
    first = np.zeros(3)
    inertia = np.diag([t.inertia_x, t.inertia_y, t.inertia_z])
    points = [(mp, np.asarray(r, dtype=float)) for mp, *r in payloads]
    for mp, r in points:
        mass += mp
        first += mp * r
    com = first / mass
    # parallel-axis: the table's own inertia about its CoM (origin), then each point mass
    d = -com
    inertia = inertia + t.mass * (d @ d * np.eye(3) - np.outer(d, d))
    for mp, r in points:
        e = r - com
        inertia = inertia + mp * (e @ e * np.eye(3) - np.outer(e, e))
    return mass, com, inertia


def check_payloads(events: Sequence[Event], p: Parameters) -> None:
    """The loaded table must keep a positive mass and a positive-definite inertia throughout."""
    if not any(e.kind == "payload" for e in events):
        return
    for n, (step_time, loads) in enumerate(_payload_states(events, 1.0)):
        if n == 0:
            continue
        mass, _, inertia = loaded_body(p, loads)
        if mass <= 0.0 or np.linalg.eigvalsh(inertia).min() <= 0.0:
            raise ParameterError(f"events: payload at t = {step_time:g} s leaves the table with "
                                 f"mass {mass:g} kg or a non-positive inertia")


def _payload_states(events: Sequence[Event], dt: float
                    ) -> list[tuple[float, list[tuple[float, ...]]]]:
    """[(time or step, the payloads carried from then on)], starting with the nominal (empty)."""
    edges: list[tuple[float, int, tuple[float, ...], bool]] = []
    for n, e in enumerate(events):
        if e.kind != "payload":
            continue
        edges.append((_at(e.time, dt), n, e.value, True))
        if e.duration is not None:
            edges.append((_at(e.time + e.duration, dt), n, e.value, False))
    edges.sort(key=lambda x: (x[0], x[1]))
    loads: dict[int, tuple[float, ...]] = {}
    states: list[tuple[float, list[tuple[float, ...]]]] = [(0.0, [])]
    for when, n, value, on in edges:
        if on:
            loads[n] = value
        else:
            loads.pop(n, None)
        states.append((when, list(loads.values())))
    return states


def _at(t: float, dt: float) -> float:
    return float(round(t / dt)) if dt != 1.0 else t


def payload_model(model: mujoco.MjModel, body: int, p: Parameters,
                  loads: Sequence[tuple[float, ...]]) -> mujoco.MjModel:
    """A copy of `model` with the table body carrying `loads`, derived constants recomputed."""
    mass, com, inertia = loaded_body(p, loads)
    w, v = np.linalg.eigh(inertia)
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(v).reshape(-1))
    out = copy.deepcopy(model)
    out.body_mass[body] = mass
    out.body_ipos[body] = com + np.array([0.0, 0.0, p.geometry.delta])  # table -> body frame
    out.body_inertia[body] = w
    out.body_iquat[body] = quat
    mujoco.mj_setConst(out, mujoco.MjData(out))
    return out


# ---- the schedule

@dataclass
class FaultSchedule:
    """A scenario's faults as the fault state in force over each interval of steps.

    The state from ``steps[j]`` on is ``power_on[j]``, ``amp_variant[j]`` (index into
    ``amp_variants``, the amplifier-gain vectors A/V of the run; 0 = nominal) and per channel
    ``sensor_mode``, ``sensor_value``, ``sensor_bias`` (m), ``hold_event`` (which event's
    held reading a holding sensor reports), ``dead``, ``low``/``high`` (A), ``active`` (a sensor,
    amplifier or limit fault on the channel). Every field comes from the set of events active
    in the interval by the rules of :func:`fault_state`, so physics, flags and summary agree.
    Noise events are drawn block by block (:meth:`noise_block`); payloads are model variants
    patched in at their steps.
    """

    steps: np.ndarray
    power_on: np.ndarray
    amp_variant: np.ndarray
    sensor_mode: np.ndarray
    sensor_value: np.ndarray
    sensor_bias: np.ndarray
    hold_event: np.ndarray
    dead: np.ndarray
    low: np.ndarray
    high: np.ndarray
    active: np.ndarray
    amp_variants: list[np.ndarray]
    noise_events: list[tuple[int, int, tuple[int, ...], float, int]]
    payload_steps: list[tuple[int, int]]
    variants: list[mujoco.MjModel]
    fields: list[str]
    records: list[dict[str, Any]] = field(default_factory=list)
    n_hold_events: int = 0

    def index_at(self, steps: np.ndarray) -> np.ndarray:
        """Index of the state in force at each of `steps`."""
        return np.searchsorted(self.steps, steps, side="right") - 1

    def rows(self, steps_at_rows: np.ndarray) -> dict[str, np.ndarray]:
        """fault_active (n, 6), power_on (n,) and the current limits low/high (n, 6) in
        force at each logged step."""
        j = self.index_at(steps_at_rows)
        return {"fault_active": self.active[j], "power_on": self.power_on[j].astype(bool),
                "low": self.low[j], "high": self.high[j]}

    def noise_block(self, start: int, stop: int) -> np.ndarray:
        """The noise (m) added to the readings of steps start..stop-1, (stop - start, 6).

        Each event's sequence is numpy's default_rng(seed) standard normals, one row per step
        of the event, drawn in order; a block continues each event's stream where the previous
        block left it, so the sum over blocks is the same as one draw.
        """
        out = np.zeros((stop - start, len(CHANNELS)))
        for n, (on, off, chans, rms, seed) in enumerate(self.noise_events):
            lo, hi = max(on, start), min(off, stop)
            if hi <= lo:
                continue
            rng = self._rngs.setdefault(n, (np.random.default_rng(seed), [on]))
            gen, drawn = rng
            if drawn[0] < lo:  # skipped steps (not expected: blocks are contiguous)
                gen.standard_normal((lo - drawn[0], len(chans)))
            z = gen.standard_normal((hi - lo, len(chans)))
            drawn[0] = hi
            out[lo - start:hi - start][:, list(chans)] += rms * z
        return out

    def __post_init__(self) -> None:
        self._rngs: dict[int, tuple[np.random.Generator, list[int]]] = {}


def _step(t: float, dt: float) -> int:
    return round(t / dt)


def _end_step(e: Event, dt: float, steps: int, restores: Sequence[int]) -> int:
    """Last step (exclusive) of event e: its duration, or the end of the run; a power loss
    also ends at the first power_restore after its start."""
    on = _step(e.time, dt)
    off = steps + 1 if e.duration is None else _step(e.time + e.duration, dt)
    if e.kind == "power_loss":
        off = min([off, *[r for r in restores if r > on]])
    return max(off, on)


def fault_state(active: Sequence[tuple[int, Event]], nominal: tuple[np.ndarray, np.ndarray],
                amp_gain: float, offsets: np.ndarray | None = None) -> dict[str, Any]:
    """The machine's fault state while the events `active` ((index, event), in start order)
    are in force. Rules for overlapping faults:

    - power: off while any power_loss is active (a power_restore ends every earlier loss);
    - amplifier_fail: the pair is dead while any is active on it;
    - amplifier_gain: the active factors on a channel multiply;
    - current_limit: the tightest active limit applies (with the pair's own limits);
    - sensor_dropout / sensor_stuck: the most recently started active one decides the reading;
      when it ends, the next most recent active one takes over again (a holding sensor reports
      the reading it held when its own event began);
    - sensor_bias: active biases add, to the sensors' own `offsets` (m; the parameters'
      electronics.sensor_offset, default none); sensor_noise: active noises add.
    """
    n = len(CHANNELS)
    low0, high0 = nominal
    state: dict[str, Any] = {
        "power_on": 1, "gain": np.full(n, amp_gain), "sensor_mode": np.zeros(n, np.int64),
        "sensor_value": np.zeros(n),
        "sensor_bias": np.zeros(n) if offsets is None else np.array(offsets, dtype=float),
        "hold_event": np.full(n, -1, np.int64), "dead": np.zeros(n, np.int64),
        "low": low0.astype(float).copy(), "high": high0.astype(float).copy(),
        "active": np.zeros(n, bool)}
    for idx, e in active:
        if e.kind == "power_loss":
            state["power_on"] = 0
        for k in e.channels:
            state["active"][k] = True
            if e.kind == "amplifier_fail":
                state["dead"][k] = 1
            elif e.kind == "amplifier_gain":
                state["gain"][k] *= e.value[0]
            elif e.kind == "current_limit":
                state["low"][k] = max(state["low"][k], -e.value[0])
                state["high"][k] = min(state["high"][k], e.value[0])
            elif e.kind == "sensor_bias":
                state["sensor_bias"][k] += e.value[0]
            elif e.kind == "sensor_dropout":
                hold = e.mode == "last"
                state["sensor_mode"][k] = S_HOLD if hold else S_VALUE
                state["sensor_value"][k] = 0.0
                state["hold_event"][k] = idx if hold else -1
            elif e.kind == "sensor_stuck":
                hold = e.mode != "value"
                state["sensor_mode"][k] = S_HOLD if hold else S_VALUE
                state["sensor_value"][k] = 0.0 if hold else e.value[0]
                state["hold_event"][k] = idx if hold else -1
    return state


def build_schedule(events: Sequence[Event], p: Parameters, dt: float, steps: int,
                   model: mujoco.MjModel, body: int) -> FaultSchedule:
    """The fault schedule of `events` over `steps` physics steps of dt (s)."""
    faults = [(n, e) for n, e in enumerate(events) if e.kind in FAULT_KINDS]
    nominal = p.current_limits()
    restores = sorted(_step(e.time, dt) for _, e in faults if e.kind == "power_restore")
    spans = [(n, e, _step(e.time, dt), _end_step(e, dt, steps, restores))
             for n, e in faults if e.kind not in ("power_restore", "payload")]
    edges = sorted({0, *(s for _, _, a, b in spans for s in (a, b) if s < steps)})
    amp_variants: list[np.ndarray] = [np.full(len(CHANNELS), p.electronics.amplifier_gain)]
    rows: dict[str, list[Any]] = {k: [] for k in (
        "power_on", "amp_variant", "sensor_mode", "sensor_value", "sensor_bias", "hold_event",
        "dead", "low", "high", "active")}
    for s in edges:
        active = sorted(((n, e) for n, e, a, b in spans if a <= s < b),
                        key=lambda x: (x[1].time, x[0]))
        st = fault_state(active, nominal, p.electronics.amplifier_gain,
                         p.electronics.sensor_offsets)
        for j, g in enumerate(amp_variants):
            if np.array_equal(g, st["gain"]):
                variant = j
                break
        else:
            amp_variants.append(st["gain"])
            variant = len(amp_variants) - 1
        rows["amp_variant"].append(variant)
        for key in rows:
            if key != "amp_variant":
                rows[key].append(st[key])
    records = []
    for _, e in faults:
        end_s = None if e.duration is None else e.time + e.duration
        if e.kind == "power_loss":  # a power_restore before its end ends it there
            on = _step(e.time, dt)
            later = [r for r in restores if r > on]
            if later and (e.duration is None or later[0] < _step(end_s, dt)):
                end_s = later[0] * dt
        rec: dict[str, Any] = {"kind": e.kind, "time_s": e.time, "end_s": end_s,
                               "channels": [CHANNELS[k] for k in e.channels],
                               "value": list(e.value) if e.value else (e.mode or None)}
        if e.kind == "sensor_noise":
            rec["seed"] = e.seed
        records.append(rec)
    noise = [(a, min(b, steps), e.channels, e.value[0], e.seed) for _, e, a, b in spans
             if e.kind == "sensor_noise" and e.value[0] > 0.0 and a < steps]
    payload_steps: list[tuple[int, int]] = []
    variants: list[mujoco.MjModel] = []
    fields: list[str] = []
    states = _payload_states(events, dt)
    if len(states) > 1:
        variants.append(copy.deepcopy(model))
        for when, loads in states[1:]:
            variants.append(payload_model(model, body, p, loads))
            if int(when) < steps:
                payload_steps.append((int(when), len(variants) - 1))
        fields = _changed_fields(variants)
    arr = {k: np.array(v) for k, v in rows.items()}
    return FaultSchedule(
        steps=np.array(edges, np.int64), power_on=arr["power_on"].astype(np.int64),
        amp_variant=arr["amp_variant"].astype(np.int64), sensor_mode=arr["sensor_mode"],
        sensor_value=arr["sensor_value"], sensor_bias=arr["sensor_bias"],
        hold_event=arr["hold_event"], dead=arr["dead"], low=arr["low"], high=arr["high"],
        active=arr["active"].astype(bool), amp_variants=amp_variants, noise_events=noise,
        payload_steps=payload_steps, variants=variants, fields=fields, records=records,
        n_hold_events=len(events))


def _changed_fields(variants: Sequence[mujoco.MjModel]) -> list[str]:
    """Names of the MjModel arrays that differ between any two variants."""
    out = []
    base = variants[0]
    for name in dir(base):
        if name.startswith("_"):
            continue
        a = getattr(base, name, None)
        if not isinstance(a, np.ndarray):
            continue
        if any(not np.array_equal(a, getattr(v, name)) for v in variants[1:]):
            out.append(name)
    return out


def copy_fields(dst: mujoco.MjModel, src: mujoco.MjModel, names: Sequence[str]) -> None:
    """Copy the named model arrays of `src` into `dst` (same shapes)."""
    for name in names:
        getattr(dst, name)[...] = getattr(src, name)


def summarize_faults(plan: FaultSchedule, t: np.ndarray, u_magnet: np.ndarray,
                     contact: np.ndarray, power_on: np.ndarray, dt: float, gap0: np.ndarray
                     ) -> list[dict[str, Any]]:
    """Fault records for summary.json; power_loss ones get touchdown time, impact speed and,
    if power came back, the re-lift and resettling times.

    The table falls once per outage: a loss that starts while an earlier one still holds the
    power off (nested in it, or starting the step the earlier one ends, so that the power
    never comes on) gets `within_outage_from_s` (the start of the outage) and no touchdown,
    fall or impact of its own; its restore, re-lift and resettling are the outage's. What
    follows an outage is its own until the power goes off again: its window runs from the
    loss to the start of the next outage after its restore (or the end of the log).
    A loss that finds the table on its pads (`on_pads_at_loss`: an earlier outage's landing
    not yet lifted off) has no fall either. Touchdown = first logged sample in contact in
    the window; fall time = touchdown minus the loss (the power goes at the loss, the table
    falls from there); impact speed = the largest downward speed of a vertical magnet point
    over the last logged interval before it
    (backward difference of u, m/s; the interval that ends in contact is already braked by
    the pads); restore = first sample with the power on again; relift = first sample after
    the restore and the touchdown with every skid free of the pads; resettle = time after the
    restore from which every |u| stays within SETTLING_BAND of the nominal gap to the window's
    end (a fall caught before touchdown resettles too).
    """
    from .summary import SETTLING_BAND

    out = []
    nested = _nested_losses(plan.records, dt)
    for n, rec in enumerate(plan.records):
        rec = dict(rec)
        if rec["kind"] == "power_loss":
            _add_outage_outcome(rec, nested[n], t, u_magnet, contact, power_on, dt,
                                SETTLING_BAND * gap0)
        out.append(rec)
    return out


def _add_outage_outcome(rec: dict[str, Any], outage: float | None, t: np.ndarray,
                        u_magnet: np.ndarray, contact: np.ndarray, power_on: np.ndarray,
                        dt: float, band: np.ndarray) -> None:
    """Add to power_loss record `rec` what its outage did (see summarize_faults); `outage`:
    the start (s) of the outage it is nested in, None if it starts one; `band` (m): each
    gap's settling band."""
    k0 = int(np.searchsorted(t, rec["time_s"] - dt / 4))
    back = np.flatnonzero(power_on[k0:]) + k0
    kr = int(back[0]) if back.size else None
    off_again = np.flatnonzero(~power_on[kr:]) + kr if kr is not None else np.empty(0, int)
    end = int(off_again[0]) if off_again.size else t.size  # the window: [k0, end)
    on_pads = bool(k0 < t.size and contact[k0])
    rec.update({"touchdown_time_s": None, "fall_time_s": None, "impact_speed_m_s": None,
                "restore_time_s": None if kr is None else float(t[kr]),
                "relift_time_s": None, "relift_delay_s": None, "resettle_time_s": None,
                "within_outage_from_s": outage, "on_pads_at_loss": on_pads})
    hits = np.flatnonzero(contact[k0:end]) + k0
    kt = int(hits[0]) if hits.size else None  # the first contact of the window
    if kt is not None and kt > 1 and outage is None and not on_pads:  # else no fall of its own
        v = (u_magnet[kt - 1, VERTICAL] - u_magnet[kt - 2, VERTICAL]) / (t[kt - 1] - t[kt - 2])
        rec["touchdown_time_s"] = float(t[kt])
        rec["fall_time_s"] = float(t[kt] - rec["time_s"])
        rec["impact_speed_m_s"] = float(max(0.0, -v.min()))
    if kr is None:
        return
    if kt is not None:
        free = np.flatnonzero(~contact[max(kr, kt):end]) + max(kr, kt)
        if not free.size:
            return  # still on the pads at the window's end: no re-lift, no resettling
        rec["relift_time_s"] = float(t[free[0]])
        rec["relift_delay_s"] = float(t[free[0]] - t[kr])
    inside = (np.abs(u_magnet[kr:end]) <= band).all(axis=1)
    if inside.size and inside[-1]:
        outside = np.flatnonzero(~inside)
        rec["resettle_time_s"] = float(t[kr + (outside[-1] + 1 if outside.size else 0)]
                                       - t[kr])


def _nested_losses(records: Sequence[Mapping[str, Any]], dt: float
                   ) -> dict[int, float | None]:
    """For each power_loss record (by index): the start (s) of the outage that already holds
    the power off when it starts, or None if the power is on then (it starts an outage). The
    power is off over the union of the losses' [time_s, end_s) intervals (end_s None: never
    restored), in steps of dt: a loss starting the step an earlier one ends continues its
    outage; of losses at one time the first listed starts the outage."""
    def step(x: float) -> float:
        return round(x / dt)

    losses = sorted((r["time_s"], j) for j, r in enumerate(records) if r["kind"] == "power_loss")
    out: dict[int, float | None] = {}
    start, end = None, -math.inf
    for t, j in losses:
        stop = records[j]["end_s"]
        stop = math.inf if stop is None else step(stop)
        if start is not None and step(t) <= end:
            out[j] = start
            end = max(end, stop)
        else:
            out[j] = None
            start, end = t, stop
    return out


def fault_event_details(e: Event) -> str:
    """One line describing a fault event (summary events, recording text log)."""
    chans = ",".join(CHANNELS[k] for k in e.channels)
    until = "to the end" if e.duration is None else f"for {e.duration:g} s"
    if e.kind == "power_loss" and e.duration is None:
        until = "until power_restore"
    what = {
        "sensor_dropout": f"sensor {chans} drops out (reads {e.mode})",
        "sensor_stuck": (f"sensor {chans} stuck at {e.value[0]:g} m" if e.value
                         else f"sensor {chans} stuck at its last reading"),
        "sensor_bias": f"sensor {chans} bias {e.value[0]:g} m" if e.value else "",
        "sensor_noise": (f"sensor {chans} noise {e.value[0]:g} m RMS, seed {e.seed}"
                         if e.value else ""),
        "amplifier_fail": f"amplifier {chans} fails (pair currents 0 A)",
        "amplifier_gain": f"amplifier {chans} gain x{e.value[0]:g}" if e.value else "",
        "current_limit": f"current limit {chans} lowered to {e.value[0]:g} A" if e.value else "",
        "power_loss": "power lost: all coils 0 A",
        "power_restore": "power restored",
        "payload": (f"payload {e.value[0]:+g} kg at ({e.value[1]:g}, {e.value[2]:g}, "
                    f"{e.value[3]:g}) m" if len(e.value) == 4 else ""),
    }[e.kind]
    return what if e.kind == "power_restore" else f"{what}, {until}"


__all__ = ["FAULT_KINDS", "FAULT_UNITS", "FaultSchedule", "build_schedule", "check_fault_event",
           "fault_state", "loaded_body", "summarize_faults"]
