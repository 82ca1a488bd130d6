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

Later events override earlier ones on the same modifier; an event's end restores that
modifier's nominal value.
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from ..model.parameters import CHANNELS, LATERAL, VERTICAL, ParameterError, Parameters, check_value

if TYPE_CHECKING:
    from ..io.scenario import Event
    from .twin import Twin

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

# schedule ops (column 1 of the change table); both step paths implement each the same way
OP_S_MODE, OP_S_BIAS, OP_A_DEAD, OP_A_GAIN, OP_LIMIT, OP_POWER = range(6)
S_NORMAL, S_VALUE, S_HOLD = 0.0, 1.0, 2.0  # sensor modes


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
class FaultPlan:
    """Everything both step paths need to apply a scenario's faults, built once per run.

    changes: (nc, 5) float64 rows [step, op, channel, a, b], in step order; gains: (ng, 31)
    rows [Ad (16), b_u (4), b_r (4), amplifier gain A/V, step-mean current row m (4), m_u,
    m_r] of one channel (DiscreteController.channel_row); noise: (nn, 6) added
    to the readings of steps noise_start .. noise_start + nn - 1; payload: (step, variant)
    with variant models (0 = nominal) and the model fields that differ between them.
    """

    changes: np.ndarray
    gains: np.ndarray
    noise: np.ndarray
    noise_start: int
    payload_steps: list[tuple[int, int]]
    variants: list[mujoco.MjModel]
    fields: list[str]
    records: list[dict[str, Any]] = field(default_factory=list)
    active: list[tuple[tuple[int, ...], int, int]] = field(default_factory=list)
    power_off: list[tuple[int, int]] = field(default_factory=list)
    limit_steps: list[tuple[int, int, float, float]] = field(default_factory=list)

    @property
    def any(self) -> bool:
        return bool(len(self.changes) or len(self.noise) or self.payload_steps)

    # -- rows for the time series and summary

    def rows(self, steps_at_rows: np.ndarray, nominal: tuple[np.ndarray, np.ndarray]
             ) -> dict[str, np.ndarray]:
        """fault_active (n, 6) bool, power_on (n,) bool and the current limits (n, 6) low/high
        in force at each logged step."""
        n = steps_at_rows.size
        active = np.zeros((n, len(CHANNELS)), dtype=bool)
        for chans, on, off in self.active:
            rows = (steps_at_rows >= on) & (steps_at_rows < off)
            active[np.ix_(rows, list(chans))] = True
        power = np.ones(n, dtype=bool)
        for on, off in self.power_off:
            power[(steps_at_rows >= on) & (steps_at_rows < off)] = False
        low = np.tile(nominal[0], (n, 1))
        high = np.tile(nominal[1], (n, 1))
        for step, k, lo, hi in self.limit_steps:  # in step order: later ones override
            rows = steps_at_rows >= step
            low[rows, k], high[rows, k] = lo, hi
        return {"fault_active": active, "power_on": power, "low": low, "high": high}


def _step(t: float, dt: float) -> int:
    return round(t / dt)


