"""`maglev-twin simulate SCENARIO`: run the MuJoCo twin, write summary.json + timeseries.npz."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

from ..io.files import (
    FILE_MIN_FREE_BYTES,
    RECORDING_MIN_FREE_BYTES,
    OutputFile,
    OutputFolder,
    check_outputs,
    recording_free_bytes,
    staged_dir,
    staged_file,
)
from ..io.progress import shown
from ..io.recording import RECORDING_RATE_HZ
from ..model.parameters import ParameterError
from .common import output_path

RUN_FILES = ("summary.json", "timeseries.npz")
"""What write_run puts into the output folder."""

PROGRESS_MIN_STEPS = 1_000_000
"""Physics steps (about 2 s of stepping) from which a run draws a progress bar on a terminal:
a shorter one would only flash it."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `simulate` subcommand."""
    sp = subparsers.add_parser("simulate", help="run a scenario in the MuJoCo twin",
                               description=__doc__)
    sp.add_argument("scenario", type=Path, help="scenario TOML file (see scenarios/)")
    sp.add_argument("--out", type=output_path, default=None,
                    help="output folder (default: runs/<scenario file stem>)")
    sp.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key, e.g. parameters.control.vertical.kp=150")
    sp.add_argument("--duration", type=float, default=None, help="simulated time (s)")
    # Rerun recording (maglev_twin.recording)
    sp.add_argument("--rrd", type=output_path, default=None, metavar="FILE",
                    help="also write a Rerun recording of the run to FILE (.rrd)")
    sp.add_argument("--rrd-rate", type=float, default=None, metavar="HZ",
                    help=f"samples per simulated second in the recording (default "
                         f"{RECORDING_RATE_HZ:g}, enough for the 3 kHz modes; inf keeps every "
                         f"logged sample)")
    sp.add_argument("--quiet", action="store_true",
                    help=f"no progress bar (drawn on a terminal for runs of "
                         f"{PROGRESS_MIN_STEPS:,} steps or more)")
    sp.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the scenario; print the verdict line; exit status 0 whatever the verdict."""
    from ..io.scenario import load_scenario
    from ..sim.summary import describe
    from ..sim.twin import memory_estimate, run_scenario, write_run

    if args.rrd_rate is not None and not args.rrd_rate > 0:  # inf keeps every sample
        raise ParameterError(f"--rrd-rate: must be > 0 samples/s (inf: every sample), got "
                             f"{args.rrd_rate}")
    scenario = load_scenario(args.scenario, args.sets, args.duration)
    out = args.out or Path("runs") / args.scenario.stem
    outputs: list[OutputFile | OutputFolder] = [OutputFolder(  # the time series and a summary
        "--out", out, RUN_FILES, memory_estimate(scenario) + FILE_MIN_FREE_BYTES)]
    if args.rrd is not None:
        outputs.append(OutputFile("--rrd", args.rrd, RECORDING_MIN_FREE_BYTES))
    check_outputs(*outputs)
    steps = scenario.simulation.steps
    with contextlib.ExitStack() as stack:
        tick = None
        if shown(not args.quiet and steps >= PROGRESS_MIN_STEPS):
            from ..io.progress import progress

            tick = stack.enter_context(progress(steps, "simulate", unit="step")).update
        result = run_scenario(scenario, tick)
    with contextlib.ExitStack() as stack:  # all staged first, renamed into place together
        if args.rrd is not None:  # first: its free space is checked for both outputs
            series = sum(a.nbytes for a in result.timeseries.values())
            staged = staged_file(args.rrd, recording_free_bytes(series, args.rrd, (out,)))
            from ..io.recording import write_recording

            write_recording(result, stack.enter_context(staged), rate_hz=args.rrd_rate)
        write_run(result, stack.enter_context(staged_dir(out)))
    s = result.summary
    written = [str(out / name) for name in RUN_FILES] + ([str(args.rrd)] if args.rrd else [])
    print(f"{scenario.name}: {describe(s)}; {s['steps']} steps in {s['wall_time_s']:.2f} s "
          f"-> {', '.join(written)}")
    return 0
