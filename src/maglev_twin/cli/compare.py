"""`maglev-twin compare SCENARIO`: the MuJoCo twin against the linear model (see compare.py)."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..io.files import (
    RECORDING_MIN_FREE_BYTES,
    OutputFile,
    OutputFolder,
    atomic_write_json,
    check_outputs,
    json_safe,
    json_text,
    recording_free_bytes,
    staged_dir,
    staged_file,
)
from ..model.parameters import Direction, ParameterError
from .common import output_path


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("compare", help="twin against the linear model: eigenvalues, small and "
                                         "large signal, stability verdicts",
                         description=__doc__)
    cmd.add_argument("scenario", type=Path, help="scenario TOML (parameters, gains, dt)")
    cmd.add_argument("--json", action="store_true", help="print one JSON object")
    cmd.add_argument("--out", type=output_path, default=None, metavar="DIR",
                     help="write compare.json and the verdict maps (PNG) into DIR")
    cmd.add_argument("--rrd", type=output_path, default=None, metavar="FILE",
                     help="write the scenario's twin run and the linear prediction into one "
                          "Rerun recording, same panels")
    cmd.add_argument("--quick", action="store_true",
                     help="short lift-offs (0.05 s) and a 5 x 4 verdict grid (for smoke tests)")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    cmd.set_defaults(run=run)


CONCURRENT_PARTS = 3
"""Parts of the comparison run at once (each steps two twins at a time)."""


def run(args: argparse.Namespace) -> int:
    from ..io.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if scenario.fault_kinds:
        raise ParameterError(f"{scenario.linear_note()}; compare sets the twin against it, "
                             "so it takes force and torque events only")
    pid = scenario.controller.kind == "pid"  # the A-D sets and the sweep vary the PID gains
    outputs: list[OutputFile | OutputFolder] = []
    if args.out is not None:
        outputs.append(OutputFolder("--out", args.out, ("compare.json", *(
            verdict_map_name(d) for d in Direction if pid))))
    if args.rrd is not None:
        outputs.append(OutputFile("--rrd", args.rrd, RECORDING_MIN_FREE_BYTES))
    check_outputs(*outputs)
    from ..io.progress import progress  # after the checks: seconds of imports
    from ..sim import compare as cmp
    from ..sim.twin import run_scenario

    liftoff = 0.05 if args.quick else cmp.LIFTOFF_DURATION
    grid = (5, 4) if args.quick else (8, 7)
    sample = scenario.controller.sample_time if scenario.controller.digital else 0.0
    if sample > cmp.SMALL_DURATION:  # the runs' own check would name their durations
        raise ParameterError(f"{args.scenario}: controller.sample_time: {sample:g} s is longer "
                             f"than compare's small-signal runs ({cmp.SMALL_DURATION:g} s); "
                             "compare takes sample times up to that")

    # progress in twin runs (the eigenvalue comparison and each map count as one)
    total = 1 + len(cmp.SMALL_OFFSETS) + 1 + 1 + (
        len(cmp.PAPER_LIFTOFF) + 2 * grid[0] * grid[1] if pid else 0) + (
        2 if args.out is not None and pid else 0)
    with progress(total, "compare", not args.quiet, unit="run") as bar, \
            ThreadPoolExecutor(CONCURRENT_PARTS) as pool:
        # the parts' twins step without the GIL, so one part's Python (setup, linear models,
        # summaries) runs while another's twins step; each part steps two twins at a time
        small_part = pool.submit(cmp.small_signal, scenario, done=bar.update)
        large_part = pool.submit(cmp.large_signal, scenario, duration=liftoff,
                                 done=bar.update) if pid else None
        sweep_parts = {str(d): pool.submit(cmp.verdict_sweep, scenario, d,
                                           *cmp.sweep_grid(d, *grid), done=bar.update)
                       for d in (Direction if pid else ())}
        own_part = pool.submit(run_scenario, scenario)
        eig = cmp.eigen_comparison(scenario)
        bar.update()
        own_entry, linear = cmp.run_against_linear(own := own_part.result())
        bar.update()
        small = small_part.result()
        large = large_part.result() if large_part is not None else {}
        sweeps = {d: part.result() for d, part in sweep_parts.items()}
        report = _report(scenario, eig, small, large, sweeps, own_entry, pid)
        _write(args, scenario, report, sweeps, own, linear, own_entry, bar.update)
    if args.json:
        print(json_text(report))
        return 0
    _print(report, args)
    return 0


def _report(scenario: Any, eig: dict[str, Any], small: dict[str, Any], large: dict[str, Any],
            sweeps: dict[str, Any], own_entry: dict[str, Any], pid: bool) -> dict[str, Any]:
    """The JSON report (NaN as null) of the four comparisons and the scenario's own run."""
    from ..analysis.linear_model import loop_description
    from ..sim import compare as cmp

    outside = sum(s["outside_band"] for s in sweeps.values())
    agree = sum(s["agreement_pct"] * s["outside_band"] / 100 for s in sweeps.values()
                if s["outside_band"])
    report = {
        "scenario": scenario.name, "source": scenario.source, "dt_s": eig["dt_s"],
        "loop": loop_description(scenario.controller),
        "sample_time_s": scenario.controller.sample_time,
        "eig_max_rel_err": eig["eig_max_rel_err"], "eig_per_mode": eig["eig_per_mode"],
        "eig_dt_sweep": eig["dt_sweep"], "eig_per_mode_detail": eig["per_mode_detail"],
        "eigenvalues": eig["eigenvalues"],
        "small_signal_nrmse": small["nrmse"], "small_signal": small,
        "large_signal": large,
        "liftoff_statements": {k: v["statement"] for k, v in large.items()},
        "scenario_run": own_entry,
        "verdict_agreement": {"percent": 100.0 * agree / outside if outside else None,
                              "points_outside_band": outside,
                              "per_direction": {k: v["agreement_pct"] for k, v in
                                                sweeps.items()}},
        "band": cmp.band_text(),
        "verdict_sweep": sweeps,
        "not_compared": None if pid else (
            f"the fig. 6 lift-offs A-D and the (K_p, K_d) verdict sweep vary the PID gains; "
            f"this scenario's controller is {scenario.controller.kind!r}"),
    }
    return json_safe(report)


