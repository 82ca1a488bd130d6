"""`maglev-twin frequency SCENARIO`: Bode/Nyquist of each loop, |S| with the ISO zones, the
compliance of each rigid-body DOF and each pair's dynamic stiffness, as PNGs and JSON; for a
digital controller those of the sampled loop, up to the Nyquist frequency."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..io.files import json_text
from .common import output_path

JSON_NAME = "frequency.json"
FIGURES = ("loops.png", "sensitivity.png", "compliance.png", "stiffness.png")
"""The PNGs written, in io.frequency_plot.write_figures order."""


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("frequency", help="frequency views of the closed loop: loops (Bode, "
                                           "Nyquist), sensitivity, compliance, pair stiffness",
                         description=__doc__)
    cmd.add_argument("scenario", type=Path, help="scenario TOML (its parameters and controller)")
    cmd.add_argument("--out", type=output_path, default=None, metavar="DIR",
                     help=f"folder for the PNGs and {JSON_NAME} (default: "
                          f"runs/<scenario stem>_frequency)")
    cmd.add_argument("--json", action="store_true",
                     help="print the peaks and margins as one JSON object (the curves are in "
                          f"{JSON_NAME})")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar")
    cmd.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..io.files import OutputFolder, atomic_write_json, check_outputs, staged_dir
    from ..io.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    out = args.out or Path("runs") / f"{args.scenario.stem}_frequency"
    names = (*FIGURES, JSON_NAME)
    check_outputs(OutputFolder("--out", out, names))  # before the seconds of imports
    from ..analysis.frequency import frequency_views
    from ..controllers.modal import MODES
    from ..io.frequency_plot import write_figures
    from ..io.progress import progress
    from ..model.parameters import CHANNELS

    with progress(len(names) + 1, "frequency", not args.quiet, unit="step") as bar:
        views = frequency_views(scenario.params, scenario.controller, scenario.name)
        bar.update(1)
        data = views.as_dict()
        with staged_dir(out) as tmp:
            write_figures(views, tmp, FIGURES, done=lambda: bar.update(1))
            atomic_write_json(tmp / JSON_NAME, data)
            bar.update(1)
    summary = {"scenario": scenario.name, "stable": views.stable, "loop": views.loop,
               "sample_time_s": data["sample_time_s"], "nyquist_hz": views.nyquist_hz,
               "grid_points": int(views.omega.size), "out": str(out),
               "loops": {k: m.as_dict() for k, m in views.margins.items()},
               "compliance_peaks": {k: {"value": p.value, "frequency_hz": p.frequency_hz,
                                        "unit": data["compliance"][k]["unit"]}
                                    for k, p in views.compliance_peaks.items()}}
    if args.json:
        print(json_text(summary))
        return 0
    f_lo, f_hi = views.omega[0] / math.tau, views.omega[-1] / math.tau
    top = " (the Nyquist frequency)" if views.nyquist_hz and f_hi >= views.nyquist_hz else ""
    print(f"{scenario.name}: {views.loop}; {views.omega.size} frequencies ({f_lo:g} Hz to "
          f"{f_hi:g} Hz{top}, refined at the lightly damped poles)")
    print(f"{'loop':8s} {'Ms':>7s} {'at (Hz)':>9s} zone")
    for k, m in views.margins.items():
        kind = "channel" if k in CHANNELS else "mode" if k in MODES else ""
        print(f"{k:8s} {m.ms:7.3f} {m.ms_frequency_hz:9.4g} {m.zone}  ({kind})")
    print("compliance peaks:")
    for k, p in views.compliance_peaks.items():
        print(f"  {k:8s} {p.value:10.4g} {data['compliance'][k]['unit']:10s} at "
              f"{p.frequency_hz:.4g} Hz")
    if not views.stable:
        print("closed loop UNSTABLE: every loop is zone D, and the compliance and stiffness "
              "curves are formal transfer functions, not steady-state responses")
    print(f"-> {len(names) - 1} PNGs and {JSON_NAME} in {out}")
    return 0
