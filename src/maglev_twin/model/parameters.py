"""The machine's parameters: the paper's Table 1 and §5, and every value it leaves open.

This module is the single source of truth for numbers. Both the linear model and the MuJoCo
model are built from a :class:`Parameters` instance; nothing else defines a physical value.
All values are SI (m, kg, s, A, V, N). Angles are radians.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

CHANNELS: tuple[str, ...] = ("z1", "z2", "z3", "z4", "y1", "y2")
"""Channel (pair) names: 1-4 vertical, 5-6 (y1, y2) lateral, in the paper's order."""
VERTICAL = slice(0, 4)
LATERAL = slice(4, 6)


class ParameterError(ValueError):
    """A parameter or scenario value is invalid; the message names the key."""


def _spec(unit: str, doc: str, check: str = "finite") -> dict[str, str]:
    """Field metadata: unit, one-line meaning and the check applied (finite|positive|nonneg)."""
    return {"unit": unit, "doc": doc, "check": check}


@dataclass(frozen=True)
class Magnet:
    """Electromagnet pairs (Table 1). Both coils of a pair carry the bias current I0."""

    permeability: float = field(
        default=4e-7 * math.pi, metadata=_spec("H/m", "vacuum permeability mu0", "positive")
    )
    pole_area: float = field(default=2.37e-4, metadata=_spec("m^2", "pole area A", "positive"))
    turns: float = field(default=300.0, metadata=_spec("1", "coil turns N", "positive"))
    coil_resistance: float = field(
        default=5.0, metadata=_spec("ohm", "coil resistance R (reported only)", "positive")
    )
    bias_current: float = field(default=1.0, metadata=_spec("A", "bias current I0", "positive"))
    vertical_gap: float = field(
        default=0.3e-3, metadata=_spec("m", "nominal vertical gap z0", "positive")
    )
    lateral_gap: float = field(
        default=0.3e-3, metadata=_spec("m", "nominal lateral gap y0", "positive")
    )
    paper_weight_current: float = field(
        default=0.09657,
        metadata=_spec("A", "i0 as printed in Table 1 (reported, never used)", "positive"),
    )
    current_limit: float = field(
        default=1.0,
        metadata=_spec("A", "amplifier limit on |control current| (the pair's own limit, "
                       "coil currents >= 0, also applies)", "positive"),
    )


@dataclass(frozen=True)
class Table:
    """The levitated table (the mover)."""

    mass: float = field(default=11.49855, metadata=_spec("kg", "table mass m", "positive"))
    inertia_x: float = field(
        default=0.053, metadata=_spec("kg m^2", "J_alpha, about x through the CoM", "positive")
    )
    inertia_y: float = field(
        default=0.066, metadata=_spec("kg m^2", "J_beta, about y through the CoM", "positive")
    )
    inertia_z: float = field(
        default=0.066, metadata=_spec("kg m^2", "J_omega, about z through the CoM", "positive")
    )
    gravity: float = field(
        default=9.81, metadata=_spec("m/s^2", "gravitational acceleration g", "positive")
    )


@dataclass(frozen=True)
class Geometry:
    """Where the pairs and sensors sit, in the table frame with its origin at the CoM."""

    a: float = field(default=33.15e-3, metadata=_spec("m", "magnet x position +-a", "positive"))
    a1: float = field(default=20e-3, metadata=_spec("m", "sensor x position +-a1", "positive"))
    b: float = field(default=62.3e-3, metadata=_spec("m", "vertical pair y position +-b",
                                                     "positive"))
    delta: float = field(
        default=0.0,
        metadata=_spec("m", "height of the CoM above the plane of magnets and sensors "
                       "(paper's delta; not given by the paper)"),
    )
    motor_height: float = field(
        default=0.0,
        metadata=_spec("m", "height of the linear motor's force line above the CoM "
                       "(not given by the paper)"),
    )
    landing_clearance: float = field(
        default=0.1e-3,
        metadata=_spec("m", "gap left at each magnet when the table sits on its backup pads "
                       "(not given by the paper)", "positive"),
    )


@dataclass(frozen=True)
class Electronics:
    """Gap sensors and power amplifiers (paper §5), first-order lags."""

    sensor_gain: float = field(default=1.0e4, metadata=_spec("V/m", "A_s", "positive"))
    sensor_time_constant: float = field(default=3.1e-5, metadata=_spec("s", "T_s", "positive"))
    amplifier_gain: float = field(default=1.0, metadata=_spec("A/V", "A_a", "positive"))
    amplifier_time_constant: float = field(
        default=6.3e-5, metadata=_spec("s", "T_a", "positive")
    )


