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
                    bandwidth_hz, damping, force_limit (N) of the motor's tracking law
    [[events]]      time (s), kind, value, duration (s), detail, channel, seed. Kinds: "force"
                    (value = world [Fx, Fy, Fz] N at the CoM) and "torque" (value = world
                    [Tx, Ty, Tz] N m about the CoM), held for `duration` (default one step;
                    an impulse is value x duration, a long duration is a step); and the fault
                    kinds of faults.py (FAULT_KINDS: sensor_*, amplifier_*, current_limit,
                    power_loss, power_restore, payload), which last to the end of the run
                    unless a duration is given. `channel` (z1..z4, y1, y2, "vertical",
                    "lateral", "all" or a list of names) selects the channels of the sensor,
                    amplifier and current-limit faults; `seed` (int) seeds sensor_noise.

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

from ..controllers.controller import Controller
from ..model.forces import ForceLaw
from ..model.motor import Trapezoid
from ..model.parameters import (
    ParameterError,
    Parameters,
    check_value,
    parameters_from_dict,
    read_toml,
)
from ..sim.faults import FAULT_KINDS, FAULT_UNITS, check_fault_event
from ..sim.mjcf import DEFAULT_TIMESTEP, PAD_SOLREF, RAIL_HALF_LENGTH
from ..sim.realisation import sample_steps_of
from .controller_spec import controller_from_dict, legacy_digital

MAX_STEPS = 200_000_000


class ControllerRate(StrEnum):
    """[simulation] controller_rate (older form of [controller] sample_time)."""

    CONTINUOUS = "continuous"
    DIGITAL = "digital"


EVENT_KINDS: dict[str, str] = {"force": "N", "torque": "N m", **FAULT_UNITS}
"""Timed event kinds and the unit of their value (fault kinds: faults.FAULT_KINDS)."""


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


_SECTIONS = ("scenario", "simulation", "parameters", "controller", "initial", "motor", "events")
_SIM_CHECKS = {"duration": "positive", "timestep": "positive", "controller_sample_steps": "int",
               "controller_delay": "bool", "log_interval": "int", "force_law": ForceLaw,
               "controller_rate": ControllerRate, "memory_limit_mb": "positive"}
_MOTOR_CHECKS = {"distance": "finite", "vmax": "positive", "amax": "positive",
                 "start": "nonneg", "bandwidth_hz": "positive", "damping": "positive",
                 "force_limit": "positive"}
_EVENT_KEYS = ("time", "kind", "value", "duration", "detail", "channel", "seed")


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


def _check(key: str, value: Any, check: Any) -> Any:
    if check == "bool":
        if not isinstance(value, bool):
            raise ParameterError(f"{key}: expected true or false, got {value!r}")
        return value
    if check == "int":
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ParameterError(f"{key}: expected an integer >= 1, got {value!r}")
        return value
    if isinstance(check, type):
        options = [m.value for m in check]
        if value not in options:
            raise ParameterError(f"{key}: expected one of {', '.join(options)}, got {value!r}")
        return check(value)
    return check_value(key, value, check)


