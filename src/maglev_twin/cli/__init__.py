"""The command line: one module per command (``maglev_twin.cli.<name>``), run by `main`.

This module imports only `typing`, so that the process entry `entry` catches a Ctrl-C from
its first line on; `main` (``maglev_twin.cli.app.main``) is imported on first use.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NoReturn


def interrupted() -> int:
    """The one line and exit status of a Ctrl-C."""
    import sys

    print("maglev-twin: interrupted", file=sys.stderr)
    # objects torn down half-way (e.g. Dask futures) must not print "Exception ignored"
    sys.unraisablehook = lambda _unraisable: None
    return 130


def entry() -> NoReturn:
    """The process entry of `maglev-twin` and `python -m maglev_twin`: main(), then exit with
    its status. A Ctrl-C while the command line's own modules load gives the one line too,
    and one after the command has ended (its outputs written, its line printed) is ignored
    while the interpreter exits, rather than ending the process by SIGINT."""
    try:
        from .app import main as run

        status = run()
    except KeyboardInterrupt:  # before the command's own handling began
        status = interrupted()
    finally:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise SystemExit(status)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI on `argv` (default sys.argv[1:]); returns the exit status."""
    from .app import main as run

    return run(argv)


__all__ = ["entry", "interrupted", "main"]
