"""Output files (io/files.py) on real file systems: checks before the work, staging on the
target's file system, OS errors as one OutputError with nothing left, stale staging cleanup."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.io import files
from maglev_twin.io.files import (
    HOST_TAG,
    RECORDING_MIN_FREE_BYTES,
    OutputError,
    OutputFile,
    OutputFolder,
    WriteError,
    atomic_write_bytes,
    atomic_write_json,
    check_outputs,
    json_text,
    recording_free_bytes,
    staged_dir,
    staged_file,
)

SRC = Path(__file__).resolve().parents[1] / "src"
RUN = ("summary.json", "timeseries.npz")


def tree(root: Path) -> list[str]:
    """Every path under root (hidden ones included), relative, sorted."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture
def place(tmp_path: Path) -> Path:
    """A folder holding a file `afile`, a folder `adir`, a folder `o/summary.json/` and a FIFO
    `f/summary.json`."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    (tmp_path / "o" / "summary.json").mkdir(parents=True)
    (tmp_path / "f").mkdir()
    os.mkfifo(tmp_path / "f" / "summary.json")
    return tmp_path


REFUSED = [
    ("folder_at_file", lambda p: [OutputFolder("--out", p / "afile", RUN)],
     "--out: {p}/afile exists and is not a folder"),
    ("file_at_folder", lambda p: [OutputFile("--rrd", p / "adir")],
     "--rrd: {p}/adir is a folder, expected a file name"),
    ("file_below_file", lambda p: [OutputFile("--plot", p / "afile" / "x.png")],
     "--plot: {p}/afile is not a folder"),
    ("folder_below_file", lambda p: [OutputFolder("--maps", p / "afile" / "deep" / "m", ())],
     "--maps: {p}/afile is not a folder"),
    ("folder_holding_a_folder_named_like_a_file", lambda p: [OutputFolder("--out", p / "o", RUN)],
     "--out: {p}/o/summary.json is a folder, and this command writes a file of that name"),
    ("file_is_a_written_file", lambda p: [OutputFolder("--out", p / "n", RUN),
                                          OutputFile("--rrd", p / "n" / "summary.json")],
     "--rrd: {p}/n/summary.json is also written by --out ({p}/n/summary.json)"),
    ("same_file_spelled_twice", lambda p: [OutputFolder("--out", p / "n", RUN),
                                           OutputFile("--rrd", p / "n" / ".." / "n" /
                                                      "timeseries.npz")],
     "--rrd: {p}/n/../n/timeseries.npz is also written by --out"),
    ("file_is_the_folder", lambda p: [OutputFolder("--out", p / "n", RUN),
                                      OutputFile("--rrd", p / "n")],
     "--rrd: {p}/n is the --out folder"),
    ("file_below_a_written_file", lambda p: [OutputFolder("--out", p / "n", RUN),
                                             OutputFile("--rrd", p / "n" / "summary.json" /
                                                        "r.rrd")],
     "--rrd: {p}/n/summary.json/r.rrd lies below {p}/n/summary.json"),
    ("folder_below_a_written_file", lambda p: [OutputFile("--rrd", p / "n"),
                                               OutputFolder("--out", p / "n" / "o", RUN)],
     "--out: {p}/n/o lies below {p}/n, a file this command writes (--rrd)"),
    ("too_little_free_space", lambda p: [OutputFile("--rrd", p / "r.rrd", 1 << 62)],
     "--rrd: No space left on device in {p}: "),
    # the staged rename would replace the device node (as root); check_outputs only looks
    ("character_device", lambda p: [OutputFile("--rrd", Path("/dev/full"))],
     "--rrd: /dev/full is a character device, not a regular file"),
    ("fifo_named_like_a_written_file", lambda p: [OutputFolder("--out", p / "f", RUN)],
     "--out: {p}/f/summary.json is a FIFO, not a regular file"),
]


@pytest.mark.parametrize(("make", "needle"), [c[1:] for c in REFUSED], ids=[c[0] for c in REFUSED])
def test_check_outputs_refuses_and_writes_nothing(place, make, needle):
    before = tree(place)
    with pytest.raises(OutputError) as err:
        check_outputs(*make(place))
    assert needle.format(p=place) in str(err.value)
    assert tree(place) == before


def test_check_outputs_accepts_new_nested_and_shared_folders(place):
    before = tree(place)
    check_outputs(OutputFolder("--out", place / "new" / "deep" / "o", RUN),
                  OutputFile("--rrd", place / "new" / "deep" / "o" / "recording.rrd"))
    check_outputs(OutputFolder("--out", place / "adir", RUN), OutputFile("--rrd", place / "x"))
    assert tree(place) == before  # checking creates nothing


def test_read_only_file_system_is_refused_before_and_while_writing(mount_tmpfs):
    ro = mount_tmpfs("ro", ro=True)
    for out in (OutputFolder("--out", ro / "o", RUN), OutputFile("--rrd", ro / "x" / "r.rrd"),
                OutputFolder("--maps", ro, ())):
        with pytest.raises(OutputError, match=re.escape(
                f"{out.option}: cannot write in {ro}: read-only file system")):
            check_outputs(out)
    with pytest.raises(WriteError, match="Read-only file system"), staged_file(ro / "r.rrd"):
        pass
    assert tree(ro) == []


@pytest.mark.skipif(shutil.which("setpriv") is None or os.geteuid() != 0,
                    reason="needs root and setpriv to drop CAP_DAC_OVERRIDE")
def test_unwritable_folder_is_refused(tmp_path):
    """Root ignores permission bits, so the check runs without CAP_DAC_OVERRIDE."""
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    code = (f"from pathlib import Path\nfrom maglev_twin.io.files import *\n"
            f"try:\n    check_outputs(OutputFolder('--out', Path({str(locked)!r}) / 'o', ()))\n"
            f"except OutputError as e:\n    print(e)\n"
            f"try:\n    with staged_file(Path({str(locked)!r}) / 'f.png'): pass\n"
            f"except OutputError as e:\n    print(e)\n")
    caps = "-dac_override,-dac_read_search"
    run = subprocess.run(["setpriv", "--bounding-set", caps, "--inh-caps", caps, "--",
                          sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(SRC)}, check=True)
    assert run.stdout.splitlines() == [
        f"--out: cannot write in {locked}: permission denied",
        f"{locked}/f.png: cannot write: Permission denied"]
    assert tree(locked) == []


def test_too_few_inodes_or_a_need_beyond_the_whole_disk_is_refused_before_the_work(
        mount_tmpfs):
    """A file system out of file entries (inodes) is refused up front, not after the run (it
    was "No space left on device" once the work was done); a need larger than the whole file
    system says so, rather than that the disk is full."""
    few = mount_tmpfs("few", inodes=3)
    free = os.statvfs(few).f_ffree
    out = OutputFolder("--out", few / "o", RUN)
    assert out.inodes_needed == len(RUN) + 1 > free
    with pytest.raises(OutputError, match=rf"--out: No space left on device in {few}: {free} "
                                          rf"file entries \(inodes\) free, {len(RUN) + 1} "
                                          "needed"):
        check_outputs(out)
    check_outputs(OutputFile("--rrd", few / "r.rrd"))  # one entry: there is room
    small = mount_tmpfs("small", size="64k")
    with pytest.raises(OutputError, match=r"--out: No space left on device in .*: 0\.0625 MiB "
                                          r"free, 1\.02e\+03 MiB needed, more than the whole "
                                          r"file system holds \(0\.0625 MiB\)$"):
        check_outputs(OutputFolder("--out", small / "o", RUN, min_free_bytes=2**30 + 2**20))
    assert tree(few) == [] and tree(small) == []


def test_full_disk_leaves_nothing_and_names_the_final_file(mount_tmpfs):
    small = mount_tmpfs("small", size="64k")
    target = small / "new" / "deep" / "o"
    with pytest.raises(WriteError) as err, staged_dir(target) as tmp:
        (tmp / "summary.json").write_text("{}")
        with staged_dir(tmp) as inner:  # nested, as write_run is inside a command's staging
            atomic_write_bytes(inner / "timeseries.npz", bytes(200_000))
    assert str(err.value) == f"{target}/timeseries.npz: cannot write: No space left on device"
    assert err.value.path == target / "timeseries.npz"
    assert tree(small) == []  # staging and the folders made for it are gone


def test_full_disk_reported_by_a_library_with_its_own_exception(mount_tmpfs):
    """Like rerun's file sink, which raises RuntimeError from flush after ENOSPC."""
    small = mount_tmpfs("small", size="64k")
    with pytest.raises(WriteError, match=r"r\.rrd: cannot write: No space left on device"), \
            staged_file(small / "r.rrd") as tmp:
        try:
            tmp.write_bytes(bytes(200_000))
        except OSError:
            raise RuntimeError("File-writer thread shut down prematurely") from None
    assert tree(small) == []


