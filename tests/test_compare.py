"""The twin against the linear model: linearised eigenvalues, small/large signal, verdicts,
and the comparison recording read back with Rerun's reader."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc

from maglev_twin.analysis.stability import Direction
from maglev_twin.cli import main
from maglev_twin.io.recording import LINEAR_SUFFIX, TIMELINE, write_comparison_recording
from maglev_twin.io.scenario import Scenario, scenario_from_dict
from maglev_twin.sim import compare as cmp
from maglev_twin.sim.twin import run_scenario

GAINS_B = {"control": {"vertical": {"kp": 20.0, "kd": 0.03, "ki": 10.0},
                       "lateral": {"kp": 20.0, "kd": 0.03, "ki": 10.0}}}


@pytest.fixture(scope="module")
def scenario_b() -> Scenario:
    return scenario_from_dict({"scenario": {"name": "b"}, "simulation": {"duration": 0.01},
                               "parameters": GAINS_B}, name="b")


def test_linearised_twin_eigenvalues_match_and_tighten_with_dt(scenario_b: Scenario) -> None:
    eig = cmp.eigen_comparison(scenario_b, dts=(4e-6, 1e-6))
    # The step applies the exact mean current over the step, which with semi-implicit Euler
    # centres the loop: no first-order (delay) error is left. Measured: 9.6e-7 at 4 us,
    # 1.9e-7 at 2 us, 2.8e-7 at 1 us (a dt-independent floor of ~3e-7 from mjd_transitionFD's
    # round-off: a 1e-8 N ctrl step against the 113 N pair-force/weight cancellation).
    sweep = {row["dt_s"]: row["max_rel_err"] for row in eig["dt_sweep"]}
    for dt, err in sweep.items():
        assert err < 1.5e-6, (dt, err)
    # order where the floor does not mask it (lateral, qpos y = 0): at least second order,
    # halving dt twice divides the error by more than 16 (measured 62)
    lateral = {row["dt_s"]: row["per_mode"]["lateral"] for row in eig["dt_sweep"]}
    assert lateral[4e-6] / lateral[1e-6] > 16.0, lateral
    # the lightly damped 2.94 kHz heave mode keeps the analytic damping at the default 2 us
    # (it was 0.030 against 0.053 with the start-of-step current)
    heave = eig["per_mode_detail"]["heave"]
    assert abs(heave["damping_twin"] - heave["damping_analytic"]) < 1e-6, heave  # 8.9e-8
    assert set(eig["eig_per_mode"]) == set(cmp.MODE_GROUPS)
    assert eig["eig_max_rel_err"] == pytest.approx(sweep[2e-6])
    structural = [m for m in eig["eigenvalues"] if m["structural"]]
    assert len(structural) == 1 and structural[0]["rel_err"] is None
    assert abs(complex(*structural[0]["twin"])) < 1e-6  # the twin has the same exact zero
    assert len(eig["eigenvalues"]) == 34


def test_small_signal_run_matches_linear_response(scenario_b: Scenario) -> None:
    small = cmp.small_signal(scenario_b, duration=0.005)
    assert set(small["nrmse"]) == set(cmp.SUSPENDED)
    assert small["max_nrmse"] < 2e-5, small["nrmse"]  # measured 6.8e-6 (y)
    assert all(r["verdict"] == "levitated" for r in small["runs"].values())
    assert small["runs"]["impulse"]["nrmse"] < 1e-6  # measured 2.9e-7: heave damping matches


def test_far_inside_and_far_outside_get_the_right_verdict(scenario_b: Scenario) -> None:
    sweep = cmp.verdict_sweep(scenario_b, Direction.VERTICAL, np.array([5.0, 1000.0]),
                              np.array([0.01]))
    inside, outside = sweep["points"]
    assert inside["eig_stable"] and inside["twin_stable"] and inside["twin_linearised_stable"]
    assert not (outside["eig_stable"] or outside["twin_stable"]
                or outside["twin_linearised_stable"])
    assert not inside["near_boundary"] and not outside["near_boundary"]
    assert sweep["agreement_pct"] == 100.0 and "factor 1.25" in sweep["band"]


def test_liftoff_c_levitates_in_the_twin_and_says_why(scenario_b: Scenario) -> None:
    large = cmp.large_signal(scenario_b, duration=0.03, sets=("C",))
    c = large["C"]
    assert c["verdict"] == "levitated" and c["linear_stable"]
    assert c["touchdowns_after_liftoff"] == 0
    assert c["linear_predicts_saturation"]  # 0.2 mm off the pads asks for tens of amps
    # a 30 ms run is too short to judge the paper's claim; the full-length wording says why
    assert "too short to judge" in c["statement"] and not c["judged"]
    full = cmp.cause_statement("C", c, paper_levitates=False)
    assert "Not confirmed" in full and "the twin levitates" in full


def _read(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    times, rows = [], []
    for chunk in rc.RrdReader(path).store().stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names:
            times += batch.column(TIMELINE).cast("int64").to_pylist()
            rows += batch.column("Scalars:scalars").to_pylist()
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.array([rows[k] for k in order], dtype=float)


def test_comparison_recording_holds_twin_and_linear_on_same_panels(tmp_path: Path) -> None:
    sc = scenario_from_dict({
        "scenario": {"name": "kick"}, "simulation": {"duration": 0.004, "log_interval": 2},
        "parameters": GAINS_B,
        "events": [{"time": 0.001, "kind": "force", "value": [0.0, 0.0, 5.0],
                    "duration": 5e-4}]}, name="kick")
    result = run_scenario(sc)
    entry, linear = cmp.run_against_linear(result)
    path = write_comparison_recording(result, linear, tmp_path / "cmp.rrd", rate_hz=math.inf)
    t_twin, twin = _read(path, "/signals/gap_magnet")
    t_lin, lin = _read(path, "/signals/gap_magnet" + LINEAR_SUFFIX)
    np.testing.assert_array_equal(t_twin, t_lin)
    np.testing.assert_allclose(twin, result.timeseries["gap_magnet"] * 1e6, rtol=1e-12)  # µm
    np.testing.assert_allclose(lin, linear["gap_magnet"] * 1e6, rtol=1e-12)
    assert np.abs(lin - twin).max() > 0  # two different curves ...
    assert entry["gap_nrmse"] < 0.1  # ... that agree for a small push
    # the gap panel's origin covers the linear child entity
    reader = rc.RrdReader(path)
    origins = []
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in batch.schema.names:
            origins += [v[0] for v in batch.column("ViewBlueprint:space_origin").to_pylist()]
    assert "signals/gap_magnet" in [o.strip("/") for o in origins]


def test_compare_cli_json_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "b.toml"
    path.write_text('[simulation]\nduration = 0.01\n')
    assert main(["compare", str(path), "--quick", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("eig_max_rel_err", "eig_per_mode", "small_signal_nrmse", "verdict_agreement",
                "band"):
        assert key in report
    assert report["verdict_agreement"]["percent"] == 100.0
    assert report["eig_max_rel_err"] < 0.06
    # a quick (0.05 s) lift-off is too short to confirm or refute the paper: no verdict on it
    for statement in report["liftoff_statements"].values():
        assert "too short to judge" in statement
        assert "Confirmed" not in statement and "confirmed" not in statement


@pytest.mark.parametrize("text, needle", [
    ("[[events]]\ntime = 0.01\nkind = \"amplifier_fail\"\nchannel = \"z1\"\n",
     "faults are not analysed: the linear model is the healthy machine"),
    ("[simulation]\nduration = -1\n", "duration"),
    ("[controller]\nkind = \"pid\"\nsample_time = 0.02\n[simulation]\nduration = 0.05\n",
     "controller.sample_time: 0.02 s is longer than compare's small-signal runs (0.01 s)"),
])
def test_compare_bad_input_one_line_nothing_written(tmp_path: Path, text: str, needle: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["compare", str(path), "--out", str(out), "--rrd", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
    assert err.count(str(path)) == 1  # the file is named once (it was named twice)
    assert not out.exists() and not (tmp_path / "x.rrd").exists()


def test_compare_text_and_out_for_another_controller_kind(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    """A transfer-function scenario: no PID lift-offs or sweep, said in the text; --out
    holds compare.json and no verdict maps."""
    text = (Path(__file__).parents[1] / "scenarios" / "pid_notch.toml").read_text()
    path = tmp_path / "notch.toml"
    path.write_text(text.replace("duration = 0.15", "duration = 0.02"))
    out = tmp_path / "out"
    assert main(["compare", str(path), "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "not compared: the fig. 6 lift-offs A-D" in printed and "transfer_function" in printed
    assert sorted(p.name for p in out.iterdir()) == ["compare.json"]
    report = json.loads((out / "compare.json").read_text())
    assert report["large_signal"] == {} and report["verdict_sweep"] == {}
    assert report["eig_max_rel_err"] < 1e-3
