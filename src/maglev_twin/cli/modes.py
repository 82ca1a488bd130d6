"""`maglev-twin modes`: the closed-loop mode table of a scenario (or of Table 1)."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from ..io.files import json_text
from ..model.parameters import Parameters

if TYPE_CHECKING:
    from ..controllers.controller import Controller


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("modes", help="closed-loop eigenvalues, frequencies, damping, labels")
    cmd.add_argument("scenario", nargs="?", default=None,
                     help="scenario TOML (its parameters and gains); default: Table 1, gains B")
    cmd.add_argument("--json", action="store_true", help="print one JSON object")
    cmd.set_defaults(run=run)


def scenario_system(path: str | None) -> tuple[Parameters, Controller | None, str | None]:
    """The parameters and controller a scenario file defines (or the defaults), and the
    scenario's note on faults (None if it has none: see Scenario.linear_note)."""
    if path is None:
        return Parameters(), None, None
    from ..io.scenario import load_scenario

    scenario = load_scenario(path)
    return scenario.params, scenario.controller, scenario.linear_note()


def run(args: argparse.Namespace) -> int:
    from ..analysis.linear_model import build_linear_model
    from ..analysis.modes import mode_table

    p, controller, note = scenario_system(args.scenario)
    model = build_linear_model(p, controller=controller)
    modes = mode_table(model, p)
    unstable = [m for m in modes if m.eigenvalue.real >= 0 and not m.structural]
    if note is not None:
        print(f"note: {note}", file=sys.stderr)
    if args.json:
        print(json_text({"stable": not unstable, "loop": model.describe(),
                          "sample_time_s": model.dt or None, "faults_analysed": note is None,
                          "note": note, "modes": [m.as_dict() for m in modes]}))
        return 0
    print(f"{model.describe()}" + (" (eigenvalues z as s = ln(z)/T; |z| < 1 is stable)"
                                   if model.discrete else ""))
    print(f"{'real (1/s)':>14} {'imag (1/s)':>14} {'f (Hz)':>10} {'zeta':>8}"
          + (f" {'|z|':>10}" if model.discrete else "") + "  mode")
    for m in modes:
        if m.eigenvalue.imag < 0:
            continue
        print(f"{m.eigenvalue.real:14.5g} {m.eigenvalue.imag:14.5g} {m.frequency_hz:10.4g} "
              f"{m.damping:8.4f}" + (f" {abs(m.z):10.6f}" if m.z is not None else "")
              + f"  {m.label}")
    print("verdict:", "stable" if not unstable else
          f"UNSTABLE ({', '.join(sorted({m.label for m in unstable}))})")
    return 0
