"""Sweeps: a grid or Monte Carlo over any scenario keys, run on Dask, written chunk by chunk.

A sweep file (TOML)::

    [sweep]
    scenario = "../scenarios/liftoff.toml"   # relative to the sweep file
    evaluate = ["twin", "linear"]            # twin run and/or the linear model
    chunk_size = 4                           # points per Dask task and per written chunk
    duration = 0.05                          # s, optional: simulation.duration of every point

    [grid]                                   # full factorial over dotted scenario keys
    "parameters.control.vertical.kp" = [10.0, 20.0, 40.0]
    "parameters.control.vertical.kd" = [0.01, 0.03]

    [montecarlo]                             # or: random samples (not with [grid])
    samples = 50
    seed = 1                                 # whole number >= 0
    [montecarlo.keys."parameters.table.mass"]
    distribution = "normal"                  # "normal" (mean, std) | "uniform" (low, high)
    mean = 11.49855
    std = 0.1

Points are never listed in memory: point i of a grid is the i-th combination in row-major
order (the last key varies fastest), and Monte Carlo sample i is drawn from its own generator,
``numpy.random.default_rng([seed, i])``, one value per key in the file's order. So each Dask
task carries only its own points (a :class:`Chunk`), tasks are generated as workers free up
(at most a few per worker are in flight), and a 10⁶-point sweep starts at once.

Keys varied by the sweep may not overlap: no key may equal or contain another (for example
``simulation`` and ``simulation.duration``). ``[sweep] duration`` sets
``simulation.duration``, so it is refused together with a grid or Monte Carlo key
``simulation.duration``: the table would otherwise show durations that were not run.

Validation: before anything runs, every point of a sweep of up to UPFRONT_POINTS points is
validated as a scenario (and, for twin runs, against its memory limit); in a larger grid,
every value of every key (the other keys at their first value), the grid's corners and every
combination of the keys a run's memory depends on (MEMORY_KEYS, up to MEMORY_COMBINATIONS);
in a larger Monte Carlo sweep, the first UPFRONT_POINTS samples. Each worker validates its
own points again; an invalid point there stops the sweep with the same one-line error, and
the chunks already written stay valid for a rerun.

Output folder: ``manifest.json`` (written only once the Dask cluster is connected),
``chunks/chunk_NNNNN.parquet`` written atomically as chunks finish, then ``results.parquet``,
``results.csv`` (in point order) and ``sweep.png``. Each chunk holds its points' inputs and,
in its Parquet metadata, the sweep's fingerprint. A rerun reuses a chunk only if its
fingerprint, chunk index, point ids and input values all match this sweep; an unreadable or
zero-byte chunk, or one whose rows do not match, is recomputed. A chunk or manifest of a
different sweep is refused (choose another folder), also when ``manifest.json`` was deleted.
A ``manifest.json`` that is not a sweep manifest (a JSON object with a fingerprint) is refused
with one line; it is never overwritten. A worker lost mid-task is replaced by Dask and its
task rerun: chunks are pure functions of their points.

Columns, besides ``point`` and the varied keys (empty = nothing measured):

- linear model (``evaluate`` has "linear"): ``linear_stable`` (every non-structural mode has a
  negative real part; empty if the model is not finite), ``least_damping_ratio`` and
  ``least_damped_mode`` (the non-structural mode with the least damping ratio, as in
  ``maglev-twin modes``), ``peak_sensitivity`` (worst loop-at-a-time peak |S| over the six
  channels, as ``maglev-twin margins`` defines it, only when ``linear_stable``), and
  ``linear_loop``, which loop these describe: "continuous-time loop", or for a digital
  controller its discrete-time loop at the sample time (e.g. "discrete-time loop at 20 kHz,
  zoh, delay 1 sample"; stable = every |z| < 1, damping that of s = ln(z)/T). Fault events are
  not analysed: the linear model is the healthy machine.
- twin run: ``verdict`` (levitated, saturated, touchdown, unstable; a run whose state or
  current goes non-finite is unstable), ``divergence`` (why the run was ended early),
  ``settling_time_s``, ``event_time_s`` (divergence, last touchdown, or the first non-finite
  sample), ``peak_current_A`` (max |i| over the channels) and
  ``peak_deviation_after_liftoff_m``: for each magnet, max |u| from its first logged sample at
  or past its nominal gap (u crossed 0, or within AT_NOMINAL_M = 1 µm of it at the start) to
  the end, or its |u| at the end if it never got there; the largest over the magnets. So an
  approach without overshoot gives what is left at the end, an overshoot or ring its peak, a
  table that never lifts its 200 µm; the lift itself never counts (max |u| from the first
  sample free of the pads is the 200 µm lift height in every row: the skids come free at
  once).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import itertools
import json
import logging
import math
import os
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..interrupts import sigint
from ..model.parameters import ParameterError, read_toml

if TYPE_CHECKING:
    import pyarrow as pa

    from ..analysis.linear_model import LinearModel
    from ..sim.twin import RunResult
    from .scenario import Scenario

EVALUATIONS = ("twin", "linear")
SWEEP_KEYS = ("scenario", "evaluate", "chunk_size", "duration")
DISTRIBUTIONS = {"normal": ("mean", "std"), "uniform": ("low", "high")}
MAX_POINTS = 10**9
"""Most points a sweep may have: its results table alone then takes about 30 GB a metric
(32 B a value), and a linear point costs about 1 ms of CPU."""
MAX_CHUNK = 100_000
"""Most points a chunk may have: one Dask task holds its rows in memory."""
UPFRONT_POINTS = 1000
"""At most this many points are validated in the driver before the sweep starts."""
MEMORY_KEYS = frozenset({"simulation.duration", "simulation.timestep",
                         "simulation.log_interval", "simulation.memory_limit_mb"})
"""The keys a twin run's memory estimate depends on (sim/twin.memory_estimate)."""
MEMORY_COMBINATIONS = 10_000
"""A grid's combinations of MEMORY_KEYS values are all validated up front, up to this many."""
CONNECT_TIMEOUT_S = 5.0
"""How long `--scheduler` may take to answer (s)."""
TASKS_PER_THREAD = 2
"""Chunks in flight per worker thread: enough to keep workers busy, few enough to stay lean."""
AT_NOMINAL_M = 1e-6
"""A magnet starting this close to its nominal gap (m) starts at it (no lift to discount)."""
FINE_GRID_DAMPING = 0.2
"""Modes damped less than this get a fine frequency grid for peak_sensitivity."""
MANIFEST = "manifest.json"
OUTPUTS = (MANIFEST, "results.parquet", "results.csv", "sweep.png")
"""What a sweep writes in its folder, beside chunks/."""
VALUE_BYTES = 32
"""Disk allowed per table value (bytes), the chunk's copy, results.parquet and results.csv
together (measured: 19 bytes for a 1000-point linear grid of 9 columns)."""
CHUNK_FILE_BYTES = 8192
"""Disk allowed per chunk file beyond its values (bytes): a one-point chunk is a 3 kB
parquet file, a 4 KiB block on disk (measured)."""
_META_KEY = b"maglev_twin.sweep"


