"""Command-line entry point `maglev-twin`: a thin edge over the physics modules.

Each subcommand lives in `maglev_twin.cli.<name>` with `register(subparsers)`; bad input
of any kind ends in one line on stderr naming the key or file, and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from ..model.parameters import ParameterError

COMMANDS: tuple[str, ...] = (
    "stability",
    "modes",
    "reproduce",
    "simulate",
    "plot",
    "liftoff_figure",
    "sweep",
    "compare",
    "margins",
    "schema",
)


class UsageError(Exception):
    """Bad command-line input (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every registered subcommand."""
    parser = _Parser(prog="maglev-twin", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"maglev_twin.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args) or 0)
    except (UsageError, ParameterError) as exc:
        print(f"maglev-twin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("maglev-twin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
