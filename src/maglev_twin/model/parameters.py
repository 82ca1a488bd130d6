"""The machine's parameters: the paper's Table 1 and §5, and every value it leaves open.

This module is the single source of truth for numbers. Both the linear model and the MuJoCo
model are built from a :class:`Parameters` instance; nothing else defines a physical value.
All values are SI (m, kg, s, A, V, N). Angles are radians.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import stat
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ParameterError

CHANNELS: tuple[str, ...] = ("z1", "z2", "z3", "z4", "y1", "y2")
"""Channel (pair) names: 1-4 vertical, 5-6 (y1, y2) lateral, in the paper's order."""
VERTICAL = slice(0, 4)
LATERAL = slice(4, 6)
MODES: tuple[str, ...] = ("heave", "roll", "pitch", "lateral", "yaw")
"""The rigid-body coordinates of the suspended table a modal controller acts on."""
MODE_DIRECTION = {"heave": "vertical", "roll": "vertical", "pitch": "vertical",
                  "lateral": "lateral", "yaw": "lateral"}


class Direction(StrEnum):
    """A gain plane's direction: the vertical (z) or the horizontal (y) channels."""

    VERTICAL = "vertical"
    HORIZONTAL = "horizontal"

    @property
    def gains_key(self) -> str:
        """The Parameters.control field holding this direction's gains."""
        return "vertical" if self is Direction.VERTICAL else "lateral"


@dataclass(frozen=True)
class Spec:
    """What one value may be: its unit, meaning, type and physical range.

    Numbers and integers must lie in [low, high] (the low end excluded when `low_open`);
    `doc` says what the value is and, where it is not obvious, where a bound comes from. `kind` is
    "number", "integer", "boolean" or "choice" (one of `choices`; a StrEnum class gives its
    members). The validators and the JSON Schema (io/schema.py) both read these.
    """

    unit: str
    doc: str
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    kind: str = "number"
    choices: type[StrEnum] | tuple[str, ...] = ()

    def range_text(self) -> str:
        """The range in interval notation with its unit, e.g. '(0, 1000] kg'."""
        if self.kind == "choice":
            return " | ".join(str(c) for c in self.choices)
        if self.kind == "boolean":
            return "true | false"
        unit = f" {self.unit}" if self.unit not in ("", "1") else ""
        low, high = (str(int(x)) if self.kind == "integer" else f"{x:g}"
                     for x in (self.low, self.high))
        if math.isinf(self.high):
            return f"{'>' if self.low_open else '>='} {low}{unit}"
        return f"{'(' if self.low_open else '['}{low}, {high}]{unit}"

    def check(self, key: str, value: Any) -> Any:
        """`value` validated (a float for numbers, an enum member for enum choices), or a
        ParameterError naming `key`."""
        if self.kind == "boolean":
            if not isinstance(value, bool):
                raise ParameterError(f"{key}: expected true or false, got {value!r}")
            return value
        if self.kind == "choice":
            for choice in self.choices:
                if value == choice:
                    return choice
            raise ParameterError(f"{key}: expected one of {', '.join(map(str, self.choices))}, "
                                 f"got {value!r}")
        if self.kind == "integer":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ParameterError(f"{key}: expected an integer in {self.range_text()}, "
                                     f"got {value!r}")
            number: float = value
        else:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParameterError(f"{key}: expected a number, got {type(value).__name__} "
                                     f"{value!r}")
            number = float(value)
            if not math.isfinite(number):
                raise ParameterError(f"{key}: must be finite, got {value!r}")
        below = number <= self.low if self.low_open else number < self.low
        if below or number > self.high:
            raise ParameterError(f"{key}: must be {_must_be(self)}, got {value!r}")
        return number


def _must_be(spec: Spec) -> str:
    text = spec.range_text()
    return text if text[0] in "<>" else f"in {text}"


_GENERIC: dict[str, Spec] = {
    "finite": Spec("", "any finite number"),
    "positive": Spec("", "a number > 0", low=0.0, low_open=True),
    "nonneg": Spec("", "a number >= 0", low=0.0),
}
"""The unit-less checks callers may name by string ("finite" | "positive" | "nonneg")."""


