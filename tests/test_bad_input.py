"""Every kind of bad input to `simulate`: one line naming file and key, exit 2, no output."""

import io
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.cli import main

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"

TEXT_CASES = [
    ("binary", b"\x00\xff\xfe\x00garbage", "not a text TOML file"),
    ("not_toml", b"hello world\n", "TOML syntax error"),
    ("syntax", b"[simulation\nduration = 1\n", "TOML syntax error"),
    ("unknown_key", b"[simulation]\ntimstep = 1e-6\n",
     "simulation.timstep: unknown key (did you mean 'timestep'?)"),
    ("unknown_section", b"[simulaton]\n", "simulaton: unknown section"),
    ("wrong_type", b"[simulation]\nduration = 'long'\n", "simulation.duration"),
    ("nan", b"[parameters.table]\nmass = nan\n", "parameters.table.mass: must be finite"),
    ("inf", b"[parameters.electronics]\nsensor_time_constant = inf\n",
     "parameters.electronics.sensor_time_constant: must be finite"),
    ("negative_mass", b"[parameters.table]\nmass = -1.0\n", "parameters.table.mass: must be in"),
    ("zero_inertia", b"[parameters.table]\ninertia_x = 0.0\n", "parameters.table.inertia_x"),
    ("zero_gap", b"[parameters.magnet]\nvertical_gap = 0.0\n", "parameters.magnet.vertical_gap"),
    ("negative_gain", b"[parameters.control.vertical]\nkd = -0.01\n",
     "parameters.control.vertical.kd: must be in [0, 10] s"),
    ("zero_time_constant", b"[parameters.control.lateral]\ntd = 0.0\n",
     "parameters.control.lateral.td: must be in [1e-08, 1] s"),
    ("coarse_timestep", b"[simulation]\ntimestep = 2e-5\n",
     "simulation.timestep: timestep 2e-05 s does not resolve the sensor/amplifier lags"),
    ("absurd_duration", b"[simulation]\nduration = 1e9\n", "simulation.duration"),
    ("sensor_off_table", b"[parameters.geometry]\na1 = 0.5\n",
     "parameters.geometry.a1: sensor at x = 0.5 m lies outside the table"),
    ("pads_beyond_gap", b"[parameters.geometry]\nlanding_clearance = 1e-3\n",
     "parameters.geometry.landing_clearance"),
]


def check_one_line(capsys, status: int, needle: str) -> str:
    """Assert exit 2 and one error line containing `needle`; return the line."""
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("maglev-twin: error: ") and needle in err[0], err[0]
    return err[0]


@pytest.mark.parametrize(("name", "content", "needle"), TEXT_CASES, ids=[c[0] for c in TEXT_CASES])
def test_bad_scenario_file(tmp_path, capsys, name, content, needle):
    path = tmp_path / f"{name}.toml"
    path.write_bytes(content)
    out = tmp_path / "out"
    line = check_one_line(capsys, main(["simulate", str(path), "--out", str(out)]), needle)
    assert str(path) in line  # the file is named as well as the key
    assert not out.exists()