def _write(args: argparse.Namespace, scenario: Any, report: dict[str, Any],
           sweeps: dict[str, Any], own: Any, linear: dict[str, Any], own_entry: dict[str, Any],
           done: Callable[[], object]) -> None:
    """--out (compare.json and the verdict maps, `done` after each map) and --rrd, staged
    first and renamed into place together."""
    from ..io.recording import write_comparison_recording

    with contextlib.ExitStack() as stack:
        if args.out is not None:
            tmp = stack.enter_context(staged_dir(args.out, ("compare.json", *(
                verdict_map_name(d) for d in Direction))))  # no maps: earlier ones go
            atomic_write_json(tmp / "compare.json", report)
            for d in Direction:
                if str(d) in sweeps:  # the PID's sweep only
                    _verdict_map(scenario, d, sweeps[str(d)], tmp / verdict_map_name(d))
                    done()
        if args.rrd is not None:
            series = sum(a.nbytes for a in own.timeseries.values())
            staged = staged_file(args.rrd, recording_free_bytes(2 * series, args.rrd))
            write_comparison_recording(own, linear, stack.enter_context(staged), note=(
                f"Gap NRMSE twin vs linear over this run: {own_entry['gap_nrmse']:.3g}."))


def verdict_map_name(direction: Direction) -> str:
    """File name of the verdict map of `direction` in the --out folder."""
    return f"verdict_map_{direction}.png"


