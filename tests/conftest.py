"""Shared fixtures."""

import os

# the suite runs two workers on two cores and its matrices are small: BLAS threads would only
# oversubscribe them (python-control's c2d twice as slow in the digital tuning tests)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# the workers, the CLI subprocesses and the Dask workers all import the same modules: let the
# first compile them to bytecode for the others (this machine sets PYTHONDONTWRITEBYTECODE;
# the caches are gitignored __pycache__ folders in the clone)
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
import select
import signal
import subprocess
import sys
import termios
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from maglev_twin.model.parameters import Parameters, parameters_from_dict

sys.dont_write_bytecode = False


@pytest.fixture
def with_delta() -> Callable[[float], Parameters]:
    """Factory: Table 1 with the CoM a height delta (m) above the magnet plane."""
    return lambda delta: parameters_from_dict({"geometry": {"delta": delta}})


@pytest.fixture
def mount_tmpfs(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    """Factory: mount a real tmpfs of `size` (e.g. "64k") on a new folder under tmp_path,
    read-only with ro=True, with at most `inodes` file entries; unmounted at teardown. Skips
    where mounting is not allowed."""
    mounted: list[Path] = []

    def mount(name: str, size: str = "1m", ro: bool = False, inodes: int | None = None
              ) -> Path:
        point = tmp_path / name
        point.mkdir()
        options = (f"size={size}" + (",ro" if ro else "")
                   + (f",nr_inodes={inodes}" if inodes is not None else ""))
        if os.geteuid() != 0 or subprocess.run(
                ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)],
                capture_output=True).returncode != 0:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        mounted.append(point)
        return point

    yield mount
    for point in reversed(mounted):
        subprocess.run(["umount", str(point)], check=True)


@pytest.fixture
def on_terminal(monkeypatch: pytest.MonkeyPatch) -> Callable[..., tuple[object, str]]:
    """Run fn(*args) with sys.stderr on a real pseudo-terminal (100 columns): returns fn's
    result and the text drawn there (io/progress draws only on a terminal)."""
    def run(fn: Callable[..., object], *args: object) -> tuple[object, str]:
        master, slave = os.openpty()
        termios.tcsetwinsize(slave, (24, 100))
        chunks = []
        with os.fdopen(slave, "w") as terminal:
            with monkeypatch.context() as patch:
                patch.setattr(sys, "stderr", terminal)
                result = fn(*args)
                terminal.flush()
            while select.select([master], [], [], 0.2)[0]:  # a read returns one write at a time
                chunks.append(os.read(master, 65536))
        os.close(master)
        return result, b"".join(chunks).decode()

    return run


def pytest_configure(config: pytest.Config) -> None:
    """In the controlling process, compile (or load) the frequency-response solver and the
    step kernel's callback and the current predictor in a thread while the workers start and
    collect: on a clean clone one process compiles them (about 2, 11 and 0.5 s of CPU) and the
    workers load numba's cache after it (they wait on the kernel's file lock) instead of each
    compiling them at once."""
    if hasattr(config, "workerinput"):  # an xdist worker: it loads what the controller made
        return
    from maglev_twin.analysis.response import compile_responses
    from maglev_twin.sim.kernel import compile_callback
    from maglev_twin.sim.prediction import compile_predictor

    def compile_all() -> None:
        compile_responses()  # first: the never-stepping tests that lead need it at once
        compile_callback()
        compile_predictor()  # the identification tests' current predictor

    thread = threading.Thread(target=compile_all, name="kernel-compile", daemon=True)
    thread.start()
    config.stash[_COMPILE] = thread


def pytest_unconfigure(config: pytest.Config) -> None:
    """Let the kernel's compile finish before the interpreter exits (a short run on a clean
    clone can end first; numba's cache writes must complete, not be cut off)."""
    thread = config.stash.get(_COMPILE, None)
    if thread is not None:
        thread.join()


_COMPILE = pytest.StashKey[threading.Thread]()
"""The controller's kernel-compile thread."""


KERNEL_FREE = frozenset({"test_digital_views.py", "test_files.py", "test_frequency.py",
                         "test_response.py",
                         "test_geometry.py", "test_linear_model.py", "test_margins.py",
                         "test_motor.py", "test_parameters.py", "test_stability.py"})
"""Test modules that never step the twin (about 17 s of the suite's CPU)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests that never step the twin first: xdist's load scheduling deals the first
    items out to the workers in turn, so that on a clean clone both run those while the
    controller compiles the kernel, instead of waiting for it. (Work stealing, `--dist
    worksteal`, hung once at the end of a run here, both workers waiting: its known race.)"""
    items[:] = ([it for it in items if it.path.name in KERNEL_FREE]
                + [it for it in items if it.path.name not in KERNEL_FREE])


@pytest.fixture
def sigint_handled():
    """SIGINT handled for the test, as in a command started from a terminal (a test run
    started in the background has it ignored, and so would the processes a test starts)."""
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, inherited)
