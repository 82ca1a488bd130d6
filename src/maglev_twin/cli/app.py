"""The `maglev-twin` command line: a thin edge over the physics modules.

Its parser and runner; the process entry is maglev_twin.cli.entry.

Each subcommand lives in `maglev_twin.cli.<name>` with `register(subparsers)`; bad input
of any kind, an output it cannot write included, ends in one line on stderr naming the key
or file, and exit status 2. Python warnings raised during a command are held back: dropped if
the command fails (its one error line says why), else printed one line each at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import os
import signal
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from ..errors import OutputError, ParameterError  # the standard library alone (see _run)
from ..interrupts import sigint
from . import interrupted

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
    "sensitivity",
    "frequency",
    "tune",
    "schema",
    "identify",
)


class UsageError(Exception):
    """Bad command-line input (exit status 2)."""


class _Done(Exception):  # noqa: N818  (not an error: --help and the like)
    """The parser has finished the command itself (e.g. --help), with this exit status."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            print(message, end="", file=sys.stderr)
        raise _Done(status)


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every registered subcommand."""
    parser = _Parser(prog="maglev-twin", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"maglev_twin.cli.{name}").register(sub)
    return parser


STDOUT_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO)
"""errno of a failed write to standard output that ends a command with one line."""

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Environment variables through which a user sets the BLAS thread count themselves."""


def _blas_limit() -> contextlib.AbstractContextManager[object]:
    """One BLAS thread while a command runs, unless the user set a count. The matrices are
    small (at most about a hundred states), so BLAS threads only spin, on CPU the twins
    stepping in parallel threads need (`compare scenarios/liftoff.toml` on 2 cores: 14.5-14.7 s
    wall and 20.5-20.7 s of CPU with one, 15.0 s and 24.7 s with two: README)."""
    if any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        return contextlib.nullcontext()
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS: a limit covers only
    from threadpoolctl import threadpool_limits  # the libraries loaded when it is set)

    return threadpool_limits(limits=1, user_api="blas")


def _run(argv: Sequence[str] | None) -> int:
    """Parse and run one command; returns the exit status."""
    with sigint("raise", keep_custom=True) as interrupts:  # a caller's own handler stays
        return _run_recorded(argv, interrupts)


def _run_recorded(argv: Sequence[str] | None, interrupts: list[int]) -> int:
    """_run with the SIGINTs received so far in `interrupts`."""
    try:
        args = build_parser().parse_args(argv)  # imports every command's module
        if interrupts:  # a Ctrl-C that an import swallowed
            raise KeyboardInterrupt
        with _blas_limit():
            status = int(args.run(args) or 0)
        if interrupts:  # swallowed on the way, and the command finished: it still was one
            raise KeyboardInterrupt
        if sys.stdout is not None:  # None: started with stdout closed (`>&-`)
            sys.stdout.flush()  # a closed pipe or a full disk shows here, not at exit
        return status
    except _Done as done:
        return done.status
    except (UsageError, ParameterError, OutputError) as exc:
        print(f"maglev-twin: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # past the up-front estimate, e.g. under a `ulimit -v`
        print(f"maglev-twin: error: out of memory{': ' + str(exc) if str(exc) else ''} (raise "
              "simulation.log_interval, shorten the run, or free memory)", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader (e.g. `head`) has gone: stop quietly, like SIGPIPE
        _drop_stdout()
        return 128 + signal.SIGPIPE
    except OSError as exc:  # a write error without a file: the terminal's, e.g. /dev/full
        if exc.filename is not None or exc.errno not in STDOUT_ERRORS:  # (files: OutputError)
            raise
        _drop_stdout()
        print(f"maglev-twin: error: standard output: cannot write: {exc.strerror}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return interrupted()
    except Exception as exc:  # e.g. a compiled module interrupted while it loads (MuJoCo's)
        if not (interrupts or _caused_by_interrupt(exc)):
            raise
        return interrupted()


def _drop_stdout() -> None:
    """Point standard output at /dev/null: what could not be written goes, and the
    interpreter's own flush at exit does not fail again."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _caused_by_interrupt(exc: BaseException) -> bool:
    """True if a KeyboardInterrupt is in exc's chain of causes: MuJoCo's extension turns a
    Ctrl-C during `import mujoco` into ImportError("initialization failed")."""
    seen: set[int] = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        if isinstance(link, KeyboardInterrupt):
            return True
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return False


def _print_warnings(caught: Sequence[warnings.WarningMessage]) -> None:
    """One stderr line per distinct warning: message, category, where it was raised."""
    seen = set()
    for w in caught:
        line = (f"maglev-twin: warning: {w.message} ({w.category.__name__} at "
                f"{Path(w.filename).name}:{w.lineno})")
        if line not in seen:
            seen.add(line)
            print(line, file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    # rerun's Rust logger would print its own lines about a failed write before the one-line
    # error (the failure itself is raised from flush); a user's RUST_LOG still wins
    os.environ.setdefault("RUST_LOG", "off")
    # no command renders, so `import mujoco` need not look for an OpenGL library (0.2 s);
    # a user's MUJOCO_GL still wins
    os.environ.setdefault("MUJOCO_GL", "disable")
    hook = sys.unraisablehook  # an interrupted command silences it (see interrupted)
    try:
        with warnings.catch_warnings(record=True) as caught:
            status = _run(argv)
    finally:
        sys.unraisablehook = hook
    if status == 0:
        _print_warnings(caught)
    return status

