"""Sweeps on real Dask clusters: results, lazy points, chunk reuse, bad schedulers, clean output.

Most tests share one two-worker LocalCluster (`cluster`) and reach it through `--scheduler`;
the CLI test, the SIGINT test and the killed-worker test start their own.
"""

import json
import os
import pickle
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import dask
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from dask.distributed import Client, LocalCluster
from matplotlib.collections import PathCollection, QuadMesh

from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_margins
from maglev_twin.analysis.modes import mode_table
from maglev_twin.cli import main
from maglev_twin.interrupts import sigint
from maglev_twin.io.progress import progress
from maglev_twin.io.scenario import load_scenario
from maglev_twin.io.sweep import (
    CONNECT_TIMEOUT_S,
    FORKSERVER,
    WORKER_MODULES,
    _start_forkserver,
    chunk_path,
    dask_client,
    evaluate_chunk,
    linear_metrics,
    load_sweep,
    parse_scheduler_address,
    peak_after_arrival,
    plan,
    read_results,
    run_sweep,
    twin_metrics,
)
from maglev_twin.io.sweep_plot import sweep_figure
from maglev_twin.model.parameters import ParameterError
from maglev_twin.sim.twin import run_scenario

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"
KP, KD = "parameters.control.vertical.kp", "parameters.control.vertical.kd"


def write_sweep(folder: Path, duration: float = 0.004, chunk: int = 2,
                kp: tuple = (20.0, 150.0), kd: tuple = (0.005, 0.01, 0.03),
                evaluate: tuple = ("twin", "linear"), name: str = "sweep.toml",
                extra: str = "") -> Path:
    """A (kp, kd) grid sweep file over the default lift-off."""
    path = folder / name
    head = f"duration = {duration}\n" if duration is not None else ""
    path.write_text(f"""
[sweep]
scenario = "{LIFTOFF}"
evaluate = {json.dumps(list(evaluate))}
chunk_size = {chunk}
{head}
[grid]
"{KP}" = {list(kp)}
"{KD}" = {list(kd)}
{extra}
""")
    return path


def write_montecarlo(folder: Path, samples: int, chunk: int, seed: int = 3) -> Path:
    path = folder / f"mc_{samples}_{chunk}_{seed}.toml"
    path.write_text(f"""
[sweep]
scenario = "{LIFTOFF}"
evaluate = ["linear"]
chunk_size = {chunk}

[montecarlo]
samples = {samples}
seed = {seed}
[montecarlo.keys."parameters.table.mass"]
distribution = "uniform"
low = 11.0
high = 12.0
[montecarlo.keys."{KD}"]
distribution = "normal"
mean = 0.02
std = 0.002
""")
    return path


QUIET = {"show_progress": False, "figure": False}
"""run_sweep options of the tests that check the table, not the figure."""


@pytest.fixture(scope="module")
def cluster():
    """A two-worker LocalCluster shared by the module's tests (reached by --scheduler). Its
    workers fork from this process's forkserver, as the CLI's local cluster's do, which
    imported maglev_twin once (spawned, each imported it again: seconds per worker). A plain
    fork of this process, which runs threads (pytest-xdist's, Dask's), once deadlocked both
    workers at their start in CI: the fixture waited for them for good."""
    forked = _start_forkserver()
    with dask.config.set(FORKSERVER if forked else {}), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                         dashboard_address=":0") as shared:
        yield shared


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cluster) -> list[dict]:
    """The uninterrupted twin + linear sweep's table (the module's comparison baseline)."""
    folder = tmp_path_factory.mktemp("ref")
    run_sweep(load_sweep(write_sweep(folder)), folder / "out",
              scheduler=cluster.scheduler_address, **QUIET)
    return read_results(folder / "out")


# ---------------------------------------------------------------- table contents

def test_table_has_inputs_informative_metrics_and_nothing_constant(reference, tmp_path):
    assert [r["point"] for r in reference] == list(range(6))
    assert set(reference[0]) == {
        "point", KP, KD, "linear_stable", "least_damping_ratio", "least_damped_mode",
        "peak_sensitivity", "linear_loop", "verdict", "divergence", "settling_time_s",
        "event_time_s", "peak_current_A", "peak_deviation_after_liftoff_m"}
    by_gain = {(r[KP], r[KD]): r for r in reference}
    assert by_gain[20.0, 0.03]["linear_stable"] and not by_gain[150.0, 0.03]["linear_stable"]
    # a point of the table equals the same scenario run directly
    sweep = load_sweep(write_sweep(tmp_path))
    scenario = sweep.chunk(2).scenarios()[1]  # point 5: kp 150, kd 0.03
    assert run_scenario(scenario).summary["verdict"] == reference[5]["verdict"]
    assert evaluate_chunk(sweep.chunk(2)) == reference[4:6]
    # the linear columns are what `modes` and `margins` report for that point
    p = scenario.params
    modes = [m for m in mode_table(build_linear_model(p), p) if not m.structural]
    least = min(modes, key=lambda m: m.damping)
    assert reference[5]["least_damping_ratio"] == pytest.approx(least.damping)
    assert reference[5]["least_damped_mode"] == least.label
    assert reference[5]["peak_sensitivity"] is None  # only for stable loops
    gain_b = sweep.chunk(1).scenarios()[0].params  # point 2: kp 20, kd 0.03
    assert (reference[2][KP], reference[2][KD]) == (20.0, 0.03)
    assert reference[2]["peak_sensitivity"] == pytest.approx(
        max(m.ms for m in channel_margins(gain_b)), rel=2e-3)
    # varying columns, not the lift height or the integrator pole in every row
    assert len({r["least_damping_ratio"] for r in reference}) == 6
    after = {(r[KP], r[KD]): r["peak_deviation_after_liftoff_m"] for r in reference}
    assert len(set(after.values())) == 6 and max(after.values()) < 2.0e-4