def _spec(unit: str, doc: str, low: float, high: float, low_open: bool = False
          ) -> dict[str, Spec]:
    """Field metadata: the field's Spec (unit, meaning, physical range [low, high])."""
    return {"spec": Spec(unit, doc, low, high, low_open)}


@dataclass(frozen=True)
class Magnet:
    """Electromagnet pairs (Table 1). Both coils of a pair carry the bias current I0."""

    permeability: float = field(
        default=4e-7 * math.pi,
        metadata=_spec("H/m", "vacuum permeability mu0 (an effective value may absorb "
                       "fringing; the range is a decade either side of mu0)", 1e-7, 1e-5),
    )
    pole_area: float = field(default=2.37e-4,
                             metadata=_spec("m^2", "pole area A", 1e-6, 1e-2))
    turns: float = field(default=300.0, metadata=_spec("1", "coil turns N", 1.0, 1e5))
    coil_resistance: float = field(
        default=5.0,
        metadata=_spec("ohm", "coil resistance R (reported only)", 0.0, 1e4, low_open=True),
    )
    bias_current: float = field(
        default=1.0, metadata=_spec("A", "bias current I0", 0.0, 100.0, low_open=True)
    )
    vertical_gap: float = field(
        default=0.3e-3, metadata=_spec("m", "nominal vertical gap z0", 1e-5, 1e-2)
    )
    lateral_gap: float = field(
        default=0.3e-3, metadata=_spec("m", "nominal lateral gap y0", 1e-5, 1e-2)
    )
    paper_weight_current: float = field(
        default=0.09657,
        metadata=_spec("A", "i0 as printed in Table 1 (reported, never used)", 0.0, 100.0,
                       low_open=True),
    )
    current_limit: float = field(
        default=1.0,
        metadata=_spec("A", "amplifier limit on |control current| (the pair's own limit, "
                       "coil currents >= 0, also applies)", 0.0, 100.0, low_open=True),
    )


@dataclass(frozen=True)
class Table:
    """The levitated table (the mover)."""

    mass: float = field(
        default=11.49855,
        metadata=_spec("kg", "table mass m", 0.1, 1000.0),
    )
    inertia_x: float = field(
        default=0.053,
        metadata=_spec("kg m^2", "J_alpha, about x through the CoM", 1e-5, 1e3),
    )
    inertia_y: float = field(
        default=0.066,
        metadata=_spec("kg m^2", "J_beta, about y through the CoM", 1e-5, 1e3),
    )
    inertia_z: float = field(
        default=0.066,
        metadata=_spec("kg m^2", "J_omega, about z through the CoM", 1e-5, 1e3),
    )
    gravity: float = field(
        default=9.81,
        metadata=_spec("m/s^2", "gravitational acceleration g", 0.0, 100.0, low_open=True),
    )


@dataclass(frozen=True)
class Geometry:
    """Where the pairs and sensors sit, in the table frame with its origin at the CoM.

    Every position must also lie within the table's equivalent box (see half_extents).
    """

    a: float = field(default=33.15e-3,
                     metadata=_spec("m", "magnet x position +-a", 0.0, 1.0, low_open=True))
    a1: float = field(default=20e-3,
                      metadata=_spec("m", "sensor x position +-a1", 0.0, 1.0, low_open=True))
    b: float = field(default=62.3e-3, metadata=_spec("m", "vertical pair y position +-b",
                                                     0.0, 1.0, low_open=True))
    delta: float = field(
        default=0.0,
        metadata=_spec("m", "height of the CoM above the plane of magnets and sensors "
                       "(paper's delta; not given by the paper)", -1.0, 1.0),
    )
    motor_height: float = field(
        default=0.0,
        metadata=_spec("m", "height of the linear motor's force line above the CoM "
                       "(not given by the paper)", -1.0, 1.0),
    )
    landing_clearance: float = field(
        default=0.1e-3,
        metadata=_spec("m", "gap left at each magnet when the table sits on its backup pads "
                       "(not given by the paper; below the nominal gaps)", 0.0, 1e-2,
                       low_open=True),
    )


def _scale_field(channel: str) -> Any:
    return field(default=1.0, metadata=_spec(
        "1", f"factor on the sensor gain A_s of channel {channel} (1 = nominal; a calibration "
        f"error of that one sensor head)", 0.1, 10.0))