@pytest.mark.parametrize(("args", "needle"), [
    (["simulate", "/nonexistent/scenario.toml"], "/nonexistent/scenario.toml: cannot read"),
    (["simulate", str(ROOT / "scenarios")], "is a directory"),
    (["simulate", str(LIFTOFF), "--set", "parameters.table.mas=3"],
     "parameters.table.mas: unknown key (did you mean 'mass'?)"),
    (["simulate", str(LIFTOFF), "--set", "simulation.duration"], "expected dotted.key=value"),
    (["simulate", str(LIFTOFF), "--duration", "nan"], "--duration"),
    (["simulate", str(LIFTOFF), "--duration", "0.01", "--rrd-rate", "-5"], "--rrd-rate"),
    (["simulate", str(LIFTOFF), "--set", "scenario.name="], "scenario.name: expected a name "
     "of 1 to 200 printable characters (it heads each result line), got ''"),
    (["simulate", str(LIFTOFF), "--set", "scenario.name=a\nb"], "got 'a\\nb'"),
])
def test_bad_command_line(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    check_one_line(capsys, main([*args, "--out", str(out)]), needle)
    assert not out.exists()


@pytest.mark.parametrize("special", ["fifo", "/dev/zero", "/dev/null"])
def test_inputs_that_are_not_regular_files_are_refused(tmp_path, special, capsys):
    """A FIFO would block the read and /dev/zero never ends; /dev/null is not an empty
    scenario. Each is one line naming the file, exit 2, for scenarios and measurements."""
    path = tmp_path / "s.toml"
    if special == "fifo":
        os.mkfifo(path)
    else:
        path = Path(special)
    assert main(["modes", str(path)]) == 2
    assert capsys.readouterr().err.strip() == (f"maglev-twin: error: {path}: not a regular "
                                               f"file (a device, FIFO or socket)")
    from maglev_twin.io.measurements import read_measurement
    from maglev_twin.model.parameters import ParameterError

    with pytest.raises(ParameterError, match="not a regular file"):
        read_measurement(path)


@pytest.mark.parametrize("args", [
    ["tune", "scenarios/liftoff_B.toml", "--out", ""],
    ["tune", "scenarios/liftoff_B.toml", "--seed", "-1"],
    ["tune", "scenarios/liftoff_B.toml", "--seed", "99999999999999999999"],
    ["sensitivity", "scenarios/liftoff_B.toml", "--method", "noise", "--seed", "-1"],
    ["sensitivity", "scenarios/liftoff_B.toml", "--out", ""],
    ["sensitivity", "scenarios/liftoff_B.toml", "--rrd", ""],
    ["frequency", "scenarios/liftoff_B.toml", "--out", ""],
    ["identify", "x.npz", "--scenario", "scenarios/liftoff.toml", "--fit", "table.mass",
     "--out", ""],
])
def test_new_commands_refuse_empty_paths_and_bad_seeds(args, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ("--out" in err or "--rrd" in err or "--seed" in err)


@pytest.mark.parametrize("channels", ["z1,", ",z1", "z1,z1", "z9"])
def test_sensitivity_channels_are_distinct_known_names(channels, capsys):
    root = Path(__file__).resolve().parents[1]
    assert main(["sensitivity", str(root / "scenarios" / "liftoff_B.toml"), "--channels",
                 channels]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("maglev-twin: error: --channels:")


@pytest.mark.parametrize(("option", "value", "bound"), [
    ("--ki", "-1", "in [0, 100000] 1/s, got -1.0"),  # 0 allowed: PD control
    ("--ki", "1e6", "in [0, 100000] 1/s, got 1000000.0"),
    ("--td", "0", "in [1e-08, 1] s, got 0.0"),
    ("--td", "1e-300", "in [1e-08, 1] s, got 1e-300"),  # was a LinAlgError traceback
    ("--td", "1e-20", "in [1e-08, 1] s, got 1e-20"),  # was accepted
    ("--td", "nan", None),
])
def test_a_gain_option_is_named_once_with_the_parameter_range(capsys, option, value, bound):
    """stability's --ki and --td take the ranges of control.*.ki and control.*.td (one line,
    exit 2, nothing computed)."""
    assert main(["stability", "--direction", "vertical", option, value]) == 2
    err = capsys.readouterr().err.strip()
    expected = (f"maglev-twin: error: {option}: must be finite, got nan" if bound is None
                else f"maglev-twin: error: {option}: must be {bound}")
    assert err == expected


@pytest.mark.parametrize("args, needle", [
    (["--out", "/"], "argument --out: /: a folder; give a file name"),
    (["--out", "tuned/"], "argument --out: tuned/: a folder; give a file name"),
    (["--out", "scenarios/liftoff_B.toml"], "--out: scenarios/liftoff_B.toml is the input "
                                            "scenario"),
    (["--popsize", "100000"], "--popsize: must be in [1, 100], got 100000"),
    (["--maxiter", "1000000"], "--maxiter: must be in [1, 1000], got 1000000"),
    (["--polish", "-1"], "--polish: must be in [0, 100000], got -1"),
])
def test_tune_refuses_a_folder_its_own_input_and_unbounded_searches(args, needle, capsys,
                                                                    monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    before = Path("scenarios/liftoff_B.toml").read_bytes()
    assert main(["tune", "scenarios/liftoff_B.toml", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"maglev-twin: error: {needle}"
    assert Path("scenarios/liftoff_B.toml").read_bytes() == before


@pytest.mark.parametrize("command", ["modes", "margins", "frequency"])
def test_a_sample_time_the_table_outgrows_is_one_line(tmp_path, command, capsys):
    """Table 1's open-loop table grows at 590 1/s: over a 0.1 s sample by e^59, past what the
    sampled loop's frequency responses keep their digits for (e^15, T <= 0.0254113 s)."""
    path = tmp_path / "slow.toml"
    path.write_text("[controller]\nkind = \"pid\"\nsample_time = 0.1\n[simulation]\n"
                    "duration = 0.5\n")
    assert main([command, str(path), "--out", str(tmp_path / "f")] if command == "frequency"
                else [command, str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("maglev-twin: error: controller.sample_time: 0.1 s is too long")
    assert "e^59" in err and "T <= 0.0254113 s" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "f").exists()


def test_an_option_that_sets_a_key_is_named_with_it(capsys):
    """--delta 1 puts the magnet plane 1 m below the CoM, outside the table: the refusal
    names the option the user set and the key it sets."""
    assert main(["stability", "--direction", "vertical", "--delta", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("maglev-twin: error: --delta: geometry.delta: magnet plane (delta "
                          "= 1 m: the CoM's height above it) at z = -1 m lies outside")
    assert len(err.splitlines()) == 1


def _bare_npy() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.zeros(3))
    return buffer.getvalue()


def _npz(**members: bytes | np.ndarray) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        for name, value in members.items():
            if isinstance(value, np.ndarray):
                inner = io.BytesIO()
                np.save(inner, value)
                value = inner.getvalue()
            z.writestr(name, value)
    return buffer.getvalue()


@pytest.mark.parametrize(("content", "needle"), [
    (b"", "not a readable .npz file"),
    (b"PK\x03\x04", "not a readable .npz file"),
    (b"not a zip at all", "not a readable .npz file"),
    (_bare_npy(), "a single array, not an npz archive"),  # was a TypeError traceback
    (_npz(t=b"garbage"), "member 't': not a .npy array"),  # an AttributeError
    (_npz(**{"t.npy": np.array(["a", "b"]), "A.npy": np.array(["a"])}),
     "expected numbers, got an array of <U1"),  # a ValueError in identify and plot
], ids=["empty", "truncated", "garbage", "bare-npy", "raw-member", "text-array"])
def test_every_npz_reader_refuses_an_unreadable_file_in_one_line(tmp_path, capsys, content,
                                                                 needle):
    """plot's timeseries.npz, identify's measurement and a state_space controller's file: an
    empty, truncated or foreign .npz, a bare .npy, a member that is no array, or text where
    numbers go, is one line (each was a traceback in at least one of the three)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    for path in (run / "timeseries.npz", tmp_path / "m.npz", tmp_path / "law.npz"):
        path.write_bytes(content)
    check_one_line(capsys, main(["plot", str(run)]), needle)
    check_one_line(capsys, main(["identify", str(tmp_path / "m.npz"), "--scenario",
                                 str(ROOT / "scenarios" / "liftoff.toml"), "--fit", "table.mass",
                                 "--out", str(tmp_path / "id")]), needle)
    toml = tmp_path / "ss.toml"
    toml.write_text('[scenario]\nname = "ss"\n[controller]\nkind = "state_space"\n'
                    'file = "law.npz"\n')
    check_one_line(capsys, main(["modes", str(toml)]),
                   f"controller.file: cannot read {tmp_path / 'law.npz'}")
    assert not (tmp_path / "id").exists() and not (run / "plot.png").exists()


@pytest.mark.parametrize("name", ["fig.svg", "noext", "fig.png.txt"])
def test_stability_plot_must_be_a_png_name(tmp_path, capsys, name):
    """--plot writes a PNG: any other name is refused before the work, as `plot --out` does
    (it wrote PNG bytes under fig.svg)."""
    check_one_line(capsys, main(["stability", "--direction", "vertical", "--plot",
                                 str(tmp_path / name)]), "the figure is a PNG")
    assert list(tmp_path.iterdir()) == []