def test_peak_sensitivity_matches_channel_margins_on_a_lightly_damped_loop(tmp_path):
    sweep = load_sweep(write_sweep(tmp_path, kp=(20.0, 80.0), kd=(0.002, 0.01),
                                   evaluate=("linear",)))
    rows = evaluate_chunk(sweep.chunk(0)) + evaluate_chunk(sweep.chunk(1))
    assert [(r[KP], r[KD]) for r in rows if r["linear_stable"]] == [
        (20.0, 0.002), (20.0, 0.01), (80.0, 0.01)]
    assert rows[3]["least_damping_ratio"] < 1e-3  # (80, 0.01): a sharp resonance
    assert rows[3]["peak_sensitivity"] == pytest.approx(
        max(m.ms for m in channel_margins(sweep.chunk(1).scenarios()[1].params)), rel=2e-3)


@pytest.mark.parametrize(("u", "expected"), [
    # overshoot past nominal after coming up from -200 µm: the overshoot and what follows
    (np.array([[-2e-4], [-1e-4], [3e-5], [-1e-5], [0.0]]), 3e-5),
    # a ring that swings back further than it overshot
    (np.array([[-2e-4], [1e-5], [-4e-5], [2e-6]]), 4e-5),
    # approaches without crossing: what is left at the end
    (np.array([[-2e-4], [-1e-5], [-2e-7]]), 2e-7),
    # never lifts: its 200 µm
    (np.array([[-2e-4], [-2e-4], [-2e-4]]), 2e-4),
    # a magnet starting at nominal (a levitated start, or a lateral pair) counts from the
    # start; the largest over the magnets
    (np.array([[0.0, -2e-4], [4e-6, -1e-4], [1e-6, 2e-5], [0.0, 0.0]]), 2e-5),
    (np.array([[5e-7, -2e-4], [9e-6, -1e-4], [1e-6, -1e-6]]), 9e-6),
])
def test_peak_deviation_after_liftoff(u, expected):
    assert peak_after_arrival(u) == pytest.approx(expected)


