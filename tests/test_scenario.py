"""Scenario files: validation, --set overrides, CLI errors (one line, exit 2, nothing written)."""

import importlib
from pathlib import Path

import pytest

from maglev_twin.io.scenario import ControllerRate, load_scenario, scenario_from_dict
from maglev_twin.model.forces import ForceLaw
from maglev_twin.model.parameters import ParameterError

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
CLI_MAIN = importlib.import_module("maglev_twin.cli.app")  # the module (cli.main is the function)


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path: Path) -> None:
    assert load_scenario(path).simulation.duration > 0


def test_fig6_gain_sets() -> None:
    expected = {"A": (150, 0.03), "B": (20, 0.03), "C": (20, 0.005), "D": (20, 0.002)}
    for name, (kp, kd) in expected.items():
        p = load_scenario(SCENARIOS / f"liftoff_{name}.toml").params
        assert (p.control.vertical.kp, p.control.vertical.kd, p.control.vertical.ki) == \
            (kp, kd, 10.0)
        assert (p.control.lateral.kp, p.control.lateral.kd) == (20, 0.03)


def test_set_overrides_are_applied_and_validated() -> None:
    sc = load_scenario(SCENARIOS / "liftoff.toml",
                       ["parameters.control.vertical.kp=150", "simulation.force_law=nonlinear",
                        "simulation.controller_rate=digital",
                        "simulation.controller_sample_steps=5"], duration=0.01)
    assert sc.params.control.vertical.kp == 150.0
    assert sc.simulation.force_law is ForceLaw.NONLINEAR
    assert sc.simulation.controller_rate is ControllerRate.DIGITAL
    assert sc.simulation.duration == 0.01
    with pytest.raises(ParameterError, match=r"simulation\.timstep: unknown key.*'timestep'"):
        load_scenario(SCENARIOS / "liftoff.toml", ["simulation.timstep=1e-6"])
    with pytest.raises(ParameterError, match=r"parameters\.control\.vertical\.kp: must be in"):
        load_scenario(SCENARIOS / "liftoff.toml", ["parameters.control.vertical.kp=-1"])


@pytest.mark.parametrize("data, message", [
    ({"simulaton": {}}, r"simulaton: unknown section.*'simulation'"),
    ({"simulation": {"duration": "long"}}, r"simulation\.duration: expected a number"),
    ({"simulation": {"force_law": "cubic"}}, r"simulation\.force_law: expected one of"),
    ({"simulation": {"timestep": 1e-3}}, r"simulation\.timestep: must be in \[1e-08, 5e-05\] s"),
    ({"initial": {"pose": [0, 0]}}, r"initial\.pose: expected a list of 6"),
    ({"events": [{"time": 0.1, "kind": "kick", "value": [0, 0, 1]}]}, r"events\[0\]\.kind"),
    ({"parameters": {"table": {"mas": 3}}}, r"parameters\.table\.mas: unknown key.*'mass'"),
])
def test_bad_scenarios_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ParameterError, match=r"^bad\.toml: " + message):
        scenario_from_dict(data, "bad.toml")


def test_cli_bad_input_one_line_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(CLI_MAIN, "COMMANDS", ("simulate",))  # only this subcommand
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulation]\nduration = -1\n")
    out = tmp_path / "out"
    assert CLI_MAIN.main(["simulate", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "simulation.duration" in err and str(bad) in err
    assert not out.exists()
    assert CLI_MAIN.main(["simulate", str(SCENARIOS / "liftoff.toml"), "--out", str(out),
                     "--set", "nokey"]) == 2
    assert not out.exists()


def test_cli_simulate_writes_outputs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    import numpy as np

    monkeypatch.setattr(CLI_MAIN, "COMMANDS", ("simulate",))
    out = tmp_path / "run"
    assert CLI_MAIN.main(["simulate", str(SCENARIOS / "liftoff.toml"), "--out", str(out),
                     "--duration", "0.002"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("verdict", "settling_time_s", "overshoot_ratio", "steady_state_gap_error_m",
                "peak_current_A", "event_time_s", "steps", "sim_time_s", "wall_time_s", "dt_s",
                "events", "log_interval_steps"):
        assert key in summary
    assert summary["steps"] == 1000
    ts = np.load(out / "timeseries.npz")
    assert ts["pose"].shape == (200, 6) and ts["channels"][0] == "z1"
    assert all(np.isfinite(ts[k]).all() for k in ts if ts[k].dtype.kind == "f")
