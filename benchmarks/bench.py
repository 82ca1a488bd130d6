"""Benchmarks (not tests): each hot path against a named baseline, timed in the same run.

Run: python benchmarks/bench.py  (prints Markdown tables; a few minutes on 2 cores).
Every twin/bare pair steps the same model in the same state class: levitated, no contacts,
and under the same clock: MuJoCo's stage timers off, as while twins step (sim/kernel.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import control
import mujoco
import numpy as np

from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_loop
from maglev_twin.analysis.response import FrequencyResponse
from maglev_twin.analysis.stability import Direction, GainPlane, default_grid, stability_map
from maglev_twin.controllers import MODES, modal
from maglev_twin.io.recording import write_recording
from maglev_twin.io.region_plot import METHOD_NAMES
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import Gains, Parameters, parameters_from_dict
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
    """A levitated twin step (PID, and an order-30 MIMO law) against bare levitated mj_step
    under the clock the twin steps with (MuJoCo's stage timers off); the PID step also
    against bare mj_step as the bindings come (their timers on) and against bare mj_step with
    the gate's disable bits set on every step (what the twin's gate skips, sim/kernel.py);
    and the twin with its collision gate off (MuJoCo collides every step, as in the bare
    step: the kernel's own cost)."""
    sc = load_scenario(LIFTOFF, HOLD, duration=steps * 2e-6)
    bare_twin = Twin(load_scenario(LIFTOFF, ["initial.on_pads=false"]))
    weight = bare_twin.forces(np.zeros(6), np.zeros(6))

    def bare(timers_off: bool = True, collide: bool = True) -> float:
        bare_twin.reset()
        bare_twin.data.ctrl[:6] = weight
        m = bare_twin.model
        base = m.opt.disableflags
        if not collide:  # the bits the twin's gate sets on a step no contact can arise in
            m.opt.disableflags = base | kernel.gate_bits(m)
        with kernel.mujoco_timers_off() if timers_off else contextlib.nullcontext():
            t = timed(lambda: mujoco.mj_step(m, bare_twin.data, nstep=steps))
        m.opt.disableflags = base
        assert bare_twin.data.ncon == 0
        return t / steps

    def twin(scenario, gate: bool = True) -> float:
        tw = Twin(scenario)
        tw.contact_gate = gate
        r = tw.run()
        assert r.summary["verdict"] == "levitated" and not r.timeseries["contact"].any()
        return r.summary["wall_time_s"] / steps

    mimo = Twin(sc)
    mimo.controller = mimo_order_30(sc.params)
    rows = []
    for name, fn in (("twin step, PID (6 SISO), levitated", lambda: twin(sc)),
                     ("same, the twin's collision gate off", lambda: twin(sc, gate=False)),
                     ("twin step, 6x6 MIMO order 30, levitated", lambda: _mimo(mimo, steps))):
        fn()  # compile and warm
        t_twin, t_bare, t_timed, t_free = [], [], [], []
        for _ in range(9):  # interleaved, so all see the same machine
            t_twin.append(fn())
            t_bare.append(bare())
            t_timed.append(bare(timers_off=False))
            t_free.append(bare(collide=False))
        rows.append((name, min(t_twin), "bare mj_step(nstep=N), levitated, weight in ctrl, "
                     "MuJoCo's stage timers off as in the twin", min(t_bare)))
        if name.startswith("twin step, PID"):
            rows.append((name, min(t_twin), "same, MuJoCo's stage timers on (the bindings' "
                         "default)", min(t_timed)))
            rows.append((name, min(t_twin), "same, timers off and MuJoCo's collision and "
                         "constraint stages off on every step (mjDSBL_CONSTRAINT, as the "
                         "twin's gate sets it: bare MuJoCo's cheapest levitated step)",
                         min(t_free)))
    return rows


def _mimo(tw: Twin, steps: int) -> float:
    tw.reset()
    r = tw.run()
    assert r.summary["verdict"] == "levitated"
    return r.summary["wall_time_s"] / steps


def bench_batch(n: int = 16, duration: float = 0.05) -> list[tuple[str, float, str, float]]:
    """16 lift-offs on 2 threads, end to end per twin-step, against one bare levitated step and
    against bare MuJoCo run the same way (16 levitated runs of as many steps on 2 threads)."""
    grid = [load_scenario(LIFTOFF, [f"parameters.control.vertical.kp={kp}"], duration=duration)
            for kp in np.linspace(15.0, 40.0, n)]
    steps = sum(sc.simulation.steps for sc in grid)
    run_summaries(grid[:2])
    bare_twins = [Twin(load_scenario(LIFTOFF, ["initial.on_pads=false"])) for _ in range(n)]
    weight = bare_twins[0].forces(np.zeros(6), np.zeros(6))

    def bare_run(tw: Twin, nstep: int) -> None:
        tw.reset()
        tw.data.ctrl[:6] = weight
        mujoco.mj_step(tw.model, tw.data, nstep=nstep)

    def bare() -> float:
        with kernel.mujoco_timers_off():
            return timed(lambda: bare_run(bare_twins[0], 20_000)) / 20_000

    def bare_batch() -> float:
        with kernel.mujoco_timers_off(), ThreadPoolExecutor(max_workers=2) as pool:
            return timed(lambda: list(pool.map(lambda tw: bare_run(tw, steps // n),
                                               bare_twins))) / steps

    t_batch, t_bare, t_bare_batch = [], [], []
    for _ in range(5):  # interleaved, so all three see the same machine
        t_batch.append(timed(lambda: run_summaries(grid, nthread=2)) / steps)
        t_bare.append(best_of(bare, 3))
        t_bare_batch.append(bare_batch())
    name = (f"{n} lift-offs of {duration:g} s on 2 threads (run_summaries), per twin-step, "
            "end to end")
    return [(name, min(t_batch), "bare single mj_step, levitated, timers off as in the twin",
             min(t_bare)),
            (name, min(t_batch), f"bare mj_step, {n} levitated runs of as many steps on 2 "
             "threads, per step, timers off", min(t_bare_batch))]


def bench_map(n: int = 200, sub: int = 20) -> list[tuple[str, float, str, float]]:
    """n x n (Kp, Kd) maps against numpy.linalg.eigvals of the closed-loop matrix at every
    point (batched, the whole grid) and a plain python-control loop (timed on a sub x sub
    subgrid and scaled per point), each timed in the same run."""
    rows = []
    kp, kd = default_grid(n)
    kpg, kdg = (g.ravel() for g in np.meshgrid(kp, kd))
    delta = parameters_from_dict({"geometry": {"delta": 0.01}})
    unequal = dataclasses.replace(delta, control=dataclasses.replace(
        delta.control, channels={"z3": Gains(kp=30.0, ki=10.0, kd=0.01, td=3e-6)}))
    for label, p in (("delta = 0", Parameters()), ("delta = 0.01 m", delta),
                     ("delta = 0.01 m, z3 held at (30, 0.01 s)", unequal)):
        plane = GainPlane(p, Direction.VERTICAL)
        mapped, method = None, ""

        def run_map(p=p) -> float:
            nonlocal mapped, method
            start = time.perf_counter()
            mapped, method = stability_map(p, Direction.VERTICAL, kp, kd)
            return time.perf_counter() - start

        def eig_every_point(plane=plane) -> float:
            start = time.perf_counter()
            stable = np.empty(kpg.size, bool)
            for s in range(0, kpg.size, 2048):
                a = (plane.a0 + kpg[s:s + 2048, None, None] * plane.a_kp
                     + kdg[s:s + 2048, None, None] * plane.a_kd)
                lam = np.linalg.eigvals(a)  # less the structural zeros, as the maps do
                keep = np.argsort(np.abs(lam), axis=1)[:, plane.n_structural:]
                stable[s:s + 2048] = np.take_along_axis(lam, keep, 1).real.max(axis=1) < 0
            return time.perf_counter() - start

        ks, ds = kp[:: n // sub], kd[:: n // sub]

        def plain(p=p, ks=ks, ds=ds) -> float:
            start = time.perf_counter()
            for d in ds:
                for k in ks:
                    q = p.with_gains("vertical", kp=k, kd=d)
                    poles = build_linear_model(q).ss().poles()
                    np.delete(poles, np.argsort(np.abs(poles))[:1]).real.max()
            return (time.perf_counter() - start) * (n * n) / (len(ks) * len(ds))

        t_map, t_eig, t_plain = [], [], []
        for _ in range(2):  # interleaved
            t_map.append(run_map())
            t_eig.append(eig_every_point())
            t_plain.append(plain())
        name = f"(Kp, Kd) map {n}x{n}, {label} ({METHOD_NAMES[method]})"
        rows.append((name, min(t_map), "numpy.linalg.eigvals of the closed-loop matrix at "
                     "every point (batched)", min(t_eig)))
        rows.append((name, min(t_map), f"plain control.ss(...).poles() loop, same grid "
                     f"({sub}x{sub} timed, scaled)", min(t_plain)))
    return rows


def bench_response(points: int = 2000) -> list[tuple[str, float, str, float]]:
    """Frequency response of the 34-state loop at channel z1 (set B) on `points` frequencies
    and at one, against the dense route (a numpy LU solve of (jωI - A) x = B at every point,
    256 points a call), timed in the same run."""
    loop = control.ss(channel_loop(build_linear_model(Parameters()), 0))
    a, b, c = loop.A, loop.B, loop.C
    omega = 2 * np.pi * np.geomspace(0.1, 1e5, points)
    dense_route = FrequencyResponse(a, b, c, loop.D, method="dense")

    def dense(w: np.ndarray) -> float:
        start = time.perf_counter()
        dense_route(w)
        return time.perf_counter() - start

    def ours(w: np.ndarray) -> float:
        start = time.perf_counter()
        FrequencyResponse(a, b, c, loop.D)(w)
        return time.perf_counter() - start

    factored = FrequencyResponse(a, b, c, loop.D)

    def one_more(w: np.ndarray) -> float:
        start = time.perf_counter()
        factored(w)
        return time.perf_counter() - start

    ours(omega[:1])  # load the compiled solver
    factored(omega[:1])  # its route checked once, before the timing
    rows = []
    for label, fn, w, repeat in (
            (f"{points} frequencies (balancing and Hessenberg form included)", ours, omega, 5),
            ("one more frequency of a factored system (a refinement step)", one_more,
             omega[:1], 200)):
        t_ours, t_dense = [], []
        for _ in range(5):  # interleaved
            t_ours.append(sum(fn(w) for _ in range(repeat)) / repeat)
            t_dense.append(sum(dense(w) for _ in range(repeat)) / repeat)
        rows.append((f"frequency response, 34-state loop, {label}", min(t_ours),
                     "dense LU solve at every point (numpy, batched)", min(t_dense)))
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
    rows = [*bench_step(), *bench_batch(), *bench_recording(), *bench_response(),
            *bench_map()]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load "
          f"{os.getloadavg()[0]:.1f}; mujoco {mujoco.__version__}, control "
          f"{control.__version__}; {time.strftime('%Y-%m-%d %H:%M')}")
    print("| hot path | time | baseline | baseline time | ratio |")
    print("|---|---|---|---|---|")
    for name, t, base_name, base in rows:
        unit, scale = ("µs", 1e6) if base < 1e-3 else ("s", 1.0)
        print(f"| {name} | {t * scale:.3g} {unit} | {base_name} | {base * scale:.3g} {unit} "
              f"| {t / base:.4g} |")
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