def test_non_finite_runs_are_unstable_and_no_nan_reaches_the_table(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its bad-control warnings into the working folder
    # a real run, its state turned non-finite from a sample on
    result = run_scenario(load_sweep(write_sweep(tmp_path)).chunk(0).scenarios()[0])
    k = result.timeseries["t"].size // 2
    for key in ("u_magnet", "current"):
        bad = result.timeseries[key].copy()
        bad[k:, 0] = np.nan if key == "u_magnet" else np.inf
        broken = type(result)(**{**vars(result), "timeseries": {**result.timeseries,
                                                                 key: bad}})
        row = twin_metrics(broken)
        assert row["verdict"] == "unstable" and row["peak_current_A"] is None
        assert row["event_time_s"] == result.timeseries["t"][k]
    # end to end: the largest gains the ranges allow (the 1e300 are now refused)
    path = tmp_path / "extreme.toml"
    path.write_text(f"""
[sweep]
scenario = "{LIFTOFF}"
chunk_size = 4
duration = 0.002
[grid]
"{KP}" = [20.0, 1e4]
"{KD}" = [0.03, 10.0]
"parameters.control.vertical.td" = [3e-6, 2e-7]
""")
    sweep = load_sweep(path)
    rows = evaluate_chunk(sweep.chunk(0)) + evaluate_chunk(sweep.chunk(1))
    for row in rows:
        assert all(not isinstance(v, float) or np.isfinite(v) for v in row.values())
        if row["verdict"] != "unstable":
            assert row["peak_current_A"] > 0 and row["divergence"] is None
    assert len(rows) == 8
    assert {r["verdict"] for r in rows} <= {"levitated", "saturated", "touchdown", "unstable"}
    assert rows[0]["verdict"] != "unstable"
    assert any(r["verdict"] != "levitated" for r in rows)  # the extreme corners do not hold


@pytest.mark.parametrize("where", ["out", "chunks", "dangling chunks"])
def test_an_output_folder_that_is_a_file_is_refused_first(tmp_path, capsys, where):
    """A file, or a dangling link (it crashed the first chunk's write), where a folder goes."""
    out = tmp_path / "out"
    if where == "out":
        out.write_text("a file")
    elif where == "chunks":
        out.mkdir()
        (out / "chunks").write_text("a file")
    else:
        out.mkdir()
        (out / "chunks").symlink_to(tmp_path / "nowhere")
    path = write_sweep(tmp_path, duration=None, evaluate=("linear",))
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists and is not a folder" in err[0]
    assert not (tmp_path / "out" / "manifest.json").exists()


@pytest.mark.parametrize("n_kp", [1, 112])
def test_a_point_over_the_memory_limit_is_refused_before_the_cluster(tmp_path, capsys, n_kp):
    """A twin sweep's points are checked against simulation.memory_limit_mb up front, in a
    grid of over UPFRONT_POINTS points too (every combination of the memory keys): one line
    naming the point, nothing written, no cluster started (it failed in a worker after the
    cluster start and left manifest.json)."""
    path = write_sweep(tmp_path, duration=None, kp=tuple(20.0 + k for k in range(n_kp)),
                       kd=(0.03,), extra='"simulation.duration" = [0.001, 0.5, 0.001]\n'
                       '"simulation.log_interval" = [100, 1, 100]\n'
                       '"simulation.memory_limit_mb" = [100.0]')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "point 4: simulation.memory_limit_mb: this run would keep" in err[0]
    assert not out.exists()


@pytest.mark.parametrize(("chunk", "fits"), [(100, True), (1, False)])
def test_a_sweep_the_disk_cannot_hold_is_refused_before_the_work(tmp_path, capsys,
                                                                 mount_tmpfs, chunk, fits):
    """32 bytes a table value (19 measured), 8 KiB a chunk file (a one-point chunk is a 3 kB
    file in a 4 KiB block) and 1 MiB a file: 400 points of 9 columns in 4 chunks fit a 6 MiB
    disk (the sweep goes on to its scheduler), in 400 chunks they do not, and nothing is
    written (a full disk failed after the computation, leaving the manifest and chunks)."""
    disk = mount_tmpfs("small", size="6m")
    path = write_sweep(tmp_path, duration=None, evaluate=("linear",), chunk=chunk,
                       kp=tuple(float(k) for k in range(1, 21)),
                       kd=tuple(0.001 * k for k in range(1, 21)))
    if fits:
        assert plan(load_sweep(path), disk / "out") == (False, [])
    else:
        assert main(["sweep", str(path), "--out", str(disk / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "No space left on device" in err[0], err
    assert list(disk.iterdir()) == []


# ---------------------------------------------------------------- lazy points, small tasks

def test_grid_points_are_generated_per_chunk_and_tasks_carry_only_their_own(tmp_path):
    small = load_sweep(write_sweep(tmp_path, kp=(1.0, 2.0), kd=(0.01, 0.02, 0.03),
                                   evaluate=("linear",), name="small.toml"))
    assert small.n_points == 6 and small.n_chunks == 3
    assert [small.point(i) for i in range(6)] == [
        (1.0, 0.01), (1.0, 0.02), (1.0, 0.03), (2.0, 0.01), (2.0, 0.02), (2.0, 0.03)]
    assert small.chunk(1).values == ((1.0, 0.03), (2.0, 0.01))
    assert list(small.chunk(2).point_ids) == [4, 5]
    # a 10^6-point grid loads at once, and each task is as small as in a 6-point grid
    kp = tuple(float(v) for v in np.geomspace(1, 500, 1000))
    kd = tuple(float(v) for v in np.geomspace(1e-4, 0.1, 1000))
    start = time.perf_counter()
    big = load_sweep(write_sweep(tmp_path, kp=kp, kd=kd, evaluate=("linear",), name="big.toml"))
    assert time.perf_counter() - start < 20.0  # listing and checking every point: minutes
    assert big.n_points == 10**6
    assert big.point(999_999) == (500.0, kd[-1]) and big.point(1000) == (kp[1], kd[0])
    size_small, size_big = (len(pickle.dumps(s.chunk(0))) for s in (small, big))
    assert size_big < 1.2 * size_small + 500


def test_montecarlo_samples_do_not_depend_on_chunking(tmp_path):
    a = load_sweep(write_montecarlo(tmp_path, 20, chunk=3))
    b = load_sweep(write_montecarlo(tmp_path, 20, chunk=7))
    other_seed = load_sweep(write_montecarlo(tmp_path, 20, chunk=3, seed=4))
    values = [v for c in range(a.n_chunks) for v in a.chunk(c).values]
    assert values == [v for c in range(b.n_chunks) for v in b.chunk(c).values]
    assert values != [other_seed.point(i) for i in range(20)]
    mass = np.array([v[0] for v in values])
    assert np.all((mass >= 11.0) & (mass <= 12.0)) and mass.std() > 0.1
    assert a.fingerprint != b.fingerprint != other_seed.fingerprint


# ---------------------------------------------------------------- durations and overlaps

@pytest.mark.parametrize(("head", "grid", "needle"), [
    ("duration = 0.01", '"simulation.duration" = [0.002, 0.004]',
     "sweep.duration: grid.simulation.duration also sets simulation.duration"),
    ("duration = 0.01", '"simulation" = [{duration = 0.002}]',
     "sweep.duration: grid.simulation also sets simulation.duration"),
    ("", '"parameters.table" = [{mass = 11.0}]\n"parameters.table.mass" = [11.0]',
     "grid.parameters.table: overlaps grid.parameters.table.mass"),
    ("", f'"parameters.control.vertical" = [{{kp = 20.0}}]\n"{KP}" = [20.0]',
     "grid.parameters.control.vertical: overlaps"),
])
def test_overlapping_keys_are_refused(tmp_path, capsys, head, grid, needle):
    path = tmp_path / "s.toml"
    path.write_text(f'[sweep]\nscenario = "{LIFTOFF}"\n{head}\n[grid]\n{grid}\n')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()


GRID_OF_1E24 = "".join(f"'parameters.control.{k}' = {list(range(1, 1001))}\n" for k in (
    "vertical.kp", "vertical.ki", "lateral.kp", "lateral.ki", "channels.z1.kp", "channels.z2.kp",
    "channels.z3.kp", "channels.z4.kp"))
"""Eight keys of 1000 values: more points than an int64 counts (it was a traceback)."""


@pytest.mark.parametrize(("text", "needle"), [
    ("[sweep]\nscenario = 'x.toml'\n[grid]\n'a.b' = [1]\n", "x.toml: cannot read"),
    ("[swep]\n", "swep: unknown section"),
    ("sweep = 3\n", "sweep: expected a table"),
    ("[sweep]\nscenario = 'S'\nchunk_size = 0\n[grid]\n'a.b' = [1]\n", "sweep.chunk_size"),
    ("[sweep]\nscenario = 'S'\n", "give exactly one"),
    ("[sweep]\nscenario = 'S'\n[grid]\n'parameters.table.mas' = [1.0]\n",
     "table.mas: unknown key (did you mean 'mass'?)"),
    ("[sweep]\nscenario = 'S'\n[grid]\n'parameters.table.mass' = [-1.0]\n", "must be in [0.1"),
    ("[sweep]\nscenario = 'S'\n[grid]\n'parameters.table.mass' = []\n", "non-empty list"),
    ("[sweep]\nscenario = 'S'\n[montecarlo]\nsamples = 3\n"
     "[montecarlo.keys.'parameters.table.mass']\ndistribution = 'gamma'\n", "distribution"),
    ("[sweep]\nscenario = 'S'\n[montecarlo]\nsamples = 3\nseed = -1\n"
     "[montecarlo.keys.'parameters.table.mass']\ndistribution = 'normal'\nmean = 11.0\n"
     "std = 0.1\n", "montecarlo.seed: expected a whole number >= 0"),
    ("[sweep]\nscenario = 'S'\nmontecarlo = 5\n", "sweep.montecarlo: unknown key"),
    ("[sweep]\nscenario = 'S'\n[montecarlo]\nsamples = 4\n"
     "[montecarlo.keys.'parameters.table.mass']\ndistribution = 'normal'\nmean = 11.0\n"
     "std = 30.0\n", "parameters.table.mass: must be in [0.1"),
    ("[sweep]\nscenario = 'S'\n[grid]\n" + GRID_OF_1E24,
     f"grid: {10**24} points (1000 x 1000 x 1000 x 1000 x 1000 x 1000 x 1000 x 1000), at most "
     "1000000000"),
    ("[sweep]\nscenario = 'S'\n[montecarlo]\nsamples = 10000000000\n"
     "[montecarlo.keys.'parameters.table.mass']\ndistribution = 'normal'\nmean = 11.0\n"
     "std = 0.1\n", "montecarlo.samples: 10000000000, at most 1000000000"),
    ("[sweep]\nscenario = 'S'\nchunk_size = 1000000\n[grid]\n'a.b' = [1]\n",
     "sweep.chunk_size: 1000000, at most 100000"),
])
def test_bad_sweep_files_give_one_line_and_exit_2(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("'S'", repr(str(LIFTOFF))))
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()


def test_an_invalid_point_found_by_a_worker_stops_the_sweep_in_one_line(tmp_path, cluster):
    # dt <= min(T_s, T_a) / 5 fails only at (dt 6 µs, T_s 20 µs): neither a grid value alone
    # nor a corner, so it is found on the worker, not up front
    path = tmp_path / "interplay.toml"
    path.write_text(f"""
[sweep]
scenario = "{LIFTOFF}"
evaluate = ["linear"]
chunk_size = 2
[grid]
"simulation.timestep" = [2e-6, 6e-6, 1e-6]
"parameters.electronics.sensor_time_constant" = [31e-6, 20e-6, 40e-6]
""")
    with pytest.raises(ParameterError, match="point 4"):
        load_sweep(path)  # all 9 points checked up front by default
    sweep = load_sweep(path, upfront_points=4)
    with pytest.raises(ParameterError, match=r"interplay.toml point 4: .*timestep"):
        run_sweep(sweep, tmp_path / "o", scheduler=cluster.scheduler_address,
                  **QUIET)
    assert not (tmp_path / "o" / "results.parquet").exists()
    assert not chunk_path(tmp_path / "o", 2).exists()


def test_grid_over_duration_runs_each_duration(tmp_path):
    path = tmp_path / "d.toml"
    path.write_text(f'[sweep]\nscenario = "{LIFTOFF}"\nevaluate = ["twin"]\nchunk_size = 3\n'
                    '[grid]\n"simulation.duration" = [0.001, 0.002, 0.003]\n')
    sweep = load_sweep(path)
    assert [s.simulation.duration for s in sweep.chunk(0).scenarios()] == [0.001, 0.002, 0.003]
    rows = evaluate_chunk(sweep.chunk(0))
    assert [r["simulation.duration"] for r in rows] == [0.001, 0.002, 0.003]


# ---------------------------------------------------------------- chunks, manifest, resume

def _linear_sweep(folder: Path, kp: tuple = (10.0, 20.0, 40.0), name: str = "lin.toml"):
    return load_sweep(write_sweep(folder, duration=None, chunk=2, kp=kp, kd=(0.01, 0.03),
                                  evaluate=("linear",), name=name))


def test_chunks_of_another_sweep_are_refused_without_the_manifest(tmp_path, cluster):
    out = tmp_path / "out"
    run_sweep(_linear_sweep(tmp_path), out, scheduler=cluster.scheduler_address,
              **QUIET)
    (out / "manifest.json").unlink()
    before = {p.name: p.read_bytes() for p in (out / "chunks").iterdir()}
    other = _linear_sweep(tmp_path, kp=(11.0, 22.0, 44.0), name="other.toml")
    with pytest.raises(ParameterError, match="chunk of a different sweep"):
        run_sweep(other, out, scheduler=cluster.scheduler_address, **QUIET)
    assert {p.name: p.read_bytes() for p in (out / "chunks").iterdir()} == before
    assert not (out / "manifest.json").exists()
    # with the manifest in place, the different sweep is refused by it
    run_sweep(_linear_sweep(tmp_path), out, scheduler=cluster.scheduler_address,
              **QUIET)
    with pytest.raises(ParameterError, match="different sweep"):
        run_sweep(other, out, scheduler=cluster.scheduler_address, **QUIET)


@pytest.mark.parametrize("damage", ["empty", "garbage", "truncated", "inputs", "schema"])
def test_damaged_chunks_are_recomputed(tmp_path, cluster, damage):
    sweep = _linear_sweep(tmp_path)
    out = tmp_path / "out"
    run_sweep(sweep, out, scheduler=cluster.scheduler_address, **QUIET)
    good = read_results(out)
    path = chunk_path(out, 1)
    if damage == "empty":
        path.write_bytes(b"")
    elif damage == "garbage":
        path.write_bytes(b"PAR1 not a parquet file")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:-40])
    else:  # the right fingerprint, but rows that are not this chunk's
        table = pq.read_table(path)
        if damage == "inputs":
            table = table.set_column(1, KP, [[99.0, 99.0]])
        else:
            table = table.drop_columns(["least_damped_mode"])
        pq.write_table(table, path)
    result = run_sweep(sweep, out, scheduler=cluster.scheduler_address, **QUIET)
    assert (result["resumed_chunks"], result["computed_chunks"]) == (2, 1)
    assert read_results(out) == good


@pytest.mark.parametrize("text", ["[1, 2, 3]", "null", "not json", '{"points": 6}',
                                  '{"fingerprint": 5}', ""])
def test_a_manifest_that_is_not_ours_is_refused_and_kept(tmp_path, capsys, text):
    path = write_sweep(tmp_path, duration=None, evaluate=("linear",))
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text(text)
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "manifest.json: not a sweep manifest" in err[0]
    assert (out / "manifest.json").read_text() == text
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


def test_finished_sweep_reassembles_without_a_cluster(tmp_path, cluster):
    sweep = _linear_sweep(tmp_path)
    out = tmp_path / "out"
    run_sweep(sweep, out, scheduler=cluster.scheduler_address, **QUIET)
    (out / "results.parquet").unlink()
    result = run_sweep(sweep, out, scheduler="tcp://127.0.0.1:1", **QUIET)
    assert (result["resumed_chunks"], result["computed_chunks"]) == (3, 0)
    assert [r[KP] for r in read_results(out)] == [10.0, 10.0, 20.0, 20.0, 40.0, 40.0]
    csv = (out / "results.csv").read_text()
    assert "nan" not in csv.lower() and csv.count("\n") == 7


def test_killed_worker_loses_nothing(reference, tmp_path, cluster):
    sweep = load_sweep(write_sweep(tmp_path, chunk=1))
    out = tmp_path / "out"
    with Client(cluster) as client:
        pids = client.run(os.getpid)
        done: dict = {}
        worker = threading.Thread(target=lambda: done.update(
            run_sweep(sweep, out, scheduler=cluster.scheduler_address, **QUIET)))
        worker.start()
        deadline = time.time() + 60
        while not list((out / "chunks").glob("chunk_*.parquet")) and time.time() < deadline:
            time.sleep(0.02)  # finished chunks only, not the hidden staging files
        written_at_kill = len(list((out / "chunks").glob("chunk_*.parquet")))
        os.kill(next(iter(pids.values())), signal.SIGKILL)
        worker.join(timeout=120)
        client.wait_for_workers(2, timeout=60)  # the nanny restarts it for the next tests
    assert 1 <= written_at_kill < 6
    assert done["computed_chunks"] == 6
    assert read_results(out) == reference


class _InterruptedWhileCollected:
    """An object whose finaliser receives a SIGINT (sent to this process, then waited for)."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.time() + 5
        while time.time() < deadline:  # Python runs the handler between these bytecodes
            pass


def test_a_ctrl_c_a_finaliser_swallows_is_still_recorded_for_the_sweep_loop(capfd,
                                                                           sigint_handled):
    """Python swallows a KeyboardInterrupt raised inside __del__ (and prints "Exception
    ignored" with a traceback); the sweep's chunk loop runs under sigint("raise"), which
    records every SIGINT and keeps that traceback off stderr, so the loop raises the
    interrupt again at its next chunk. Outside a finaliser it raises at once. Where SIGINT is
    ignored (a process started in the background), it stays ignored."""
    unraisable: list[type] = []  # what reaches Python's hook for errors in finalisers
    hook, sys.unraisablehook = sys.unraisablehook, lambda u: unraisable.append(u.exc_type)
    try:
        with sigint("raise") as held:  # no KeyboardInterrupt leaves the block: it landed
            _InterruptedWhileCollected()  # in __del__ (collected at once), and was recorded
        assert held == [signal.SIGINT] and unraisable == []
        assert capfd.readouterr().err == ""
        with pytest.raises(KeyboardInterrupt), sigint("raise") as held:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        assert held == [signal.SIGINT]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a process started in the background
        with sigint("raise") as held:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
        assert held == [] and signal.getsignal(signal.SIGINT) == signal.SIG_IGN  # still ignored
    finally:
        sys.unraisablehook = hook


def test_ctrl_c_prints_one_line_and_the_cli_resumes_to_the_whole_table(tmp_path, capfd,
                                                                     cluster, sigint_handled):
    """Ctrl-C in a terminal (SIGINT to the driver and its local cluster's workers) mid-sweep:
    one line, exit 130, the finished chunks kept. The CLI run again (on the shared cluster)
    computes only the rest and prints one line and no Dask noise; the table holds every point
    once, each row equal to its point evaluated alone (every 13th checked)."""
    kp = tuple(float(v) for v in np.geomspace(2, 200, 10))
    kd = tuple(float(v) for v in np.geomspace(2e-4, 0.1, 8))
    path = write_sweep(tmp_path, duration=None, chunk=2, kp=kp, kd=kd, evaluate=("linear",))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "maglev_twin", "sweep", str(path),
                             "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 90
    while len(list((out / "chunks").glob("chunk_*.parquet"))) < 2 and time.time() < deadline:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: driver and workers
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (stdout, stderr)
    assert stderr.splitlines() == ["maglev-twin: interrupted"] and stdout == ""
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("chunk_*.parquet")}
    assert 2 <= len(kept) < 40 and not (out / "results.parquet").exists()
    capfd.readouterr()
    assert main(["sweep", str(path), "--out", str(out),
                 "--scheduler", cluster.scheduler_address]) == 0
    captured = capfd.readouterr()
    assert captured.err == ""
    assert captured.out.splitlines() == [
        f"80 points in 40 chunks ({len(kept)} already done, {40 - len(kept)} computed) -> "
        f"{out / 'results.parquet'}, {out / 'sweep.png'}"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("chunk_*.parquet")
            if p.name in kept} == kept  # nothing computed twice
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "manifest.json").read_text())["points"] == 80
    rows = read_results(out)
    assert [r["point"] for r in rows] == list(range(80))
    assert sorted((r[KP], r[KD]) for r in rows) == sorted((a, b) for a in kp for b in kd)
    for row in rows[::13]:
        alone = linear_metrics(load_scenario(LIFTOFF, [f"{KP}={row[KP]!r}",
                                                       f"{KD}={row[KD]!r}"]))
        assert {k: row[k] for k in alone} == alone


def test_a_local_cluster_starts_and_ends_without_dask_noise(tmp_path, capfd):
    """The cluster a sweep starts without --scheduler (two worker processes forked from a
    forkserver): a task runs, the workers ignore SIGINT and hold the analysis modules before
    their first task (imported once, in the forkserver), a twin chunk evaluated there equals
    the same chunk evaluated here, and neither the cluster's start nor its end writes to
    stdout or stderr (Dask's heartbeat tracebacks once followed a sweep that ended well)."""
    chunk = load_sweep(write_sweep(tmp_path, duration=0.002, kp=(20.0,), kd=(0.03,),
                                   evaluate=("twin",))).chunk(0)
    with dask_client(None, forked_workers=True) as client:
        assert client.submit(evaluate_chunk, chunk).result() == evaluate_chunk(chunk)
        assert len(client.scheduler_info()["workers"]) == 2
        assert set(client.run(signal.getsignal, signal.SIGINT).values()) == {signal.SIG_IGN}
        loaded = client.run(eval, f"{sorted(WORKER_MODULES)} and {{'control', 'mujoco'}}"
                                  " <= set(__import__('sys').modules)")
        assert set(loaded.values()) == {True}
        blas = client.run(eval, "{p['num_threads'] for p in __import__('threadpoolctl')"
                                ".threadpool_info() if p['user_api'] == 'blas'}")
        assert list(blas.values()) == [{1}, {1}]  # Dask's worker environment, as spawned
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""


def test_ctrl_c_while_a_local_cluster_starts_is_raised_once_it_is_up(capfd, sigint_handled):
    """SIGINT to this process as soon as a forked-worker cluster's start has taken over
    SIGINT (the driver used to ignore it then, and a Ctrl-C in the first seconds of a sweep
    was lost): held until the cluster is up, then KeyboardInterrupt, before the caller's block
    runs; the cluster closes without a line from Dask."""
    own = signal.getsignal(signal.SIGINT)

    def holding() -> bool:  # the start's handler is in place (not ours, not SIG_IGN)
        handler = signal.getsignal(signal.SIGINT)
        return callable(handler) and handler is not own

    done = threading.Event()

    def interrupt_the_start() -> None:
        while not holding() and not done.is_set():
            time.sleep(0.0005)
        if not done.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt_the_start)
    entered = []
    sender.start()
    try:
        with pytest.raises(KeyboardInterrupt), dask_client(None, forked_workers=True):
            entered.append(True)
            time.sleep(10)
    finally:
        done.set()  # no stray SIGINT after the test, whatever happened
        sender.join()
    assert entered == []
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""


def test_no_figure_writes_the_table_only(tmp_path, capsys, cluster):
    path = write_sweep(tmp_path, duration=None, evaluate=("linear",))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--scheduler",
                 cluster.scheduler_address, "--no-figure", "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"6 points in 3 chunks (0 already done, 3 computed) -> {out / 'results.parquet'}"]
    assert not (out / "sweep.png").exists() and len(read_results(out)) == 6


# ---------------------------------------------------------------- schedulers

@pytest.mark.parametrize(("text", "address"), [
    ("tcp://127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("scheduler.example.org:1", "tcp://scheduler.example.org:1"),
    (" tcp://node-7:65535 ", "tcp://node-7:65535"),
    ("[::1]:8786", "tcp://[::1]:8786"),
])
def test_scheduler_addresses_are_normalised(text, address):
    assert parse_scheduler_address(text) == address


@pytest.mark.parametrize("text", ["garbage", "http://127.0.0.1:8786", "tcp://host",
                                  "tcp://host:0", "host:99999", "tcp://:8786", "ucx://h:1",
                                  "host:80/path", ""])
def test_bad_scheduler_address_is_refused_before_anything_else(tmp_path, capsys, text):
    missing = tmp_path / "no_such_sweep.toml"  # the address is checked first
    assert main(["sweep", str(missing), "--out", str(tmp_path / "o"), "--scheduler", text]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("maglev-twin: error: --scheduler: expected")
    assert not (tmp_path / "o").exists()


def _serve_once(reply: bytes) -> tuple[socket.socket, str]:
    """A TCP server on a free local port that answers every connection with `reply`."""
    server = socket.create_server(("127.0.0.1", 0))

    def answer() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            with conn:
                conn.sendall(reply)
                time.sleep(0.2)

    threading.Thread(target=answer, daemon=True).start()
    return server, f"tcp://127.0.0.1:{server.getsockname()[1]}"


@pytest.mark.parametrize("reply", [b"HTTP/1.1 400 Bad Request\r\n\r\n" * 4, b"\xff" * 64])
def test_a_server_that_is_not_dask_is_refused_in_one_line(tmp_path, capsys, reply):
    server, address = _serve_once(reply)
    with server:
        start = time.perf_counter()
        assert main(["sweep", str(write_sweep(tmp_path)), "--out", str(tmp_path / "o"),
                     "--scheduler", address]) == 2
        assert time.perf_counter() - start < CONNECT_TIMEOUT_S + 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"maglev-twin: error: --scheduler: {address}")
    assert not (tmp_path / "o").exists()


def test_unreachable_or_wrong_dask_address_fails_within_the_timeout(tmp_path, cluster):
    free = socket.create_server(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens there now
    worker = next(iter(cluster.scheduler_info["workers"]))
    sweep = load_sweep(write_sweep(tmp_path))
    for address, needle in ((f"127.0.0.1:{port}", "no Dask scheduler answered at tcp://"
                             f"127.0.0.1:{port} within 0.5 s"),
                            (worker, "is not a Dask scheduler (it answered as Worker)")):
        start = time.perf_counter()
        with pytest.raises(ParameterError, match=f"^--scheduler: .*{re.escape(needle)}"):
            run_sweep(sweep, tmp_path / "o", scheduler=address, connect_timeout_s=0.5)
        assert time.perf_counter() - start < 3.0
        assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- figure and progress

def _scatter_counts(ax) -> list[int]:
    """Points drawn by each verdict's markers (the shading is a QuadMesh, not counted)."""
    return sorted(len(c.get_offsets()) for c in ax.collections
                  if isinstance(c, PathCollection))


def test_sweep_figure_is_a_verdict_map_or_a_scatter(reference, tmp_path, cluster):
    # the twin grid: one marker per point, by twin verdict, and the linear-stable shading
    grid = load_sweep(write_sweep(tmp_path))
    table = tmp_path / "table.parquet"
    pq.write_table(pa.Table.from_pylist(reference, schema=grid.schema()), table)
    (ax,) = sweep_figure(grid, table).axes
    verdicts = [r["verdict"] for r in reference]
    assert _scatter_counts(ax) == sorted(verdicts.count(v) for v in set(verdicts))
    assert any(isinstance(c, QuadMesh) for c in ax.collections)
    legend = {t.get_text() for t in ax.figure.legends[0].get_texts()}
    assert legend == set(verdicts) | {"linear model stable"}
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("vertical.kp", "vertical.kd")
    # a linear-only grid spanning two decades of kp: log x axis, linear verdict markers
    wide = load_sweep(write_sweep(tmp_path, duration=None, kp=(2.0, 20.0, 200.0),
                                  kd=(0.01, 0.03), evaluate=("linear",), name="wide.toml"))
    out = tmp_path / "wide"
    run_sweep(wide, out, scheduler=cluster.scheduler_address, show_progress=False)
    (ax,) = sweep_figure(wide, out / "results.parquet").axes
    assert (ax.get_xscale(), ax.get_yscale()) == ("log", "linear")
    stable = [r["linear_stable"] for r in read_results(out)]
    assert _scatter_counts(ax) == sorted(n for n in (stable.count(True), stable.count(False))
                                         if n)
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Monte Carlo: a scatter of the first two keys
    mc = load_sweep(write_montecarlo(tmp_path, 6, chunk=3))
    out = tmp_path / "mc"
    run_sweep(mc, out, scheduler=cluster.scheduler_address, **QUIET)
    ax, colour_bar = sweep_figure(mc, out / "results.parquet").axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("table.mass", "vertical.kd")
    assert colour_bar.get_ylabel() == "least damping ratio of the linear model"
    assert sum(_scatter_counts(ax)) == 6
    assert not any(isinstance(c, QuadMesh) for c in ax.collections)


def test_progress_draws_on_a_terminal_only(monkeypatch, on_terminal):
    def bars() -> None:
        with progress(10, "sweep", True, initial=4, unit="point") as bar:
            bar.update(6)
        with progress(10, "quiet", False) as bar:
            bar.update(10)

    _, drawn = on_terminal(bars)
    assert "sweep" in drawn and "10/10" in drawn and "4/10" in drawn and "quiet" not in drawn
    read_end, write_end = os.pipe()
    with os.fdopen(write_end, "w") as pipe:
        monkeypatch.setattr(sys, "stderr", pipe)
        with progress(5, "piped", True) as bar:
            bar.update(5)
    with os.fdopen(read_end) as piped:
        assert piped.read() == ""


def test_a_point_the_sampled_loop_analysis_refuses_gets_empty_linear_columns():
    """A 0.03 s sample (the open-loop table grows by e^17.7 over it): no linear columns, where
    a 50 µs sample of the same controller gets them; the sweep goes on (the twin runs both)."""
    slow, fast = (linear_metrics(load_scenario(LIFTOFF, ["controller.kind='pid'",
                                                         f"controller.sample_time={t}"]))
                  for t in (0.03, 5e-5))
    assert slow["linear_stable"] is None and slow["peak_sensitivity"] is None
    assert fast["linear_stable"] is not None and fast["least_damping_ratio"] is not None