def build_plan(twin: Twin, steps: int) -> FaultPlan:
    """The fault schedule of `twin`'s scenario over `steps` physics steps."""
    sc = twin.scenario
    dt = sc.simulation.timestep
    ctl = twin.controller
    events = [e for e in sc.events if e.kind in FAULT_KINDS]
    changes: list[tuple[float, int, float, float, float, float]] = []  # (step, order, op, ...)
    gains: list[np.ndarray] = []
    nominal_gain_rows: dict[int, int] = {}
    records: list[dict[str, Any]] = []
    active: list[tuple[tuple[int, ...], int, int]] = []
    power_off: list[tuple[int, int]] = []
    limit_steps: list[tuple[int, int, float, float]] = []
    low0, high0 = twin.params.current_limits()
    noise_parts: list[tuple[int, int, tuple[int, ...], np.ndarray]] = []
    end_of_run = steps + 1
    power_lost_at: int | None = None
    order = 0

    def add(step: int, op: int, k: int, a: float = 0.0, b: float = 0.0) -> None:
        nonlocal order
        changes.append((float(step), order, float(op), float(k), a, b))
        order += 1

    def gain_row(k: int, g: float) -> int:
        if g == 1.0:
            if k not in nominal_gain_rows:
                nominal_gain_rows[k] = len(gains)
                gains.append(ctl.channel_row(k))
            return nominal_gain_rows[k]
        gains.append(ctl.channel_row(k, g))
        return len(gains) - 1

    for e in events:
        on = _step(e.time, dt)
        off = end_of_run if e.duration is None else _step(e.time + e.duration, dt)
        end_s = None if e.duration is None else e.time + e.duration
        rec: dict[str, Any] = {"kind": e.kind, "time_s": e.time, "end_s": end_s,
                               "channels": [CHANNELS[k] for k in e.channels],
                               "value": list(e.value) if e.value else (e.mode or None)}
        if e.kind == "sensor_noise":
            rec["seed"] = e.seed
        records.append(rec)
        if e.kind in CHANNEL_KINDS:
            active.append((e.channels, on, off))
        for k in e.channels:
            if e.kind == "sensor_dropout":
                add(on, OP_S_MODE, k, S_VALUE if e.mode == "zero" else S_HOLD, 0.0)
                add(off, OP_S_MODE, k, S_NORMAL, 0.0)
            elif e.kind == "sensor_stuck":
                if e.mode == "value":
                    add(on, OP_S_MODE, k, S_VALUE, e.value[0])
                else:
                    add(on, OP_S_MODE, k, S_HOLD, 0.0)
                add(off, OP_S_MODE, k, S_NORMAL, 0.0)
            elif e.kind == "sensor_bias":
                add(on, OP_S_BIAS, k, e.value[0])
                add(off, OP_S_BIAS, k, 0.0)
            elif e.kind == "amplifier_fail":
                add(on, OP_A_DEAD, k, 1.0)
                add(off, OP_A_DEAD, k, 0.0)
            elif e.kind == "amplifier_gain":
                add(on, OP_A_GAIN, k, float(gain_row(k, e.value[0])))
                add(off, OP_A_GAIN, k, float(gain_row(k, 1.0)))
            elif e.kind == "current_limit":
                lim = e.value[0]
                lo, hi = max(-lim, float(low0[k])), min(lim, float(high0[k]))
                add(on, OP_LIMIT, k, lo, hi)
                add(off, OP_LIMIT, k, float(low0[k]), float(high0[k]))
                limit_steps += [(on, k, lo, hi), (off, k, float(low0[k]), float(high0[k]))]
        if e.kind == "sensor_noise" and e.value[0] > 0.0:
            stop = min(off, steps)
            if stop > on:
                z = np.random.default_rng(e.seed).standard_normal((stop - on, len(e.channels)))
                noise_parts.append((on, stop, e.channels, e.value[0] * z))
        elif e.kind == "power_loss":
            add(on, OP_POWER, 0, 1.0)
            if e.duration is not None:
                add(off, OP_POWER, 0, 0.0)
            power_off.append((on, off))
            power_lost_at = on
        elif e.kind == "power_restore":
            add(on, OP_POWER, 0, 0.0)
            power_off = [(a, min(b, on)) if a <= on < b else (a, b) for a, b in power_off]
    del power_lost_at
    changes.sort(key=lambda c: (c[0], c[1]))
    table = np.array([[c[0], c[2], c[3], c[4], c[5]] for c in changes if c[0] < steps]
                     or np.zeros((0, 5)), dtype=float).reshape(-1, 5)
    limit_steps.sort(key=lambda x: x[0])
    if noise_parts:
        start = min(p[0] for p in noise_parts)
        stop = max(p[1] for p in noise_parts)
        noise = np.zeros((stop - start, len(CHANNELS)))
        for a, b, chans, z in noise_parts:
            noise[a - start:b - start][:, list(chans)] += z
    else:
        start, noise = 0, np.zeros((0, len(CHANNELS)))
    # payloads: a model variant per distinct load state
    payload_steps: list[tuple[int, int]] = []
    variants: list[mujoco.MjModel] = []
    fields: list[str] = []
    states = _payload_states(sc.events, dt)
    if len(states) > 1:
        base = twin._pristine if twin._pristine is not None else twin.model
        variants.append(copy.deepcopy(base))
        for when, loads in states[1:]:
            variants.append(payload_model(base, twin.body, twin.params, loads))
            if int(when) < steps:
                payload_steps.append((int(when), len(variants) - 1))
        fields = _changed_fields(variants)
    return FaultPlan(table, np.array(gains or np.zeros((0, 31))).reshape(-1, 31), noise, start,
                     payload_steps, variants, fields, records, active, power_off, limit_steps)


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


