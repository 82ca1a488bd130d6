"""`maglev-twin liftoff-figure`: run the lift-off scenarios A-D and plot them like fig. 6."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.files import OutputFolder, check_outputs
from ..model.parameters import CHANNELS, ParameterError
from .common import output_path

GAIN_SETS: tuple[str, ...] = ("A", "B", "C", "D")
SHIPPED_SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
"""The repository's scenarios/ folder (the package is installed editable from src/)."""
DEFAULT_OUT = Path("runs") / "liftoff_figure"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `liftoff-figure` subcommand."""
    parser = subparsers.add_parser(
        "liftoff-figure", help=__doc__.splitlines()[0],
        description="Run liftoff_[A-D].toml and write liftoff_<channel>.png: per gain set the "
                    "channel's gap, its current against the limits, and the run's last ms.")
    parser.add_argument("--out", type=output_path, default=DEFAULT_OUT,
                        help=f"output folder (default: {DEFAULT_OUT})")
    parser.add_argument("--scenarios", type=Path, default=SHIPPED_SCENARIOS,
                        help="folder holding liftoff_A.toml .. liftoff_D.toml "
                             "(default: the shipped scenarios/)")
    parser.add_argument("--channel", choices=CHANNELS, default="z1", help="channel to plot")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Check inputs and output, run the four gain sets (two at a time), write the figure;
    prints its path."""
    from ..io.figures import plot_liftoff
    from ..io.progress import progress
    from ..io.scenario import load_scenario
    from ..sim.batch import run_batch

    name = f"liftoff_{args.channel}.png"
    check_outputs(OutputFolder("--out", args.out, (name,)))  # before the runs
    out = args.out / name
    scenarios = {}
    for name in GAIN_SETS:
        path = args.scenarios / f"liftoff_{name}.toml"
        if not path.is_file():
            raise ParameterError(f"{path}: lift-off scenario not found")
        scenarios[name] = load_scenario(path)
    with progress(len(scenarios), "lift-offs", not args.quiet, unit="run") as bar:
        runs = run_batch(list(scenarios.values()), nthread=2, done=bar.update)
    print(plot_liftoff(dict(zip(scenarios, runs, strict=True)), out, channel=args.channel))
    return 0
