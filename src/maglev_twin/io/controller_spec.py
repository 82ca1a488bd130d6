"""The scenario's ``[controller]`` table: which controller the twin and the analyses run.

::

    [controller]
    kind = "pid"              # "pid" (default) | "modal" | "transfer_function" | "state_space"
    sample_time = 5e-5        # s: a digital controller at this period (absent: analog)
    discretisation = "zoh"    # "zoh" | "tustin": how a continuous law is run digitally
    delay = false             # one-sample computation delay (digital only)
    output_limit = 10.0       # V: |U_out| clip of a digital controller's output
    anti_windup = "conditional"  # | "none"

- ``pid``: the gains are the parameter set's ``[parameters.control.vertical|lateral]`` and
  ``[parameters.control.channels.<ch>]`` keys, exactly as before.
- ``modal``: ``[controller.modes.<mode>]`` for heave, roll, pitch, lateral, yaw: PID gains
  (``kp`` V/V, ``ki`` 1/s, ``kd`` s, ``td`` s) or a transfer function (``num``, ``den``); modes
  not given use their direction's PID.
- ``transfer_function``: ``[controller.vertical]``, ``[controller.lateral]`` and
  ``[controller.channels.<ch>]`` tables with ``num`` and ``den`` (coefficients in descending
  powers of s, or of z with ``dt`` = the sample time in s); a channel table overrides its
  direction's.
- ``state_space``: one 6 x 6 MIMO law from the six error voltages (e_z1..e_y2, V) to the six
  commands (V): ``A``, ``B``, ``C``, ``D`` as nested lists, or ``file = "law.npz"`` holding
  arrays A, B, C, D (and optionally dt), relative to the scenario file; ``dt`` (s) makes it
  discrete.

The older ``[simulation]`` keys ``controller_rate = "digital"``, ``controller_sample_steps`` and
``controller_delay`` still work: they set sample_time = steps x timestep and delay.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..controllers.controller import (
    KINDS,
    MAX_STATES,
    Controller,
    from_lti,
    pid_from_parameters,
)
from ..controllers.modal import MODES, modal
from ..model.parameters import (
    CHANNELS,
    Gains,
    ParameterError,
    Parameters,
    check_input_file,
    check_value,
)
from .files import load_npz

if TYPE_CHECKING:
    import control

_COMMON = ("kind", "sample_time", "discretisation", "delay", "output_limit", "anti_windup")
_BY_KIND = {"pid": (), "modal": ("modes",),
            "transfer_function": ("vertical", "lateral", "channels"),
            "state_space": ("A", "B", "C", "D", "file", "dt")}
_GAIN_KEYS = ("kp", "ki", "kd", "td")
MAX_ENTRY = 1e15
"""Largest magnitude of a state-space matrix entry or transfer-function coefficient."""
FILE_MAX_BYTES = 16 * ((MAX_STATES + len(CHANNELS)) ** 2 + 1)
"""Most bytes the arrays of a state_space file may declare (1.05 MiB at MAX_STATES = 256): A,
B, C, D of MAX_STATES states ((n + 6)^2 entries) and dt, at 16 bytes an entry (the widest
number type), checked in the file's headers before any array is read."""


def _suggest(name: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean '{close[0]}'?)" if close else f" (valid: {', '.join(options)})"


