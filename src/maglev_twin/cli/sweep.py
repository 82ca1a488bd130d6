"""`maglev-twin sweep`: a grid or Monte Carlo over scenario keys on Dask, resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.sweep import load_sweep, run_sweep


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("sweep", help="grid / Monte Carlo over scenario keys, on Dask")
    cmd.add_argument("sweep", type=Path, help="sweep TOML file (see scenarios/sweeps/)")
    cmd.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="existing Dask scheduler (default: a LocalCluster on this machine)")
    cmd.add_argument("--out", type=Path, default=None,
                     help="output folder (default runs/sweep_<stem>); rerun to resume")
    cmd.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    sweep = load_sweep(args.sweep)
    out = args.out or Path("runs") / f"sweep_{args.sweep.stem}"
    result = run_sweep(sweep, out, scheduler=args.scheduler)
    print(f"{result['points']} points in {result['chunks']} chunks "
          f"({result['resumed_chunks']} already done, {result['computed_chunks']} computed) "
          f"-> {result['table']}")
    return 0