def test_other_errors_pass_unchanged_and_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match="bad data"), staged_dir(tmp_path / "a" / "o") as tmp:
        (tmp / "summary.json").write_text("{}")
        raise ValueError("bad data")
    with pytest.raises(KeyboardInterrupt), staged_file(tmp_path / "b" / "r.rrd") as tmp:
        tmp.write_bytes(b"partial")
        raise KeyboardInterrupt
    assert tree(tmp_path) == []


def test_folder_on_its_own_mount_point_commits_without_exdev(mount_tmpfs):
    point = mount_tmpfs("mnt")
    (point / "keep.txt").write_text("kept")
    (point / "summary.json").write_text("old")
    with staged_dir(point) as tmp:
        assert tmp.parent == point and os.stat(tmp).st_dev == os.stat(point).st_dev
        (tmp / "summary.json").write_text("new")
    assert tree(point) == ["keep.txt", "summary.json"]
    assert (point / "summary.json").read_text() == "new"


def test_new_folder_and_file_appear_whole_with_normal_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        with staged_dir(tmp_path / "o") as tmp:
            (tmp / "a.json").write_text("1")
            assert not (tmp_path / "o").exists()
        with staged_file(tmp_path / "o" / "r.rrd") as tmp:
            tmp.write_bytes(b"rrd")
    finally:
        os.umask(old)
    assert tree(tmp_path) == ["o", "o/a.json", "o/r.rrd"]
    assert {oct((tmp_path / p).stat().st_mode & 0o777) for p in ("o/a.json", "o/r.rrd")} == \
        {"0o644"}
    assert oct((tmp_path / "o").stat().st_mode & 0o777) == "0o755"


