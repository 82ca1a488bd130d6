"""What a user sees from every command: output paths refused before the work, OS errors as
one line, quiet on a closed pipe, no stray files or warnings, a truthful simulate line."""

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from maglev_twin.cli import main
from maglev_twin.cli.app import (
    BLAS_THREAD_VARIABLES,
    _blas_limit,
    _caused_by_interrupt,
    build_parser,
)
from maglev_twin.sim.twin import ROW_BYTES

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
LIFTOFF = str(SCENARIOS / "liftoff.toml")
POWER_LOSS = str(SCENARIOS / "faults" / "power_loss.toml")


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def one_error_line(capfd, status: int) -> str:
    """Exit 2 and exactly one stderr line (fd level: C libraries included), nothing on stdout."""
    out, err = capfd.readouterr()
    assert status == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("maglev-twin: error: "), err
    return lines[0]


@pytest.fixture(scope="module", autouse=True)
def commands_imported() -> None:
    """Import every command module once, so that timings below measure the commands alone."""
    build_parser()


@pytest.fixture
def place(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The current folder: a file `afile`, a folder `adir`, `o/summary.json/` a folder, and
    FIFOs `fifo` and `fifo.png`."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    (tmp_path / "o" / "summary.json").mkdir(parents=True)
    os.mkfifo(tmp_path / "fifo")
    os.mkfifo(tmp_path / "fifo.png")
    return tmp_path


BAD_OUTPUTS = [
    (["simulate", LIFTOFF, "--out", "afile"], "--out: afile exists and is not a folder"),
    (["simulate", LIFTOFF, "--out", "n", "--rrd", "adir"], "--rrd: adir is a folder"),
    (["simulate", LIFTOFF, "--out", "n", "--rrd", "n/summary.json"],
     "--rrd: n/summary.json is also written by --out (n/summary.json)"),
    (["simulate", LIFTOFF, "--out", "n", "--rrd", "n"], "--rrd: n is the --out folder"),
    (["simulate", LIFTOFF, "--out", "o"], "--out: o/summary.json is a folder"),
    (["simulate", LIFTOFF, "--out", "afile/run"], "--out: afile is not a folder"),
    (["simulate", LIFTOFF, "--rrd-rate", "nan", "--out", "n"], "--rrd-rate: must be > 0"),
    (["simulate", LIFTOFF, "--out", "/proc/run"],
     "--out: /proc is on a file system with no storage (such as /proc or /sys)"),
    (["stability", "--direction", "vertical", "--plot", "adir"], "--plot: adir is a folder"),
    (["stability", "--direction", "vertical", "--plot", "afile/r.png"],
     "--plot: afile is not a folder"),
    (["margins", LIFTOFF, "--maps", "afile"], "--maps: afile exists and is not a folder"),
    (["reproduce", "--out", "afile"], "--out: afile exists and is not a folder"),
    (["reproduce", "--out", "afile/x"], "--out: afile is not a folder"),
    (["compare", LIFTOFF, "--out", "afile"], "--out: afile exists and is not a folder"),
    (["compare", LIFTOFF, "--out", "n", "--rrd", "n/compare.json"],
     "--rrd: n/compare.json is also written by --out"),
    (["liftoff-figure", "--out", "afile"], "--out: afile exists and is not a folder"),
    # a FIFO (or device, socket) would be replaced by the staged rename
    (["simulate", LIFTOFF, "--out", "n", "--rrd", "fifo"],
     "--rrd: fifo is a FIFO, not a regular file"),
    (["plot", "adir", "--out", "fifo.png"], "--out: fifo.png is a FIFO, not a regular file"),
    (["stability", "--direction", "vertical", "--plot", "fifo.png"], "--plot: fifo.png is a FIFO"),
    # an empty path would be the current folder
    *[(args, f"argument {args[-2]}: empty path") for args in (
        ["simulate", LIFTOFF, "--out", ""], ["simulate", LIFTOFF, "--rrd", ""],
        ["stability", "--direction", "vertical", "--plot", ""], ["margins", LIFTOFF, "--maps", ""],
        ["reproduce", "--out", ""], ["compare", LIFTOFF, "--out", ""],
        ["compare", LIFTOFF, "--rrd", ""], ["liftoff-figure", "--out", ""],
        ["plot", "adir", "--out", ""], ["sweep", "s.toml", "--out", ""])],
]


@pytest.mark.parametrize(("args", "needle"), BAD_OUTPUTS,
                         ids=[f"{a[0]}:{' '.join(a[2:])}" for a, _ in BAD_OUTPUTS])
def test_bad_output_path_fails_before_the_work(place, capfd, args, needle):
    before = tree(place)
    start = time.perf_counter()
    line = one_error_line(capfd, main(args))
    assert needle in line
    assert time.perf_counter() - start < 3.0  # reproduce and compare alone take tens of s
    assert tree(place) == before


def test_read_only_file_system_fails_before_the_work(mount_tmpfs, capfd):
    ro = mount_tmpfs("ro", ro=True)
    for args in (["simulate", LIFTOFF, "--out", str(ro / "run")],
                 ["stability", "--direction", "vertical", "--plot", str(ro / "r.png")],
                 ["reproduce", "--out", str(ro)], ["liftoff-figure", "--out", str(ro)],
                 ["plot", str(ROOT / "scenarios"), "--out", str(ro / "p.png")]):
        line = one_error_line(capfd, main(args))
        assert line.endswith(f"cannot write in {ro}: read-only file system")


def test_full_disk_is_refused_before_the_work_and_leaves_nothing(mount_tmpfs, capfd):
    """Every output asks for its free space first: FILE_MIN_FREE_BYTES a file (a run's folder
    its time series' bytes besides), a recording 1 MiB at the least (rerun hangs on a disk
    full while it opens). A write that fails later anyway is tested in test_files.py."""
    small = mount_tmpfs("small", size="64k")
    for args, option in (
            (["simulate", LIFTOFF, "--duration", "0.004", "--out", str(small / "runs" / "o")],
             "--out"),
            (["frequency", LIFTOFF, "--out", str(small / "f")], "--out"),
            (["compare", LIFTOFF, "--out", str(small / "c")], "--out"),
            (["tune", LIFTOFF, "--out", str(small / "t.toml")], "--out"),
            (["stability", "--direction", "vertical", "--plot", str(small / "r.png")],
             "--plot"),
            (["simulate", LIFTOFF, "--duration", "0.001", "--out", str(small / "o"), "--rrd",
              str(small / "o" / "r.rrd")], "--out")):
        start = time.perf_counter()
        line = one_error_line(capfd, main(args))
        assert line.startswith(f"maglev-twin: error: {option}: No space left on device in "
                               f"{small}: 0.0625 MiB free, ") and " MiB needed" in line
        assert time.perf_counter() - start < 2.0  # before the work
    assert tree(small) == []
    # a run's folder: 1 MiB for the summary, and the time series' own bytes: 2000 steps of
    # 2 µs logged every 5th, 400 samples
    line = one_error_line(capfd, main(["simulate", LIFTOFF, "--duration", "0.004", "--out",
                                       str(small / "o")]))
    needed = float(line.split(", ")[1].split()[0])
    assert needed == pytest.approx((2 ** 20 + 400 * ROW_BYTES) / 2 ** 20, abs=0.005)


def test_outputs_on_one_disk_need_their_free_space_together(mount_tmpfs, capfd):
    """tune writes its TOML and its report: 1 MiB each, so a disk with 1.5 MiB free holds
    either alone but not both, and is refused before the search."""
    disk = mount_tmpfs("disk", size="1536k")
    line = one_error_line(capfd, main(["tune", LIFTOFF, "--out", str(disk / "t.toml")]))
    assert line == (f"maglev-twin: error: --out and --out (report): No space left on device "
                    f"in {disk}: 1.5 MiB free, 2 MiB needed, more than the whole file "
                    "system holds (1.5 MiB)")
    assert tree(disk) == []


def test_recording_too_big_for_the_disk_is_refused_before_writing(mount_tmpfs, tmp_path,
                                                                   capfd):
    """rerun can hang on a disk that fills while it writes: ask for the recording's estimated
    size (its time series' bytes) before starting, beyond the 1 MiB floor."""
    disk = mount_tmpfs("disk", size="1600k")
    line = one_error_line(capfd, main(["simulate", LIFTOFF, "--duration", "0.03", "--out",
                                       str(tmp_path / "o"), "--rrd", str(disk / "r.rrd")]))
    assert line.startswith(f"maglev-twin: error: {disk}/r.rrd: No space left on device in "
                           f"{disk}: 1.56 MiB free, ")
    assert line.endswith("needed, more than the whole file system holds (1.56 MiB)")
    needed = float(line.split(", ")[1].split()[0])
    assert 1.7 < needed < 1.8  # the 1.77 MiB of arrays
    assert tree(disk) == [] and not (tmp_path / "o").exists()
    assert main(["simulate", LIFTOFF, "--duration", "0.01", "--out", str(tmp_path / "o"),
                 "--rrd", str(disk / "r.rrd")]) == 0  # a shorter run fits
    assert tree(disk) == ["r.rrd"]
    assert (disk / "r.rrd").stat().st_size < (tmp_path / "o" / "timeseries.npz").stat().st_size


def test_out_on_a_mount_point(mount_tmpfs, capfd):
    point = mount_tmpfs("mnt", size="4m")
    assert main(["simulate", LIFTOFF, "--duration", "0.002", "--out", str(point)]) == 0
    assert tree(point) == ["summary.json", "timeseries.npz"]
    assert capfd.readouterr().err == ""


def closed_pipe_stdout(monkeypatch: pytest.MonkeyPatch) -> None:
    """Point sys.stdout at a real pipe whose reading end is already closed."""
    read, write = os.pipe()
    os.close(read)
    monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(io.FileIO(write, "w"), write_through=False))