@dataclass(frozen=True)
class Distribution:
    """A Monte Carlo key's distribution: normal (a = mean, b = std) or uniform (a = low,
    b = high)."""

    kind: str
    a: float
    b: float

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "normal":
            return float(rng.normal(self.a, self.b))
        return float(rng.uniform(self.a, self.b))


def _value_kind(values: Sequence[Any]) -> str:
    """How a key's values are stored in the table: bool, int, float, str or json (text)."""
    if all(isinstance(v, bool) for v in values):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int"
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return "float"
    if all(isinstance(v, str) for v in values):
        return "str"
    return "json"


def _encode(kind: str, value: Any) -> Any:
    if kind == "float":
        return float(value)
    if kind == "json":
        return json.dumps(value, sort_keys=True, default=str)
    return value


def point_data(base: Mapping[str, Any], keys: Sequence[str], values: Sequence[Any],
               duration: float | None) -> dict[str, Any]:
    """The scenario data of one point: `base` with each key set to its value."""
    from .scenario import set_dotted

    data = copy.deepcopy(dict(base))
    for key, value in zip(keys, values, strict=True):
        set_dotted(data, key.split("."), value)
    if duration is not None:
        set_dotted(data, ("simulation", "duration"), duration)
    return data


@dataclass(frozen=True)
class Chunk:
    """What one Dask task needs: the sweep's recipe and its own points, nothing more."""

    first: int  # id of the chunk's first point
    values: tuple[tuple[Any, ...], ...]  # each point's values of `keys`
    keys: tuple[str, ...]
    kinds: tuple[str, ...]
    base: Mapping[str, Any]
    evaluate: tuple[str, ...]
    duration: float | None
    source: str
    name: str

    @property
    def point_ids(self) -> range:
        return range(self.first, self.first + len(self.values))

    def inputs(self) -> list[dict[str, Any]]:
        """Each point's table inputs: its id and its (encoded) key values."""
        return [{"point": i, **{k: _encode(kind, v) for k, kind, v in
                                zip(self.keys, self.kinds, values, strict=True)}}
                for i, values in zip(self.point_ids, self.values, strict=True)]

    def scenarios(self) -> list[Scenario]:
        """The validated scenario of each point (ParameterError naming the point)."""
        from .scenario import scenario_from_dict

        return [scenario_from_dict(point_data(self.base, self.keys, values, self.duration),
                                   f"{self.source} point {i}", self.name)
                for i, values in zip(self.point_ids, self.values, strict=True)]


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: the base scenario data and the rule that gives every point."""

    source: str
    name: str  # the base scenario's name (its file stem)
    base: Mapping[str, Any]
    keys: tuple[str, ...]
    kinds: tuple[str, ...]
    evaluate: tuple[str, ...]
    chunk_size: int
    duration: float | None
    axes: tuple[tuple[Any, ...], ...] | None = None  # grid: the values of each key
    seed: int = 0  # Monte Carlo
    samples: int = 0
    distributions: tuple[Distribution, ...] = ()

    @property
    def is_grid(self) -> bool:
        return self.axes is not None

    @property
    def n_points(self) -> int:
        return math.prod(len(a) for a in self.axes) if self.axes is not None else self.samples

    @property
    def n_chunks(self) -> int:
        return -(-self.n_points // self.chunk_size)

    def point(self, i: int) -> tuple[Any, ...]:
        """Values of `keys` at point i (0 <= i < n_points)."""
        if self.axes is not None:
            index = np.unravel_index(i, [len(a) for a in self.axes])
            return tuple(axis[int(j)] for axis, j in zip(self.axes, index, strict=True))
        rng = np.random.default_rng([self.seed, i])
        return tuple(d.draw(rng) for d in self.distributions)

    def chunk_length(self, index: int) -> int:
        """How many points chunk `index` has."""
        return min(self.chunk_size, self.n_points - index * self.chunk_size)

    def chunk(self, index: int) -> Chunk:
        """Chunk `index`: points index*chunk_size onwards, generated now."""
        first = index * self.chunk_size
        ids = range(first, first + self.chunk_length(index))
        return Chunk(first, tuple(self.point(i) for i in ids), self.keys, self.kinds,
                     self.base, self.evaluate, self.duration, self.source, self.name)

    @functools.cached_property
    def fingerprint(self) -> str:
        """Hash of everything that determines the results table."""
        rule: dict[str, Any] = ({"axes": self.axes} if self.axes is not None else
                                {"seed": self.seed, "samples": self.samples,
                                 "distributions": [vars(d) for d in self.distributions]})
        blob = json.dumps({"format": 2, "base": self.base, "keys": self.keys, **rule,
                           "evaluate": self.evaluate, "chunk_size": self.chunk_size,
                           "duration": self.duration}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()

    def schema(self) -> pa.Schema:
        """The table's columns and types (the same for every chunk and the final table)."""
        import pyarrow as pa

        types = {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64(),
                 "str": pa.string(), "json": pa.string()}
        fields = [pa.field("point", pa.int64(), nullable=False)]
        fields += [pa.field(k, types[kind]) for k, kind in zip(self.keys, self.kinds,
                                                                 strict=True)]
        if "linear" in self.evaluate:
            fields += [pa.field("linear_stable", pa.bool_()),
                       pa.field("least_damping_ratio", pa.float64()),
                       pa.field("least_damped_mode", pa.string()),
                       pa.field("peak_sensitivity", pa.float64()),
                       pa.field("linear_loop", pa.string())]
        if "twin" in self.evaluate:
            fields += [pa.field("verdict", pa.string()), pa.field("divergence", pa.string()),
                       *(pa.field(name, pa.float64()) for name in (
                           "settling_time_s", "event_time_s", "peak_current_A",
                           "peak_deviation_after_liftoff_m"))]
        meta = {"fingerprint": self.fingerprint, "source": self.source}
        return pa.schema(fields, metadata={_META_KEY: json.dumps(meta).encode()})


