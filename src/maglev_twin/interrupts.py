"""Ctrl-C (SIGINT) inside a block: ignored, held, or raised, and recorded either way.

Standard library only: the command line uses it before numpy and the physics modules load.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

HANDLINGS = ("ignore", "hold", "raise")


@contextlib.contextmanager
def sigint(handling: str, keep_custom: bool = False) -> Iterator[list[int]]:
    """SIGINT handled inside as `handling` says; yields the list of the SIGINTs received.

    "ignore": ignored (processes started inside inherit that: a Ctrl-C in the terminal
    reaches the whole process group, and only the driver should handle it, e.g. by closing a
    cluster). "hold": recorded, not raised (the caller raises it when it can: one half-way
    through a LocalCluster's start would leave processes and tracebacks behind). "raise":
    raised as Python's own handler does, and recorded, for the caller to raise again: Python
    runs a signal's handler between any two bytecodes, so the KeyboardInterrupt can land in a
    finaliser or a weakref or ctypes callback (a Dask future's ``__del__``; llvmlite's while
    numba loads its cache), which swallows it; Python's "Exception ignored" traceback for it
    is not printed inside. An interrupt a library turns into another error (numpy's C
    extension into an ImportError) is recorded too.

    Nothing changes in a thread other than the main one, where SIGINT is ignored already (a
    process started in the background inherits that, by POSIX convention), and, with
    `keep_custom`, where a handler other than Python's own (a caller's) is installed."""
    if handling not in HANDLINGS:
        raise ValueError(f"handling: one of {HANDLINGS}, got {handling!r}")
    held: list[int] = []
    current = signal.getsignal(signal.SIGINT)
    if (threading.current_thread() is not threading.main_thread()
            or current == signal.SIG_IGN
            or (keep_custom and current is not signal.default_int_handler)):
        yield held
        return

    def record(signum: int, _frame: Any) -> None:
        held.append(signum)
        if handling == "raise":
            raise KeyboardInterrupt

    def quiet(unraisable: Any) -> None:  # a Ctrl-C a callback swallowed is in `held`
        if not issubclass(unraisable.exc_type, KeyboardInterrupt):
            hook(unraisable)

    hook = sys.unraisablehook
    if handling == "raise":
        sys.unraisablehook = quiet
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN if handling == "ignore" else record)
    try:
        yield held
    finally:
        signal.signal(signal.SIGINT, previous)
        if sys.unraisablehook is quiet:  # unless replaced inside (a Ctrl-C's own teardown)
            sys.unraisablehook = hook


__all__ = ["HANDLINGS", "sigint"]
