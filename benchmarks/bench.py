"""Benchmarks (not tests): each hot path against a named baseline, timed in the same run.

Run: python benchmarks/bench.py  (prints a Markdown table; about a minute on 2 cores).
"""

from __future__ import annotations

import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import control
import mujoco
import numpy as np

from maglev_twin import mjcf
from maglev_twin.linear_model import build_linear_model
from maglev_twin.parameters import Parameters
from maglev_twin.recording import write_recording
from maglev_twin.scenario import load_scenario
from maglev_twin.stability import Direction, default_grid, stability_map
from maglev_twin.twin import run_scenario, write_run

ROOT = Path(__file__).resolve().parents[1]


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """Smallest wall time (s) of `repeat` calls."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_map(n: int) -> list[tuple[str, float, str, float]]:
    """n x n vertical map: Routh route and eigenvalue route against control.ss().poles()."""
    p = Parameters()
    kp, kd = default_grid(n)
    routh = best_of(lambda: stability_map(p, Direction.VERTICAL, kp, kd, method="routh"))
    eig = best_of(lambda: stability_map(p, Direction.VERTICAL, kp, kd, method="eig"), 1)

    def plain_loop() -> np.ndarray:
        out = np.zeros((n, n), dtype=bool)
        for i, d in enumerate(kd):
            for j, k in enumerate(kp):
                q = p.with_gains("vertical", kp=k, kd=d)
                poles = build_linear_model(q).ss().poles()
                poles = np.delete(poles, np.argsort(np.abs(poles))[:1])
                out[i, j] = poles.real.max() < 0
        return out

    baseline = best_of(plain_loop, 1)
    name = f"plain loop of control.ss(...).poles() ({n}x{n})"
    return [(f"(Kp, Kd) map {n}x{n}, Routh-Hurwitz on modal polynomials", routh, name, baseline),
            (f"(Kp, Kd) map {n}x{n}, affine A + eigvals, 2 threads", eig, name, baseline)]


def bench_step(steps: int = 50_000) -> list[tuple[str, float, str, float]]:
    """Twin cost per step against bare mj_step(nstep=N) on the same model and dt."""
    scenario = load_scenario(ROOT / "scenarios" / "liftoff.toml",
                             duration=steps * mjcf.DEFAULT_TIMESTEP)
    model = mjcf.build_model(scenario.params, scenario.simulation.timestep)
    data = mujoco.MjData(model)
    bare = best_of(lambda: mujoco.mj_step(model, data, nstep=steps)) / steps
    twin = min(run_scenario(scenario).summary["wall_time_s"] for _ in range(2)) / steps
    return [("twin step (numpy controller + force law + mj_step1/2)", twin,
             "bare mj_step(nstep=N), same model", bare)]


def bench_recording() -> list[tuple[str, float, str, float]]:
    """Recording's added time against the same run written without it."""
    scenario = load_scenario(ROOT / "scenarios" / "liftoff.toml")
    result = run_scenario(scenario)
    with tempfile.TemporaryDirectory() as tmp:
        run_and_write = best_of(lambda: write_run(run_scenario(scenario), Path(tmp) / "r"), 2)
        record = best_of(lambda: write_recording(result, Path(tmp) / "r.rrd"), 3)
    return [("lift-off run + write + Rerun recording", run_and_write + record,
             "same run + write without recording", run_and_write)]


def main() -> None:
    rows = [*bench_step(), *bench_recording(), *bench_map(200)]
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
          f"{__import__('os').cpu_count()} cores; mujoco {mujoco.__version__}, "
          f"control {control.__version__}; {time.strftime('%Y-%m-%d')}")
    print("| hot path | time | baseline | baseline time | ratio |")
    print("|---|---|---|---|---|")
    for name, t, base_name, base in rows:
        unit, scale = ("µs", 1e6) if base < 1e-3 else ("s", 1.0)
        print(f"| {name} | {t * scale:.3g} {unit} | {base_name} | {base * scale:.3g} {unit} "
              f"| {t / base:.3g} |")


if __name__ == "__main__":
    main()
