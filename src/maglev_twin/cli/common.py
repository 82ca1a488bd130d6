"""Options and helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

from ..model.parameters import (
    ParameterError,
    Parameters,
    check_value,
    load_parameters,
    parameters_from_dict,
)


def positive_float(allow_zero: bool = False) -> Callable[[str], float]:
    """argparse type: a finite float > 0 (>= 0 with allow_zero); argparse names the option in
    front of the error."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            bound = ">= 0" if allow_zero else "> 0"
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
        return value

    return parse


def output_path(text: str) -> Path:
    """argparse type of every output option (--out, --rrd, --plot, --maps): a non-empty path
    (Path("") would be the current folder); a symbolic link is followed to where it points
    (the output is written there, the link kept), and a dangling one refused."""
    if not text:
        raise argparse.ArgumentTypeError("empty path (give a file or folder name)")
    path = Path(text)
    if path.is_symlink():
        if not path.exists():
            raise argparse.ArgumentTypeError(f"{text}: a dangling symbolic link (to "
                                             f"{os.readlink(path)}); remove it or give "
                                             "another name")
        return Path(os.path.realpath(path))
    return path


def check_png_path(option: str, path: Path) -> None:
    """Refuse an output path given with `option` that cannot become a PNG file (the figure
    options of `plot` and `stability`), before any work is done."""
    if path.is_dir():
        raise ParameterError(f"{option}: {path} is a folder; give a .png file name")
    if path.suffix.lower() != ".png":
        raise ParameterError(f"{option}: {path}: the figure is a PNG; give a .png file name")
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ParameterError(f"{option}: {parent} is not a folder")


def output_file_path(text: str) -> Path:
    """argparse type of an output option naming one file: output_path's rules, and a name
    that is not a folder's (no trailing separator, not a root)."""
    path = output_path(text)
    if text.endswith(("/", os.sep)) or not path.name:
        raise argparse.ArgumentTypeError(f"{text}: a folder; give a file name")
    return path


def seed(text: str) -> int:
    """argparse type of a random seed: a whole number from 0 to 2**32 - 1 (numpy's range)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must lie between 0 and 2**32 - 1, got {text}")
    return value


def add_parameter_options(cmd: argparse.ArgumentParser) -> None:
    cmd.add_argument("--params", default=None, help="parameter TOML file (default: Table 1)")


def parameters_from_args(args: argparse.Namespace, delta: float | None = None) -> Parameters:
    """Parameters from --params (or the defaults), with an optional delta override."""
    p = load_parameters(args.params) if args.params else Parameters()
    if delta is not None:
        check_value("--delta", delta, "finite")
        try:
            p = parameters_from_dict({"geometry": {"delta": delta}}, base=p)
        except ParameterError as exc:  # the user set --delta, not the file's key
            raise ParameterError(f"--delta: {exc}") from None
    return p