class UnknownKeyError(ParameterError):
    """A key that the table it is in does not have; `key` is its dotted name."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


def _keys(key: str, table: Mapping[str, Any], allowed: Sequence[str]) -> None:
    if not isinstance(table, Mapping):
        raise ParameterError(f"{key}: expected a table, got {table!r}")
    for k in table:
        if k not in allowed:
            raise UnknownKeyError(f"{key}.{k}", f"{key}.{k}: unknown key{_suggest(k, allowed)}")


def _owner(key: str) -> str | None:
    """The controller kind a top-level [controller] key belongs to (None: every kind)."""
    return next((k for k, keys in _BY_KIND.items() if key in keys), None)


def _not_this_kind(key: str, kind: str) -> ParameterError:
    """`controller.<key>` belongs to another kind than `kind`."""
    owner = _owner(key)
    hint = (" (a PID's gains are [parameters.control.vertical|lateral] and "
            "[parameters.control.channels.<ch>])" if kind == "pid" else "")
    return ParameterError(f"controller.{key}: only for kind {owner!r} (this controller is "
                          f"{kind!r}){hint}")


def _coefficients(key: str, raw: Any) -> list[float]:
    if not isinstance(raw, list) or not raw:
        raise ParameterError(f"{key}: expected a non-empty list of numbers, got {raw!r}")
    out = [check_value(f"{key}[{n}]", v, "finite") for n, v in enumerate(raw)]
    if max(abs(v) for v in out) > MAX_ENTRY ** 2:
        raise ParameterError(f"{key}: coefficients must be within +-{MAX_ENTRY ** 2:g}")
    return out


def _dt(key: str, raw: Any) -> float:
    return check_value(key, raw, "positive") if raw is not None else 0.0


def transfer_function(key: str, table: Mapping[str, Any]) -> control.TransferFunction:
    """num/den (and optional dt, s) of `table` as a python-control TransferFunction."""
    import control

    _keys(key, table, ("num", "den", "dt"))
    for k in ("num", "den"):
        if k not in table:
            raise ParameterError(f"{key}.{k}: missing")
    num = _coefficients(f"{key}.num", table["num"])
    den = _coefficients(f"{key}.den", table["den"])
    if den[0] == 0.0:
        raise ParameterError(f"{key}.den: the leading coefficient must not be 0")
    if len(np.trim_zeros(num, "f")) > len(den):
        raise ParameterError(f"{key}: improper (num of higher degree than den)")
    return control.tf(num, den, _dt(f"{key}.dt", table.get("dt")))


def _gains(key: str, table: Mapping[str, Any], base: Gains) -> Gains:
    _keys(key, table, _GAIN_KEYS)
    specs = {f.name: f.metadata["spec"] for f in fields(Gains)}
    values = {k: check_value(f"{key}.{k}", v, specs[k]) for k, v in table.items()}
    return Gains(**{**{k: getattr(base, k) for k in _GAIN_KEYS}, **values})


def _flat(raw: Any) -> list[Any]:
    return [x for row in raw for x in _flat(row)] if isinstance(raw, list) else [raw]


def _matrix(key: str, raw: Any) -> np.ndarray:
    if isinstance(raw, np.ndarray) and raw.dtype.kind not in "iuf":  # from a file
        problem = "must be real" if raw.dtype.kind == "c" else "expected real numbers"
        raise ParameterError(f"{key}: {problem}, got an array of {raw.dtype}")
    if isinstance(raw, list) and any(isinstance(x, bool) or not isinstance(x, int | float)
                                     for x in _flat(raw)):
        raise ParameterError(f"{key}: expected a matrix of numbers (lists of rows)")
    try:
        arr = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{key}: expected a matrix (list of rows of numbers)") from None
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 0)
    if arr.ndim != 2:
        raise ParameterError(f"{key}: expected a matrix (list of rows), got {arr.ndim} "
                             f"dimensions")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{key}: must be finite")
    if arr.size and np.abs(arr).max() > MAX_ENTRY:
        raise ParameterError(f"{key}: entries must be within +-{MAX_ENTRY:g} (a law that needs "
                             f"more is not resolved in double precision at the twin's step)")
    return arr


def _state_space(table: Mapping[str, Any], base_dir: Path
                 ) -> tuple[control.StateSpace, str]:
    """The [controller] table's A, B, C, D (inline or from its file) and dt (s) as one 6 x 6
    StateSpace, and the key that gave dt (controller.dt or controller.file[dt])."""
    import control

    if "file" in table:
        if any(k in table for k in ("A", "B", "C", "D")):
            raise ParameterError("controller.file: give either file or A, B, C, D inline")
        path = base_dir / str(table["file"])
        try:
            check_input_file(path)
            raw = load_npz(path, FILE_MAX_BYTES)
        except ParameterError as exc:  # "<path>: <reason>", said as this key's
            reason = str(exc).removeprefix(f"{path}: ")
            raise ParameterError(f"controller.file: cannot read {path} ({reason})") from None
        for k in ("A", "B", "C", "D"):
            if k not in raw:
                raise ParameterError(f"controller.file: {path} has no array {k!r}")
        keys = {k: f"controller.file[{k}]" for k in ("A", "B", "C", "D")}
        mats = {k: _matrix(keys[k], raw[k]) for k in keys}
        dt, dt_key = table.get("dt"), "controller.dt"
        if "dt" in raw:
            dt_key = "controller.file[dt]"
            if raw["dt"].size != 1 or raw["dt"].dtype.kind not in "iuf":
                raise ParameterError(f"{dt_key}: expected one real number (s), got an array "
                                     f"of {raw['dt'].dtype} of shape {raw['dt'].shape}")
            dt = float(raw["dt"].item())
    else:
        for k in ("A", "B", "C", "D"):
            if k not in table:
                raise ParameterError(f"controller.{k}: missing (or give file)")
        keys = {k: f"controller.{k}" for k in ("A", "B", "C", "D")}
        mats = {k: _matrix(keys[k], table[k]) for k in keys}
        dt, dt_key = table.get("dt"), "controller.dt"
    a, b, c, d = mats["A"], mats["B"], mats["C"], mats["D"]
    n, nch = a.shape[0], len(CHANNELS)
    if n > MAX_STATES:
        raise ParameterError(f"{keys['A']}: {n} states, more than the {MAX_STATES} a state_space "
                             f"law may have")
    want = {"A": (n, n), "B": (n, nch), "C": (nch, n), "D": (nch, nch)}
    for k, shape in want.items():
        if mats[k].size == 0 and shape[0] * shape[1] == 0:
            continue
        if mats[k].shape != shape:
            raise ParameterError(f"{keys[k]}: expected shape {shape} (6 error inputs, 6 "
                                 f"command outputs, {n} states), got {mats[k].shape}")
    if n == 0:
        a, b, c = np.zeros((0, 0)), np.zeros((0, nch)), np.zeros((nch, 0))
    return control.ss(a, b, c, d, _dt(dt_key, dt)), dt_key


def controller_from_dict(raw: Any, params: Parameters, legacy: Mapping[str, Any],
                         base_dir: Path, *, timestep: float, duration: float) -> Controller:
    """The Controller of a scenario's [controller] table (validated; errors name the key).

    legacy: sample_time and delay from the older [simulation] digital keys, if set. A digital
    law's sample time must be a whole number of physics steps (timestep, s) and at most the
    run's duration (s); errors name the key that set it (controller.sample_time, or a law's
    own dt: controller.dt, controller.file[dt], controller.vertical.dt, ...).
    """
    table = {} if raw is None else raw
    if not isinstance(table, Mapping):
        raise ParameterError(f"controller: expected a table, got {table!r}")
    kind = table.get("kind", "pid")
    if kind not in KINDS:
        raise ParameterError(f"controller.kind: unknown kind {kind!r}{_suggest(str(kind), KINDS)}")
    _keys("controller", table, _COMMON + tuple(k for keys in _BY_KIND.values() for k in keys))
    options: dict[str, Any] = {}
    if "sample_time" in table:
        if legacy:
            raise ParameterError("controller.sample_time: also set by [simulation] "
                                 "controller_rate = \"digital\"; give one of them")
        options["sample_time"] = check_value("controller.sample_time", table["sample_time"],
                                              "positive")
    options.update(legacy)
    for key in ("discretisation", "anti_windup"):  # the choices are checked by Controller
        if key in table:
            options[key] = table[key]
    if "discretisation" in table and "sample_time" not in options:
        raise ParameterError("controller.discretisation: only for a digital controller (set "
                             "controller.sample_time)")
    if "delay" in table:
        if not isinstance(table["delay"], bool):
            raise ParameterError(f"controller.delay: expected true or false, got "
                                 f"{table['delay']!r}")
        options["delay"] = table["delay"]
    if "output_limit" in table:
        options["output_limit"] = check_value("controller.output_limit",
                                               table["output_limit"], "positive")
    # Another kind's sub-tables are read first, so that a value out of range names its leaf
    # (as the schema does); a key unknown there means the table is not this kind's at all.
    try:
        laws = _mode_laws(table, params) if "modes" in table else {}
        systems = _transfer_functions(table)
    except UnknownKeyError as exc:
        top = exc.key.split(".")[1]
        if _owner(top) != kind:
            raise _not_this_kind(top, kind) from None
        raise
    mimo, dt_key = _state_space(table, base_dir) if kind == "state_space" else (None, "")
    for key in table:
        if _owner(key) not in (None, kind):
            raise _not_this_kind(key, kind)
    sample_key = _sample_time_key(table, legacy, dt_key)
    _check_law_rates(table, options, kind, mimo, dt_key, sample_key)
    if kind == "pid":
        ctl = pid_from_parameters(params, **options)
    elif kind == "modal":
        ctl = modal(params, laws, **options)
    elif kind == "transfer_function":
        ctl = from_lti(systems, "transfer_function", **options)
    else:
        ctl = from_lti(mimo, "state_space", **options)
    _check_rate(ctl, sample_key, timestep, duration)
    return ctl


def _check_law_rates(table: Mapping[str, Any], options: Mapping[str, Any], kind: str,
                     mimo: control.StateSpace | None, dt_key: str, sample_key: str) -> None:
    """The laws' own sample times (a dt in a law's table, or a state_space file's) agree with
    each other and with the sample time of options (set by `sample_key`), and every law has
    one if any has: refused naming the two keys that differ."""
    if kind == "state_space":
        rates = [(dt_key, float(mimo.dt))] if mimo is not None and mimo.dt else []
        if "dt" in table and dt_key != "controller.dt":
            file_dt = rates[0][1] if rates else 0.0
            if not math.isclose(float(table["dt"]), file_dt, rel_tol=1e-9):
                raise ParameterError(f"controller.dt: {table['dt']:g} s, but {dt_key} is "
                                     f"{file_dt:g} s: give one of them")
    else:
        laws = [(key, law) for key, law in _law_tables(table)
                if kind == "modal" or not key.startswith("controller.modes.")]
        rates = [(f"{key}.dt", float(law["dt"])) for key, law in laws if "dt" in law]
        if rates and len(rates) < len(laws) and kind == "transfer_function":
            analog = next(key for key, law in laws if "dt" not in law)
            raise ParameterError(f"{analog}: no dt, but {rates[0][0]} is {rates[0][1]:g} s: "
                                 "every law is discrete or none is")
    if "sample_time" in options:  # sample_key: controller.sample_time or the [simulation] keys
        rates = [(sample_key, float(options["sample_time"])), *rates]
    for key, dt in rates[1:]:
        if not math.isclose(dt, rates[0][1], rel_tol=1e-9):
            raise ParameterError(f"{key}: {dt:g} s, but {rates[0][0]} is {rates[0][1]:g} s: "
                                 "a controller has one sample time")


def _sample_time_key(table: Mapping[str, Any], legacy: Mapping[str, Any], dt_key: str) -> str:
    """The key that set a digital law's sample time: controller.sample_time, the [simulation]
    digital keys, or the first law's own dt (state_space: dt_key)."""
    if "sample_time" in table:
        return "controller.sample_time"
    if legacy:
        return "simulation.controller_sample_steps"
    if dt_key:
        return dt_key
    return next((f"{key}.dt" for key, law in _law_tables(table) if "dt" in law),
                "controller.sample_time")