@dataclass(frozen=True)
class Gains:
    """PID gains of one channel: G_c = kp + ki/s + kd s/(1 + td s) (eq. 14)."""

    kp: float = field(default=20.0, metadata=_spec("V/V", "proportional gain K_p", "nonneg"))
    ki: float = field(default=10.0, metadata=_spec("1/s", "integral gain K_i", "nonneg"))
    kd: float = field(default=0.03, metadata=_spec("s", "derivative gain K_d", "nonneg"))
    td: float = field(
        default=3.0e-6,
        metadata=_spec("s", "derivative filter time constant T_d (not given by the paper; "
                       "default about a decade faster than the sensor lag)",
                       "positive"),
    )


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


def check_value(key: str, value: Any, check: str) -> float:
    """Validate one numeric value; returns it as float or raises ParameterError naming `key`."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"{key}: expected a number, got {type(value).__name__} {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ParameterError(f"{key}: must be finite, got {value!r}")
    if check == "positive" and number <= 0.0:
        raise ParameterError(f"{key}: must be > 0, got {value!r}")
    if check == "nonneg" and number < 0.0:
        raise ParameterError(f"{key}: must be >= 0, got {value!r}")
    return number


def _build(cls: type, data: Mapping[str, Any], prefix: str, base: Any) -> Any:
    """Build dataclass `cls` from `data`, starting from instance `base`, validating each key."""
    if not isinstance(data, Mapping):
        raise ParameterError(f"{prefix.rstrip('.')}: expected a table, got {data!r}")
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
            changes[key] = check_value(full, value, f.metadata["check"])
    return replace(base, **changes)


def _validate(p: Parameters) -> None:
    """Cross-field checks: sensors on the table, pads inside the gaps."""
    g, m = p.geometry, p.magnet
    if g.a1 > half_extents(p)[0]:
        raise ParameterError(
            f"geometry.a1: sensor at x = {g.a1} m lies outside the table "
            f"(half-length {half_extents(p)[0]:.4f} m)"
        )
    for key, value, limit in (("a", g.a, half_extents(p)[0]), ("b", g.b, half_extents(p)[1])):
        if value > limit:
            raise ParameterError(
                f"geometry.{key}: magnet at {value} m lies outside the table "
                f"(half-extent {limit:.4f} m)"
            )
    if abs(g.delta) > half_extents(p)[2] or abs(g.motor_height) > half_extents(p)[2]:
        raise ParameterError("geometry.delta/motor_height: outside the table's height")
    smallest_gap = min(m.vertical_gap, m.lateral_gap)
    if g.landing_clearance >= smallest_gap:
        raise ParameterError(
            f"geometry.landing_clearance: {g.landing_clearance} m must be smaller than the "
            f"nominal gap {smallest_gap} m"
        )
    low, high = p.current_limits()
    if np.any(high <= 0.0) or np.any(low >= 0.0):
        raise ParameterError("magnet.bias_current: too small to carry the weight current i0")


def half_extents(p: Parameters) -> np.ndarray:
    """Half-sizes (m) of the uniform box with the table's mass and three inertias.

    From J_x = m (W^2 + H^2)/12 etc.; this box is used for drawing, pads and the check that
    sensors lie on the table. Table 1 gives W = H = 0.166 m, L = 0.203 m.
    """
    t = p.table
    j = np.array([t.inertia_x, t.inertia_y, t.inertia_z])
    squares = 12.0 / t.mass * (j.sum() / 2.0 - j)  # (L^2, W^2, H^2)
    if np.any(squares <= 0.0):
        raise ParameterError("table.inertia_*: violate the triangle inequality of a rigid body")
    return 0.5 * np.sqrt(squares)


def parameters_from_dict(data: Mapping[str, Any], base: Parameters | None = None) -> Parameters:
    """Parameters from a nested mapping (as read from TOML), validated; unknown keys rejected."""
    params = _build(Parameters, data, "", base or Parameters())
    _validate(params)
    return params


def load_parameters(path: str | Path) -> Parameters:
    """Read parameters from a TOML file (sections magnet, table, geometry, electronics, control)."""
    return parameters_from_dict(read_toml(path))


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; any failure is a ParameterError naming the file."""
    path = Path(path)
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
