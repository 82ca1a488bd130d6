"""Sweeps: a grid or Monte Carlo over any scenario keys, run on Dask, written chunk by chunk.

A sweep file (TOML)::

    [sweep]
    scenario = "../scenarios/liftoff.toml"   # relative to the sweep file
    evaluate = ["twin", "linear"]            # twin run and/or the linear eigenvalue verdict
    chunk_size = 4                           # points per Dask task and per written chunk
    duration = 0.05                          # s, optional override of the scenario's

    [grid]                                   # full factorial over dotted scenario keys
    "parameters.control.vertical.kp" = [10.0, 20.0, 40.0]
    "parameters.control.vertical.kd" = [0.01, 0.03]

    [montecarlo]                             # or: random samples (not with [grid])
    samples = 50
    seed = 1
    [montecarlo.keys."parameters.table.mass"]
    distribution = "normal"                  # "normal" (mean, std) | "uniform" (low, high)
    mean = 11.49855
    std = 0.1

Every point is validated as a scenario before anything runs. Chunks are computed on Dask
workers (a chunk's twin runs go through the batched runner, batch.run_summaries) and written by
the driver as they finish (`chunks/chunk_NNNNN.parquet`, atomically); a rerun with the same
sweep and output folder computes only the missing chunks, and the final table `results.parquet`
(also `results.csv`) is assembled from the chunks in point order, so an interrupted and resumed
sweep gives the same table as an uninterrupted one. A worker lost mid-task is replaced by Dask
and its task rerun; chunks are pure functions of their points.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.parameters import ParameterError, read_toml
from .scenario import scenario_from_dict, set_dotted

EVALUATIONS = ("twin", "linear")
_SWEEP_KEYS = ("scenario", "evaluate", "chunk_size", "duration")
_DISTRIBUTIONS = {"normal": ("mean", "std"), "uniform": ("low", "high")}


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: the base scenario data and the overrides of every point."""

    source: str
    base: Mapping[str, Any]
    keys: tuple[str, ...]
    points: tuple[tuple[Any, ...], ...]  # values of `keys`, one tuple per point
    evaluate: tuple[str, ...]
    chunk_size: int
    duration: float | None

    @property
    def n_chunks(self) -> int:
        return -(-len(self.points) // self.chunk_size)

    def chunk(self, index: int) -> list[tuple[int, dict[str, Any]]]:
        """(point id, {dotted key: value}) of the points in chunk `index`."""
        start = index * self.chunk_size
        ids = range(start, min(start + self.chunk_size, len(self.points)))
        return [(i, dict(zip(self.keys, self.points[i], strict=True))) for i in ids]

    def fingerprint(self) -> str:
        """Hash of everything that determines the results table."""
        blob = json.dumps({"base": self.base, "keys": self.keys, "points": self.points,
                           "evaluate": self.evaluate, "chunk_size": self.chunk_size,
                           "duration": self.duration}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()


def point_data(sweep: Sweep, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario data of one point."""
    data = copy.deepcopy(dict(sweep.base))
    for key, value in overrides.items():
        set_dotted(data, key.split("."), value)
    if sweep.duration is not None:
        set_dotted(data, ("simulation", "duration"), sweep.duration)
    return data


def _number_list(key: str, value: Any) -> list[Any]:
    if not isinstance(value, list) or not value:
        raise ParameterError(f"{key}: expected a non-empty list of values")
    return value


def _montecarlo(raw: Mapping[str, Any], where: str) -> tuple[tuple[str, ...], list[tuple]]:
    unknown = set(raw) - {"samples", "seed", "keys"}
    if unknown:
        raise ParameterError(f"{where}.{sorted(unknown)[0]}: unknown key "
                             "(valid: samples, seed, keys)")
    samples, seed = raw.get("samples", 0), raw.get("seed", 0)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ParameterError(f"{where}.samples: expected a whole number >= 1, got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ParameterError(f"{where}.seed: expected a whole number, got {seed!r}")
    specs = raw.get("keys", {})
    if not isinstance(specs, Mapping) or not specs:
        raise ParameterError(f"{where}.keys: expected a table of dotted keys")
    rng = np.random.default_rng(seed)
    columns = []
    for key, spec in specs.items():
        name = f"{where}.keys.{key}"
        if not isinstance(spec, Mapping) or spec.get("distribution") not in _DISTRIBUTIONS:
            raise ParameterError(f"{name}.distribution: expected one of "
                                 f"{', '.join(_DISTRIBUTIONS)}")
        a_key, b_key = _DISTRIBUTIONS[spec["distribution"]]
        extra = set(spec) - {"distribution", a_key, b_key}
        if extra:
            raise ParameterError(f"{name}.{sorted(extra)[0]}: unknown key")
        a, b = (spec.get(k) for k in (a_key, b_key))
        for k, v in ((a_key, a), (b_key, b)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise ParameterError(f"{name}.{k}: expected a finite number, got {v!r}")
        if spec["distribution"] == "normal":
            if b < 0:
                raise ParameterError(f"{name}.std: must be >= 0, got {b}")
            columns.append(rng.normal(a, b, samples))
        else:
            if b < a:
                raise ParameterError(f"{name}.high: must be >= low")
            columns.append(rng.uniform(a, b, samples))
    return tuple(specs), [tuple(float(c[i]) for c in columns) for i in range(samples)]


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file, including every point's scenario."""

    path = Path(path)
    data = read_toml(path)
    try:
        for section in data:
            if section not in ("sweep", "grid", "montecarlo"):
                raise ParameterError(f"{section}: unknown section (valid: sweep, grid, "
                                     "montecarlo)")
        head = data.get("sweep", {})
        for key in head:
            if key not in _SWEEP_KEYS:
                raise ParameterError(f"sweep.{key}: unknown key (valid: {', '.join(_SWEEP_KEYS)})")
        if "scenario" not in head or not isinstance(head["scenario"], str):
            raise ParameterError("sweep.scenario: required, the scenario file to vary")
        evaluate = head.get("evaluate", list(EVALUATIONS))
        if (not isinstance(evaluate, list) or not evaluate
                or any(e not in EVALUATIONS for e in evaluate)):
            raise ParameterError(f"sweep.evaluate: expected a list of {', '.join(EVALUATIONS)}")
        chunk_size = head.get("chunk_size", 4)
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ParameterError(f"sweep.chunk_size: expected a whole number >= 1, "
                                 f"got {chunk_size!r}")
        duration = head.get("duration")
        if duration is not None and (isinstance(duration, bool)
                                     or not isinstance(duration, int | float)
                                     or not np.isfinite(duration) or duration <= 0):
            raise ParameterError(f"sweep.duration: expected a positive number, got {duration!r}")
        if ("grid" in data) == ("montecarlo" in data):
            raise ParameterError("grid/montecarlo: give exactly one of the two tables")
        if "grid" in data:
            grid = data["grid"]
            if not isinstance(grid, Mapping) or not grid:
                raise ParameterError("grid: expected a table of dotted keys and value lists")
            keys = tuple(grid)
            points = list(itertools.product(*(_number_list(f"grid.{k}", grid[k])
                                              for k in keys)))
        else:
            keys, points = _montecarlo(data["montecarlo"], "montecarlo")
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    scenario_path = (path.parent / head["scenario"]).resolve()
    base = read_toml(scenario_path)
    sweep = Sweep(str(path), base, keys, tuple(points), tuple(evaluate), chunk_size,
                  None if duration is None else float(duration))
    for i, overrides in itertools.chain.from_iterable(
            sweep.chunk(c) for c in range(sweep.n_chunks)):
        scenario_from_dict(point_data(sweep, overrides), f"{path} point {i}",
                           scenario_path.stem)
    return sweep


def evaluate_chunk(sweep: Sweep, index: int, nthread: int = 1) -> list[dict[str, Any]]:
    """Rows (inputs and metrics) of chunk `index`; deterministic, run on a Dask worker.

    The chunk's twin runs go through the batched runner (batch.run_summaries, `nthread`
    threads; one per single-threaded Dask worker by default).
    """
    from ..analysis.linear_model import build_linear_model, structural_zero_count
    from ..analysis.modes import spectral_abscissa
    from ..sim.batch import run_summaries

    points = sweep.chunk(index)
    scenarios = [scenario_from_dict(point_data(sweep, overrides), f"point {point}")
                 for point, overrides in points]
    summaries = (run_summaries(scenarios, nthread=nthread) if "twin" in sweep.evaluate
                 else [None] * len(points))
    rows = []
    for (point, overrides), scenario, s in zip(points, scenarios, summaries, strict=True):
        row: dict[str, Any] = {"point": point, **overrides}
        if "linear" in sweep.evaluate:
            p = scenario.params
            abscissa = spectral_abscissa(build_linear_model(p).a, structural_zero_count(p))
            row["linear_abscissa_per_s"] = abscissa
            row["linear_stable"] = bool(abscissa < 0)
        if s is not None:
            row["verdict"] = s["verdict"]
            row["settling_time_s"] = s["settling_time_s"]
            row["event_time_s"] = s["event_time_s"]
            row["peak_current_A"] = max(s["peak_current_A"].values())
            row["peak_deviation_m"] = max(s["peak_deviation_m"].values())
        rows.append(row)
    return rows


def _chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"chunk_{index:05d}.parquet"


def _write_rows(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .files import staged_file

    with staged_file(path) as tmp:
        pq.write_table(pa.Table.from_pylist(list(rows)), tmp)


def _check_manifest(sweep: Sweep, out: Path) -> None:
    from .files import atomic_write_json

    manifest = out / "manifest.json"
    if manifest.exists():
        try:
            held = json.loads(manifest.read_text()).get("fingerprint")
        except (OSError, ValueError):
            raise ParameterError(f"{manifest}: unreadable sweep manifest") from None
        if held != sweep.fingerprint():
            raise ParameterError(f"{out}: holds the results of a different sweep; "
                                 "choose another --out")
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(manifest, {"source": sweep.source, "fingerprint": sweep.fingerprint(),
                                 "points": len(sweep.points), "chunks": sweep.n_chunks})


class _Progress:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

    def __init__(self, total: int, done: int) -> None:
        self.total, self.done, self._last = total, done, -1
        self._tty = sys.stderr.isatty()
        self.show()

    def step(self) -> None:
        self.done += 1
        self.show()

    def show(self) -> None:
        tenth = 10 * self.done // max(self.total, 1)
        if not self._tty and tenth == self._last:
            return
        self._last = tenth
        bar = "#" * (30 * self.done // max(self.total, 1))
        end = "\r" if self._tty and self.done < self.total else "\n"
        sys.stderr.write(f"sweep [{bar:<30}] {self.done}/{self.total} chunks{end}")
        sys.stderr.flush()


def run_sweep(sweep: Sweep, out: str | Path, scheduler: str | None = None,
              progress: bool = True) -> dict[str, Any]:
    """Compute the missing chunks on Dask, then assemble results.parquet/.csv in `out`.

    scheduler: address of an existing Dask scheduler; None starts a LocalCluster on this
    machine (two single-threaded worker processes). Returns counts and the table's path.
    """
    from dask.distributed import Client, LocalCluster, as_completed

    out = Path(out)
    _check_manifest(sweep, out)
    pending = [c for c in range(sweep.n_chunks) if not _chunk_path(out, c).exists()]
    resumed = sweep.n_chunks - len(pending)
    bar = _Progress(sweep.n_chunks, resumed) if progress else None
    if pending:
        cluster = None if scheduler else LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        try:
            with Client(scheduler or cluster) as client:
                futures = {client.submit(evaluate_chunk, sweep, c, pure=False, retries=3): c
                           for c in pending}
                for future in as_completed(futures):
                    _write_rows(future.result(), _chunk_path(out, futures[future]))
                    if bar:
                        bar.step()
        finally:
            if cluster is not None:
                cluster.close()
    table = assemble(out, sweep.n_chunks)
    return {"points": len(sweep.points), "chunks": sweep.n_chunks, "resumed_chunks": resumed,
            "computed_chunks": len(pending), "table": str(table)}


def assemble(out: Path, n_chunks: int) -> Path:
    """Concatenate the chunks in order into results.parquet and results.csv (atomically)."""
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    from .files import staged_file

    table = pa.concat_tables([pq.read_table(_chunk_path(out, c)) for c in range(n_chunks)],
                             promote_options="default")
    path = out / "results.parquet"
    with staged_file(path) as tmp:
        pq.write_table(table, tmp)
    with staged_file(out / "results.csv") as tmp:
        pcsv.write_csv(table, tmp)
    return path


def read_results(out: str | Path) -> list[dict[str, Any]]:
    """The final table as a list of row dicts."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out) / "results.parquet").to_pylist()