KILLED_WRITER = """
import sys, time
from pathlib import Path
from maglev_twin.io.files import staged_dir, staged_file
with staged_dir(Path(sys.argv[1])) as new, staged_dir(Path(sys.argv[2])) as old, \\
        staged_file(Path(sys.argv[3])) as part:
    (new / "timeseries.npz").write_bytes(bytes(1000))
    (old / "timeseries.npz").write_bytes(bytes(1000))
    part.write_bytes(b"half a recording")
    print("staged", flush=True)
    time.sleep(60)
"""


def start_writer(new: Path, old: Path, rrd: Path) -> subprocess.Popen:
    """A process that stages a new folder, an existing one and a file, then waits."""
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(new), str(old), str(rrd)],
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(SRC)})
    assert proc.stdout.readline() == "staged\n"
    return proc


NEXT_WRITER = """
import sys
from pathlib import Path
from maglev_twin.io.files import staged_dir
for out in sys.argv[1:]:
    with staged_dir(Path(out)) as tmp:
        (tmp / "summary.json").write_text("{}")
"""


def staging_entries(root: Path) -> list[str]:
    return [p for p in tree(root) if files._STAGING_NAME.match(Path(p).name)]


def test_staging_left_by_sigkill_is_removed_by_the_next_write(tmp_path):
    existing = tmp_path / "existing"
    existing.mkdir()
    proc = start_writer(tmp_path / "o", existing, tmp_path / "r.rrd")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = staging_entries(tmp_path)  # beside the new folder, inside the old one, the file
    assert [p.split(".maglev-")[0] for p in left] == [".o", ".r.rrd", "existing/.existing"]
    subprocess.run([sys.executable, "-c", NEXT_WRITER, str(tmp_path / "o"), str(existing)],
                   env={**os.environ, "PYTHONPATH": str(SRC)}, check=True)
    assert tree(tmp_path) == ["existing", "existing/summary.json", "o", "o/summary.json"]


def test_live_or_foreign_staging_is_kept(tmp_path):
    (tmp_path / "old").mkdir()
    proc = start_writer(tmp_path / "o", tmp_path / "old", tmp_path / "r.rrd")
    try:
        foreign = "0" * 8 if HOST_TAG != "0" * 8 else "1" * 8
        (tmp_path / f".x.maglev-{foreign}-999999999-0a0b0c0d").mkdir()  # another host's
        (tmp_path / f".y.maglev-{HOST_TAG}-999999999-0a0b0c0d").mkdir()  # no marker inside
        (tmp_path / f".z.maglev-{HOST_TAG}-999999999-0a0b0c0d.txt").write_text("stale")
        before = tree(tmp_path)
        assert len(staging_entries(tmp_path)) == 6
        assert files.remove_stale_staging(tmp_path) == [
            tmp_path / f".z.maglev-{HOST_TAG}-999999999-0a0b0c0d.txt"]
        assert tree(tmp_path) == [p for p in before if not p.startswith(".z.")]
    finally:
        proc.kill()
        proc.wait()


def test_a_recording_asks_for_its_arrays_again_for_each_output_on_its_disk(tmp_path,
                                                                          mount_tmpfs):
    """recording_free_bytes: the time series' bytes, once more per other output written from
    them on the same file system, and 1 MiB at the least."""
    other = mount_tmpfs("other")
    rrd = tmp_path / "r.rrd"
    assert recording_free_bytes(5 << 20, rrd) == 5 << 20
    assert recording_free_bytes(5 << 20, rrd, (tmp_path / "run",)) == 10 << 20
    assert recording_free_bytes(5 << 20, rrd, (other / "run",)) == 5 << 20
    assert recording_free_bytes(1000, rrd, (tmp_path / "run",)) == RECORDING_MIN_FREE_BYTES