def _value_list(key: str, value: Any) -> list[Any]:
    if not isinstance(value, list) or not value:
        raise ParameterError(f"{key}: expected a non-empty list of values")
    return value


def _whole(key: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ParameterError(f"{key}: expected a whole number >= {low}, got {value!r}")
    return value


def _montecarlo(raw: Any, where: str) -> tuple[tuple[str, ...], int, int,
                                                tuple[Distribution, ...]]:
    if not isinstance(raw, Mapping):
        raise ParameterError(f"{where}: expected a table")
    unknown = set(raw) - {"samples", "seed", "keys"}
    if unknown:
        raise ParameterError(f"{where}.{sorted(unknown)[0]}: unknown key "
                             "(valid: samples, seed, keys)")
    samples = _whole(f"{where}.samples", raw.get("samples", 0), 1)
    if samples > MAX_POINTS:
        raise ParameterError(f"{where}.samples: {samples}, at most {MAX_POINTS}")
    seed = _whole(f"{where}.seed", raw.get("seed", 0), 0)
    specs = raw.get("keys", {})
    if not isinstance(specs, Mapping) or not specs:
        raise ParameterError(f"{where}.keys: expected a table of dotted keys")
    distributions = []
    for key, spec in specs.items():
        name = f"{where}.keys.{key}"
        if not isinstance(spec, Mapping) or spec.get("distribution") not in DISTRIBUTIONS:
            raise ParameterError(f"{name}.distribution: expected one of "
                                 f"{', '.join(DISTRIBUTIONS)}")
        a_key, b_key = DISTRIBUTIONS[spec["distribution"]]
        extra = set(spec) - {"distribution", a_key, b_key}
        if extra:
            raise ParameterError(f"{name}.{sorted(extra)[0]}: unknown key")
        a, b = (spec.get(k) for k in (a_key, b_key))
        for k, v in ((a_key, a), (b_key, b)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise ParameterError(f"{name}.{k}: expected a finite number, got {v!r}")
        if spec["distribution"] == "normal" and b < 0:
            raise ParameterError(f"{name}.std: must be >= 0, got {b}")
        if spec["distribution"] == "uniform" and b < a:
            raise ParameterError(f"{name}.high: must be >= low")
        distributions.append(Distribution(spec["distribution"], float(a), float(b)))
    return tuple(specs), samples, seed, tuple(distributions)


def _check_overlaps(keys: Sequence[str], table: str, duration: float | None) -> None:
    """No varied key may equal or contain another, [sweep] duration included."""
    for key in keys:
        if duration is not None and (key == "simulation.duration"
                                     or "simulation.duration".startswith(key + ".")):
            raise ParameterError(f"sweep.duration: {table}.{key} also sets "
                                 "simulation.duration; give the duration in one place only")
    for a, b in itertools.combinations(keys, 2):
        if a.startswith(b + ".") or b.startswith(a + "."):
            raise ParameterError(f"{table}.{a}: overlaps {table}.{b} (one key sets part of "
                                 "the other)")


def _upfront_ids(sweep: Sweep, limit: int) -> list[int]:
    """Points validated before the sweep starts: all of a sweep of at most `limit` points;
    else, in a grid, every value of every key (the other keys at their first value), the
    grid's corners and every combination of the MEMORY_KEYS it varies (up to
    MEMORY_COMBINATIONS), and in a Monte Carlo sweep the first `limit` samples."""
    n = sweep.n_points
    if n <= limit:
        return list(range(n))
    if sweep.axes is None:
        return list(range(limit))
    shape = [len(a) for a in sweep.axes]
    ids = set()
    for k, size in enumerate(shape):
        for j in range(size):
            index = [0] * len(shape)
            index[k] = j
            ids.add(int(np.ravel_multi_index(index, shape)))
    if len(shape) <= 10:
        for corner in itertools.product(*((0, s - 1) for s in shape)):
            ids.add(int(np.ravel_multi_index(corner, shape)))
    # every combination of the keys a run's memory depends on (the others at their first)
    memory = [k for k, key in enumerate(sweep.keys) if key in MEMORY_KEYS]
    if memory and math.prod(shape[k] for k in memory) <= MEMORY_COMBINATIONS:
        for values in itertools.product(*(range(shape[k]) for k in memory)):
            index = [0] * len(shape)
            for k, j in zip(memory, values, strict=True):
                index[k] = j
            ids.add(int(np.ravel_multi_index(index, shape)))
    return sorted(ids)


def load_sweep(path: str | Path, upfront_points: int = UPFRONT_POINTS) -> Sweep:
    """Read and validate a sweep file, and up to about `upfront_points` of its points (all of
    a smaller sweep; see the module docstring)."""

    path = Path(path)
    data = read_toml(path)
    try:
        for section in data:
            if section not in ("sweep", "grid", "montecarlo"):
                raise ParameterError(f"{section}: unknown section (valid: sweep, grid, "
                                     "montecarlo)")
        head = data.get("sweep", {})
        if not isinstance(head, Mapping):
            raise ParameterError("sweep: expected a table")
        for key in head:
            if key not in SWEEP_KEYS:
                raise ParameterError(f"sweep.{key}: unknown key (valid: {', '.join(SWEEP_KEYS)})")
        if "scenario" not in head or not isinstance(head["scenario"], str):
            raise ParameterError("sweep.scenario: required, the scenario file to vary")
        evaluate = head.get("evaluate", list(EVALUATIONS))
        if (not isinstance(evaluate, list) or not evaluate
                or any(e not in EVALUATIONS for e in evaluate)):
            raise ParameterError(f"sweep.evaluate: expected a list of {', '.join(EVALUATIONS)}")
        chunk_size = _whole("sweep.chunk_size", head.get("chunk_size", 4), 1)
        if chunk_size > MAX_CHUNK:
            raise ParameterError(f"sweep.chunk_size: {chunk_size}, at most {MAX_CHUNK} (one "
                                 "task holds its chunk's rows in memory)")
        duration = head.get("duration")
        if duration is not None and (isinstance(duration, bool)
                                     or not isinstance(duration, int | float)
                                     or not np.isfinite(duration) or duration <= 0):
            raise ParameterError(f"sweep.duration: expected a positive number, got {duration!r}")
        duration = None if duration is None else float(duration)
        if ("grid" in data) == ("montecarlo" in data):
            raise ParameterError("grid/montecarlo: give exactly one of the two tables")
        if "grid" in data:
            grid = data["grid"]
            if not isinstance(grid, Mapping) or not grid:
                raise ParameterError("grid: expected a table of dotted keys and value lists")
            keys = tuple(grid)
            axes = tuple(tuple(_value_list(f"grid.{k}", grid[k])) for k in keys)
            _check_overlaps(keys, "grid", duration)
            points = math.prod(len(a) for a in axes)
            if points > MAX_POINTS:
                sizes = " x ".join(str(len(a)) for a in axes)
                raise ParameterError(f"grid: {points} points ({sizes}), at most "
                                     f"{MAX_POINTS}")
            rule: dict[str, Any] = {"axes": axes, "kinds": tuple(_value_kind(a) for a in axes)}
        else:
            keys, samples, seed, distributions = _montecarlo(data["montecarlo"], "montecarlo")
            _check_overlaps(keys, "montecarlo.keys", duration)
            rule = {"samples": samples, "seed": seed, "distributions": distributions,
                    "kinds": ("float",) * len(keys)}
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    scenario_path = (path.parent / head["scenario"]).resolve()
    sweep = Sweep(str(path), scenario_path.stem, read_toml(scenario_path), keys,
                  evaluate=tuple(dict.fromkeys(evaluate)), chunk_size=chunk_size,
                  duration=duration, **rule)
    from .scenario import scenario_from_dict

    if "twin" in sweep.evaluate:
        from ..sim.twin import check_memory
    for i in _upfront_ids(sweep, upfront_points):
        where = f"{path} point {i}"
        scenario = scenario_from_dict(point_data(sweep.base, keys, sweep.point(i), duration),
                                      where, sweep.name)
        if "twin" in sweep.evaluate:
            check_memory(scenario, where)
    return sweep


# ---------------------------------------------------------------- evaluation (on a worker)

def _finite_or_none(value: Any) -> float | None:
    """A float metric, or None if nothing finite was measured."""
    if value is None or not np.isfinite(value):
        return None
    return float(value)


def peak_sensitivity(model: LinearModel, n_structural: int, eigenvalues: np.ndarray) -> float:
    """Worst loop-at-a-time peak |S| over the six channels of a stable closed loop.

    The quantity of margins.channel_margins' Ms, computed by margins.sensitivity_peaks (one
    eigendecomposition) on margins.MAP_OMEGA plus a fine grid across the resonance of each
    mode damped less than FINE_GRID_DAMPING (|Im λ| ± 3 |Re λ|, 61 points), so that a lightly
    damped peak is not missed (within 0.2 % of channel_margins, tested).
    """
    from ..analysis.margins import MAP_OMEGA, sensitivity_peaks

    light = eigenvalues[(eigenvalues.imag > 0)
                        & (-eigenvalues.real < FINE_GRID_DAMPING * np.abs(eigenvalues))]
    local = np.abs(light.imag)[:, None] + np.abs(light.real)[:, None] * np.linspace(-3, 3, 61)
    omega = np.unique(np.concatenate([MAP_OMEGA, local[local > 0]]))
    return float(sensitivity_peaks(model.a, model, list(range(6)), omega, n_structural).max())


def linear_metrics(scenario: Scenario) -> dict[str, Any]:
    """Linear-model columns of one point (see the module docstring); empty (None) where the
    linear model is not finite or its analysis refuses the point (a sample time over which the
    open-loop table grows by more than linear_model.MAX_GROWTH_PER_SAMPLE)."""
    from ..analysis.linear_model import (
        build_linear_model,
        loop_description,
        structural_zero_count,
    )
    from ..analysis.modes import mode_table

    p = scenario.params
    empty = {"linear_stable": None, "least_damping_ratio": None, "least_damped_mode": None,
             "peak_sensitivity": None, "linear_loop": loop_description(scenario.controller)}
    with np.errstate(all="ignore"):
        try:
            model = build_linear_model(p, controller=scenario.controller)
        except ParameterError:  # a sample time too long for the sampled-loop analysis: the
            return empty        # twin still runs the point
        if not np.isfinite(model.a).all():
            return empty
        modes = [m for m in mode_table(model, p) if not m.structural]
        stable = all(m.eigenvalue.real < 0 for m in modes)
        least = min(modes, key=lambda m: m.damping)
        eigenvalues = np.array([m.eigenvalue for m in modes])
        ms = (peak_sensitivity(model, structural_zero_count(model), eigenvalues) if stable
              else None)
    return {"linear_stable": stable, "least_damping_ratio": _finite_or_none(least.damping),
            "least_damped_mode": least.label, "peak_sensitivity": _finite_or_none(ms),
            "linear_loop": model.describe()}


def peak_after_arrival(u: np.ndarray) -> float:
    """Peak deviation after lift-off (m): for each magnet, the largest |u| from its first
    sample at or past its nominal gap (u crossed 0, or |u| <= AT_NOMINAL_M at the start) to
    the end; a magnet that never gets there gives its |u| at the end; the largest over the
    magnets.

    u: (n, magnets) displacements from nominal (m).
    """
    started_at = np.abs(u[0]) <= AT_NOMINAL_M
    arrived = (np.sign(u) != np.sign(u[0])) | started_at
    return float(max(np.abs(u[np.argmax(arrived[:, k]):, k]).max() if arrived[:, k].any()
                     else abs(u[-1, k]) for k in range(u.shape[1])))


def twin_metrics(result: RunResult) -> dict[str, Any]:
    """Twin-run columns of one point (see the module docstring)."""
    s, ts = result.summary, result.timeseries
    t, u, current = ts["t"], ts["u_magnet"], ts["current"]
    finite = np.isfinite(u).all(axis=1) & np.isfinite(current).all(axis=1)
    if not finite.all():
        return {"verdict": "unstable", "divergence": "non-finite state or current",
                "settling_time_s": None, "event_time_s": float(t[np.argmin(finite)]),
                "peak_current_A": None, "peak_deviation_after_liftoff_m": None}
    return {
        "verdict": s["verdict"],
        "divergence": next((e["detail"] for e in s["events"] if e["kind"] == "divergence"),
                           None),
        "settling_time_s": _finite_or_none(s["settling_time_s"]),
        "event_time_s": _finite_or_none(s["event_time_s"]),
        "peak_current_A": _finite_or_none(np.abs(current).max()),
        "peak_deviation_after_liftoff_m": peak_after_arrival(u),
    }


def evaluate_chunk(chunk: Chunk, nthread: int = 1) -> list[dict[str, Any]]:
    """Rows (inputs and metrics) of a chunk's points; deterministic, run on a Dask worker.

    Twin runs go through the batched runner (batch.run_batch, `nthread` threads; one per
    single-threaded Dask worker by default), `nthread` runs at a time, so a chunk holds at
    most `nthread` time series at once.
    """
    scenarios = chunk.scenarios()
    rows = chunk.inputs()
    if "linear" in chunk.evaluate:
        for row, scenario in zip(rows, scenarios, strict=True):
            row.update(linear_metrics(scenario))
    if "twin" in chunk.evaluate:
        from ..sim.batch import run_batch

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # non-finite runs are flagged
            for start in range(0, len(scenarios), nthread):
                group = scenarios[start:start + nthread]
                for row, result in zip(rows[start:], run_batch(group, nthread), strict=False):
                    row.update(twin_metrics(result))
    return rows


# ---------------------------------------------------------------- output folder

def chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"chunk_{index:05d}.parquet"


def _fingerprint_of(schema: pa.Schema) -> str | None:
    raw = (schema.metadata or {}).get(_META_KEY)
    try:
        return json.loads(raw)["fingerprint"] if raw else None
    except (ValueError, KeyError, TypeError):
        return None


def _reusable(sweep: Sweep, out: Path, index: int) -> bool:
    """Whether chunk `index` on disk holds exactly this sweep's rows of that chunk.

    Unreadable, zero-byte or mismatching chunks are not reusable (they are recomputed); a
    readable chunk of a different sweep is refused (ParameterError).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = chunk_path(out, index)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException):
        return False
    held = _fingerprint_of(table.schema)
    if held is not None and held != sweep.fingerprint:
        raise ParameterError(f"{path}: a chunk of a different sweep; choose another --out")
    expected = sweep.chunk(index).inputs()
    names = ["point", *sweep.keys]
    return (held == sweep.fingerprint and table.schema.equals(sweep.schema())
            and table.select(names).to_pylist() == expected)


def _read_manifest(sweep: Sweep, out: Path) -> bool:
    """Whether `out` already has this sweep's manifest; refuses another sweep's or a
    file that is not a sweep manifest."""
    manifest = out / MANIFEST
    if not manifest.exists():
        return False
    try:
        held = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        held = None
    if not isinstance(held, dict) or not isinstance(held.get("fingerprint"), str):
        raise ParameterError(f"{manifest}: not a sweep manifest (expected a JSON object with "
                             "a fingerprint); delete it or choose another --out")
    if held["fingerprint"] != sweep.fingerprint:
        raise ParameterError(f"{out}: holds the results of a different sweep; "
                             "choose another --out")
    return True


def _check_out(out: Path) -> None:
    """The output folder can be a sweep folder: a folder (or nothing yet) we can write."""
    for path in (out, out / "chunks"):
        if os.path.lexists(path) and not path.is_dir():  # a dangling link is no folder either
            raise ParameterError(f"{path}: exists and is not a folder")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ParameterError(f"{out}: cannot write in {existing}")


def plan(sweep: Sweep, out: str | Path, figure: bool = True) -> tuple[bool, list[int]]:
    """(manifest present, reusable chunk indices) of `out`, after refusing a folder the sweep
    cannot fill (OutputError: not a folder, unwritable, or short of VALUE_BYTES per table
    value, CHUNK_FILE_BYTES per chunk to compute and FILE_MIN_FREE_BYTES per file); nothing
    is written."""
    from .files import FILE_MIN_FREE_BYTES, OutputFolder, check_outputs

    out = Path(out)
    _check_out(out)
    has_manifest = _read_manifest(sweep, out)
    chunk_dir = out / "chunks"
    present = sorted(int(m.group(1)) for p in (chunk_dir.iterdir() if chunk_dir.is_dir()
                                                else ())
                     if (m := re.fullmatch(r"chunk_(\d+)\.parquet", p.name)))
    for c in present:
        if chunk_path(out, c).is_dir():
            raise ParameterError(f"--out: {chunk_path(out, c)} is a folder, and the sweep "
                                 "writes a chunk of that name")
    reusable = [c for c in present if c < sweep.n_chunks and _reusable(sweep, out, c)]
    values = sweep.n_points * len(sweep.schema())
    names = OUTPUTS if figure else OUTPUTS[:-1]
    pending = sweep.n_chunks - len(reusable)
    check_outputs(OutputFolder("--out", out, names, values * VALUE_BYTES
                               + pending * CHUNK_FILE_BYTES + FILE_MIN_FREE_BYTES * len(names),
                               more_entries=pending + 2))  # chunks, their folder, manifest
    return has_manifest, reusable


# ---------------------------------------------------------------- Dask

def parse_scheduler_address(text: str) -> str:
    """`tcp://HOST:PORT` or `HOST:PORT` (HOST a name, IPv4 or [IPv6]) as `tcp://HOST:PORT`."""
    match = re.fullmatch(r"(?:tcp://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*"
                         r"[A-Za-z0-9])?):(\d{1,5})", text.strip())
    if match is None or not 1 <= int(match.group(2)) <= 65535:
        raise ParameterError(f"--scheduler: expected tcp://HOST:PORT or HOST:PORT "
                             f"(port 1-65535), got {text!r}")
    return f"tcp://{match.group(1)}:{int(match.group(2))}"


WORKER_MODULES = ("numpy", "distributed", "maglev_twin.io.sweep", "maglev_twin.io.scenario",
                  "maglev_twin.analysis.modes", "maglev_twin.analysis.margins",
                  "maglev_twin.sim.batch")
"""What a local cluster's forked workers import before their first task: once, in the
forkserver, instead of once per worker (python-control alone takes 2 s of CPU)."""

FORKSERVER = {"distributed.worker.multiprocessing-method": "forkserver"}
"""Dask configuration under which a LocalCluster's workers fork from the forkserver."""


def _start_forkserver() -> bool:
    """Start this process's forkserver importing WORKER_MODULES, with SIGINT ignored (the
    workers forked from it inherit that) and Dask's worker environment (one BLAS thread...);
    False where the platform has no forkserver. Process-wide: a forkserver that is already
    running (started by other code) is used as it is."""
    import multiprocessing
    from multiprocessing import forkserver

    import dask
    from distributed.utils import get_mp_context

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    with dask.config.set(FORKSERVER):
        get_mp_context().set_forkserver_preload(list(WORKER_MODULES))  # after Dask's own
    environ = {k: os.environ.get(k, str(v))  # a user's own setting wins, as in Dask
               for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
               if v is not None}
    saved = {k: os.environ.get(k) for k in environ}
    os.environ.update(environ)  # read by numpy's BLAS when the forkserver imports it
    try:
        with sigint("ignore"):
            forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return True


@contextlib.contextmanager
def dask_client(scheduler: str | None, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                forked_workers: bool = False) -> Iterator[Any]:
    """A connected Client: to `scheduler` (within `connect_timeout_s`) or to a new LocalCluster
    of two single-threaded worker processes that ignore SIGINT. Dask's own logging and
    warnings are silenced throughout, and the cluster is closed on the way out (also on
    KeyboardInterrupt; a Ctrl-C during the close is raised after it).

    forked_workers: the workers fork from this process's forkserver, which imports the
    analysis and the twin once (_start_forkserver; an 80-point linear sweep took 6.8 s of CPU
    instead of 10.9 s), and a Ctrl-C while the cluster starts is raised once it is up (spawned
    workers inherit SIGINT ignored from the driver, so a Ctrl-C during their start is lost).
    It sets the process-wide forkserver (its preload, its children ignoring SIGINT): the CLI
    uses it, library calls get spawned workers unless they ask."""
    from dask.distributed import Client, LocalCluster
    from distributed.utils import silence_logging_cmgr

    address = parse_scheduler_address(scheduler) if scheduler is not None else None
    with contextlib.ExitStack() as stack:
        stack.enter_context(silence_logging_cmgr(logging.CRITICAL))
        stack.enter_context(warnings.catch_warnings())
        warnings.filterwarnings("ignore", module=r"distributed(\.|$)")
        if address is None:
            import dask

            forked = forked_workers and _start_forkserver()
            with sigint("hold" if forked else "ignore") as held, \
                    dask.config.set(FORKSERVER if forked else {}):
                cluster = stack.enter_context(LocalCluster(
                    n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                    silence_logs=logging.CRITICAL))
            if held:  # a Ctrl-C while the cluster started: it is up, so it closes cleanly
                raise KeyboardInterrupt
            client = stack.enter_context(Client(cluster, set_as_default=False))
        else:
            _probe_scheduler(address, connect_timeout_s)
            client = stack.enter_context(Client(address, timeout=connect_timeout_s,
                                                set_as_default=False))
        try:
            yield client
        finally:  # a Ctrl-C while Dask closes would be swallowed there: held, then raised
            with sigint("hold") as closing:
                stack.close()
            if closing:
                raise KeyboardInterrupt


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Ask `address` who it is (Dask's identity call) within `timeout_s`; anything but a
    Dask scheduler's answer is a ParameterError. No Client is made for a bad address (its
    teardown would wait and print)."""
    import asyncio

    from distributed.comm import connect

    async def identity() -> Any:
        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    try:
        reply = asyncio.run(asyncio.wait_for(identity(), timeout_s))
    except (OSError, TimeoutError):
        raise ParameterError(f"--scheduler: no Dask scheduler answered at {address} within "
                             f"{timeout_s:g} s") from None
    except Exception as exc:  # a server that is not Dask's answers with anything
        raise ParameterError(f"--scheduler: {address} did not answer as a Dask scheduler "
                             f"({type(exc).__name__})") from None
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise ParameterError(f"--scheduler: {address} is not a Dask scheduler (it answered as "
                             f"{kind})")


def _compute(client: Any, sweep: Sweep, out: Path, pending: Iterator[int], bar: Any) -> None:
    """Submit chunks as workers free up, write each as it finishes. A Ctrl-C a finaliser
    swallowed is raised before the next chunk is written."""
    from dask.distributed import as_completed

    window = TASKS_PER_THREAD * max(1, sum(client.nthreads().values()))
    schema = sweep.schema()
    running = as_completed(loop=client.loop)
    index_of: dict[Any, int] = {}

    def submit(index: int) -> None:
        future = client.submit(evaluate_chunk, sweep.chunk(index), pure=False)
        index_of[future] = index
        running.add(future)

    for index in itertools.islice(pending, window):
        submit(index)
    with sigint("raise") as interrupted:
        for future in running:
            rows = future.result()
            if interrupted:
                raise KeyboardInterrupt
            _write_rows(rows, chunk_path(out, index_of.pop(future)), schema)
            bar.update(len(rows))
            next_index = next(pending, None)
            if next_index is not None:
                submit(next_index)
        if interrupted:
            raise KeyboardInterrupt


def _write_rows(rows: Sequence[Mapping[str, Any]], path: Path, schema: pa.Schema) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .files import staged_file

    with staged_file(path) as tmp:
        pq.write_table(pa.Table.from_pylist(list(rows), schema=schema), tmp)


def run_sweep(sweep: Sweep, out: str | Path, scheduler: str | None = None,
              show_progress: bool = True,
              connect_timeout_s: float = CONNECT_TIMEOUT_S,
              figure: bool = True, forked_workers: bool = False) -> dict[str, Any]:
    """Compute the missing chunks on Dask, then write results.parquet/.csv and (`figure`)
    sweep.png.

    scheduler: address of an existing Dask scheduler (see parse_scheduler_address); None
    starts a LocalCluster on this machine. Nothing is written before the cluster answers
    (within `connect_timeout_s`).
    show_progress: a bar on stderr over the points (only on a terminal). forked_workers: see
    dask_client (the CLI sets it). Returns counts and the paths written ("plot": None without
    the figure).
    """
    from .files import atomic_write_json
    from .progress import progress

    out = Path(out)
    if scheduler is not None:
        scheduler = parse_scheduler_address(scheduler)
    has_manifest, reusable = plan(sweep, out, figure)
    done = set(reusable)
    pending = [c for c in range(sweep.n_chunks) if c not in done]

    def write_manifest() -> None:
        if not has_manifest:
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_json(out / MANIFEST, {
                "source": sweep.source, "fingerprint": sweep.fingerprint,
                "points": sweep.n_points, "chunks": sweep.n_chunks})

    if pending:
        with dask_client(scheduler, connect_timeout_s, forked_workers) as client:
            write_manifest()
            resumed_points = sum(sweep.chunk_length(c) for c in reusable)
            with progress(sweep.n_points, "sweep", show_progress, initial=resumed_points,
                          unit="point") as bar:
                _compute(client, sweep, out, iter(pending), bar)
    else:
        write_manifest()
    table, plot = write_results(sweep, out, figure)
    return {"points": sweep.n_points, "chunks": sweep.n_chunks,
            "resumed_chunks": len(reusable), "computed_chunks": len(pending),
            "table": str(table), "plot": None if plot is None else str(plot)}


def write_results(sweep: Sweep, out: Path, figure: bool) -> tuple[Path, Path | None]:
    """Stream the chunks in order into results.parquet and results.csv and (`figure`) draw
    sweep.png from that table: all staged first, renamed into place together, so a
    Ctrl-C or an error on the way leaves none of them (the chunks stay, to resume)."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    from .files import staged_file

    schema = sweep.schema()
    path, png = out / "results.parquet", out / "sweep.png"
    with contextlib.ExitStack() as stack:
        parquet_tmp = stack.enter_context(staged_file(path))
        csv_tmp = stack.enter_context(staged_file(out / "results.csv"))
        with pq.ParquetWriter(parquet_tmp, schema) as parquet, \
                pcsv.CSVWriter(csv_tmp, schema) as csv:
            for c in range(sweep.n_chunks):
                table = pq.read_table(chunk_path(out, c))
                parquet.write_table(table)
                csv.write_table(table)
        if figure:
            from .sweep_plot import sweep_figure

            png_tmp = stack.enter_context(staged_file(png))
            sweep_figure(sweep, parquet_tmp).savefig(png_tmp, format="png", dpi=120)
    return path, png if figure else None


def read_results(out: str | Path) -> list[dict[str, Any]]:
    """The final table as a list of row dicts."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out) / "results.parquet").to_pylist()
