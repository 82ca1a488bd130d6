"""`maglev-twin sweep`: a grid or Monte Carlo over scenario keys on Dask, resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.sweep import CONNECT_TIMEOUT_S, load_sweep, parse_scheduler_address, run_sweep
from .common import output_path


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("sweep", help="grid / Monte Carlo over scenario keys, on Dask")
    cmd.add_argument("sweep", type=Path, help="sweep TOML file (see scenarios/sweeps/)")
    cmd.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="existing Dask scheduler, tcp://HOST:PORT or HOST:PORT (must answer "
                          f"within {CONNECT_TIMEOUT_S:g} s; default: a LocalCluster of two "
                          "workers on this machine)")
    cmd.add_argument("--out", type=output_path, default=None,
                     help="output folder (default runs/sweep_<stem>); rerun to resume")
    cmd.add_argument("--no-figure", action="store_true",
                     help="write the table only, not sweep.png")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    cmd.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    scheduler = parse_scheduler_address(args.scheduler) if args.scheduler is not None else None
    sweep = load_sweep(args.sweep)
    out = args.out or Path("runs") / f"sweep_{args.sweep.stem}"
    result = run_sweep(sweep, out, scheduler=scheduler, show_progress=not args.quiet,
                       figure=not args.no_figure, forked_workers=True)
    written = ", ".join(w for w in (result["table"], result["plot"]) if w)
    print(f"{result['points']} points in {result['chunks']} chunks "
          f"({result['resumed_chunks']} already done, {result['computed_chunks']} computed) "
          f"-> {written}")
    return 0
