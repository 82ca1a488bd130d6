"""`maglev-twin tune SCENARIO`: PID gains that minimise the worst peak sensitivity with every
rigid-body compliance peak at most the scenario's own, checked by a twin lift-off; a digital
controller is tuned on its sampled loop and stays digital (sample time, delay, discretisation)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..io.files import json_text
from .common import output_file_path, positive_float, seed

SEARCH_LIMITS = {"maxiter": (1, 1000), "popsize": (1, 100), "polish": (0, 100_000)}
"""Allowed [least, most] of the search options: each generation holds popsize x the tuned
variables candidates, each a linear analysis (20-90 ms for a digital law)."""

MAX_LIFTOFF_TRIES = 4
"""Candidates (best first) whose lift-off is tried before the command gives up."""


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("tune", help="tune the PID gains for the least peak sensitivity "
                                      "under the scenario's compliance peaks",
                         description=__doc__)
    cmd.add_argument("scenario", type=Path, help="scenario TOML (pid or modal controller, "
                                                 "analog or digital)")
    cmd.add_argument("--objective", choices=("worst", "channels", "modes"), default="worst",
                     help="worst M_s over the channel and mode loops (default), the channel "
                          "loops only, or the mode loops only (modal)")
    cmd.add_argument("--per-channel", action="store_true",
                     help="one PID per channel instead of one per direction (PID only)")
    cmd.add_argument("--out", type=output_file_path, default=None, metavar="FILE",
                     help="tuned scenario TOML (default runs/<scenario stem>_tuned.toml); the "
                          "report goes next to it as <FILE stem>.report.json")
    cmd.add_argument("--seed", type=seed, default=0, help="seed of the search (default 0)")
    cmd.add_argument("--maxiter", type=int, default=40,
                     help="most generations of differential evolution (default 40)")
    cmd.add_argument("--popsize", type=int, default=8,
                     help="population per tuned variable (default 8)")
    cmd.add_argument("--tol", type=positive_float(), default=1e-3,
                     help="stop when the population's spread of scores is below tol times "
                          "their mean (default 1e-3)")
    cmd.add_argument("--polish", type=int, default=300,
                     help="most Nelder-Mead evaluations polishing the best candidate "
                          "(default 300)")
    cmd.add_argument("--json", action="store_true", help="print the report as one JSON object")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar")
    cmd.set_defaults(run=run)


def _liftoff(data: dict[str, Any], source: str, base_dir: Path) -> dict[str, Any]:
    """Verdict and settling time (s) of the lift-off check of scenario `data`."""
    from ..io.scenario import scenario_from_dict
    from ..io.tuned_scenario import liftoff_data
    from ..sim.twin import run_scenario

    scenario = scenario_from_dict(liftoff_data(data), f"{source} (lift-off check)",
                                  base_dir=base_dir)
    s = run_scenario(scenario).summary
    return {"verdict": s["verdict"], "settling_time_s": s["settling_time_s"]}


def run(args: argparse.Namespace) -> int:
    import contextlib

    from ..io.files import OutputFile, check_outputs, staged_file
    from ..io.scenario import load_scenario
    from ..model.parameters import ParameterError

    for name, (least, most) in SEARCH_LIMITS.items():
        if not least <= getattr(args, name) <= most:
            raise ParameterError(f"--{name}: must be in [{least}, {most}], got "
                                 f"{getattr(args, name)}")
    scenario = load_scenario(args.scenario)
    out = args.out or Path("runs") / f"{args.scenario.stem}_tuned.toml"
    report_path = out.with_name(f"{out.stem}.report.json")
    for option, path in (("--out", out), ("--out (report)", report_path)):
        if os.path.realpath(path) == os.path.realpath(args.scenario):
            raise ParameterError(f"{option}: {path} is the input scenario")
    check_outputs(OutputFile("--out", out), OutputFile("--out (report)", report_path))
    import tomli_w  # after the checks: seconds of imports

    from ..analysis import tuning
    from ..analysis.linear_model import loop_description
    from ..io.progress import progress
    from ..io.tuned_scenario import gains_dict

    p = scenario.params
    space = tuning.gain_space(p, scenario.controller, args.per_channel)
    with progress(args.maxiter, "tune", not args.quiet, unit="generation") as bar:
        result = tuning.tune(p, scenario.controller, per_channel=args.per_channel,
                             objective=args.objective, seed=args.seed, popsize=args.popsize,
                             maxiter=args.maxiter, tol=args.tol, polish=args.polish,
                             on_generation=lambda _k: bar.update(1))
    before = tuning.assess(p, scenario.controller)
    lift_before = _liftoff(scenario.data, str(args.scenario), args.scenario.parent)
    data, tuned, lift, tried = _first_that_lifts_off(args, scenario, space, result, out)
    after = tuning.assess(p, tuned.controller)
    loops = tuning.objective_loops(args.objective, list(before.ms))
    report = {
        "scenario": scenario.name, "source": str(args.scenario), "tuned_scenario": str(out),
        "objective": args.objective, "objective_loops": loops, "kind": space.kind,
        "loop": loop_description(scenario.controller),
        "groups": list(space.groups), "improved": bool(result.improved),
        "search": _search_record(args, result, len(tried)),
        "gains": {"before": gains_dict(space.start),
                  "after": gains_dict(space.written(tuned.controller))},
        "before": {**before.as_dict(), "objective_ms": before.worst_ms(loops),
                   "zone": tuning.zone_of(before, loops), "liftoff": lift_before},
        "after": {**after.as_dict(), "objective_ms": after.worst_ms(loops),
                  "zone": tuning.zone_of(after, loops), "liftoff": lift},
        "compliance_ratio": {k: after.compliance_peaks[k] / before.compliance_peaks[k]
                             for k in before.compliance_peaks},
    }
    texts = {out: tomli_w.dumps(data),
             report_path: json_text(report, indent=2) + "\n"}
    with contextlib.ExitStack() as stack:  # both staged first, renamed into place together
        for path, text in texts.items():
            stack.enter_context(staged_file(path)).write_text(text, encoding="utf-8")
    if args.json:
        print(json_text(report))
        return 0
    _print_report(report)
    return 0


def _first_that_lifts_off(args: argparse.Namespace, scenario: Any, space: Any, result: Any,
                          out: Path) -> tuple[dict[str, Any], Any, dict[str, Any], list[str]]:
    """The first of the search's best candidates (at most MAX_LIFTOFF_TRIES) whose tuned
    scenario levitates the twin from the pads: its scenario data, Scenario, lift-off check and
    the verdicts tried. ParameterError if none does."""
    from ..io.scenario import scenario_from_dict
    from ..io.tuned_scenario import tuned_scenario_data
    from ..model.parameters import ParameterError

    base_dir = args.scenario.parent
    note = (f"tuned by maglev-twin tune ({args.objective} M_s, seed {args.seed}) from "
            f"{args.scenario.name}")
    tried = []
    for gains in result.candidates[:MAX_LIFTOFF_TRIES]:
        data = tuned_scenario_data(scenario.data, space.kind, gains, note)
        tuned = scenario_from_dict(data, str(out), out.stem, base_dir=base_dir)
        lift = _liftoff(data, str(out), base_dir)
        tried.append(lift["verdict"])
        if lift["verdict"] == "levitated":
            return data, tuned, lift, tried
    raise ParameterError(f"tune: no tuned candidate levitates the twin from the pads "
                         f"(lift-off verdicts {', '.join(tried)}); nothing written")


def _search_record(args: argparse.Namespace, result: Any, liftoff_tries: int) -> dict[str, Any]:
    """The report's account of the search: method, settings and counts."""
    from ..analysis import tuning

    return {"method": "scipy.optimize.differential_evolution (best1bin, latin hypercube, "
                      "scenario's gains in the first population), then Nelder-Mead polish",
            "seed": args.seed, "popsize": args.popsize, "maxiter": args.maxiter,
            "tol": args.tol, "atol": 1e-4,
            "polish": {"xatol": 1e-4, "fatol": 1e-5, "maxfev": args.polish},
            "secondary_weight": tuning.SECONDARY_WEIGHT, "gain_bounds": tuning.GAIN_BOUNDS,
            "ki_floor": "the scenario's own K_i", "compliance_margin": tuning.COMPLIANCE_MARGIN,
            "evaluations": result.evaluations, "generations": result.generations,
            "liftoff_candidates_tried": liftoff_tries}


