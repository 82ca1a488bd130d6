"""`maglev-twin schema [scenario|sweep]`: print the JSON Schema (draft 2020-12) of a format."""

from __future__ import annotations

import argparse
import json

FORMATS = ("scenario", "sweep")
"""The formats `maglev-twin schema` prints (the keys of io.schema.SCHEMAS)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `schema` subcommand."""
    cmd = sub.add_parser("schema", help="print the JSON Schema of the scenario or sweep format",
                         description=__doc__)
    cmd.add_argument("format", nargs="?", choices=FORMATS, default="scenario",
                     help="which file format (default: scenario)")
    cmd.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the schema as indented JSON on stdout."""
    from ..io.schema import SCHEMAS

    print(json.dumps(SCHEMAS[args.format](), indent=2, allow_nan=False))
    return 0