@pytest.mark.parametrize("args", [["modes", LIFTOFF], ["modes", "--json"],
                                  ["simulate", LIFTOFF, "--duration", "0.0002", "--out", "o"]])
def test_closed_pipe_exits_quietly(tmp_path, monkeypatch, capsys, args):
    monkeypatch.chdir(tmp_path)
    closed_pipe_stdout(monkeypatch)
    assert main(args) == 141  # 128 + SIGPIPE, as a tool killed by the signal
    assert capsys.readouterr().err == ""


def test_reader_gone_before_output_has_no_traceback(tmp_path):
    """`maglev-twin modes ... | head -3` with the reader gone first, so that the write surely
    fails, in a real process (a failed flush at interpreter exit printed a traceback too).
    `schema` stands for `modes` here: the same print path, without importing python-control
    (`modes` itself is test_closed_pipe_exits_quietly's, in process)."""
    proc = subprocess.Popen([sys.executable, "-m", "maglev_twin", "schema", "scenario"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    proc.stdout.close()
    assert proc.stderr.read() == b"" and proc.wait() == 141
    assert tree(tmp_path) == []


def test_diverging_run_writes_no_mujoco_log_and_prints_one_line(tmp_path, monkeypatch, capfd):
    """MuJoCo's warnings (here its bad-position warning) once printed to stdout and wrote
    MUJOCO_LOG.TXT; the run that meets one ends with a verdict line."""
    import mujoco

    from maglev_twin.io.scenario import load_scenario
    from maglev_twin.sim.twin import CHECK_STEPS, Twin

    monkeypatch.chdir(tmp_path)
    twin = Twin(load_scenario(LIFTOFF, duration=0.02))
    twin.data.qpos[0] = float("nan")  # MuJoCo warns, and resets the state, at its first step
    s = twin.run().summary
    assert twin.data.warning[mujoco.mjtWarning.mjWARN_BADQPOS].number > 0
    assert s["verdict"] == "unstable" and s["steps"] <= CHECK_STEPS + 1  # the first check
    status = main(["simulate", LIFTOFF, "--duration", "0.1", "--out", "o", "--set",
                   "parameters.control.vertical.kd=0.0"])
    out, err = capfd.readouterr()
    assert status == 0 and err == ""
    assert out.startswith("liftoff: unstable (diverged at ")
    assert len(out.splitlines()) == 1
    assert tree(tmp_path) == ["o", "o/summary.json", "o/timeseries.npz"]


@pytest.mark.parametrize(("args", "needle"), [
    (["simulate", str(SCENARIOS / "faults" / "payload.toml"), "--out", "o", "--set",
      'events=[{time=0.02,kind="payload",value=[-11.49855,0,0,0]}]'], "leaves the table with"),
    (["stability", "--direction", "vertical", "--ki", "1e300"], "--ki: must be in [0, 100000]"),
])
def test_no_runtime_warning_before_the_error(tmp_path, monkeypatch, capfd, args, needle):
    monkeypatch.chdir(tmp_path)
    assert needle in one_error_line(capfd, main(args))
    assert tree(tmp_path) == []


def test_warnings_of_a_successful_command_are_one_line_each(capsys):
    import warnings

    from maglev_twin.cli.app import _print_warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            warnings.warn("overflow encountered in multiply", RuntimeWarning, stacklevel=1)
        warnings.warn("another", UserWarning, stacklevel=1)
    _print_warnings(caught)
    assert capsys.readouterr().err.splitlines() == [
        "maglev-twin: warning: overflow encountered in multiply (RuntimeWarning at "
        f"test_cli_robustness.py:{caught[0].lineno})",
        f"maglev-twin: warning: another (UserWarning at test_cli_robustness.py:{caught[3].lineno})"]


SIMULATE_LINES = [
    ("levitated_throughout", [POWER_LOSS, "--duration", "0.01", "--set", "events=[]"],
     "power_loss: levitated (every gap within ±5 % of nominal throughout); "),
    ("lift_off_settles", [LIFTOFF, "--duration", "0.03"],
     "liftoff: levitated (every gap within ±5 % of nominal from 5.49 ms); "),
    ("never_lifts", [LIFTOFF, "--duration", "0.004", "--set", "parameters.control.vertical.kp=0"],
     "liftoff: touchdown (never lifted off the pads); "),
    ("power_loss_and_restore", [POWER_LOSS, "--duration", "0.07"],
     "power_loss: levitated (every gap within ±5 % of nominal from 55.49 ms); power lost at "
     "20 ms: touchdown at 26.39 ms (6.39 ms fall, 0.0625 m/s), power back at 50 ms, lifted "
     "off at 50.02 ms, gaps within ±5 % 5.49 ms after the restore; "),
    ("power_loss_for_good", [POWER_LOSS, "--duration", "0.03", "--set",
                             'events=[{time=0.01,kind="power_loss"}]'],
     "power_loss: touchdown (on the pads in the last 20 % of the run, last pad strike at "
     "17.99 ms); power lost at 10 ms: touchdown at 16.39 ms (6.39 ms fall, 0.0625 m/s), "
     "power not restored; "),
    ("stuck_sensor", [str(SCENARIOS / "faults" / "sensor_stuck.toml")],
     "sensor_stuck: touchdown (on the pads in the last 20 % of the run, last pad strike at "
     "25 ms); sensor_stuck z1 at 20 ms: touchdown at 25 ms; "),
]


@pytest.mark.parametrize(("args", "start"), [c[1:] for c in SIMULATE_LINES],
                         ids=[c[0] for c in SIMULATE_LINES])
def test_simulate_line_tells_what_happened(tmp_path, capsys, args, start):
    out = tmp_path / "o"
    assert main(["simulate", *args, "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert line.startswith(start), line
    assert line.endswith(f"-> {out}/summary.json, {out}/timeseries.npz\n")
    assert "None" not in line and "0.0 s" not in line
    summary = json.loads((out / "summary.json").read_text())
    assert "overshoot" not in summary and set(summary["overshoot_ratio"]) == {
        "z1", "z2", "z3", "z4", "y1", "y2"}


def test_a_long_simulate_draws_a_progress_bar_on_a_terminal_and_a_short_one_none(tmp_path):
    """In a real process with stderr on a pseudo-terminal: a run of PROGRESS_MIN_STEPS steps
    draws a bar that ends at its step count; a short run draws none and never imports tqdm
    (30 ms of a first run). (--quiet is `not args.quiet` in the same condition: not run here,
    a long run costs 2 s.)"""
    import fcntl
    import pty
    import struct
    import termios

    from maglev_twin.cli.simulate import PROGRESS_MIN_STEPS

    def run(duration: float) -> tuple[str, str]:
        leader, follower = pty.openpty()
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        code = ("import sys; from maglev_twin.cli.app import main; rc = main(sys.argv[1:]); "
                "print('tqdm' in sys.modules); raise SystemExit(rc)")
        proc = subprocess.run(
            [sys.executable, "-c", code, "simulate", LIFTOFF, "--out", str(tmp_path / "o"),
             "--duration", str(duration)], stdout=subprocess.PIPE, stderr=follower,
            text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
        os.close(follower)
        chunks = []
        with contextlib.suppress(OSError):  # EIO: the pty's writer is gone
            while chunk := os.read(leader, 65536):
                chunks.append(chunk)
        os.close(leader)
        assert proc.returncode == 0
        return proc.stdout, b"".join(chunks).decode()

    steps = PROGRESS_MIN_STEPS
    out, err = run(steps * 2e-6)  # the default 2 us step
    assert out.endswith("True\n") and "simulate" in err and "1.00M/1.00M" in err
    out, err = run(0.01)
    assert out.endswith("False\n") and err == ""


def _blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


def test_commands_run_with_one_blas_thread_unless_the_user_sets_a_count(monkeypatch):
    """numpy's and scipy's OpenBLAS at 2 threads: a command runs with 1 (and the count is
    restored after it); with OPENBLAS_NUM_THREADS (or OMP_, MKL_) set, the user's count
    stays."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("OpenBLAS caps its threads at the core count")
    for name in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    with threadpool_limits(limits=2, user_api="blas"):
        assert _blas_threads() == {2}
        with _blas_limit():
            assert _blas_threads() == {1}
        assert _blas_threads() == {2}
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        with _blas_limit():
            assert _blas_threads() == {2}


def _interrupted_import() -> None:
    """The chain MuJoCo's extension raises when Ctrl-C lands in `import mujoco`."""
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise ImportError("initialization failed") from interrupt
    except ImportError as inner:
        raise ImportError("initialization failed") from inner


def test_a_ctrl_c_a_library_swallows_is_still_recorded(sigint_handled):
    """numpy's C import turns a Ctrl-C into an ImportError that does not chain it, and a
    weakref callback during an import swallows one: the CLI's own handler records each real
    SIGINT (and raises it as Python's does), and puts Python's handler back after."""
    import signal

    from maglev_twin.interrupts import sigint

    with sigint("raise", keep_custom=True) as seen:  # as the CLI runs a command
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs here
        except KeyboardInterrupt:
            pass  # swallowed, as a finaliser would
        assert seen == [signal.SIGINT]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    caught: list[int] = []  # a caller's own handler (an in-process user of `main`) stays

    def callers(signum: int, _frame: object) -> None:
        caught.append(signum)

    signal.signal(signal.SIGINT, callers)
    with sigint("raise", keep_custom=True) as seen:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)
    assert seen == [] and caught == [signal.SIGINT]
    assert signal.getsignal(signal.SIGINT) is callers


def test_a_ctrl_c_after_the_command_has_ended_is_ignored():
    """In a real process: SIGINT delivered while the interpreter exits, after `entry` ran the
    command (its output written), no longer ends the process by signal or prints anything."""
    code = ("import atexit, os, signal, sys; "
            "atexit.register(lambda: os.kill(os.getpid(), signal.SIGINT)); "
            "from maglev_twin.cli import entry; sys.argv = ['maglev-twin', 'schema', 'sweep']; "
            "entry()")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.returncode == 0 and proc.stderr == "" and json.loads(proc.stdout)


def test_an_interrupted_command_in_process_gives_back_the_handlers(sigint_handled, tmp_path):
    """A Ctrl-C (a real SIGINT from another thread) during an in-process `main`: 130 and the
    line; a second Ctrl-C while it winds down is ignored; after it, Python's SIGINT handler
    and the caller's unraisable hook are back (a notebook keeps both)."""
    import threading

    hook = sys.unraisablehook

    def ctrl_c(times: int) -> None:
        time.sleep(0.3)
        for _ in range(times):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.005)

    sender = threading.Thread(target=ctrl_c, args=(2,))
    sender.start()
    status = main(["simulate", LIFTOFF, "--duration", "2", "--out", str(tmp_path / "o")])
    handler = signal.getsignal(signal.SIGINT)
    try:  # the second Ctrl-C may come after main has returned (its wind-down can take < 5 ms)
        sender.join()
        time.sleep(0.05)
    except KeyboardInterrupt:
        pass  # it did: Python's handler, given back, raised it here
    assert status == 130
    assert handler is signal.default_int_handler
    assert sys.unraisablehook is hook
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("cli", [False, True])
def test_a_ctrl_c_marked_unhandled_by_cpython_does_not_end_the_process_by_signal(tmp_path, cli):
    """CPython marks a KeyboardInterrupt unhandled when one leaves code run through PyRun_*
    (a compiled module's initialisation; here a statement), and then ends `python -m` by
    SIGINT whatever its exit status (measured: -2 for a plain exit 130): after the CLI's
    line, the process exits with 130."""
    (tmp_path / "interrupted_module.py").write_text(
        "import ctypes\nctypes.pythonapi.PyRun_SimpleString(b'raise KeyboardInterrupt')\n"
        "from maglev_twin.cli import interrupted\n"
        f"raise SystemExit({'interrupted()' if cli else '130'})\n")
    proc = subprocess.run([sys.executable, "-m", "interrupted_module"], capture_output=True,
                          text=True, timeout=60, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": f"{tmp_path}:{ROOT / 'src'}"},
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.returncode == (130 if cli else -signal.SIGINT)  # the mechanism, and the cure


@pytest.mark.parametrize(("stdout", "status", "err"), [
    ("/dev/full", 2, "maglev-twin: error: standard output: cannot write: No space left on "
                     "device\n"),
    (None, 0, ""),  # started with stdout closed
])
def test_standard_output_that_cannot_be_written_is_one_line(stdout, status, err):
    """`modes > /dev/full` (the table cannot be written) and `modes >&-`: no traceback."""
    import subprocess as sp

    with contextlib.ExitStack() as stack:
        target = sp.DEVNULL if stdout is None else stack.enter_context(open(stdout, "w"))
        code = "import sys; from maglev_twin.cli import entry; sys.argv[1:] = ['modes']; entry()"
        proc = sp.run([sys.executable, "-c", code], stdout=target, stderr=sp.PIPE, text=True,
                      timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
                      preexec_fn=(lambda: os.close(1)) if stdout is None else None)
    assert (proc.returncode, proc.stderr) == (status, err)


def test_help_returns_its_status_in_process(capsys):
    assert main(["--help"]) == 0 and main(["modes", "--help"]) == 0
    assert "usage: maglev-twin" in capsys.readouterr().out


def test_an_import_failed_by_ctrl_c_counts_as_an_interrupt_and_no_other_does():
    with pytest.raises(ImportError) as interrupted:
        _interrupted_import()
    with pytest.raises(ImportError) as missing:
        __import__("no_such_module_here")
    assert _caused_by_interrupt(interrupted.value)
    assert not _caused_by_interrupt(missing.value)


def test_running_out_of_memory_past_the_estimate_is_one_line(tmp_path):
    """Under an address-space limit (`ulimit -v`) the up-front estimate cannot see, a run
    whose samples do not fit ends with one line and exit 2, and writes nothing; the same
    limit runs a short run (so the limit is not what fails it)."""
    import resource

    from maglev_twin.sim.twin import physical_memory

    need = 10**7 * ROW_BYTES  # 20 s logged every step: 9.3 GB, a 3.8 GB array of them
    if (physical_memory() or 0) < 2 * need:
        pytest.skip("the machine refuses this run up front (half its memory is under 9.3 GB)")

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 * 10**9, 2 * 10**9))

    def simulate(duration: float, out: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "maglev_twin", "simulate", LIFTOFF, "--quiet", "--out",
             str(out), "--set", "simulation.log_interval=1", "--set",
             "simulation.memory_limit_mb=1e5", "--set", f"simulation.duration={duration}"],
            capture_output=True, text=True, timeout=120, preexec_fn=limited)

    short = simulate(0.002, tmp_path / "short")
    assert short.returncode == 0, short.stderr
    proc = simulate(20.0, tmp_path / "long")
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, proc.stderr
    assert err[0].startswith("maglev-twin: error: out of memory: ")
    assert not (tmp_path / "long").exists()
