"""Sweeps on a real Dask LocalCluster: results, a killed worker, an interrupted sweep resumed."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from dask.distributed import Client, LocalCluster

from maglev_twin.cli import main
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.io.sweep import evaluate_chunk, load_sweep, point_data, read_results, run_sweep
from maglev_twin.model.parameters import ParameterError
from maglev_twin.sim.twin import run_scenario

ROOT = Path(__file__).resolve().parents[1]


def write_sweep(folder: Path, duration: float = 0.004, chunk: int = 2) -> Path:
    path = folder / "sweep.toml"
    path.write_text(f"""
[sweep]
scenario = "{ROOT / 'scenarios' / 'liftoff.toml'}"
chunk_size = {chunk}
duration = {duration}

[grid]
"parameters.control.vertical.kp" = [20.0, 150.0]
"parameters.control.vertical.kd" = [0.005, 0.01, 0.03]
""")
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[dict]:
    """The uninterrupted sweep's table (the module's comparison baseline)."""
    folder = tmp_path_factory.mktemp("ref")
    run_sweep(load_sweep(write_sweep(folder)), folder / "out", progress=False)
    return read_results(folder / "out")


def test_sweep_table_has_inputs_and_metrics_of_each_point(reference, tmp_path):
    assert [r["point"] for r in reference] == list(range(6))
    assert {r["parameters.control.vertical.kp"] for r in reference} == {20.0, 150.0}
    by_gain = {(r["parameters.control.vertical.kp"], r["parameters.control.vertical.kd"]): r
               for r in reference}
    assert by_gain[20.0, 0.03]["linear_stable"] and not by_gain[150.0, 0.03]["linear_stable"]
    # a point of the table equals the same scenario run directly
    sweep = load_sweep(write_sweep(tmp_path))
    direct = run_scenario(scenario_from_dict(point_data(sweep, sweep.chunk(2)[1][1]))).summary
    row = reference[5]
    assert row["verdict"] == direct["verdict"]
    assert row["peak_deviation_m"] == max(direct["peak_deviation_m"].values())
    assert evaluate_chunk(sweep, 2) == reference[4:6]


def test_killed_worker_loses_nothing(reference, tmp_path):
    sweep = load_sweep(write_sweep(tmp_path, chunk=1))
    out = tmp_path / "out"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)
        done: dict = {}
        worker = threading.Thread(target=lambda: done.update(
            run_sweep(sweep, out, scheduler=cluster.scheduler_address, progress=False)))
        worker.start()
        deadline = time.time() + 60
        while not list((out / "chunks").glob("*.parquet")) and time.time() < deadline:
            time.sleep(0.05)
        written_at_kill = len(list((out / "chunks").glob("*.parquet")))
        os.kill(next(iter(pids.values())), signal.SIGKILL)
        worker.join(timeout=120)
    assert 1 <= written_at_kill < 6
    assert done["computed_chunks"] == 6
    assert read_results(out) == reference


def test_interrupted_sweep_resumes_to_the_same_table(reference, tmp_path):
    path = write_sweep(tmp_path, chunk=1)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "maglev_twin", "sweep", str(path),
                             "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 90
    while len(list((out / "chunks").glob("*.parquet"))) < 2 and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.parquet")}
    assert len(kept) >= 2 and not (out / "results.parquet").exists()
    result = run_sweep(load_sweep(path), out, progress=False)
    assert result["resumed_chunks"] == len(kept)
    assert result["computed_chunks"] == 6 - len(kept)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.parquet")
            if p.name in kept} == kept  # nothing computed twice
    assert read_results(out) == reference


def test_other_sweep_in_same_folder_is_refused(tmp_path):
    out = tmp_path / "out"
    run_sweep(load_sweep(write_sweep(tmp_path)), out, progress=False)
    other = load_sweep(write_sweep(tmp_path, duration=0.003))
    with pytest.raises(ParameterError, match="different sweep"):
        run_sweep(other, out, progress=False)


@pytest.mark.parametrize(("text", "needle"), [
    ("[sweep]\nscenario = 'x.toml'\n[grid]\n'a.b' = [1]\n", "x.toml: cannot read"),
    ("[swep]\n", "swep: unknown section"),
    ("[sweep]\nscenario = 'S'\nchunk_size = 0\n[grid]\n'a.b' = [1]\n", "sweep.chunk_size"),
    ("[sweep]\nscenario = 'S'\n", "give exactly one"),
    ("[sweep]\nscenario = 'S'\n[grid]\n'parameters.table.mas' = [1.0]\n",
     "table.mas: unknown key (did you mean 'mass'?)"),
    ("[sweep]\nscenario = 'S'\n[grid]\n'parameters.table.mass' = [-1.0]\n", "must be in [0.1"),
    ("[sweep]\nscenario = 'S'\n[montecarlo]\nsamples = 3\n"
     "[montecarlo.keys.'parameters.table.mass']\ndistribution = 'gamma'\n", "distribution"),
])
def test_bad_sweep_files_give_one_line_and_exit_2(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("'S'", repr(str(ROOT / "scenarios" / "liftoff.toml"))))
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()
