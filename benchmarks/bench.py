"""Benchmarks (not tests): each hot path against a named baseline, timed in the same run.

Run: python benchmarks/bench.py  (prints Markdown tables; a few minutes on 2 cores).
Every twin/bare pair steps the same model in the same state class: levitated, no contacts.
"""

from __future__ import annotations

import os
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
from maglev_twin.controllers import MODES, modal
from maglev_twin.io.recording import write_recording
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import Parameters, parameters_from_dict
from maglev_twin.sim import kernel
from maglev_twin.sim.batch import run_summaries
from maglev_twin.sim.twin import Twin, run_scenario, write_run

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"
HOLD = ["initial.on_pads=false", "initial.pose=[0, 0, 1e-5, 0, 0, 0]"]
"""Levitated 10 um off nominal (an exact equilibrium decays into subnormal numbers)."""


def best_of(fn: Callable[[], float], repeat: int = 5) -> float:
    """Smallest of `repeat` values returned by fn (each a time in s)."""
    return min(fn() for _ in range(repeat))


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def mimo_order_30(p: Parameters):
    """A 6 x 6 modal controller of order 30: per mode PID x notch (15 kHz) x low-pass (60 kHz)."""
    s = control.tf("s")
    kd = {"heave": 0.0073, "roll": 0.0078, "pitch": 0.015, "lateral": 0.0098, "yaw": 0.021}
    wn, wl = 2 * np.pi * 15e3, 2 * np.pi * 60e3
    laws = {m: control.minreal((20 + 10 / s + kd[m] * s / (3e-6 * s + 1))
                               * (s**2 + 0.6 * wn * s + wn**2) / (s**2 + 1.4 * wn * s + wn**2)
                               * wl**2 / (s**2 + 1.4 * wl * s + wl**2), verbose=False)
            for m in MODES}
    return modal(p, laws)


def bench_step(steps: int = 20_000) -> list[tuple[str, float, str, float]]:
    """A levitated twin step (PID, and an order-30 MIMO law) against bare levitated mj_step."""
    sc = load_scenario(LIFTOFF, HOLD, duration=steps * 2e-6)
    bare_twin = Twin(load_scenario(LIFTOFF, ["initial.on_pads=false"]))
    weight = bare_twin.forces(np.zeros(6), np.zeros(6))

    def bare() -> float:
        bare_twin.reset()
        bare_twin.data.ctrl[:6] = weight
        t = timed(lambda: mujoco.mj_step(bare_twin.model, bare_twin.data, nstep=steps))
        assert bare_twin.data.ncon == 0
        return t / steps

    def twin(scenario) -> float:
        r = Twin(scenario).run()
        assert r.summary["verdict"] == "levitated" and not r.timeseries["contact"].any()
        return r.summary["wall_time_s"] / steps

    mimo = Twin(sc)
    mimo.controller = mimo_order_30(sc.params)
    rows = []
    for name, fn in (("twin step, PID (6 SISO), levitated", lambda: twin(sc)),
                     ("twin step, 6x6 MIMO order 30, levitated", lambda: _mimo(mimo, steps))):
        fn()  # compile and warm
        t_twin, t_bare = [], []
        for _ in range(5):  # interleaved, so both see the same machine
            t_twin.append(fn())
            t_bare.append(bare())
        rows.append((name, min(t_twin), "bare mj_step(nstep=N), levitated, weight in ctrl",
                     min(t_bare)))
    return rows


def _mimo(tw: Twin, steps: int) -> float:
    tw.reset()
    r = tw.run()
    assert r.summary["verdict"] == "levitated"
    return r.summary["wall_time_s"] / steps


def bench_batch(n: int = 16, duration: float = 0.05) -> list[tuple[str, float, str, float]]:
    """16 lift-offs on 2 threads, end to end per twin-step, against one bare levitated step."""
    grid = [load_scenario(LIFTOFF, [f"parameters.control.vertical.kp={kp}"], duration=duration)
            for kp in np.linspace(15.0, 40.0, n)]
    steps = sum(sc.simulation.steps for sc in grid)
    run_summaries(grid[:2])
    batched = best_of(lambda: timed(lambda: run_summaries(grid, nthread=2)), 3)
    tw = Twin(load_scenario(LIFTOFF, ["initial.on_pads=false"]))
    weight = tw.forces(np.zeros(6), np.zeros(6))

    def bare() -> float:
        tw.reset()
        tw.data.ctrl[:6] = weight
        return timed(lambda: mujoco.mj_step(tw.model, tw.data, nstep=20_000)) / 20_000

    return [(f"{n} lift-offs of {duration:g} s on 2 threads (run_summaries), per twin-step, "
             "end to end", batched / steps, "bare single mj_step, levitated", best_of(bare))]