@dataclass(frozen=True)
class SensorScale:
    """Per-channel factors on the sensor gain A_s: channel k reads A_s s_k u (V)."""

    z1: float = _scale_field("z1")
    z2: float = _scale_field("z2")
    z3: float = _scale_field("z3")
    z4: float = _scale_field("z4")
    y1: float = _scale_field("y1")
    y2: float = _scale_field("y2")


def _offset_field(channel: str) -> Any:
    return field(default=0.0, metadata=_spec(
        "m", f"offset b of sensor {channel}: it reads u + b, u its displacement from nominal "
        f"(a zero error of that head, in m of displacement; A_s s_k b in V)", -1e-3, 1e-3))


@dataclass(frozen=True)
class SensorOffset:
    """Per-channel sensor offsets b_k (m of displacement): channel k reads u + b_k, i.e. its
    output is A_s s_k (u + b_k) V. The same reading as a ``sensor_bias`` fault in force from
    the start (they add)."""

    z1: float = _offset_field("z1")
    z2: float = _offset_field("z2")
    z3: float = _offset_field("z3")
    z4: float = _offset_field("z4")
    y1: float = _offset_field("y1")
    y2: float = _offset_field("y2")


@dataclass(frozen=True)
class Electronics:
    """Gap sensors and power amplifiers (paper §5), first-order lags."""

    sensor_gain: float = field(
        default=1.0e4, metadata=_spec("V/m", "sensor gain A_s", 0.0, 1e7, low_open=True)
    )
    sensor_time_constant: float = field(
        default=3.1e-5, metadata=_spec("s", "sensor lag T_s", 1e-7, 1.0)
    )
    amplifier_gain: float = field(
        default=1.0, metadata=_spec("A/V", "amplifier gain A_a", 0.0, 1e3, low_open=True)
    )
    amplifier_time_constant: float = field(
        default=6.3e-5, metadata=_spec("s", "amplifier lag T_a", 1e-7, 1.0)
    )
    sensor_scale: SensorScale = field(default_factory=SensorScale)
    sensor_offset: SensorOffset = field(default_factory=SensorOffset)

    @property
    def sensor_gains(self) -> np.ndarray:
        """Each channel's sensor gain A_s s_k (V/m), CHANNELS order."""
        return self.sensor_gain * np.array([getattr(self.sensor_scale, c) for c in CHANNELS])

    @property
    def sensor_offsets(self) -> np.ndarray:
        """Each channel's sensor offset b_k (m of displacement), CHANNELS order."""
        return np.array([getattr(self.sensor_offset, c) for c in CHANNELS], dtype=float)


@dataclass(frozen=True)
class Gains:
    """PID gains of one channel: G_c = kp + ki/s + kd s/(1 + td s) (eq. 14)."""

    kp: float = field(
        default=20.0,
        metadata=_spec("V/V", "proportional gain K_p (the bound is 67 times gain set A's "
                       "150)", 0.0, 1e4),
    )
    ki: float = field(default=10.0,
                      metadata=_spec("1/s", "integral gain K_i", 0.0, 1e5))
    kd: float = field(default=0.03,
                      metadata=_spec("s", "derivative gain K_d", 0.0, 10.0))
    td: float = field(
        default=3.0e-6,
        metadata=_spec("s", "derivative filter time constant T_d (not given by the paper; "
                       "default about a decade faster than the sensor lag; a scenario also "
                       "needs T_d >= timestep/10)", 1e-8, 1.0),
    )


GAIN_SPECS: dict[str, Spec] = {f.name: f.metadata["spec"] for f in fields(Gains)}
"""The Spec (unit, physical range) of each PID gain, for values given outside a parameter set
(the stability command's --ki and --td)."""


@dataclass(frozen=True)
class Control:
    """Gains per direction; `channels` overrides single channels (keys z1..z4, y1, y2)."""

    vertical: Gains = field(default_factory=Gains)
    lateral: Gains = field(default_factory=Gains)
    channels: Mapping[str, Gains] = field(default_factory=dict)

    def channel_gains(self) -> tuple[Gains, ...]:
        """The gains of the six channels in CHANNELS order."""
        base = [self.vertical] * 4 + [self.lateral] * 2
        return tuple(self.channels.get(name, base[k]) for k, name in enumerate(CHANNELS))

    def arrays(self) -> dict[str, np.ndarray]:
        """kp, ki, kd, td as arrays of six, in CHANNELS order."""
        gains = self.channel_gains()
        return {f.name: np.array([getattr(g, f.name) for g in gains]) for f in fields(Gains)}


