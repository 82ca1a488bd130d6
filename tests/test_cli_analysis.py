"""CLI of the analysis commands: JSON contract, bad input in one line with exit status 2."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from maglev_twin.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "maglev_twin", *args], capture_output=True,
                          text=True, timeout=300)


def test_stability_json_has_the_contract_keys(capsys):
    assert main(["stability", "--direction", "horizontal", "--ki", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("direction", "ki", "td", "delta", "kp_min", "kp_max", "kd_min", "kd_max"):
        assert key in out
    assert set(out["limiting_mode"]) == {"kp_min", "kp_max", "kd_min", "kd_max"}
    assert out["kp_min"] < 20.0 < out["kp_max"]


def test_modes_json(capsys):
    assert main(["modes", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["stable"] is True and len(out["modes"]) == 34


LIFTOFF = str(Path(__file__).resolve().parents[1] / "scenarios" / "liftoff.toml")


@pytest.mark.parametrize(("args", "needle"), [
    (["stability", "--direction", "sideways"], "--direction"),
    (["stability", "--direction", "vertical", "--ki", "-1"], "--ki"),
    (["stability", "--direction", "vertical", "--td", "nan"], "--td"),
    (["stability", "--direction", "vertical", "--params", "/nonexistent.toml"],
     "/nonexistent.toml: cannot read"),
    (["stability", "--direction", "vertical", "--params", "/"], "is a directory"),
    (["modes", "/bin/sh"], "/bin/sh"),
    (["stability", "--direction", "vertical", "--params", LIFTOFF],
     f"{LIFTOFF}: scenario: unknown key (valid: control, electronics, geometry, "
     "magnet, table) (a scenario file: a parameter file holds what a scenario has under "
     "[parameters])"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, capfd):
    assert main(args) == 2
    out, err = capfd.readouterr()  # fd level: C libraries' output would show too
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and needle in lines[0]


def test_bad_parameter_file_names_key_in_a_real_process(tmp_path):
    """The one subprocess case: exit status and the whole of stderr of a fresh interpreter."""
    bad = tmp_path / "p.toml"
    bad.write_text("[table]\nmass = -3\n")
    proc = run_cli("stability", "--direction", "vertical", "--params", str(bad))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == (f"maglev-twin: error: {bad}: table.mass: must be in "
                           "[0.1, 1000] kg, got -3\n")


def test_reproduce_writes_report_json_and_figures(tmp_path):
    out = tmp_path / "rep"
    assert main(["reproduce", "--out", str(out)]) == 0
    data = json.loads((out / "reproduction.json").read_text())
    assert len(data["ranges"]) == 8 and len(data["liftoff"]) == 4
    assert {r["gain_set"]: r["linear_stable"] for r in data["liftoff"]}["A"] is False
    report = (out / "report.md").read_text()
    assert report.count("| vertical ") == 4 and report.count("| horizontal ") == 4
    assert "i0 (A)" in report
    for name in data["figures"]:
        assert (out / name).stat().st_size > 10_000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_stability_grid_sets_the_map_resolution(capsys):
    """--grid 30: the bounds are bracketed on a 30 x 30 map and still root-found (kp_max of
    set B's plane as on the default 120 x 120 grid); a grid below 10 is refused."""
    assert main(["stability", "--direction", "vertical", "--grid", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["grid"] == 30
    assert out["kp_max"] == pytest.approx(108.13, rel=1e-3)
    assert main(["stability", "--direction", "vertical", "--grid", "5"]) == 2
    assert capsys.readouterr().err.strip() == ("maglev-twin: error: argument --grid: must be "
                                               "in [10, 1000] points, got 5")
