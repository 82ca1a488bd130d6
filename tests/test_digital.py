"""Digital controllers in the analysis: the sampled closed loop against an independent build,
its limit T -> 0, and its verdicts against short twin runs."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import control
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from maglev_twin import CHANNELS, Parameters
from maglev_twin.analysis.linear_model import build_linear_model, continuous_equivalent
from maglev_twin.analysis.margins import channel_loop, closed_loop_stable, loop_margins
from maglev_twin.analysis.modes import mode_table
from maglev_twin.analysis.stability import Direction, GainPlane, stability_map
from maglev_twin.cli import main
from maglev_twin.controllers.controller import pid_from_parameters
from maglev_twin.controllers.modal import modal
from maglev_twin.io.scenario import FAULTS_NOT_ANALYSED, load_scenario
from maglev_twin.io.sweep import linear_metrics
from maglev_twin.model.parameters import Gains
from maglev_twin.model.plant import build_plant
from maglev_twin.sim import compare as cmp
from maglev_twin.sim.twin import run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
DIGITAL = SCENARIOS / "digital_20khz.toml"
GAINS_B = [f"parameters.control.{d}.{k}={v}" for d in ("vertical", "lateral")
           for k, v in (("kp", 20), ("kd", 0.03), ("td", 3e-6))]
LEVITATED = ["initial.on_pads=false", "initial.pose=[0, 1e-6, 2e-6, 1e-5, 1e-5, 1e-5]"]


def matched_error(a: np.ndarray, b: np.ndarray, scale: np.ndarray | None = None) -> float:
    """Largest |a_i - b_j| over a one-to-one matching (divided by `scale` if given)."""
    cost = np.abs(a[:, None] - b[None, :])
    if scale is not None:
        cost = cost / scale[:, None]
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


@pytest.mark.parametrize("make", ["pid_delay", "modal_tustin"])
def test_sampled_loop_equals_python_control_c2d_and_feedback(make: str) -> None:
    """Closed form against c2d(plant) * z^-1 * K closed by control.feedback: same z to 1e-9."""
    p = Parameters()
    if make == "pid_delay":
        sc = load_scenario(DIGITAL)
        p, ctl = sc.params, sc.controller
    else:
        ctl = modal(p, {"heave": Gains(kp=5, ki=10, kd=0.002, td=2.5e-5)}, sample_time=2e-5,
                    discretisation="tustin")
    t = ctl.sample_time
    g = build_plant(p).ss()[[f"vs_{c}" for c in CHANNELS], [f"uamp_{c}" for c in CHANNELS]]
    forward = control.c2d(g, t, method="zoh")
    if ctl.delay:
        forward = forward * control.ss(np.zeros((6, 6)), np.eye(6), np.eye(6),
                                       np.zeros((6, 6)), t)
    independent = control.poles(control.feedback(forward * ctl.as_statespace(), np.eye(6)))
    model = build_linear_model(p, controller=ctl)
    assert model.dt == t and model.a.shape[0] == independent.size
    assert matched_error(np.linalg.eigvals(model.a), independent) < 1e-9


def test_sampled_loop_tends_to_the_continuous_loop_as_the_sample_time_shrinks() -> None:
    """No delay, ZOH: the sampled loop lags by about T/2, a first-order error in T."""
    p = load_scenario(DIGITAL).params
    cont = np.array([m.eigenvalue for m in mode_table(build_linear_model(p), p)
                     if not m.structural])
    errors = []
    for t in (4e-6, 2e-6, 1e-6):
        model = build_linear_model(p, controller=pid_from_parameters(p, sample_time=t))
        lam, _ = continuous_equivalent(np.linalg.eigvals(model.a), t)
        lam = np.delete(lam, np.argmin(np.abs(lam)))  # the structural warp z = 1
        assert lam.size == cont.size
        errors.append(matched_error(cont, lam, np.maximum(np.abs(cont), 1.0)))
    assert errors[2] < 0.02  # 1.4 % at 1 us (an amplifier mode), 2.8 % at 2 us
    for coarse, fine in itertools.pairwise(errors):
        assert 1.7 < coarse / fine < 2.3  # halves with T


def test_hand_discrete_loop_margins_at_nyquist() -> None:
    """L(z) = 0.5/(z - 0.5): closed-loop pole z = 0; at Nyquist L = -1/3, so GM up = 3 with
    no sign change of Im L, and |S| peaks there at 1/(1 - 1/3) = 1.5."""
    t = 1e-4
    m = loop_margins(control.ss([[0.5]], [[1.0]], [[0.5]], [[0.0]], t))
    assert m.gm_high == pytest.approx(3.0, rel=1e-9) and m.gm_low == 0.0
    assert m.ms == pytest.approx(1.5, rel=1e-9)
    assert m.ms_frequency_hz == pytest.approx(0.5 / t, rel=1e-6)
    assert m.closed_loop_stable and m.zone == "A"


def twin_holds(sets: list[str]) -> bool:
    """A 20 ms twin run of the digital scenario from a small offset: compare's stable rule
    (levitated, no pad, no current at its limit in the last 20 %, the offset decays)."""
    return cmp.twin_stable(run_scenario(load_scenario(DIGITAL, [*LEVITATED, *sets],
                                                  duration=0.02)))


def test_digital_verdicts_against_short_twin_runs() -> None:
    """Gain set B at 20 kHz with a computation delay: the continuous loop is stable (zone B),
    the sampled loop is not, and the twin cannot hold it; the shipped tuning both hold."""
    b = load_scenario(DIGITAL, GAINS_B, duration=0.02)
    analog = linear_metrics(dataclasses.replace(b, controller=pid_from_parameters(b.params)))
    assert analog["linear_loop"] == "continuous-time loop"
    assert analog["linear_stable"] and 3 < analog["peak_sensitivity"] < 4  # zone B
    model = build_linear_model(b.params, controller=b.controller)
    digital = [m for m in mode_table(model, b.params) if not m.structural]
    worst = max(digital, key=lambda m: m.eigenvalue.real)
    assert worst.eigenvalue.real > 1000 and abs(worst.z) > 1
    assert not closed_loop_stable(model)  # so every loop is zone D
    assert not twin_holds(GAINS_B)

    own = load_scenario(DIGITAL)
    digital = [m for m in mode_table(build_linear_model(own.params, controller=own.controller),
                                     own.params) if not m.structural]
    assert all(abs(m.z) < 1 for m in digital)
    model = build_linear_model(own.params, controller=own.controller)
    stable = closed_loop_stable(model)  # z1 and y1 stand for their directions (symmetric)
    margins = [loop_margins(channel_loop(model, k), closed_loop_stable=stable) for k in (0, 4)]
    assert max(m.ms for m in margins) < 3 and {m.zone for m in margins} == {"A"}
    assert twin_holds([])
    # the sweep's linear columns are the same sampled loop's
    row = linear_metrics(b)
    assert row["linear_loop"].startswith("discrete-time loop at 20 kHz")
    assert row["linear_stable"] is False and row["peak_sensitivity"] is None
    row = linear_metrics(own)
    assert row["linear_stable"]
    assert row["peak_sensitivity"] == pytest.approx(max(m.ms for m in margins), rel=5e-3)


def test_digital_gain_plane_is_the_sampled_loop() -> None:
    """The affine plane equals the sampled loop built at each point, and its map is a strict
    part of the continuous one."""
    sc = load_scenario(DIGITAL)
    plane = GainPlane(sc.params, Direction.VERTICAL, sc.controller)
    for kp, kd in ((20.0, 0.03), (3.0, 0.001)):
        direct = build_linear_model(plane.at(kp, kd), controller=plane.controller_at(kp, kd))
        assert np.allclose(plane.matrix(kp, kd), direct.a, rtol=0, atol=1e-9)
    kp, kd = np.array([2.0, 5.0, 20.0]), np.array([0.002, 0.01])
    rows_done = []  # the slow eigenvalue route reports each K_d row (stability's progress)
    digital, method = stability_map(sc.params, Direction.VERTICAL, kp, kd,
                                    controller=sc.controller, done=lambda: rows_done.append(1))
    analog, _ = stability_map(sc.params, Direction.VERTICAL, kp, kd)
    assert method == "eig-discrete" and len(rows_done) == len(kd)
    assert digital[0, :2].all() and (analog >= digital).all()
    assert analog[1].all() and not digital[1].any()  # K_d = 0.01 s: lost at 20 kHz


def test_modes_cli_says_which_loop(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["modes", str(DIGITAL), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["loop"] == "discrete-time loop at 20 kHz, zoh, delay 1 sample"
    assert out["stable"] and out["sample_time_s"] == 5e-5 and out["faults_analysed"]
    assert all(m["z_abs"] < 1 for m in out["modes"] if not m["structural"])


def test_fault_scenarios_say_faults_are_not_analysed(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["modes", str(SCENARIOS / "faults" / "amplifier_fail.toml"), "--json"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert not out["faults_analysed"] and FAULTS_NOT_ANALYSED in out["note"]
    assert FAULTS_NOT_ANALYSED in captured.err and "amplifier_fail" in captured.err
    assert load_scenario(DIGITAL).linear_note() is None


def test_linearised_twin_is_the_sampled_loop_to_second_order_in_the_physics_step() -> None:
    """The twin's own one-sample matrix (MuJoCo's linearisation, the kernel's order and
    matrices) against the analytic sampled loop: the error falls 4x per halving of dt."""
    errors = []
    for dt in (2e-6, 1e-6):
        sc = load_scenario(DIGITAL, [f"simulation.timestep={dt}"], duration=1e-3)
        matches = cmp.match_eigenvalues(sc.params, sc.controller, cmp.twin_eigenvalues(sc))
        slow = [m["rel_err"] for m in matches
                if m["rel_err"] is not None and abs(complex(*m["analytic"])) < 2e4]
        errors.append(max(slow))
    assert errors[0] < 2e-4 and 3.5 < errors[0] / errors[1] < 4.5


def test_twin_run_follows_the_sampled_loop_response() -> None:
    """A 10 ms twin run from a 2 um heave offset against compare's linear response of the
    sampled loop (held command, delay, loads switching at physics steps)."""
    pose = cmp.pose_vector(z=2e-6)
    sc = cmp.scenario_variant(load_scenario(DIGITAL), pose=pose, on_pads=False, events=[],
                              duration=0.01, log_interval=1, keep_motor=False)
    ts = run_scenario(sc).timeseries
    lin = cmp.linear_response(sc, ts["t"], pose)
    assert cmp.nrmse(ts["u_magnet"], lin["u_magnet"]) < 1e-4
    assert cmp.nrmse(ts["controller_output"], lin["controller_output"]) < 1e-3


def test_digital_bounds_do_not_depend_on_a_coarse_grid() -> None:
    """The 20 kHz scenario's region is narrow (K_d < 4 ms of the 0.15 s span): the log-spaced
    K_d lines of a 10 x 10 bracketing grid still meet it (a linear spacing found no stable
    cell), and its bounds agree with a 60 x 60 grid's."""
    from maglev_twin.analysis.stability import Direction, default_grid, stability_bounds

    sc = load_scenario(SCENARIOS / "digital_20khz.toml")
    g = sc.params.control.vertical
    mask, _ = stability_map(sc.params, Direction.VERTICAL, *default_grid(10),
                            controller=sc.controller)
    assert mask.sum() == 4
    coarse, fine = (stability_bounds(sc.params, Direction.VERTICAL, ki=g.ki, td=g.td,
                                     controller=sc.controller, grid=n, names=("kp_max",))
                    for n in (10, 60))
    assert coarse["kp_max"].value == pytest.approx(fine["kp_max"].value, rel=1e-6)
    assert fine["kp_max"].value == pytest.approx(14.825, rel=1e-4)  # README