def bench_map(n: int = 200, sub: int = 20) -> list[tuple[str, float, str, float]]:
    """n x n (Kp, Kd) maps against a plain python-control loop (timed on a sub x sub grid and
    scaled per point)."""
    rows = []
    kp, kd = default_grid(n)
    for label, p in (("delta = 0", Parameters()),
                     ("delta = 0.01 m", parameters_from_dict({"geometry": {"delta": 0.01}}))):
        mapped, method = None, ""

        def run_map(p=p) -> float:
            nonlocal mapped, method
            start = time.perf_counter()
            mapped, method = stability_map(p, Direction.VERTICAL, kp, kd)
            return time.perf_counter() - start

        t_map = best_of(run_map, 2)
        ks, ds = kp[:: n // sub], kd[:: n // sub]

        def plain(p=p, ks=ks, ds=ds) -> float:
            start = time.perf_counter()
            for d in ds:
                for k in ks:
                    q = p.with_gains("vertical", kp=k, kd=d)
                    poles = build_linear_model(q).ss().poles()
                    np.delete(poles, np.argsort(np.abs(poles))[:1]).real.max()
            return (time.perf_counter() - start) * (n * n) / (len(ks) * len(ds))

        rows.append((f"(Kp, Kd) map {n}x{n}, {label} ({method})", t_map,
                     f"plain control.ss(...).poles() loop, same grid ({sub}x{sub} timed)",
                     plain()))
    return rows


def bench_recording() -> list[tuple[str, float, str, float]]:
    """Recording's added time against the same run written without it."""
    sc = load_scenario(LIFTOFF)
    result = run_scenario(sc)
    with tempfile.TemporaryDirectory() as tmp:
        run_write = best_of(lambda: timed(lambda: write_run(run_scenario(sc), Path(tmp) / "r")),
                            2)
        record = best_of(lambda: timed(lambda: write_recording(result, Path(tmp) / "r.rrd")), 3)
    return [("lift-off run + write + Rerun recording", run_write + record,
             "same run + write without recording", run_write)]


def profile_liftoff() -> list[tuple[str, float]]:
    """Wall time of each stage of a default lift-off (parse, build, run, write, record)."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        sc = load_scenario(LIFTOFF)
        out.append(("parse scenario", time.perf_counter() - start))
        start = time.perf_counter()
        tw = Twin(sc)
        out.append(("build model + twin", time.perf_counter() - start))
        start = time.perf_counter()
        result = tw.run()
        total = time.perf_counter() - start
        out.append(("stepping (mj_step + compiled kernel)", result.summary["wall_time_s"]))
        out.append(("run setup + summary", total - result.summary["wall_time_s"]))
        out.append(("write summary.json + timeseries.npz",
                    timed(lambda: write_run(result, Path(tmp) / "r"))))
        out.append(("write Rerun recording",
                    timed(lambda: write_recording(result, Path(tmp) / "r.rrd"))))
    return out


def main() -> None:
    compile_s = timed(kernel.compile_callback)
    rows = [*bench_step(), *bench_batch(), *bench_recording(), *bench_map()]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load "
          f"{os.getloadavg()[0]:.1f}; mujoco {mujoco.__version__}, control "
          f"{control.__version__}; {time.strftime('%Y-%m-%d %H:%M')}")
    print("| hot path | time | baseline | baseline time | ratio |")
    print("|---|---|---|---|---|")
    for name, t, base_name, base in rows:
        unit, scale = ("µs", 1e6) if base < 1e-3 else ("s", 1.0)
        print(f"| {name} | {t * scale:.3g} {unit} | {base_name} | {base * scale:.3g} {unit} "
              f"| {t / base:.3g} |")
    print(f"\ncompile of the control callback in this process: {compile_s:.2f} s")
    stages = profile_liftoff()
    total = sum(t for _, t in stages)
    print(f"\ndefault lift-off end to end, {total:.2f} s:\n")
    print("| stage | time | share |")
    print("|---|---|---|")
    for name, t in stages:
        print(f"| {name} | {t:.3f} s | {100 * t / total:.0f} % |")


if __name__ == "__main__":
    main()
