""".npz inputs (a state_space controller's file, plot's and identify's timeseries.npz): a member
declaring a huge or pickled array is refused from its header, a controller's matrices must be
real and its dt is named as the file's, and a run's series must have the shapes simulate
writes. Each is one line, exit 2, nothing written."""

import io
import re
import shutil
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.cli import main
from maglev_twin.controllers.controller import MAX_STATES
from maglev_twin.errors import ParameterError
from maglev_twin.io.controller_spec import FILE_MAX_BYTES, controller_from_dict
from maglev_twin.io.files import NPZ_MAX_BYTES, load_npz
from maglev_twin.io.scenario import Simulation, load_scenario
from maglev_twin.model.parameters import MAX_INPUT_BYTES, Parameters
from maglev_twin.sim.twin import ROW_BYTES

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"


def check_one_line(capsys: pytest.CaptureFixture[str], status: int, needle: str) -> str:
    """Assert exit 2 and one error line containing `needle`; return the line."""
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("maglev-twin: error: ") and needle in err[0], err[0]
    return err[0]


def npy_header(shape: tuple[int, ...], dtype: str, payload: bytes = b"") -> bytes:
    """A .npy member: a version 1.0 header declaring `shape` of `dtype`, then `payload`."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {
        "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
        "shape": shape})
    return buffer.getvalue() + payload


def write_npz(path: Path, **members: bytes | np.ndarray) -> Path:
    """An npz (deflated) of raw .npy members (bytes) and arrays, named <key>.npy."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, value in members.items():
            if isinstance(value, np.ndarray):
                inner = io.BytesIO()
                np.save(inner, value)
                value = inner.getvalue()
            z.writestr(f"{name}.npy", value)
    return path


def law(n: int = 2, **arrays: np.ndarray) -> dict[str, np.ndarray]:
    """A stable n-state 6 x 6 law's A, B, C, D (arrays override them)."""
    return {"A": -1e3 * np.eye(n), "B": np.zeros((n, 6)), "C": np.zeros((6, n)),
            "D": np.zeros((6, 6)), **arrays}


def law_scenario(tmp_path: Path, members: dict[str, bytes | np.ndarray], extra: str = "") -> Path:
    """A scenario whose state_space controller is the file law.npz holding `members`."""
    write_npz(tmp_path / "law.npz", **members)
    toml = tmp_path / "ss.toml"
    toml.write_text('[scenario]\nname = "ss"\n[controller]\nkind = "state_space"\n'
                    f'file = "law.npz"\n{extra}')
    return toml


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real `simulate` output folder (10 ms of liftoff)."""
    out = tmp_path_factory.mktemp("sim") / "run"
    assert main(["simulate", str(LIFTOFF), "--set", "simulation.duration=0.01", "--out",
                 str(out), "--quiet"]) == 0
    return out


# ---- 1. declared sizes and object arrays, from the headers


@pytest.mark.parametrize(("member", "needle"), [
    (npy_header((100_000, 100_000), "<f8", bytes(64)),  # was a 74.5 GiB MemoryError
     "A: declares shape (100000, 100000) of float64, 74.5 GiB"),
    (npy_header((10**6,), "|O"),
     "A: expected numbers, got an array of Python objects"),
], ids=["huge", "object"])
def test_every_npz_reader_refuses_a_huge_or_pickled_member_from_its_header(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], member: bytes, needle: str) -> None:
    """plot, identify and a state_space controller's file: one line naming file and member."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    for path in (run / "timeseries.npz", tmp_path / "m.npz"):
        write_npz(path, A=member)
    toml = law_scenario(tmp_path, {"A": member})
    line = check_one_line(capsys, main(["plot", str(run)]), needle)
    assert str(run / "timeseries.npz") in line
    check_one_line(capsys, main(["identify", str(tmp_path / "m.npz"), "--scenario",
                                 str(LIFTOFF), "--fit", "table.mass", "--out",
                                 str(tmp_path / "id")]), needle)
    check_one_line(capsys, main(["modes", str(toml)]),
                   f"controller.file: cannot read {tmp_path / 'law.npz'} ({needle}")
    assert not (tmp_path / "id").exists() and not (run / "plot.png").exists()