@dataclass(frozen=True)
class Parameters:
    """The full parameter set: Table 1, §5, and the documented defaults the paper leaves open."""

    magnet: Magnet = field(default_factory=Magnet)
    table: Table = field(default_factory=Table)
    geometry: Geometry = field(default_factory=Geometry)
    electronics: Electronics = field(default_factory=Electronics)
    control: Control = field(default_factory=Control)

    # ---- derived quantities (computed, never typed) ----
    @property
    def force_constant(self) -> float:
        """mu0 A N^2 (N m^2 / A^2); the pair force law's k is a quarter of it."""
        m = self.magnet
        return m.permeability * m.pole_area * m.turns**2

    @property
    def current_stiffness(self) -> float:
        """k_i = mu0 A N^2 I0 / z0^2 (N/A), vertical pairs (eq. 10)."""
        return self.force_constant * self.magnet.bias_current / self.magnet.vertical_gap**2

    @property
    def lateral_current_stiffness(self) -> float:
        """k_i of the lateral pairs, mu0 A N^2 I0 / y0^2 (N/A)."""
        return self.force_constant * self.magnet.bias_current / self.magnet.lateral_gap**2

    @property
    def weight_current(self) -> float:
        """i0 = m g / (4 k_i) (A): the extra current of the vertical pairs that carries the weight.

        Exact for the nonlinear law at the nominal gap, where F = k_i i0.
        """
        return self.table.mass * self.table.gravity / (4.0 * self.current_stiffness)

    @property
    def gravity_implied_by_paper_i0(self) -> float:
        """The g (m/s^2) for which the paper's printed i0 carries the weight."""
        return 4.0 * self.current_stiffness * self.magnet.paper_weight_current / self.table.mass

    @property
    def position_stiffness(self) -> float:
        """k_s = mu0 A N^2 (I0^2 + i0^2) / z0^3 (N/m), vertical pairs, with the derived i0."""
        m = self.magnet
        currents = m.bias_current**2 + self.weight_current**2
        return self.force_constant * currents / m.vertical_gap**3

    @property
    def lateral_position_stiffness(self) -> float:
        """k_s = mu0 A N^2 I0^2 / y0^3 (N/m), lateral pairs (no weight current)."""
        m = self.magnet
        return self.force_constant * m.bias_current**2 / m.lateral_gap**3

    def channel_arrays(self) -> dict[str, np.ndarray]:
        """Per-channel physical constants, CHANNELS order: nominal gap, k_s, k_i, bias offset."""
        m = self.magnet
        return {
            "gap": np.array([m.vertical_gap] * 4 + [m.lateral_gap] * 2),
            "ks": np.array([self.position_stiffness] * 4 + [self.lateral_position_stiffness] * 2),
            "ki": np.array([self.current_stiffness] * 4 + [self.lateral_current_stiffness] * 2),
            "i_weight": np.array([self.weight_current] * 4 + [0.0] * 2),
        }

    def current_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) bounds of each channel's control current (A).

        The pair's coils carry I0 + i_w + i and I0 - i_w - i; neither may go negative, and the
        amplifier limit |i| <= current_limit applies on top.
        """
        m = self.magnet
        i_w = self.channel_arrays()["i_weight"]
        low = np.maximum(-(m.bias_current + i_w), -m.current_limit)
        high = np.minimum(m.bias_current - i_w, m.current_limit)
        return low, high

    def with_gains(self, direction: str, **gains: float) -> Parameters:
        """A copy with the vertical or lateral gains changed (kp, ki, kd, td)."""
        if direction not in ("vertical", "lateral"):
            raise ParameterError(f"direction: expected 'vertical' or 'lateral', got {direction!r}")
        control = self.control
        new = replace(getattr(control, direction), **gains)
        return replace(self, control=replace(control, **{direction: new}))

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict, TOML-ready (inverse of :func:`parameters_from_dict`)."""
        out = _dataclass_to_dict(self)
        out["control"]["channels"] = {
            k: _dataclass_to_dict(v) for k, v in self.control.channels.items()
        }
        return out


