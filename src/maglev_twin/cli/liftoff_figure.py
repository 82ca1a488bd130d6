"""`maglev-twin liftoff-figure`: run the lift-off scenarios A-D and plot them like fig. 6."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..model.parameters import CHANNELS, ParameterError

GAIN_SETS: tuple[str, ...] = ("A", "B", "C", "D")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `liftoff-figure` subcommand."""
    parser = subparsers.add_parser(
        "liftoff-figure", help=__doc__.splitlines()[0],
        description="Run scenarios/liftoff_[A-D].toml and write liftoff_<channel>.png.")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--scenarios", type=Path, default=Path("scenarios"),
                        help="folder holding liftoff_A.toml .. liftoff_D.toml")
    parser.add_argument("--channel", choices=CHANNELS, default="z1", help="channel to plot")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the four gain sets and write the figure; prints its path."""
    from ..io.figures import plot_liftoff
    from ..io.scenario import load_scenario
    from ..sim.twin import run_scenario

    results = {}
    for name in GAIN_SETS:
        path = args.scenarios / f"liftoff_{name}.toml"
        if not path.is_file():
            raise ParameterError(f"{path}: lift-off scenario not found")
        results[name] = run_scenario(load_scenario(path))
    out = plot_liftoff(results, args.out / f"liftoff_{args.channel}.png", channel=args.channel)
    print(out)
    return 0