def test_load_npz_caps_the_bytes_all_members_declare_together(tmp_path: Path) -> None:
    """max_bytes bounds the sum of the members' declared sizes; at the cap is read."""
    path = write_npz(tmp_path / "two.npz", a=np.zeros(100), b=np.zeros(100))  # 800 B each
    assert set(load_npz(path, max_bytes=1600)) == {"a", "b"}
    with pytest.raises(ParameterError, match=r"two\.npz: b: declares shape \(100,\) of "
                                             r"float64, 0\.781 kiB \(with the arrays before "
                                             r"it, 1\.56 kiB\): more than the 1\.56 kiB"):
        load_npz(path, max_bytes=1599)


def test_the_npz_cap_covers_what_simulate_writes(run_dir: Path) -> None:
    """A run's timeseries.npz holds at most ROW_BYTES per logged row, so one within the
    default memory_limit_mb fits the cap, which is the input-file cap."""
    arrays = load_npz(run_dir / "timeseries.npz")
    assert sum(a.nbytes for a in arrays.values()) <= ROW_BYTES * arrays["t"].size
    assert NPZ_MAX_BYTES == MAX_INPUT_BYTES >= Simulation().memory_limit_mb * 2**20


def test_a_controller_file_has_a_much_tighter_cap(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A controller file's arrays: at most FILE_MAX_BYTES declared (A, B, C, D of MAX_STATES
    states at 16 bytes an entry), and at most MAX_STATES states, named as controller.file[A]."""
    assert 8 * (MAX_STATES + 6) ** 2 < FILE_MAX_BYTES < 2**24
    toml = law_scenario(tmp_path, {**law(), "A": npy_header((2000, 2000), "<f8")})
    check_one_line(capsys, main(["modes", str(toml)]),
                   f"(A: declares shape (2000, 2000) of float64, 30.5 MiB: more than the "
                   f"{FILE_MAX_BYTES / 2**20:.3g} MiB")
    toml = law_scenario(tmp_path, law(MAX_STATES + 1))  # under the byte cap
    with pytest.raises(ParameterError, match=rf"controller\.file\[A\]: {MAX_STATES + 1} states, "
                                             rf"more than the {MAX_STATES}"):
        load_scenario(toml)


# ---- 2. real matrices


@pytest.mark.parametrize(("arrays", "needle"), [
    ({"A": -1e3 * np.eye(2) + 1e3j * np.eye(2)},
     "controller.file[A]: must be real, got an array of complex128"),
    ({"A": (-1e3 * np.eye(2)).astype(complex)},  # a zero imaginary part is still complex
     "controller.file[A]: must be real, got an array of complex128"),
    ({"D": np.zeros((6, 6), dtype=bool)},
     "controller.file[D]: expected real numbers, got an array of bool"),
    ({"dt": np.array(1e-5 + 0j)}, "controller.file[dt]: expected one real number (s)"),
], ids=["complex", "complex-zero-imag", "bool", "complex-dt"])
def test_controller_file_matrices_must_be_real(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               arrays: dict[str, np.ndarray],
                                               needle: str) -> None:
    """The imaginary part was discarded with a ComplexWarning (exit 0)."""
    toml = law_scenario(tmp_path, law(**arrays))
    check_one_line(capsys, main(["modes", str(toml)]), needle)


# ---- 3. plot: the shapes simulate writes


@pytest.mark.parametrize(("key", "change", "needle"), [
    ("current", lambda a: a[:, :3], "'current' has shape ({n}, 3), expected ({n}, 6) real numbers"),
    ("pose", lambda a: a[:, :5], "'pose' has shape ({n}, 5), expected ({n}, 6) real numbers"),
    ("force", lambda a: np.vstack([a, a[:1]]),
     "'force' has shape ({n1}, 6), expected ({n}, 6) real numbers"),
    ("motor_force", lambda a: np.column_stack([a, a]),
     "'motor_force' has shape ({n}, 2), expected ({n},) real numbers"),
    ("x_reference", lambda a: a[1:],
     "'x_reference' has shape ({n_1},), expected ({n},) real numbers"),
    ("pose_names", lambda a: a[::-1], "'pose_names' is ['omega', 'beta'"),
    ("current", lambda a: a + 0j, "'current' holds complex128 values, expected ({n}, 6) real "
     "numbers"),
    ("pose", lambda a: a > 0, "'pose' holds bool values, expected ({n}, 6) real numbers"),
    ("t", lambda a: a.reshape(-1, 2), "'t' has shape ({h}, 2), expected (n,) numbers"),
], ids=["current", "pose", "force-rows", "motor-columns", "x-reference-rows", "pose-names",
        "current-complex", "pose-bool", "t-2d"])
def test_plot_refuses_series_of_the_wrong_shape(tmp_path: Path, run_dir: Path,
                                                capsys: pytest.CaptureFixture[str], key: str,
                                                change, needle: str) -> None:
    """`current` of (n, 3) was an IndexError in figures.py; identify's check is reused."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(run_dir / "summary.json", run / "summary.json")
    with np.load(run_dir / "timeseries.npz") as data:
        ts = {k: data[k] for k in data.files}
    n = ts["t"].size
    ts[key] = change(ts[key])
    np.savez(run / "timeseries.npz", **ts)
    needle = needle.format(n=n, n1=n + 1, n_1=n - 1, h=n // 2)
    line = check_one_line(capsys, main(["plot", str(run)]), needle)
    assert str(run / "timeseries.npz") in line
    assert sorted(p.name for p in run.iterdir()) == ["summary.json", "timeseries.npz"]
    if key in ("current", "pose"):  # identify reads these too: the same line
        assert check_one_line(capsys, main([
            "identify", str(run / "timeseries.npz"), "--scenario", str(LIFTOFF), "--fit",
            "table.mass", "--out", str(tmp_path / "id")]), needle).endswith(
            line.split(": error: ", 1)[1])


# ---- 4. dt named as the file's


def test_a_file_dt_off_the_physics_step_names_the_file_member(tmp_path: Path) -> None:
    """A dt that is no whole number of steps named controller.sample_time, a key not set."""
    write_npz(tmp_path / "law.npz", **law(dt=np.array(1.5e-5)))
    table = {"kind": "state_space", "file": "law.npz"}
    with pytest.raises(ParameterError, match=r"^controller\.file\[dt\]: 1\.5e-05 s is not a "
                                             r"whole number of physics steps \(2e-06 s\)$"):
        controller_from_dict(table, Parameters(), {}, tmp_path, timestep=2e-6, duration=1.0)
    inline = {"kind": "state_space", "dt": 1.5e-5,
              **{k: v.tolist() for k, v in law().items()}}
    with pytest.raises(ParameterError, match=r"^controller\.dt: 1\.5e-05 s is not a whole"):
        controller_from_dict(inline, Parameters(), {}, tmp_path, timestep=2e-6, duration=1.0)
    toml = law_scenario(tmp_path, law(dt=np.array(1.5e-5)), "sample_time = 1.5e-5\n")
    with pytest.raises(ParameterError, match=r": controller\.sample_time: 1\.5e-05 s is not"):
        load_scenario(toml)  # the key set in the scenario is named
    assert controller_from_dict(table, Parameters(), {}, tmp_path, timestep=5e-6,
                                duration=1.0).digital


def test_a_transfer_functions_own_dt_is_named_when_off_the_step_or_longer_than_the_run(
        tmp_path: Path) -> None:
    """A sampled transfer function's dt names its own table's key, not controller.sample_time."""
    law = {"num": [1.0, -0.5], "den": [1.0, -0.9], "dt": 1.5e-5}
    table = {"kind": "transfer_function", "vertical": law, "lateral": law}
    with pytest.raises(ParameterError, match=r"^controller\.vertical\.dt: 1\.5e-05 s is not a "
                                             r"whole number of physics steps \(2e-06 s\)$"):
        controller_from_dict(table, Parameters(), {}, tmp_path, timestep=2e-6, duration=1.0)
    with pytest.raises(ParameterError, match=r"^controller\.vertical\.dt: 1\.5e-05 s is longer "
                                             r"than the run \(simulation\.duration = 1e-05 s\)$"):
        controller_from_dict(table, Parameters(), {}, tmp_path, timestep=5e-6, duration=1e-5)


@pytest.mark.parametrize(("dt", "needle"), [
    (np.array(0.0), "controller.file[dt]: must be > 0"),
    (np.array([1e-5, 2e-5]), "controller.file[dt]: expected one real number (s), got an "
                             "array of float64 of shape (2,)"),
], ids=["zero", "two-values"])
def test_a_bad_file_dt_names_the_file_member(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             dt: np.ndarray, needle: str) -> None:
    check_one_line(capsys, main(["modes", str(law_scenario(tmp_path, law(dt=dt)))]), needle)


def _npy(array: np.ndarray) -> bytes:
    """The .npy bytes of `array`."""
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


@pytest.mark.parametrize(("members", "why"), [
    ([("A.npy", _npy(np.eye(3))), ("A.npy", _npy(np.eye(2)))], "member 'A' is there twice)"),
    ([("A.npy", _npy(np.eye(2))), ("junk.bin", b"x" * 100)],
     "member 'junk.bin': not a .npy array)"),
    ([("A.npy", _npy(np.eye(2)).replace(b"'descr': '<f8'", b"'descr': nope"))],
     "member 'A': its .npy header is malformed)"),
    (None, "not a zip archive)"),
], ids=["duplicate", "not-npy", "malformed-header", "text"])
def test_odd_npz_files_are_one_plain_line(tmp_path: Path, members, why) -> None:
    """A member twice (numpy keeps the last, which the header check had not seen), a member
    that is no .npy array (its message was wrapped twice), a malformed header (numpy's text
    quoted an AST node) and a text file (numpy calls it pickled data)."""
    path = tmp_path / "law.npz"
    if members is None:
        path.write_text("hello")
    else:
        with warnings.catch_warnings(), zipfile.ZipFile(path, "w") as archive:
            warnings.simplefilter("ignore")  # zipfile warns of the duplicate name
            for name, data in members:
                archive.writestr(name, data)
    with pytest.raises(ParameterError) as err:
        load_npz(path)
    assert str(err.value) == f"{path}: not a readable .npz file ({why}"


@pytest.mark.parametrize(("table", "needle"), [
    ({"kind": "state_space", "file": "law.npz", "dt": 3e-6},
     "controller.dt: 3e-06 s, but controller.file[dt] is 1e-05 s: give one of them"),
    ({"kind": "state_space", "file": "law.npz", "sample_time": 2e-5},
     "controller.file[dt]: 1e-05 s, but controller.sample_time is 2e-05 s"),
    ({"kind": "transfer_function", "vertical": {"num": [1.0], "den": [1.0, -0.5], "dt": 1e-5},
      "lateral": {"num": [1.0], "den": [1.0, -0.5], "dt": 2e-5}},
     "controller.lateral.dt: 2e-05 s, but controller.vertical.dt is 1e-05 s"),
    ({"kind": "transfer_function", "vertical": {"num": [1.0], "den": [1.0, 1.0]},
      "lateral": {"num": [1.0], "den": [1.0, -0.5], "dt": 1e-5}},
     "controller.vertical: no dt, but controller.lateral.dt is 1e-05 s"),
])
def test_conflicting_sample_times_name_both_keys(tmp_path: Path, table, needle) -> None:
    """A law's own dt against another's or against controller.sample_time: refused naming
    the keys (a table dt beside a file's was ignored; the others said only "controller")."""
    write_npz(tmp_path / "law.npz", **law(dt=np.array(1e-5)))
    with pytest.raises(ParameterError, match=re.escape(needle)):
        controller_from_dict(table, Parameters(), {}, tmp_path, timestep=1e-6, duration=1.0)
