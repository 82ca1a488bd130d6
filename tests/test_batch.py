"""Batched runs: each result equals the single run, in order, on several threads."""

from pathlib import Path

import numpy as np
import pytest

from maglev_twin.io.scenario import load_scenario
from maglev_twin.sim.batch import ModelCache, run_batch, run_summaries
from maglev_twin.sim.twin import run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def grid() -> list:
    sets = [["parameters.control.vertical.kp=20"], ["parameters.control.vertical.kp=40"],
            ["parameters.control.vertical.kd=0.005"], ["controller.sample_time=4e-6"],
            ["parameters.control.vertical.kd=0.0"]]  # the last one diverges
    return [load_scenario(SCENARIOS / "liftoff_B.toml", s, duration=0.01 if k < 4 else 0.04)
            for k, s in enumerate(sets)]


def test_batch_results_equal_single_runs_in_order() -> None:
    scenarios = grid()
    batch = run_batch(scenarios, nthread=2)
    assert len(batch) == len(scenarios)
    for sc, got in zip(scenarios, batch, strict=True):
        solo = run_scenario(sc)
        assert got.scenario.params == sc.params
        for key in ("u_magnet", "current", "contact"):
            ref = solo.timeseries[key]
            np.testing.assert_array_equal(got.timeseries[key], ref)
        assert got.summary["verdict"] == solo.summary["verdict"]
        assert got.summary["steps"] == solo.summary["steps"]
    assert batch[-1].summary["verdict"] == "unstable"


def test_summaries_match_batch_summaries() -> None:
    scenarios = grid()[:3]
    full = [r.summary for r in run_batch(scenarios, nthread=1)]
    lean = run_summaries(scenarios, nthread=2)
    for a, b in zip(full, lean, strict=True):
        a, b = dict(a), dict(b)
        for key in ("wall_time_s", "us_per_step"):
            a.pop(key), b.pop(key)
        assert a == b


def test_model_cache_shares_models_across_gains_only() -> None:
    cache = ModelCache()
    a, b = grid()[:2]
    c = load_scenario(SCENARIOS / "liftoff_B.toml", ["parameters.geometry.delta=0.01"])
    dt = a.simulation.timestep
    assert cache.get(a.params, dt) is cache.get(b.params, dt)
    assert cache.get(c.params, dt) is not cache.get(a.params, dt)
    assert cache.get(a.params, dt / 2) is not cache.get(a.params, dt)


def test_top_level_exports_are_the_entry_points_and_load_lazily() -> None:
    """maglev_twin.run_scenario, run_batch, run_summaries, load_scenario, Parameters are the
    modules' own functions; `import maglev_twin`, and the command line's entry module, load
    neither numpy nor MuJoCo nor numba (so the CLI catches a Ctrl-C from its first line)."""
    import subprocess
    import sys

    import maglev_twin
    from maglev_twin.model.parameters import ParameterError, Parameters

    assert maglev_twin.run_scenario is run_scenario and maglev_twin.run_batch is run_batch
    assert maglev_twin.run_summaries is run_summaries
    assert maglev_twin.load_scenario is load_scenario and maglev_twin.Parameters is Parameters
    assert maglev_twin.ParameterError is ParameterError and "Parameters" in dir(maglev_twin)
    code = ("import sys, maglev_twin.cli; entry = {'argparse', 'signal'} & set(sys.modules); "
            "import maglev_twin.cli.app; "
            "print(sorted({'mujoco', 'numba', 'numpy'} & set(sys.modules)), sorted(entry))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    assert out.strip() == "[] []"  # the process entry module: not even argparse


def test_run_scenario_takes_a_scenario_file(tmp_path) -> None:
    """run_scenario("path.toml") loads the file (as the CLI does) and runs it."""
    import maglev_twin

    path = tmp_path / "short.toml"
    path.write_text("[simulation]\nduration = 0.002\n[initial]\non_pads = false\n")
    result = maglev_twin.run_scenario(path)
    assert result.summary["steps"] == 1000 and result.summary["verdict"] == "levitated"
    again = maglev_twin.run_scenario(str(path))
    np.testing.assert_array_equal(again.timeseries["pose"], result.timeseries["pose"])


@pytest.mark.parametrize("nthread", [0, -1, 1.5, True])
def test_run_batch_refuses_a_thread_count_that_is_not_a_whole_number_from_one(nthread) -> None:
    from maglev_twin.sim.batch import run_batch

    with pytest.raises(ValueError, match="nthread: a whole number >= 1"):
        run_batch([], nthread=nthread)


def test_a_failed_run_drops_the_runs_not_started() -> None:
    """An exception in a run's thread (here its `done` callback; Ctrl-C reaches the batch the
    same way) ends the batch once the runs under way finish: the queued ones never start. Each
    run is 10 000 steps, so the batch is cancelled long before a third pair of runs could
    start (a thread starts its next run as soon as its last one fails: at most 4 finish)."""
    scenarios = [load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.02)] * 12
    finished = []

    def done() -> None:
        finished.append(1)
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        run_batch(scenarios, nthread=2, done=done)
    assert 1 <= len(finished) <= 4
