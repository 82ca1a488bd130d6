"""Scenarios: what to simulate, read from TOML and validated (errors name the file and key).

A scenario file has these tables (every key optional unless stated; units SI)::

    [scenario]      name (default: file stem), description
    [simulation]    duration (s, default 0.2), timestep (s, default mjcf.DEFAULT_TIMESTEP),
                    force_law ("linear" eq. 10 | "nonlinear"), controller_rate
                    ("continuous" | "digital"), controller_sample_steps (physics steps per
                    controller sample, digital only), controller_delay (bool: one-sample
                    computation delay, digital only), log_interval (store every k-th step,
                    default 5), memory_limit_mb (MB the run's logged samples may take,
                    default 2048; a run that would need more is refused before it starts)
    [controller]    which controller runs (io/controller_spec.py): kind "pid" (default, the
                    [parameters.control] gains), "modal", "transfer_function", "state_space";
                    sample_time, discretisation, delay, output_limit, anti_windup
    [parameters.<section>]  overrides of Parameters, same keys as parameters.py, e.g.
                    [parameters.control.vertical] kp = 20
    [initial]       on_pads (bool: table resting on the lower and centred between the side
                    pads), pose = [x, y, z, alpha, beta, omega] offsets from the nominal
                    levitated pose (m, rad; added after on_pads)
    [motor]         distance (m), vmax (m/s), amax (m/s^2), start (s) of a trapezoidal move;
                    bandwidth_hz, damping, force_limit (N) of the motor's tracking law; a
                    move whose m amax exceeds FEEDFORWARD_SHARE (80 %) of force_limit is
                    refused
    [[events]]      time (s), kind, value, duration (s), detail, channel, seed. Kinds: "force"
                    (value = world [Fx, Fy, Fz] N at the CoM) and "torque" (value = world
                    [Tx, Ty, Tz] N m about the CoM), held for `duration` (default one step;
                    an impulse is value x duration, a long duration is a step); and the fault
                    kinds of faults.py (FAULT_KINDS: sensor_*, amplifier_*, current_limit,
                    power_loss, power_restore, payload), which last to the end of the run
                    unless a duration is given. `channel` (z1..z4, y1, y2, "vertical",
                    "lateral", "all" or a list of names) selects the channels of the sensor,
                    amplifier and current-limit faults; `seed` (int) seeds sensor_noise.

Every value has a physical range, stated once in a Spec (unit, meaning, bounds): the
Parameters fields' metadata and the check tables below (_SIM_CHECKS, _MOTOR_CHECKS,
_INITIAL_CHECKS, _EVENT_CHECKS, EVENT_VALUES); io/schema.py publishes them as a JSON Schema.
Cross-field checks name the keys the user set and the derived quantity that failed.

Command-line overrides `--set dotted.key=value` (value in TOML syntax, bare words are strings)
are applied to the file's data and validated the same way.
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from ..controllers.controller import Controller
from ..model.forces import ForceLaw
from ..model.geometry import build_geometry
from ..model.motor import FEEDFORWARD_SHARE, Trapezoid
from ..model.parameters import (
    CHANNELS,
    VERTICAL,
    ParameterError,
    Parameters,
    Spec,
    blame,
    check_value,
    given_keys,
    parameters_from_dict,
    read_toml,
)
from ..sim.faults import FAULT_KINDS, FAULT_UNITS, check_fault_event
from ..sim.mjcf import (
    DEFAULT_TIMESTEP,
    PAD_SOLREF,
    RAIL_HALF_LENGTH,
    SEAT_DEPTH,
    start_pose,
    stop_distance,
)
from .controller_spec import controller_from_dict, legacy_digital

MAX_STEPS = 200_000_000
MAX_TIMESTEP = PAD_SOLREF[0] / 2
"""s: the coarsest physics step the pad contacts allow (half their time constant)."""
MAX_TIME = MAX_STEPS * MAX_TIMESTEP
"""s: the longest run (MAX_STEPS at MAX_TIMESTEP); also bounds event and move times."""
MAX_TRAVEL = 0.8 * RAIL_HALF_LENGTH
"""m: how far the table may be from x = 0 and stay on its pads."""
TD_RESOLUTION = 10
"""The derivative filter T_d may not be shorter than timestep/TD_RESOLUTION: a faster filter
is already a one-step difference and only raises the high-frequency gain K_d/T_d."""


class ControllerRate(StrEnum):
    """[simulation] controller_rate (older form of [controller] sample_time)."""

    CONTINUOUS = "continuous"
    DIGITAL = "digital"


FAULTS_NOT_ANALYSED = "faults are not analysed: the linear model is the healthy machine"
"""What the linear commands (modes, margins, stability, compare's linear part) say of a
scenario with fault events."""
EVENT_KINDS: dict[str, str] = {"force": "N", "torque": "N m", **FAULT_UNITS}
"""Timed event kinds and the unit of their value (fault kinds: faults.FAULT_KINDS)."""


@dataclass(frozen=True)
class EventValue:
    """The `value` of one event kind: one Spec per element (a bare value when `scalar`, else a
    list), and whether it must be given. No specs: the kind takes no value."""

    specs: tuple[Spec, ...] = ()
    scalar: bool = True
    required: bool = True


def _world(unit: str, what: str, limit: float, bound: str) -> tuple[Spec, ...]:
    return tuple(Spec(unit, f"{what} {axis} (world frame; {bound})", -limit, limit)
                 for axis in "xyz")


_PAYLOAD_POSITION = "payload position {} in the table frame (origin at the unloaded CoM)"
EVENT_VALUES: dict[str, EventValue] = {
    "force": EventValue(_world("N", "force at the CoM along", 1e4,
                               "the bound is about 90 times Table 1's weight"), scalar=False),
    "torque": EventValue(_world("N m", "torque about the CoM about", 1e3,
                                "the bound is the force bound times 0.1 m"), scalar=False),
    "sensor_dropout": EventValue((Spec("", "what the dead sensor reads: 0 V (the nominal gap) "
                                       "or its last reading", kind="choice",
                                       choices=("zero", "last")),), required=False),
    "sensor_stuck": EventValue((Spec("m", "displacement the stuck sensor reads (default: its "
                                     "last reading)", -1e-2, 1e-2),), required=False),
    "sensor_bias": EventValue((Spec("m", "bias b added to the displacement read",
                                    -1e-2, 1e-2),)),
    "sensor_noise": EventValue((Spec("m", "RMS of white noise on the displacement read",
                                     0.0, 1e-3),)),
    "amplifier_fail": EventValue(),
    "amplifier_gain": EventValue((Spec("1", "factor g on the amplifier gain A_a", 0.0, 100.0),)),
    "current_limit": EventValue((Spec("A", "amplifier limit L on |control current|",
                                      0.0, 100.0, low_open=True),)),
    "power_loss": EventValue(),
    "power_restore": EventValue(),
    "payload": EventValue((Spec("kg", "payload mass (negative removes)", -1e3, 1e3),
                           *(Spec("m", _PAYLOAD_POSITION.format(axis), -1.0, 1.0)
                             for axis in "xyz")), scalar=False),
}
"""The value of each event kind (EVENT_KINDS), with its unit and physical range."""


@dataclass(frozen=True)
class Simulation:
    """Run settings: duration and timestep (s), force law, controller rate, logging."""

    duration: float = 0.2
    timestep: float = DEFAULT_TIMESTEP
    force_law: ForceLaw = ForceLaw.LINEAR
    controller_rate: ControllerRate = ControllerRate.CONTINUOUS
    controller_sample_steps: int = 1
    controller_delay: bool = False
    log_interval: int = 5
    memory_limit_mb: float = 2048.0

    @property
    def steps(self) -> int:
        """Number of physics steps."""
        return round(self.duration / self.timestep)


@dataclass(frozen=True)
class Initial:
    """Initial state: on the pads or not, plus pose offsets [x, y, z, alpha, beta, omega]."""

    on_pads: bool = False
    pose: tuple[float, ...] = (0.0,) * 6


@dataclass(frozen=True)
class MotorSettings:
    """The x move (a motor.Trapezoid) and the motor's tracking law (Hz, 1, N)."""

    move: Trapezoid = field(default_factory=Trapezoid)
    bandwidth_hz: float = 20.0
    damping: float = 1.0
    force_limit: float = 200.0


@dataclass(frozen=True)
class Event:
    """A timed event: kind, start time (s), value (unit per kind), duration (s), detail.

    Fault events (faults.FAULT_KINDS) also carry `channels` (indices into CHANNELS), `mode`
    (sensor_dropout: "zero" | "last"; sensor_stuck: "value" | "last") and `seed`
    (sensor_noise); their duration is None when the fault lasts to the end of the run.
    """

    time: float
    kind: str
    value: tuple[float, ...]
    duration: float | None
    detail: str = ""
    channels: tuple[int, ...] = ()
    mode: str = ""
    seed: int = 0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; `data` is the raw mapping it was built from (for re-validation)."""

    name: str
    description: str
    source: str
    params: Parameters
    simulation: Simulation
    initial: Initial
    motor: MotorSettings
    events: tuple[Event, ...]
    controller: Controller
    data: Mapping[str, Any] = field(repr=False)

    @property
    def fault_kinds(self) -> tuple[str, ...]:
        """The fault kinds among the events (FAULT_KINDS), sorted, each once."""
        return tuple(sorted({e.kind for e in self.events if e.kind in FAULT_KINDS}))

    def linear_note(self) -> str | None:
        """The linear commands' note on faults (None without fault events): the linear model
        is the healthy machine, so a fault is not analysed."""
        if not self.fault_kinds:
            return None
        return (f"{self.source}: {FAULTS_NOT_ANALYSED} (this scenario's "
                f"{', '.join(self.fault_kinds)} events are left out)")


_SECTIONS = ("scenario", "simulation", "parameters", "controller", "initial", "motor", "events")
_SIM_CHECKS = {
    "duration": Spec("s", f"simulated time, at most {MAX_STEPS:,} steps", 0.0, MAX_TIME,
                     low_open=True),
    "timestep": Spec("s", "physics step: at most half the pad contact time constant, and "
                     "small enough to resolve the sensor and amplifier lags, "
                     "dt <= min(T_s, T_a)/5", 1e-8, MAX_TIMESTEP),
    "force_law": Spec("", "pair force law: linear (eq. 10) or nonlinear (differential "
                      "1/gap^2)", kind="choice", choices=ForceLaw),
    "controller_rate": Spec("", "continuous, or digital (the PID samples every "
                            "controller_sample_steps steps)", kind="choice",
                            choices=ControllerRate),
    "controller_sample_steps": Spec("1", "physics steps per controller sample (digital only)",
                                    1, 1e6, kind="integer"),
    "controller_delay": Spec("", "one-sample computation delay (digital only)",
                             kind="boolean"),
    "log_interval": Spec("1", "store every k-th step in timeseries.npz", 1, MAX_STEPS,
                         kind="integer"),
    "memory_limit_mb": Spec("MB", "memory the run's logged samples may take; a run that would "
                            "need more is refused before it starts", 0.0, 1e7, low_open=True),
}
_MOTOR_CHECKS = {
    "distance": Spec("m", "signed length of the trapezoidal x move (the table must stay on "
                     "its pads)", -MAX_TRAVEL, MAX_TRAVEL),
    "vmax": Spec("m/s", "cruise speed of the move", 0.0, 10.0, low_open=True),
    "amax": Spec("m/s^2", "acceleration of the move (the table mass times amax must stay "
                 f"within {FEEDFORWARD_SHARE:.0%} of force_limit)", 0.0, 1e3, low_open=True),
    "start": Spec("s", "start time of the move", 0.0, MAX_TIME),
    "bandwidth_hz": Spec("Hz", "bandwidth of the motor's x tracking loop", 0.0, 1e3,
                         low_open=True),
    "damping": Spec("1", "damping ratio of the motor's x tracking loop", 0.0, 10.0,
                    low_open=True),
    "force_limit": Spec("N", "motor force limit: the force is clipped to +-force_limit",
                        0.0, 1e4, low_open=True),
}
_POSE_CHECKS = (
    Spec("m", "x offset of the CoM (the table must stay on its pads)", -MAX_TRAVEL,
         MAX_TRAVEL),
    *(Spec("m", f"{axis} offset of the CoM (every magnet must stay within its pad travel)",
           -1e-2, 1e-2) for axis in "yz"),
    *(Spec("rad", f"small rotation {name} about {axis}", -0.1, 0.1)
      for name, axis in (("alpha", "x"), ("beta", "y"), ("omega", "z"))),
)
_INITIAL_CHECKS: dict[str, Spec | tuple[Spec, ...]] = {
    "on_pads": Spec("", "start resting on the lower pads, centred between the side pads",
                    kind="boolean"),
    "pose": _POSE_CHECKS,
}
_EVENT_CHECKS = {
    "time": Spec("s", "start time of the event", 0.0, MAX_TIME),
    "duration": Spec("s", "how long it lasts, at least one timestep (default: one step for "
                     "force and torque, to the end of the run for faults)", 0.0, MAX_TIME,
                     low_open=True),
    "seed": Spec("1", "seed of the sensor_noise generator", 0, 2**63 - 1, kind="integer"),
}
_EVENT_KEYS = ("time", "kind", "value", "duration", "detail", "channel", "seed")
_EVENT_REQUIRED = ("time", "kind")
MAX_NAME = 200
"""Longest scenario name (characters)."""
_HEAD_KEYS = {"name": "scenario name (default: the file stem)",
              "description": "what the scenario shows (free text)"}


def _suggest(name: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean '{close[0]}'?)" if close else f" (valid: {', '.join(options)})"


def _table(data: Mapping[str, Any], key: str, allowed: Sequence[str]) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ParameterError(f"{key}: expected a table, got {value!r}")
    for k in value:
        if k not in allowed:
            raise ParameterError(f"{key}.{k}: unknown key{_suggest(k, allowed)}")
    return dict(value)


def _vector(key: str, value: Any, specs: Sequence[Spec]) -> tuple[float, ...]:
    """A list of len(specs) numbers, each checked against its Spec."""
    if not isinstance(value, list) or len(value) != len(specs):
        raise ParameterError(f"{key}: expected a list of {len(specs)} numbers, got {value!r}")
    return tuple(check_value(f"{key}[{k}]", v, spec)
                 for k, (v, spec) in enumerate(zip(value, specs, strict=True)))


def scenario_from_dict(data: Mapping[str, Any], source: str = "<scenario>",
                       name: str = "scenario", base_dir: Path | None = None) -> Scenario:
    """Validate `data` (a parsed TOML mapping); errors are prefixed with `source`."""
    try:
        return _from_dict(data, name, source, base_dir)
    except ParameterError as exc:
        raise ParameterError(f"{source}: {exc}") from None


def _from_dict(data: Mapping[str, Any], name: str, source: str,
               base_dir: Path | None) -> Scenario:
    for key in data:
        if key not in _SECTIONS:
            raise ParameterError(f"{key}: unknown section{_suggest(key, _SECTIONS)}")
    head = _table(data, "scenario", tuple(_HEAD_KEYS))
    for key in head:
        if not isinstance(head[key], str):
            raise ParameterError(f"scenario.{key}: expected a string, got {head[key]!r}")
    if "name" in head and not (head["name"].strip() and head["name"].isprintable()
                               and len(head["name"]) <= MAX_NAME):
        raise ParameterError(f"scenario.name: expected a name of 1 to {MAX_NAME} printable "
                             f"characters (it heads each result line), got {head['name']!r}")
    given = given_keys(data)
    sim_raw = _table(data, "simulation", tuple(_SIM_CHECKS))
    sim = Simulation(**{k: check_value(f"simulation.{k}", v, _SIM_CHECKS[k])
                        for k, v in sim_raw.items()})
    _check_simulation(sim, given)
    params = parameters_from_dict(data.get("parameters", {}), prefix="parameters.")
    _check_resolution(sim, params, given)
    if base_dir is None:  # files named in the scenario are relative to it
        base_dir = Path(source).parent if not source.startswith("<") else Path.cwd()
    controller = controller_from_dict(data.get("controller"), params, legacy_digital(sim),
                                      base_dir, timestep=sim.timestep, duration=sim.duration)
    init_raw = _table(data, "initial", tuple(_INITIAL_CHECKS))
    initial = Initial(
        on_pads=check_value("initial.on_pads", init_raw.get("on_pads", False),
                            _INITIAL_CHECKS["on_pads"]),
        pose=_vector("initial.pose", init_raw.get("pose", [0.0] * 6), _POSE_CHECKS),
    )
    _check_initial(initial, params, given)
    motor_raw = _table(data, "motor", tuple(_MOTOR_CHECKS))
    checked = {k: check_value(f"motor.{k}", v, _MOTOR_CHECKS[k]) for k, v in motor_raw.items()}
    move_keys = {f.name for f in fields(Trapezoid)}
    motor = MotorSettings(move=Trapezoid(**{k: v for k, v in checked.items() if k in move_keys}),
                          **{k: v for k, v in checked.items() if k not in move_keys})
    events = _events(data.get("events", []), sim, params)
    _check_motor(motor, initial, params, events, given)
    return Scenario(
        name=head.get("name", name), description=head.get("description", ""),
        source=source, params=params, simulation=sim, initial=initial, motor=motor,
        events=events, controller=controller, data=copy.deepcopy(dict(data)),
    )


LAG_RESOLUTION = 5
"""Physics steps required per sensor or amplifier time constant."""


def _check_resolution(sim: Simulation, p: Parameters, given: set[str]) -> None:
    """The timestep must resolve the sensor and amplifier lags (LAG_RESOLUTION steps each),
    and no derivative filter may be faster than timestep/TD_RESOLUTION.

    The channels are discretised exactly, but the pair force is held over a step, so a step
    that is not small against T_s and T_a adds a delay the loop does not have.
    """
    e = p.electronics
    limit = min(e.sensor_time_constant, e.amplifier_time_constant) / LAG_RESOLUTION
    if sim.timestep > limit:
        keys = ("simulation.timestep", "parameters.electronics.sensor_time_constant",
                "parameters.electronics.amplifier_time_constant")
        raise ParameterError(f"{blame(keys, given)}: timestep {sim.timestep:g} s does not "
                             f"resolve the sensor/amplifier lags (<= min(T_s, T_a)/"
                             f"{LAG_RESOLUTION} = {limit:.3g} s)")
    floor = sim.timestep / TD_RESOLUTION
    for channel, gains in zip(CHANNELS, p.control.channel_gains(), strict=True):
        if gains.td < floor:
            keys = (f"parameters.control.channels.{channel}.td",
                    f"parameters.control.{'vertical' if channel[0] == 'z' else 'lateral'}.td",
                    "simulation.timestep")
            raise ParameterError(f"{blame(keys, given)}: T_d = {gains.td:g} s on channel "
                                 f"{channel} is shorter than timestep/{TD_RESOLUTION} = "
                                 f"{floor:.3g} s")


def _check_simulation(sim: Simulation, given: set[str]) -> None:
    if sim.steps < 1 or sim.steps > MAX_STEPS:
        keys = ("simulation.duration", "simulation.timestep")
        raise ParameterError(f"{blame(keys, given)}: {sim.duration:g} s at {sim.timestep:g} s "
                             f"is {sim.steps} steps (1..{MAX_STEPS})")
    digital = sim.controller_rate is ControllerRate.DIGITAL
    if not digital and (sim.controller_sample_steps != 1 or sim.controller_delay):
        raise ParameterError("simulation.controller_sample_steps/controller_delay: only "
                             "with controller_rate = \"digital\"")


def _check_initial(initial: Initial, p: Parameters, given: set[str]) -> None:
    """The start may not put any magnet point beyond its pad stop (g0 - clearance): the
    offsets alone, or, on the pads, the offsets from the seated pose (whose vertical points
    sit SEAT_DEPTH past their stops)."""
    start = start_pose(p, initial.pose, initial.on_pads)
    travel = build_geometry(p).magnet_map @ start
    stop = stop_distance(p)
    low = -stop.copy()  # the seat: the vertical points SEAT_DEPTH into their lower pads
    low[VERTICAL] -= SEAT_DEPTH * (1 + 1e-9) if initial.on_pads else 0.0
    beyond = np.maximum(travel - stop, low - travel)
    worst = int(np.argmax(beyond))
    if beyond[worst] > 0:
        keys = ("initial.pose", *(("initial.on_pads",) if initial.on_pads else ()),
                "parameters.magnet.vertical_gap", "parameters.magnet.lateral_gap",
                "parameters.geometry.landing_clearance")
        seated = " from its seat on the lower pads (initial.on_pads)" if initial.on_pads else ""
        raise ParameterError(f"{blame(keys, given)}: the offset{seated} moves magnet "
                             f"{CHANNELS[worst]} {travel[worst]:.6g} m, beyond its pad stop at "
                             f"{stop[worst]:.6g} m (gap - landing clearance)")


def _check_motor(motor: MotorSettings, initial: Initial, p: Parameters,
                 events: Sequence[Event], given: set[str]) -> None:
    """The move must stay on the pads, and its feedforward m amax within FEEDFORWARD_SHARE of
    the force limit, m being the table plus every payload added (the heaviest it can be)."""
    move = motor.move
    end = initial.pose[0] + move.distance
    if abs(end) > MAX_TRAVEL:
        raise ParameterError(f"{blame(('motor.distance', 'initial.pose'), given)}: the move "
                             f"ends at x = {end:g} m, off the pads (|x| <= {MAX_TRAVEL:g} m)")
    mass = p.table.mass + sum(e.value[0] for e in events if e.kind == "payload"
                              and e.value[0] > 0.0)
    needed, allowed = move.feedforward_force(mass), FEEDFORWARD_SHARE * motor.force_limit
    if needed > allowed:
        keys = ("motor.amax", "motor.force_limit", "parameters.table.mass")
        raise ParameterError(f"{blame(keys, given)}: the move needs m amax = {mass:g} kg x "
                             f"{move.amax:g} m/s^2 = {needed:.4g} N of motor force, more than "
                             f"{FEEDFORWARD_SHARE:.0%} of the force limit {motor.force_limit:g} N "
                             f"({allowed:.4g} N; the rest is left to the tracking loop)")


def _events(raw: Any, sim: Simulation, params: Parameters) -> tuple[Event, ...]:
    if not isinstance(raw, list):
        raise ParameterError(f"events: expected an array of tables [[events]], got {raw!r}")
    out = []
    for n, item in enumerate(raw):
        key = f"events[{n}]"
        if not isinstance(item, Mapping):
            raise ParameterError(f"{key}: expected a table, got {item!r}")
        for k in item:
            if k not in _EVENT_KEYS:
                raise ParameterError(f"{key}.{k}: unknown key{_suggest(k, _EVENT_KEYS)}")
        for k in _EVENT_REQUIRED:
            if k not in item:
                raise ParameterError(f"{key}.{k}: missing")
        kind = item["kind"]
        if kind not in EVENT_KINDS:
            raise ParameterError(f"{key}.kind: unknown kind {kind!r}"
                                 f"{_suggest(str(kind), tuple(EVENT_KINDS))}")
        time = check_value(f"{key}.time", item["time"], _EVENT_CHECKS["time"])
        fault = kind in FAULT_KINDS
        default = None if fault else sim.timestep
        duration = item.get("duration", default)
        if duration is not None:
            duration = check_value(f"{key}.duration", duration, _EVENT_CHECKS["duration"])
            if duration < sim.timestep * (1 - 1e-9):
                raise ParameterError(f"{key}.duration: {duration} s is shorter than one "
                                     f"timestep")
        detail = item.get("detail", "")
        if not isinstance(detail, str):
            raise ParameterError(f"{key}.detail: expected a string, got {detail!r}")
        form = EVENT_VALUES[kind]
        if fault:
            if "seed" in item:
                check_value(f"{key}.seed", item["seed"], _EVENT_CHECKS["seed"])
            value, channels, mode, seed = check_fault_event(key, kind, item, duration)
            names = [f"{key}.value"] if form.scalar else [f"{key}.value[{k}]"
                                                          for k in range(len(value))]
            for name, number, spec in zip(names, value, form.specs, strict=False):  # ranges
                check_value(name, number, spec)
            out.append(Event(time, kind, value, duration, detail, channels, mode, seed))
            continue
        for k in ("channel", "seed"):
            if k in item:
                raise ParameterError(f"{key}.{k}: not used by kind {kind!r}")
        if "value" not in item:
            raise ParameterError(f"{key}.value: missing")
        out.append(Event(time, kind, _vector(f"{key}.value", item["value"], form.specs),
                         duration, detail))
    events = tuple(sorted(out, key=lambda e: e.time))
    from ..sim.faults import check_payloads

    check_payloads(events, params)
    return events


def parse_set(item: str) -> tuple[list[str], Any]:
    """'a.b.c=value' -> (['a', 'b', 'c'], value); value in TOML syntax, else a plain string."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ParameterError(f"--set {item!r}: expected dotted.key=value")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key.split("."), value


def set_dotted(data: dict[str, Any], path: Sequence[str], value: Any) -> None:
    """data[a][b][c] = value for path (a, b, c), creating tables on the way."""
    node = data
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ParameterError(f"{'.'.join(path)}: {part} is not a table")
        node = child
    node[path[-1]] = value


def apply_sets(data: Mapping[str, Any], sets: Sequence[str]) -> dict[str, Any]:
    """A deep copy of `data` with the `--set` overrides applied (not yet validated)."""
    out = copy.deepcopy(dict(data))
    for item in sets:
        path, value = parse_set(item)
        try:
            set_dotted(out, path, value)
        except ParameterError as exc:
            raise ParameterError(f"--set {item!r}: {exc}") from None
    return out


def load_scenario(path: str | Path, sets: Sequence[str] = (),
                  duration: float | None = None) -> Scenario:
    """Read, validate, apply `--set` overrides and an optional duration (s), validate again."""
    path = Path(path)
    data = read_toml(path)
    scenario = scenario_from_dict(data, str(path), path.stem)
    if not sets and duration is None:
        return scenario
    merged = apply_sets(data, sets)
    if duration is not None:
        if not math.isfinite(duration) or duration <= 0:
            raise ParameterError(f"--duration: must be a positive number, got {duration}")
        simulation = merged.setdefault("simulation", {})
        if isinstance(simulation, dict):  # else scenario_from_dict names the bad table
            simulation["duration"] = duration
    return scenario_from_dict(merged, f"{path} (with --set/--duration)", path.stem,
                              base_dir=path.parent)
