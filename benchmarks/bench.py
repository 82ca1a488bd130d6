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

from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.stability import Direction, default_grid, stability_map
from maglev_twin.io.recording import write_recording
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import Parameters
from maglev_twin.sim import mjcf
from maglev_twin.sim.batch import run_summaries
from maglev_twin.sim.twin import Twin, run_scenario, write_run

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
    rows = []
    scenario = load_scenario(ROOT / "scenarios" / "liftoff.toml",
                             duration=steps * mjcf.DEFAULT_TIMESTEP)
    model = mjcf.build_model(scenario.params, scenario.simulation.timestep)
    data = mujoco.MjData(model)
    bare = best_of(lambda: mujoco.mj_step(model, data, nstep=steps)) / steps
    base = "bare mj_step(nstep=N), same model"
    for engine, name in (("numpy", "twin step (numpy controller + force law + mj_step1/2)"),
                         ("compiled", "twin step, compiled (numba callback, lift-off)")):
        sc = load_scenario(ROOT / "scenarios" / "liftoff.toml",
                           [f"simulation.engine={engine}"], duration=steps * mjcf.DEFAULT_TIMESTEP)
        twin = min(run_scenario(sc).summary["wall_time_s"] for _ in range(3)) / steps
        rows.append((name, twin, base, bare))
    # no contacts on either side: the twin levitated, 10 µm off nominal (an exact equilibrium
    # would decay into subnormal numbers, which are slow), bare MuJoCo from the nominal pose
    # with the weight forces held in ctrl (open loop: it drifts only nm in 20 ms)
    hold_steps = 10_000
    hold = load_scenario(ROOT / "scenarios" / "liftoff.toml",
                         ["initial.on_pads=false", "initial.pose=[0, 0, 1e-5, 0, 0, 0]"],
                         duration=hold_steps * mjcf.DEFAULT_TIMESTEP)
    twin = min(run_scenario(hold).summary["wall_time_s"] for _ in range(3)) / hold_steps
    tw = Twin(load_scenario(ROOT / "scenarios" / "liftoff.toml", ["initial.on_pads=false"]))
    weight = tw.forces(np.zeros(6), np.zeros(6))

    def bare_hold() -> None:
        tw.reset()
        tw.data.ctrl[:6] = weight
        mujoco.mj_step(tw.model, tw.data, nstep=hold_steps)
        assert tw.data.ncon == 0

    rows.append(("twin step, compiled, levitated (no contacts)", twin,
                 "bare mj_step(nstep=N), levitated, weight in ctrl",
                 best_of(bare_hold) / hold_steps))
    return rows


def liftoff_grid(n: int, engine: str = "compiled", duration: float = 0.02) -> list:
    """n x n (Kp, Kd) grid of short lift-offs (gain set B elsewhere)."""
    return [load_scenario(ROOT / "scenarios" / "liftoff.toml",
                          [f"parameters.control.vertical.kp={kp}",
                           f"parameters.control.vertical.kd={kd}",
                           f"simulation.engine={engine}"], duration=duration)
            for kp in np.linspace(10.0, 120.0, n) for kd in np.linspace(0.003, 0.04, n)]


def bench_batch(n: int = 4) -> list[tuple[str, float, str, float]]:
    """Batched twins per table-step, and a simulated verdict map, against single baselines."""
    model = mjcf.build_model(Parameters())
    data = mujoco.MjData(model)
    bare = best_of(lambda: mujoco.mj_step(model, data, nstep=50_000)) / 50_000
    grid = liftoff_grid(n)
    steps = sum(sc.simulation.steps for sc in grid)
    run_summaries(grid[:2])  # compile once outside the timing
    batched = best_of(lambda: run_summaries(grid, nthread=2), 2)
    serial = best_of(lambda: [run_scenario(sc) for sc in liftoff_grid(n, "numpy")], 1)
    return [(f"batched twins ({n * n} lift-offs, 2 threads), per table-step", batched / steps,
             "bare single mj_step(nstep=N)", bare),
            (f"simulated verdict map {n}x{n} (Kp, Kd), 20 ms lift-offs, run_summaries",
             batched, "same map, plain python-control loop (numpy engine, serial)", serial)]


def profile_liftoff() -> list[tuple[str, float]]:
    """Wall time of each stage of a default lift-off (parse, build, run, write, record)."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        sc = load_scenario(ROOT / "scenarios" / "liftoff.toml")
        out.append(("parse scenario", time.perf_counter() - start))
        start = time.perf_counter()
        tw = Twin(sc)
        out.append(("build model + twin", time.perf_counter() - start))
        start = time.perf_counter()
        result = tw.run()
        total = time.perf_counter() - start
        out.append(("stepping (mj_step + compiled controller)", result.summary["wall_time_s"]))
        out.append(("run setup + summary", total - result.summary["wall_time_s"]))
        start = time.perf_counter()
        write_run(result, Path(tmp) / "r")
        out.append(("write summary.json + timeseries.npz", time.perf_counter() - start))
        start = time.perf_counter()
        write_recording(result, Path(tmp) / "r.rrd")
        out.append(("write Rerun recording", time.perf_counter() - start))
    return out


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
    from maglev_twin.sim.fast import compile_callback

    start = time.perf_counter()
    compile_callback()
    compile_s = time.perf_counter() - start
    rows = [*bench_step(), *bench_batch(), *bench_recording(), *bench_map(200)]
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
          f"{__import__('os').cpu_count()} cores; mujoco {mujoco.__version__}, "
          f"control {control.__version__}; {time.strftime('%Y-%m-%d')}")
    print("| hot path | time | baseline | baseline time | ratio |")
    print("|---|---|---|---|---|")
    for name, t, base_name, base in rows:
        unit, scale = ("µs", 1e6) if base < 1e-3 else ("s", 1.0)
        print(f"| {name} | {t * scale:.3g} {unit} | {base_name} | {base * scale:.3g} {unit} "
              f"| {t / base:.3g} |")
    print(f"\nnumba compile of the callback in this process: {compile_s:.2f} s")
    stages = profile_liftoff()
    total = sum(t for _, t in stages)
    print(f"\ndefault lift-off end to end, {total:.2f} s:\n")
    print("| stage | time | share |")
    print("|---|---|---|")
    for name, t in stages:
        print(f"| {name} | {t:.3f} s | {100 * t / total:.0f} % |")


if __name__ == "__main__":
    main()
