"""The command line: one module per command (``maglev_twin.cli.<name>``), run by `main`.

This module imports only `contextlib` and `typing`, so that the process entry `entry` catches
a Ctrl-C from its first line on; `main` (``maglev_twin.cli.app.main``) is imported on first
use.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import NoReturn


def interrupted() -> int:
    """The one line and exit status of a Ctrl-C. A second Ctrl-C while the command winds
    down is ignored (in-process, `main` puts the handler back as it returns)."""
    import ctypes
    import signal
    import sys

    print("maglev-twin: interrupted", file=sys.stderr)
    with contextlib.suppress(ValueError):  # not in the main thread: nothing to ignore there
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    _quiet_teardown()
    # CPython marks a KeyboardInterrupt unhandled when one leaves code it ran through
    # PyRun_* (compiled modules' initialisation does), and then ends `python -m` and
    # `python -c` by SIGINT whatever the exit status; each such run clears the mark first
    ctypes.pythonapi.PyRun_SimpleString(b"pass")
    return 130


def _quiet_teardown() -> None:
    """Objects torn down half-way after a Ctrl-C (e.g. Dask futures) print no "Exception
    ignored" lines."""
    import sys

    sys.unraisablehook = lambda _unraisable: None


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
    if status == 130:
        _quiet_teardown()  # `main` restored the hook; the interpreter's exit tears down too
    raise SystemExit(status)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI on `argv` (default sys.argv[1:]); returns the exit status."""
    from .app import main as run

    return run(argv)


__all__ = ["entry", "interrupted", "main"]
