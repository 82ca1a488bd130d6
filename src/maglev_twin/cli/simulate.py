"""`maglev-twin simulate SCENARIO`: run the MuJoCo twin, write summary.json + timeseries.npz."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.recording import RECORDING_RATE_HZ, write_recording
from ..io.scenario import load_scenario
from ..sim.twin import run_scenario, write_run


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `simulate` subcommand."""
    sp = subparsers.add_parser("simulate", help="run a scenario in the MuJoCo twin",
                               description=__doc__)
    sp.add_argument("scenario", type=Path, help="scenario TOML file (see scenarios/)")
    sp.add_argument("--out", type=Path, default=None,
                    help="output folder (default: runs/<scenario file stem>)")
    sp.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key, e.g. parameters.control.vertical.kp=150")
    sp.add_argument("--duration", type=float, default=None, help="simulated time (s)")
    # Rerun recording (maglev_twin.recording)
    sp.add_argument("--rrd", type=Path, default=None, metavar="FILE",
                    help="also write a Rerun recording of the run to FILE (.rrd)")
    sp.add_argument("--rrd-rate", type=float, default=None, metavar="HZ",
                    help=f"samples per simulated second in the recording (default "
                         f"{RECORDING_RATE_HZ:g}, enough for the 3 kHz modes; inf keeps every "
                         f"logged sample)")
    sp.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the scenario; print the verdict line; exit status 0 whatever the verdict."""
    scenario = load_scenario(args.scenario, args.sets, args.duration)
    out = args.out or Path("runs") / args.scenario.stem
    result = run_scenario(scenario)
    write_run(result, out)
    if args.rrd is not None:
        write_recording(result, args.rrd, rate_hz=args.rrd_rate)
    s = result.summary
    print(f"{scenario.name}: {s['verdict']} (settling {s['settling_time_s']} s, "
          f"{s['steps']} steps in {s['wall_time_s']:.2f} s) -> {out}/summary.json, "
          f"{out}/timeseries.npz" + (f", {args.rrd}" if args.rrd is not None else ""))
    return 0