def _verdict_map(scenario: Any, direction: Direction, sweep: dict[str, Any], path: Path) -> None:
    from ..analysis.margins import sensitivity_map
    from ..analysis.stability import stability_map
    from ..io.region_plot import plot_region

    p = scenario.params
    kp = np.geomspace(0.1, 1000.0, 160)
    kd = np.geomspace(5e-5, 0.2, 140)
    like = scenario.controller if scenario.controller.digital else None
    mask, method = stability_map(p, direction, kp, kd, controller=like)
    zkp, zkd = np.geomspace(0.3, 500.0, 28), np.geomspace(1e-4, 0.15, 26)
    ms = sensitivity_map(p, direction, zkp, zkd, controller=like)
    plot_region(mask, kp, kd, path, method=method, title=(
        f"{scenario.name}: {direction} (K_p, K_d), linear verdict (shaded) vs twin runs "
        f"(markers); ISO 14839-3 zone contours\nagreement outside the band "
        f"{sweep['agreement_pct']:.1f} % of {sweep['outside_band']} points"),
        zones=(zkp, zkd, ms), twin_points=sweep["points"])


def _number(value: Any) -> str:
    """A JSON-safe metric for print: 3 digits, or 'inf' / 'n/a (the linear response
    diverged)' where json_safe replaced a non-finite value."""
    if isinstance(value, int | float):
        return f"{value:.3g}"
    return str(value) if value is not None else "n/a (the linear response diverged)"


def _print(r: dict[str, Any], args: argparse.Namespace) -> None:
    print(f"{r['scenario']}: twin vs linear model (dt = {r['dt_s']:g} s; {r['loop']})")
    print(f"1. eigenvalues: largest relative error {r['eig_max_rel_err']:.3g} "
          f"(structural warp zero excluded)")
    for g, e in r["eig_per_mode"].items():
        d = r["eig_per_mode_detail"][g]
        extra = (f"  ({d['frequency_hz']:.4g} Hz: zeta {d['damping_analytic']:.4f} analytic, "
                 f"{d['damping_twin']:.4f} twin)" if "frequency_hz" in d else "")
        print(f"   {g:11s} {e:.3g}{extra}")
    print("   dt (s)    max rel err  " + "  ".join(f"{g[:5]:>7s}" for g in r["eig_per_mode"]))
    for row in r["eig_dt_sweep"]:
        print(f"   {row['dt_s']:<9g} {row['max_rel_err']:<12.3g} " + "  ".join(
            f"{row['per_mode'].get(g, float('nan')):7.2g}" for g in r["eig_per_mode"]))
    print("2. small signal NRMSE: " + ", ".join(
        f"{k} {v:.3g}" for k, v in r["small_signal_nrmse"].items()))
    if r["not_compared"]:
        print(f"3.-4. not compared: {r['not_compared']}")
    else:
        print("3. lift-off:")
    for k, v in r["large_signal"].items():
        lin = "stable" if v["linear_stable"] else "UNSTABLE"
        print(f"   {k}: twin {v['verdict']}, linear {lin}, z1 NRMSE "
              f"{_number(v['z1_gap_nrmse'])}, saturated {v['saturation_time_s'] * 1e3:.3g} ms"
              f" (linear peak {_number(v['linear_peak_current_A'])} A), touchdowns "
              f"{v['touchdowns_after_liftoff']}, force-law nonlinearity "
              f"{v['force_nonlinearity_rel']:.2g}")
    for k in ("C", "D"):
        if k in r["liftoff_statements"]:
            print("   " + r["liftoff_statements"][k])
    va = r["verdict_agreement"]
    if va["percent"] is not None:
        print(f"4. verdict agreement outside the band: {va['percent']:.1f} % of "
              f"{va['points_outside_band']} points ({r['band']})")
    for name, s in r["verdict_sweep"].items():
        for pt in s["disagreeing"]:
            print(f"   disagree {name}: K_p {pt['kp']:.4g}, K_d {pt['kd']:.4g}: eig "
                  f"{'stable' if pt['eig_stable'] else 'unstable'}, twin "
                  f"{'stable' if pt['twin_stable'] else 'unstable'} ({pt['verdict']})"
                  + (", in band" if pt["near_boundary"] else ""))
    written = [str(p) for p in (args.out, args.rrd) if p is not None]
    if written:
        print("wrote " + ", ".join(written))