def _dataclass_to_dict(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = _dataclass_to_dict(value)
        elif isinstance(value, Mapping):
            continue
        else:
            out[f.name] = value
    return out


def _suggest(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1)
    return f" (did you mean '{close[0]}'?)" if close else f" (valid: {', '.join(options)})"


def check_value(key: str, value: Any, check: Spec | str) -> Any:
    """Validate one value against a Spec (or "finite" | "positive" | "nonneg"); returns it
    (numbers as float) or raises ParameterError naming `key`."""
    return (_GENERIC[check] if isinstance(check, str) else check).check(key, value)


def given_keys(data: Any, prefix: str = "") -> set[str]:
    """The dotted keys set in nested mapping `data` (leaves only), each prefixed."""
    if not isinstance(data, Mapping):
        return {prefix.rstrip(".")} if prefix else set()
    out: set[str] = set()
    for key, value in data.items():
        out |= given_keys(value, f"{prefix}{key}.")
    return out


def blame(keys: Iterable[str], given: set[str]) -> str:
    """The keys among `keys` that the user set (all of `keys` if none), joined by '/'."""
    keys = list(keys)
    return "/".join([k for k in keys if k in given] or keys)


def _build(cls: type, data: Mapping[str, Any], prefix: str, base: Any) -> Any:
    """Build dataclass `cls` from `data`, starting from instance `base`, validating each key."""
    if not isinstance(data, Mapping):
        raise ParameterError(f"{prefix.rstrip('.') or 'parameters'}: expected a table, "
                             f"got {data!r}")
    known = {f.name: f for f in fields(cls)}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in known:
            raise ParameterError(f"{full}: unknown key{_suggest(key, sorted(known))}")
        f = known[key]
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _build(type(current), value, f"{full}.", current)
        elif isinstance(current, Mapping):
            if not isinstance(value, Mapping):
                raise ParameterError(f"{full}: expected a table of channels, got {value!r}")
            overrides = dict(current)
            for channel, gains in value.items():
                if channel not in CHANNELS:
                    raise ParameterError(
                        f"{full}.{channel}: unknown channel{_suggest(channel, list(CHANNELS))}"
                    )
                direction = base.vertical if CHANNELS.index(channel) < 4 else base.lateral
                start = overrides.get(channel, direction)
                overrides[channel] = _build(Gains, gains, f"{full}.{channel}.", start)
            changes[key] = overrides
        else:
            changes[key] = check_value(full, value, f.metadata["spec"])
    return replace(base, **changes)


_INERTIAS = ("table.mass", "table.inertia_x", "table.inertia_y", "table.inertia_z")
_FORCE_CONSTANT = ("magnet.permeability", "magnet.pole_area", "magnet.turns",
                   "magnet.vertical_gap")


def _validate(p: Parameters, given: set[str], prefix: str) -> None:
    """Cross-field checks, each naming the keys the user set and the derived quantity."""

    def fail(keys: Iterable[str], problem: str) -> None:
        raise ParameterError(f"{blame((prefix + k for k in keys), given)}: {problem}")

    t, g, m = p.table, p.geometry, p.magnet
    j = (t.inertia_x, t.inertia_y, t.inertia_z)
    squares = box_squares(p)
    if np.any(squares <= 0.0):
        fail(_INERTIAS[1:], f"inertias J = ({j[0]:g}, {j[1]:g}, {j[2]:g}) kg m^2 violate the "
                            f"triangle inequality of a rigid body (each J must be below the "
                            f"sum of the other two)")
    half = 0.5 * np.sqrt(squares)
    box = (f"the uniform box of mass {t.mass:g} kg and inertias ({j[0]:g}, {j[1]:g}, "
           f"{j[2]:g}) kg m^2 is {2 * half[0]:.4g} x {2 * half[1]:.4g} x {2 * half[2]:.4g} m")
    inside = (("geometry.a1", "sensor at x", g.a1, 0, "half-length"),
              ("geometry.a", "magnet at x", g.a, 0, "half-length"),
              ("geometry.b", "magnet at y", g.b, 1, "half-width"),
              ("geometry.delta", f"magnet plane (delta = {g.delta:g} m: the CoM's height "
               f"above it) at z", -g.delta, 2, "half-height"),
              ("geometry.motor_height", "motor force line at z", g.motor_height, 2,
               "half-height"))
    for key, what, value, axis, extent in inside:
        if abs(value) > half[axis]:
            fail((key, *_INERTIAS), f"{what} = {value:g} m lies outside the table ({extent} "
                                    f"{half[axis]:.4g} m: {box})")
    smallest_gap = min(m.vertical_gap, m.lateral_gap)
    if g.landing_clearance >= smallest_gap:
        fail(("geometry.landing_clearance", "magnet.vertical_gap", "magnet.lateral_gap"),
             f"landing clearance {g.landing_clearance:g} m must be smaller than the nominal "
             f"gap {smallest_gap:g} m")
    if p.weight_current >= m.bias_current:
        fail(("table.mass", "table.gravity", "magnet.bias_current", *_FORCE_CONSTANT),
             f"the weight current i0 = m g / (4 k_i) = {p.weight_current:.4g} A (k_i = "
             f"{p.current_stiffness:.4g} N/A) must be below the bias current I0 = "
             f"{m.bias_current:g} A, or the lower coils would need a negative current")


def box_squares(p: Parameters) -> np.ndarray:
    """(L^2, W^2, H^2) (m^2) of the uniform box with the table's mass and three inertias.

    From J_x = m (W^2 + H^2)/12 etc.; a rigid body makes all three positive.
    """
    t = p.table
    j = np.array([t.inertia_x, t.inertia_y, t.inertia_z])
    return 12.0 / t.mass * (j.sum() / 2.0 - j)


def half_extents(p: Parameters) -> np.ndarray:
    """Half-sizes (m) of the uniform box with the table's mass and three inertias.

    This box is used for drawing, pads and the check that magnets and sensors lie on the
    table. Table 1 gives W = H = 0.166 m, L = 0.203 m.
    """
    squares = box_squares(p)
    if np.any(squares <= 0.0):
        raise ParameterError("table.inertia_*: violate the triangle inequality of a rigid body")
    return 0.5 * np.sqrt(squares)


def parameters_from_dict(data: Mapping[str, Any], base: Parameters | None = None,
                         prefix: str = "") -> Parameters:
    """Parameters from a nested mapping (as read from TOML), validated; unknown keys rejected.

    Error messages name keys with `prefix` (e.g. "parameters." inside a scenario).
    """
    params = _build(Parameters, data, prefix, base or Parameters())
    _validate(params, given_keys(data, prefix), prefix)
    return params


def load_parameters(path: str | Path) -> Parameters:
    """Read parameters from a TOML file (sections magnet, table, geometry, electronics,
    control); errors name the file."""
    data = read_toml(path)
    try:
        return parameters_from_dict(data)
    except ParameterError as exc:
        hint = (" (a scenario file: a parameter file holds what a scenario has under "
                "[parameters])" if "scenario" in data or "parameters" in data else "")
        raise ParameterError(f"{path}: {exc}{hint}") from None


MAX_INPUT_BYTES = 1 << 31
"""Largest input file read (2 GiB): a scenario, parameter set, controller or measurement."""


def check_input_file(path: Path, limit: int = MAX_INPUT_BYTES) -> None:
    """Refuse (ParameterError naming the file) anything but an existing regular file of at most
    `limit` bytes: a FIFO would block the read, a device (/dev/zero) never ends, and /dev/null
    would read as an empty file."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ParameterError(f"{path}: is a directory, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise ParameterError(f"{path}: not a regular file (a device, FIFO or socket)")
    if st.st_size > limit:
        raise ParameterError(f"{path}: {st.st_size / 2**20:.0f} MiB, larger than the "
                             f"{limit / 2**20:.0f} MiB an input file may be")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file (at most 64 MiB); any failure is a ParameterError naming the file."""
    path = Path(path)
    check_input_file(path, 1 << 26)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise ParameterError(f"{path}: is a directory, expected a TOML file") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ParameterError(f"{path}: not a text TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: TOML syntax error: {exc}") from None


def dump_parameters(p: Parameters) -> str:
    """TOML text of `p`, loadable by :func:`load_parameters`."""
    import tomli_w

    return tomli_w.dumps(p.to_dict())
