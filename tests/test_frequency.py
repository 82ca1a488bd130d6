"""Frequency views: compliance and pair stiffness against hand formulas, the adaptive grid
against a local optimiser, loop views against loop_margins, the CLI once."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from maglev_twin import Parameters
from maglev_twin.analysis.frequency import (
    COMPLIANCE_DOFS,
    compliance_system,
    frequency_grid,
    frequency_views,
    loop_poles,
    named_loops,
    pair_stiffness,
    refine_peak,
    siso_response,
)
from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_loop, loop_margins
from maglev_twin.cli import main
from maglev_twin.controllers.controller import pid_from_parameters
from maglev_twin.io.files import json_text
from maglev_twin.io.frequency_plot import loops_figure, sensitivity_figure
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import parameters_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _dc(sys, w: float = 2 * np.pi * 1e-7) -> float:
    return float(np.abs(siso_response(sys, np.array([w]))[0]))


def test_static_compliance_of_pd_by_hand() -> None:
    """K_i = 0: the static compliance of each DOF is 1/(its pairs' stiffness): a pair gives
    k' K_p (reading) - k_s (magnet) with k' = k_i A_s A_a; the sensors sit at x = +-a1, so a
    pitch beta is read as a1 beta at a magnet moving a beta (yaw likewise)."""
    p = Parameters().with_gains("vertical", ki=0.0).with_gains("lateral", ki=0.0)
    model = build_linear_model(p)
    e, g = p.electronics, p.geometry
    kv = p.current_stiffness * e.sensor_gain * e.amplifier_gain * p.control.vertical.kp
    kl = p.lateral_current_stiffness * e.sensor_gain * e.amplifier_gain * p.control.lateral.kp
    ks, ksl = p.position_stiffness, p.lateral_position_stiffness
    hand = {"heave": 1 / (4 * (kv - ks)), "roll": 1 / (4 * g.b**2 * (kv - ks)),
            "pitch": 1 / (4 * g.a * (kv * g.a1 - ks * g.a)),
            "lateral": 1 / (2 * (kl - ksl)), "yaw": 1 / (2 * g.a * (kl * g.a1 - ksl * g.a))}
    for dof, _, _ in COMPLIANCE_DOFS:
        assert _dc(compliance_system(model, dof)) == pytest.approx(hand[dof], rel=1e-6), dof


def test_integral_action_compliance_falls_as_omega_over_ki() -> None:
    """With K_i the heave compliance at low frequency is ω/(4 k' K_i) (the integrators carry
    the load), so its DC value is 0, not the proportional stiffness's."""
    p = Parameters()
    model = build_linear_model(p)
    e = p.electronics
    k1 = p.current_stiffness * e.sensor_gain * e.amplifier_gain * p.control.vertical.ki
    w = 2 * np.pi * 1e-4
    assert _dc(compliance_system(model, "heave"), w) == pytest.approx(w / (4 * k1), rel=1e-3)


def test_pair_stiffness_by_hand() -> None:
    """k + jωc at 500 Hz from the PID formula, the lags and the force law, for set B."""
    p = Parameters()
    w = 2 * np.pi * 500.0
    kw = pair_stiffness(p, pid_from_parameters(p), np.array([w]))[:, 0]
    g, e = p.control.vertical, p.electronics
    s = 1j * w
    gc = g.kp + g.ki / s + g.kd * s / (1 + g.td * s)
    hand = (p.current_stiffness * e.sensor_gain * e.amplifier_gain * gc
            / ((1 + s * e.sensor_time_constant) * (1 + s * e.amplifier_time_constant))
            - p.position_stiffness)
    assert kw[0] == pytest.approx(hand, rel=1e-10)
    # a lateral pair has the same gains and k_i but no weight current in its k_s
    assert p.lateral_current_stiffness == pytest.approx(p.current_stiffness)
    assert kw[4] - kw[0] == pytest.approx(p.position_stiffness - p.lateral_position_stiffness,
                                          rel=1e-6)


def test_grid_resolves_a_lightly_damped_peak() -> None:
    """Set D's heave resonance (ζ 0.0025 at 737 Hz): the adaptive grid's maximum is within
    0.1 % of the local optimiser's; the plain log grid misses it by more than 1 %."""
    scenario = load_scenario(SCENARIOS / "liftoff_D.toml")
    model = build_linear_model(scenario.params, controller=scenario.controller)
    omega = frequency_grid(loop_poles(model, named_loops(model)))
    peaks = {}
    for dof in ("heave", "pitch"):
        sys = compliance_system(model, dof)
        on_grid = np.abs(siso_response(sys, omega))
        peaks[dof] = refine_peak(lambda w, s=sys: np.abs(siso_response(s, w)), omega, on_grid)
        assert on_grid.max() == pytest.approx(peaks[dof][0], rel=1e-3), dof
    assert 700 < peaks["heave"][1] / (2 * np.pi) < 780
    plain = frequency_grid([])
    heave = np.abs(siso_response(compliance_system(model, "heave"), plain))
    assert heave.max() < 0.99 * peaks["heave"][0]


def test_frequency_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Set B: the JSON's |S| peaks at loop_margins' M_s (0.1 %), its L is channel_loop's,
    the PNGs are written (a digital controller's views: test_digital_views.py)."""
    out = tmp_path / "f"
    assert main(["frequency", str(SCENARIOS / "liftoff_B.toml"), "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert sorted(summary["loops"]) == sorted(["z1", "z2", "z3", "z4", "y1", "y2"])
    data = json.loads((out / "frequency.json").read_text())
    model = build_linear_model(load_scenario(SCENARIOS / "liftoff_B.toml").params)
    omega = 2 * np.pi * np.array(data["frequency_hz"])
    for k, ch in ((0, "z1"), (4, "y1")):
        loop = data["loops"][ch]
        ms = loop["margins"]["ms"]
        assert ms == pytest.approx(loop_margins(channel_loop(model, k), ch).ms, rel=1e-9)
        assert max(loop["sensitivity"]) == pytest.approx(ms, rel=1e-3)
        lw = np.array(loop["re"]) + 1j * np.array(loop["im"])
        assert np.allclose(lw[::97], siso_response(channel_loop(model, k), omega[::97]))
    assert summary["loops"]["z1"]["zone"] == "B" and summary["loops"]["y1"]["zone"] == "A"
    assert data["compliance"]["heave"]["peak"] == summary["compliance_peaks"]["heave"]["value"]
    for name in ("loops.png", "sensitivity.png", "compliance.png", "stiffness.png"):
        assert (out / name).stat().st_size > 10_000


def test_a_loop_with_no_gain_has_s_of_one_and_draws_without_warnings() -> None:
    """All gains 0: L = 0 at every frequency, so |S| = 1 (M_s = 1, 0 dB) and |L| is -inf dB in
    the JSON (strict: "-inf") and the Bode plot, with no RuntimeWarning from log10 (the CLI
    printed two); the loop is unstable (negative stiffness, no control), so zone D."""
    zero = {"kp": 0.0, "ki": 0.0, "kd": 0.0}
    p = parameters_from_dict({"control": {"vertical": zero, "lateral": zero}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        views = frequency_views(p, pid_from_parameters(p), "no gain",
                                omega=2 * np.pi * np.logspace(-1, 5, 61))
        data = json.loads(json_text(views.as_dict()))
        loops_figure(views)
        sensitivity_figure(views)
    for ch in ("z1", "y2"):
        assert set(data["loops"][ch]["magnitude_db"]) == {"-inf"}
        assert np.allclose(data["loops"][ch]["sensitivity"], 1.0)
        assert data["loops"][ch]["margins"]["ms_db"] == 0.0
        assert data["loops"][ch]["margins"]["zone"] == "D"
    assert not data["stable"]