def _law_tables(table: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """(key, table) of each transfer function or mode law in a [controller] table."""
    out = [(f"controller.{d}", table[d]) for d in ("vertical", "lateral") if d in table]
    for group in ("channels", "modes"):
        out += [(f"controller.{group}.{k}", law) for k, law in table.get(group, {}).items()]
    return [(k, law) for k, law in out if isinstance(law, Mapping)]


def _check_rate(ctl: Controller, key: str, timestep: float, duration: float) -> None:
    """A digital law's sample time (set by `key`): a whole number of physics steps (timestep,
    s), and no longer than the run (duration, s)."""
    from ..sim.realisation import sample_steps_of

    sample_steps_of(ctl, timestep, key)
    if ctl.digital and ctl.sample_time > duration:
        raise ParameterError(f"{key}: {ctl.sample_time:g} s is longer than the run "
                             f"(simulation.duration = {duration:g} s)")


def _mode_laws(table: Mapping[str, Any], params: Parameters) -> dict[str, Any]:
    """[controller.modes.<mode>]: a PID (Gains) or a transfer function per mode."""
    modes = table["modes"]
    _keys("controller.modes", modes, MODES)
    laws: dict[str, Any] = {}
    for m, law in modes.items():
        key = f"controller.modes.{m}"
        _keys(key, law, (*_GAIN_KEYS, "num", "den", "dt"))
        if "num" in law or "den" in law:
            laws[m] = transfer_function(key, law)
        else:
            direction = "vertical" if m in ("heave", "roll", "pitch") else "lateral"
            laws[m] = _gains(key, law, getattr(params.control, direction))
    return laws


def _transfer_functions(table: Mapping[str, Any]) -> dict[str, control.TransferFunction]:
    """[controller.vertical|lateral] and [controller.channels.<ch>] transfer functions."""
    systems: dict[str, control.TransferFunction] = {}
    for direction in ("vertical", "lateral"):
        if direction in table:
            systems[direction] = transfer_function(f"controller.{direction}", table[direction])
    channels = table.get("channels", {})
    _keys("controller.channels", channels, CHANNELS)
    for ch, law in channels.items():
        systems[ch] = transfer_function(f"controller.channels.{ch}", law)
    return systems


def legacy_digital(sim: Any) -> dict[str, Any]:
    """sample_time/delay from the older [simulation] controller_rate keys ({} if analog)."""
    if str(sim.controller_rate) != "digital":
        return {}
    out: dict[str, Any] = {"sample_time": sim.controller_sample_steps * sim.timestep}
    if sim.controller_delay:
        out["delay"] = True
    return out


__all__ = ["controller_from_dict", "legacy_digital", "transfer_function"]