@pytest.mark.parametrize("target", ["/nonexistent/x.rrd", "later.rrd"])
def test_a_symlink_output_is_replaced_and_a_dangling_one_is_no_crash(tmp_path, target):
    """A symlink at an output path counts where it stands: its folder's file system for the
    free-space checks, and the staged write replaces the link (its target is not created).
    A dangling link made the recording's free-space estimate raise FileNotFoundError after
    the whole run."""
    link = tmp_path / "r.rrd"
    link.symlink_to(target if target.startswith("/") else tmp_path / target)
    assert recording_free_bytes(5 << 20, link, (tmp_path / "run",)) == 10 << 20
    check_outputs(OutputFile("--rrd", link))
    atomic_write_bytes(link, b"rrd")
    assert not link.is_symlink() and link.read_bytes() == b"rrd"
    assert not (tmp_path / "later.rrd").exists()


def test_the_command_line_writes_through_a_live_link_and_refuses_a_dangling_one(tmp_path,
                                                                                capsys):
    """An output option naming a symbolic link writes where it points and keeps the link (as
    --out naming a link to a folder does); a dangling link is refused in one line, exit 2,
    before any work (it was silently replaced by a file)."""
    from maglev_twin.cli import main

    scenario = str(Path(__file__).resolve().parents[1] / "scenarios" / "liftoff.toml")
    (tmp_path / "target").mkdir()
    (tmp_path / "target" / "real.rrd").write_bytes(b"old")
    live, dangling = tmp_path / "live.rrd", tmp_path / "dangling.rrd"
    live.symlink_to(tmp_path / "target" / "real.rrd")
    dangling.symlink_to(tmp_path / "nowhere" / "x.rrd")
    run = ["simulate", scenario, "--quiet", "--set", "simulation.duration=0.002"]
    assert main([*run, "--out", str(tmp_path / "a"), "--rrd", str(dangling)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a dangling symbolic link" in err[0]
    assert dangling.is_symlink() and not (tmp_path / "a").exists()
    assert main([*run, "--out", str(tmp_path / "b"), "--rrd", str(live)]) == 0
    assert live.is_symlink() and (tmp_path / "target" / "real.rrd").read_bytes()[:3] != b"old"
    assert (tmp_path / "target" / "real.rrd").stat().st_size > 1000


def test_a_dangling_link_above_an_output_is_refused(tmp_path):
    """A folder on the output's path that is a dangling link cannot take the file: refused
    before any work (and the free-space estimate does not raise)."""
    (tmp_path / "gone").symlink_to(tmp_path / "nowhere")
    rrd = tmp_path / "gone" / "r.rrd"
    assert recording_free_bytes(5 << 20, rrd, (tmp_path / "run",)) == 5 << 20
    with pytest.raises(OutputError, match="not a folder"):
        check_outputs(OutputFile("--rrd", rrd))


def test_a_folder_written_again_loses_the_outputs_this_run_did_not_write(tmp_path):
    """staged_dir(path, outputs): an earlier run's output this run does not write goes (an
    earlier channel's figure); a file that is not one of the command's outputs stays."""
    out = tmp_path / "o"
    outputs = ("summary.json", "bode_z1.png", "bode_z2.png")
    with staged_dir(out, outputs) as tmp:
        for name in outputs:
            (tmp / name).write_text("first")
    (out / "notes.txt").write_text("mine")
    with staged_dir(out, outputs) as tmp:
        (tmp / "summary.json").write_text("second")
        (tmp / "bode_z2.png").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["bode_z2.png", "notes.txt", "summary.json"]
    assert (out / "bode_z2.png").read_text() == "second"


def test_json_outputs_are_strict_json_whatever_the_numbers(tmp_path):
    """Non-finite and numpy values (a loop with no gain has an infinite gain margin and a
    -inf dB one) become "inf"/"-inf"/null and plain numbers: the file and the printed text
    parse as strict JSON, where json.dumps(allow_nan=False) had raised after the work."""
    data = {"gm": float("inf"), "gm_db": -np.inf, "ms": np.float64(1.5), "bad": float("nan"),
            "curve": np.array([1.0, np.inf]), 3: (np.int64(2), None)}
    want = {"gm": "inf", "gm_db": "-inf", "ms": 1.5, "bad": None, "curve": [1.0, "inf"],
            "3": [2, None]}
    path = atomic_write_json(tmp_path / "r.json", data)

    def strict(text: str) -> object:
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))

    assert strict(path.read_text()) == want
    assert strict(json_text(data)) == want
