"""Tuning: the issue's reference point checks M_s and compliance, the fast path against the
accurate one, and `tune` on set B reaches zone A within B's compliance peaks and levitates."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from maglev_twin.analysis.margins import loop_margins, mode_loop
from maglev_twin.analysis.tuning import FastLoop
from maglev_twin.cli import main
from maglev_twin.controllers.controller import pid_from_parameters
from maglev_twin.io.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_issue_reference_point() -> None:
    """One PID per direction, vertical K_p 30, K_d 0.015 s, K_i 10 (lateral at B): M_s 1.87,
    heave, roll, pitch compliance peaks 0.66, 0.66, 0.88 of B's (the issue says 0.67 for
    heave and roll; the heave peak is the proportional plateau, whose ratio by hand is
    (20 k' - k_s)/(30 k' - k_s) = 0.664 with k' = k_i A_s A_a: 20/30 would be k_s = 0)."""
    b = load_scenario(SCENARIOS / "liftoff_B.toml")
    p = b.params
    ref = p.with_gains("vertical", kp=30.0, kd=0.015, ki=10.0)
    fast = FastLoop(p)
    _, _, comp_b = fast.peaks(b.controller)
    stable, ms, comp = fast.peaks(pid_from_parameters(ref))
    assert stable
    assert max(ms.values()) == pytest.approx(1.87, abs=3e-3)
    ratio = {k: comp[k] / comp_b[k] for k in comp}
    assert ratio["heave"] == pytest.approx(0.664, abs=2e-3)
    assert ratio["roll"] == pytest.approx(0.664, abs=2e-3)
    assert ratio["pitch"] == pytest.approx(0.880, abs=2e-3)
    assert ratio["lateral"] == pytest.approx(1.0, rel=1e-9)
    e = p.electronics
    k1 = p.current_stiffness * e.sensor_gain * e.amplifier_gain
    hand = (20 * k1 - p.position_stiffness) / (30 * k1 - p.position_stiffness)
    assert ratio["heave"] == pytest.approx(hand, rel=5e-3)


def test_fast_path_mode_loops() -> None:
    """modal.toml: the fast path's mode-loop M_s are the README's (2.12, 1.96, 1.34, 1.64,
    1.22) and the heave loop's equals loop_margins' to 1e-3."""
    s = load_scenario(SCENARIOS / "modal.toml")
    fast = FastLoop(s.params)
    _, ms, _ = fast.peaks(s.controller)
    got = [ms[m] for m in ("heave", "roll", "pitch", "lateral", "yaw")]
    assert got == pytest.approx([2.12, 1.96, 1.34, 1.64, 1.22], abs=6e-3)
    ref = loop_margins(mode_loop(fast.model(s.controller), 0), "heave").ms
    assert ms["heave"] == pytest.approx(ref, rel=1e-3)


def test_tune_cli_set_b(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A reduced search (5 generations) on set B: zone A on every channel, every compliance
    peak at most B's, the twin levitates; the tuned TOML loads with the reported gains."""
    out = tmp_path / "b.toml"
    assert main(["tune", str(SCENARIOS / "liftoff_B.toml"), "--out", str(out), "--maxiter",
                 "5", "--popsize", "4", "--polish", "50", "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads(out.with_name("b.report.json").read_text())
    after, before = report["after"], report["before"]
    assert before["zone"] == "B" and before["objective_ms"] == pytest.approx(3.72, abs=5e-3)
    assert set(after["zones"].values()) == {"A"} and after["worst_ms"] < 3.0
    assert all(r <= 1.0 for r in report["compliance_ratio"].values())
    assert after["liftoff"]["verdict"] == "levitated"
    tuned = load_scenario(out)
    assert tuned.params.control.vertical.kp == report["gains"]["after"]["vertical"]["kp"]
    fast = FastLoop(tuned.params)
    _, ms, _ = fast.peaks(tuned.controller)
    assert max(ms.values()) == pytest.approx(after["worst_ms"], rel=1e-3)


def test_tune_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One-line errors, nothing written: no PID gains, --per-channel on a modal controller,
    a digital controller whose own sampled loop is unstable (set B at 20 kHz: no compliance
    bound)."""
    digital = tmp_path / "d.toml"
    digital.write_text("[controller]\nsample_time = 5e-5\n")
    for args in ([str(SCENARIOS / "pid_notch.toml")],
                 [str(SCENARIOS / "modal.toml"), "--per-channel"], [str(digital)]):
        assert main(["tune", *args, "--out", str(tmp_path / "t.toml")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
    assert "unstable" in err[0]
    assert not (tmp_path / "t.toml").exists()
