"""`maglev-twin plot RUN_DIR`: a PNG of a `simulate` folder (summary.json, timeseries.npz)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..io.files import OutputFile, check_outputs, load_npz
from ..io.measurements import series_block
from ..model.geometry import POSE
from ..model.parameters import CHANNELS, ParameterError
from .common import check_png_path, output_path

REQUIRED_SERIES: tuple[str, ...] = ("t", "pose", "pose_names", "u_magnet", "gap_magnet",
                                    "current", "force", "motor_force", "x_reference")
"""timeseries.npz keys the figure needs (see the README's time-series list)."""
SERIES_WIDTHS: dict[str, int | None] = {
    "t": None, "pose": len(POSE), "u_magnet": len(CHANNELS), "gap_magnet": len(CHANNELS),
    "current": len(CHANNELS), "force": len(CHANNELS), "motor_force": None, "x_reference": None}
"""Columns of each numeric series of REQUIRED_SERIES (None: one value per sample)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `plot` subcommand."""
    parser = subparsers.add_parser(
        "plot", help=__doc__.splitlines()[0],
        description="Plot a run folder written by `maglev-twin simulate`: gaps (µm), currents "
                    "against their limits, pair forces, the motor, events and faults.")
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="folder holding summary.json and timeseries.npz")
    parser.add_argument("--out", type=output_path, default=None, metavar="FILE",
                        help="PNG to write (default: RUN_DIR/plot.png)")
    parser.set_defaults(run=run)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def read_summary(path: Path) -> dict[str, Any]:
    """summary.json of a run, as a dict."""
    if not path.is_file():
        raise ParameterError(f"{path}: not found (is this a `maglev-twin simulate` folder?)")
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ParameterError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(summary, dict):
        raise ParameterError(f"{path}: expected a JSON object")
    for key in ("events", "faults"):
        entries = summary.get(key, [])
        if not (isinstance(entries, list) and all(
                isinstance(e, dict) and _is_number(e.get("time_s")) and "kind" in e
                for e in entries)):
            raise ParameterError(f"{path}: {key}: expected a list of objects with a time_s "
                                 f"(s) and a kind")
    limits = summary.get("current_limits_A", {})
    if not (isinstance(limits, dict) and all(
            isinstance(v, list) and v and all(
                isinstance(r, list) and len(r) == 3 and all(map(_is_number, r)) for r in v)
            for v in limits.values())):
        raise ParameterError(f"{path}: current_limits_A: expected, per channel, a list of "
                             f"[from s, low A, high A]")
    return summary


def read_timeseries(path: Path) -> dict[str, np.ndarray]:
    """timeseries.npz of a run, with the REQUIRED_SERIES present, one row per sample and
    the columns of SERIES_WIDTHS (floats), and the pose named as POSE."""
    if not path.is_file():
        raise ParameterError(f"{path}: not found (is this a `maglev-twin simulate` folder?)")
    ts = load_npz(path)
    missing = [k for k in REQUIRED_SERIES if k not in ts]
    if missing:
        raise ParameterError(f"{path}: missing time series {', '.join(missing)}")
    t = ts["t"]
    if t.ndim != 1 or t.shape[0] < 2:
        raise ParameterError(f"{path}: 't' has shape {t.shape}, expected (n,) numbers with at "
                             f"least two samples")
    for key, width in SERIES_WIDTHS.items():
        ts[key] = series_block(path, key, ts[key], t.shape[0], width)
    names = ts["pose_names"]
    if names.shape != (len(POSE),) or [str(s) for s in names] != list(POSE):
        raise ParameterError(f"{path}: 'pose_names' is {names.tolist()!r}, expected "
                             f"{list(POSE)!r}")
    return ts


def run(args: argparse.Namespace) -> int:
    """Check the folder and the output path, draw the figure, print its path."""
    from ..io.figures import plot_run

    run_dir: Path = args.run_dir
    if not run_dir.is_dir():
        raise ParameterError(f"{run_dir}: not a folder")
    out: Path = args.out or run_dir / "plot.png"
    check_png_path("--out", out)
    check_outputs(OutputFile("--out", out))
    summary = read_summary(run_dir / "summary.json")
    ts = read_timeseries(run_dir / "timeseries.npz")
    print(plot_run(summary, ts, out))
    return 0