def _print_report(r: dict[str, Any]) -> None:
    """The before/after table of a tuning report."""
    b, a = r["before"], r["after"]
    print(f"{r['scenario']}: {r['kind']} gains per {', '.join(r['groups'])} ({r['loop']}); "
          f"objective {r['objective']} M_s; {r['search']['evaluations']} candidates in "
          f"{r['search']['generations']} generations")
    for g in r["groups"]:
        x, y = r["gains"]["before"][g], r["gains"]["after"][g]
        print(f"  {g:9s} K_p {x['kp']:8.4g} -> {y['kp']:8.4g}   K_i {x['ki']:8.4g} -> "
              f"{y['ki']:8.4g}   K_d {x['kd']:8.4g} -> {y['kd']:8.4g} s")
    print(f"{'':14s}{'before':>12s}{'after':>12s}")
    print(f"{'worst M_s':14s}{b['objective_ms']:12.3f}{a['objective_ms']:12.3f}")
    print(f"{'zone':14s}{b['zone']:>12s}{a['zone']:>12s}")
    for k in b["ms"]:
        print(f"{'M_s ' + k:14s}{b['ms'][k]:12.3f}{a['ms'][k]:12.3f}")
    for k, v in b["compliance_peaks"].items():
        print(f"{'peak ' + k:14s}{v:12.4g}{a['compliance_peaks'][k]:12.4g}  "
              f"({r['compliance_ratio'][k]:.3f} of before)")
    for k, v in b["damping"].items():
        after = a["damping"].get(k, {}).get("damping", float("nan"))
        print(f"{'zeta ' + k:14s}{v['damping']:12.3f}{after:12.3f}")
    for label, x in (("before", b), ("after", a)):
        lift = x["liftoff"]
        t = lift["settling_time_s"]
        print(f"lift-off {label}: {lift['verdict']}"
              + (f", settles in {t * 1e3:.2f} ms" if t is not None else ""))
    if not r["improved"]:
        print("no candidate beat the scenario's own gains under the compliance bound: kept")
    print(f"-> {r['tuned_scenario']} and its report")