def _vector(key: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ParameterError(f"{key}: expected a list of {n} numbers, got {value!r}")
    return tuple(check_value(f"{key}[{k}]", v, "finite") for k, v in enumerate(value))


def scenario_from_dict(data: Mapping[str, Any], source: str = "<scenario>",
                       name: str = "scenario") -> Scenario:
    """Validate `data` (a parsed TOML mapping); errors are prefixed with `source`."""
    try:
        return _from_dict(data, name, source)
    except ParameterError as exc:
        raise ParameterError(f"{source}: {exc}") from None


def _from_dict(data: Mapping[str, Any], name: str, source: str) -> Scenario:
    for key in data:
        if key not in _SECTIONS:
            raise ParameterError(f"{key}: unknown section{_suggest(key, _SECTIONS)}")
    head = _table(data, "scenario", ("name", "description"))
    for key in head:
        if not isinstance(head[key], str):
            raise ParameterError(f"scenario.{key}: expected a string, got {head[key]!r}")
    sim_raw = _table(data, "simulation", tuple(_SIM_CHECKS))
    sim = Simulation(**{k: _check(f"simulation.{k}", v, _SIM_CHECKS[k])
                        for k, v in sim_raw.items()})
    _check_simulation(sim)
    try:
        params = parameters_from_dict(data.get("parameters", {}))
    except ParameterError as exc:
        raise ParameterError(f"parameters.{exc}") from None
    _check_resolution(sim, params)
    base_dir = Path(source).parent if not source.startswith("<") else Path.cwd()
    controller = controller_from_dict(data.get("controller"), params, legacy_digital(sim),
                                      base_dir)
    sample_steps_of(controller, sim.timestep)
    init_raw = _table(data, "initial", ("on_pads", "pose"))
    initial = Initial(
        on_pads=_check("initial.on_pads", init_raw.get("on_pads", False), "bool"),
        pose=_vector("initial.pose", init_raw.get("pose", [0.0] * 6), 6),
    )
    motor_raw = _table(data, "motor", tuple(_MOTOR_CHECKS))
    checked = {k: check_value(f"motor.{k}", v, _MOTOR_CHECKS[k]) for k, v in motor_raw.items()}
    move_keys = {f.name for f in fields(Trapezoid)}
    motor = MotorSettings(move=Trapezoid(**{k: v for k, v in checked.items() if k in move_keys}),
                          **{k: v for k, v in checked.items() if k not in move_keys})
    if abs(motor.move.distance) > 0.8 * RAIL_HALF_LENGTH:
        raise ParameterError(f"motor.distance: {motor.move.distance} m leaves the pads "
                             f"(|distance| <= {0.8 * RAIL_HALF_LENGTH} m)")
    events = _events(data.get("events", []), sim, params)
    return Scenario(
        name=head.get("name", name), description=head.get("description", ""),
        source=source, params=params, simulation=sim, initial=initial, motor=motor,
        events=events, controller=controller, data=copy.deepcopy(dict(data)),
    )


LAG_RESOLUTION = 5
"""Physics steps required per sensor or amplifier time constant."""


def _check_resolution(sim: Simulation, p: Parameters) -> None:
    """The timestep must resolve the sensor and amplifier lags (LAG_RESOLUTION steps each).

    The channels are discretised exactly, but the pair force is held over a step, so a step
    that is not small against T_s and T_a adds a delay the loop does not have.
    """
    e = p.electronics
    limit = min(e.sensor_time_constant, e.amplifier_time_constant) / LAG_RESOLUTION
    if sim.timestep > limit:
        raise ParameterError(f"simulation.timestep: {sim.timestep} s does not resolve the "
                             f"sensor/amplifier lags (<= min(T_s, T_a)/{LAG_RESOLUTION} = "
                             f"{limit:.3g} s)")


def _check_simulation(sim: Simulation) -> None:
    if sim.timestep > PAD_SOLREF[0] / 2:
        raise ParameterError(f"simulation.timestep: {sim.timestep} s is too coarse for the pad "
                             f"contacts (<= {PAD_SOLREF[0] / 2} s)")
    if sim.steps < 1 or sim.steps > MAX_STEPS:
        raise ParameterError(f"simulation.duration: {sim.duration} s is {sim.steps} steps "
                             f"(1..{MAX_STEPS})")
    digital = sim.controller_rate is ControllerRate.DIGITAL
    if not digital and (sim.controller_sample_steps != 1 or sim.controller_delay):
        raise ParameterError("simulation.controller_sample_steps/controller_delay: only "
                             "with controller_rate = \"digital\"")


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
        for k in ("time", "kind"):
            if k not in item:
                raise ParameterError(f"{key}.{k}: missing")
        kind = item["kind"]
        if kind not in EVENT_KINDS:
            raise ParameterError(f"{key}.kind: unknown kind {kind!r}"
                                 f"{_suggest(str(kind), tuple(EVENT_KINDS))}")
        time = check_value(f"{key}.time", item["time"], "nonneg")
        fault = kind in FAULT_KINDS
        default = None if fault else sim.timestep
        duration = item.get("duration", default)
        if duration is not None:
            duration = check_value(f"{key}.duration", duration, "positive")
            if duration < sim.timestep * (1 - 1e-9):
                raise ParameterError(f"{key}.duration: {duration} s is shorter than one "
                                     f"timestep")
        detail = item.get("detail", "")
        if not isinstance(detail, str):
            raise ParameterError(f"{key}.detail: expected a string, got {detail!r}")
        if fault:
            value, channels, mode, seed = check_fault_event(key, kind, item, duration)
            out.append(Event(time, kind, value, duration, detail, channels, mode, seed))
            continue
        for k in ("channel", "seed"):
            if k in item:
                raise ParameterError(f"{key}.{k}: not used by kind {kind!r}")
        if "value" not in item:
            raise ParameterError(f"{key}.value: missing")
        out.append(Event(time, kind, _vector(f"{key}.value", item["value"], 3), duration,
                         detail))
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
        merged.setdefault("simulation", {})["duration"] = duration
    return scenario_from_dict(merged, f"{path} (with --set/--duration)", path.stem)