class NumpyFaults:
    """The plan applied in the numpy reference loop, operation for operation as in fast.py."""

    def __init__(self, plan: FaultPlan, twin: Twin) -> None:
        self.plan, self.twin = plan, twin
        n = len(CHANNELS)
        self.gain = np.ones(n)
        self.bias = np.zeros(n)
        self.mode = np.zeros(n)
        self.value = np.zeros(n)
        self.dead = np.zeros(n, dtype=bool)
        self.off = False
        self.last = np.zeros(n)
        self.ci = 0
        self.pi = 0

    def apply(self, n: int) -> None:
        """The schedule's changes at step n."""
        plan, ctl = self.plan, self.twin.controller
        ch = plan.changes
        while self.ci < len(ch) and ch[self.ci, 0] == n:
            _, op, k, a, b = ch[self.ci]
            k = int(k)
            if op == OP_S_MODE:
                self.mode[k], self.value[k] = a, b
            elif op == OP_S_BIAS:
                self.bias[k] = a
            elif op == OP_A_DEAD:
                self.dead[k] = a != 0.0
            elif op == OP_A_GAIN:
                ctl.set_channel_row(k, plan.gains[int(a)])
            elif op == OP_LIMIT:
                ctl.low[k], ctl.high[k] = a, b
            elif op == OP_POWER:
                self.off = a != 0.0
            self.ci += 1
        while self.pi < len(plan.payload_steps) and plan.payload_steps[self.pi][0] == n:
            copy_fields(self.twin.model, plan.variants[plan.payload_steps[self.pi][1]],
                        plan.fields)
            self.pi += 1

    def read(self, us: np.ndarray, n: int) -> np.ndarray:
        """The displacements (m) the sensors report at step n."""
        seen = self.gain * us + self.bias
        k = n - self.plan.noise_start
        if 0 <= k < len(self.plan.noise):
            seen = seen + self.plan.noise[k]
        seen = np.where(self.mode == S_VALUE, self.value,
                        np.where(self.mode == S_HOLD, self.last, seen))
        self.last = seen
        return seen

    def dead_mask(self) -> np.ndarray:
        return self.dead | self.off


def copy_fields(dst: mujoco.MjModel, src: mujoco.MjModel, names: Sequence[str]) -> None:
    """Copy the named model arrays of `src` into `dst` (same shapes)."""
    for name in names:
        getattr(dst, name)[...] = getattr(src, name)


def summarize_faults(plan: FaultPlan, t: np.ndarray, u_magnet: np.ndarray,
                     contact: np.ndarray, power_on: np.ndarray, dt: float, gap0: np.ndarray
                     ) -> list[dict[str, Any]]:
    """Fault records for summary.json; power_loss ones get touchdown time, impact speed and,
    if power came back, the re-lift time.

    Touchdown = first logged sample in contact at or after the loss; impact speed = the
    largest downward speed of a vertical magnet point over the last logged interval before it
    (backward difference of u, m/s; the interval that ends in contact is already braked by
    the pads); relift = first sample after the restore with every skid
    free of the pads; resettle = time after the restore from which every |u| stays within
    SETTLING_BAND of the nominal gap.
    """
    from .summary import SETTLING_BAND

    out = []
    for rec in plan.records:
        rec = dict(rec)
        if rec["kind"] == "power_loss":
            loss = rec["time_s"]
            k0 = int(np.searchsorted(t, loss - dt / 4))
            hits = np.flatnonzero(contact[k0:]) + k0
            rec.update({"touchdown_time_s": None, "fall_time_s": None,
                        "impact_speed_m_s": None, "restore_time_s": None,
                        "relift_time_s": None, "relift_delay_s": None,
                        "resettle_time_s": None})
            if hits.size and hits[0] > 1:
                k = int(hits[0])
                v = (u_magnet[k - 1, VERTICAL] - u_magnet[k - 2, VERTICAL]) / (
                    t[k - 1] - t[k - 2])
                rec["touchdown_time_s"] = float(t[k])
                rec["fall_time_s"] = float(t[k] - loss)
                rec["impact_speed_m_s"] = float(max(0.0, -v.min()))
            back = np.flatnonzero(power_on[k0:]) + k0
            if back.size:
                kr = int(back[0])
                rec["restore_time_s"] = float(t[kr])
                free = np.flatnonzero(~contact[kr:]) + kr
                if free.size and (hits.size and hits[0] < kr):
                    rec["relift_time_s"] = float(t[free[0]])
                    rec["relift_delay_s"] = float(t[free[0]] - t[kr])
                    gap = np.abs(u_magnet[kr:]) <= SETTLING_BAND * gap0
                    out_band = np.flatnonzero(~gap.all(axis=1))
                    if gap[-1].all():
                        last = out_band[-1] + 1 if out_band.size else 0
                        rec["resettle_time_s"] = float(t[kr + last] - t[kr])
        out.append(rec)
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


__all__ = ["FAULT_KINDS", "FAULT_UNITS", "FaultPlan", "NumpyFaults", "build_plan",
           "check_fault_event", "loaded_body", "summarize_faults"]
