"""Controllers as data: PID, modal and any LTI, in the analysis and in the MuJoCo twin."""

from __future__ import annotations

from pathlib import Path

import control
import numpy as np
import pytest

from maglev_twin.analysis.linear_model import build_linear_model, structural_zero_count
from maglev_twin.analysis.margins import channel_margins, mode_margins
from maglev_twin.analysis.modes import mode_table
from maglev_twin.controllers import MODES, modal, pid, pid_from_parameters
from maglev_twin.controllers.controller import separate_integrators
from maglev_twin.controllers.modal import mode_maps
from maglev_twin.io.scenario import load_scenario, scenario_from_dict
from maglev_twin.model.geometry import SUSPENDED, WARP, build_geometry
from maglev_twin.model.parameters import CHANNELS, Gains, ParameterError, Parameters
from maglev_twin.model.plant import build_plant
from maglev_twin.sim import compare as cmp
from maglev_twin.sim.twin import run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
S = control.tf("s")
W = 2 * np.pi * np.geomspace(1.0, 1e5, 40)


def response(sys: control.LTI) -> np.ndarray:
    return np.asarray(control.frequency_response(sys, W).complex).reshape(-1)


def test_pid_block_is_the_papers_transfer_function() -> None:
    kp, ki, kd, td = 20.0, 10.0, 0.03, 3e-6
    blk = pid(kp, ki, kd, td).blocks[0]
    want = kp + ki / S + kd * S / (1 + td * S)
    np.testing.assert_allclose(response(blk.system), response(want), rtol=1e-10)
    assert blk.integrating == (True, False)
    pd = pid(kp, 0.0, kd, td).blocks[0]
    assert pd.system.nstates == 1 and pd.integrating == (False,)  # PD: no integrator state


def test_separated_integrators_keep_the_transfer_function() -> None:
    law = (20 + 10 / S + 0.03 * S / (3e-6 * S + 1)) * (S + 300) / (S + 3000)
    sep, flags = separate_integrators(control.ss(law))
    assert flags.count(True) == 1
    a = np.asarray(sep.A)
    k = flags.index(True)
    others = [j for j in range(len(flags)) if j != k]
    assert abs(a[k, k]) < 1e-9 and np.abs(a[k, others]).max() < 1e-9 * np.abs(a).max()
    assert np.abs(a[others, k]).max() < 1e-9 * np.abs(a).max()
    np.testing.assert_allclose(response(sep), response(law), rtol=1e-8)


def test_only_the_integrator_of_a_badly_scaled_law_is_integrating() -> None:
    """PID x notch x low-pass as a transfer function: its companion form holds entries near
    1e26 while its poles lie at 0 and beyond 9e4 rad/s; exactly one state integrates, and the
    separated realisation keeps the transfer function."""
    s = control.tf("s")
    wn, wl = 2 * np.pi * 15e3, 2 * np.pi * 60e3
    law = control.minreal((20 + 10 / s + 0.0073 * s / (3e-6 * s + 1))
                          * (s**2 + 0.6 * wn * s + wn**2) / (s**2 + 1.4 * wn * s + wn**2)
                          * wl**2 / (s**2 + 1.4 * wl * s + wl**2), verbose=False)
    assert np.abs(control.ss(law).A).max() > 1e20
    sep, flags = separate_integrators(control.ss(law))
    assert flags == (True,) + (False,) * 5
    w = 2 * np.pi * np.array([1.0, 1e2, 1e3, 15e3, 1e5])
    np.testing.assert_allclose(sep(1j * w), law(1j * w), rtol=1e-10)
    assert abs(sep.A[0, 0]) < 1e-9 and np.allclose(sep.A[0, 1:], 0) and np.allclose(sep.A[1:, 0], 0)


@pytest.mark.parametrize("delta", [0.0, 0.01])
def test_modal_maps_invert_the_geometry_and_never_command_warp(delta: float) -> None:
    p = scenario_from_dict({"parameters": {"geometry": {"delta": delta}}}, "t").params
    geo = build_geometry(p)
    t_in, t_out = mode_maps(p)
    arm = np.array([1.0, 1.0, p.geometry.b, p.geometry.a, p.geometry.a])
    order = [1, 2, 3, 0, 4]  # heave z, roll alpha, pitch beta, lateral y, yaw omega
    hs = geo.sensor_map[:, SUSPENDED][:, order] / arm[order]
    hm = geo.magnet_map[:, SUSPENDED][:, order] / arm[order]
    np.testing.assert_allclose(t_in @ hs, np.eye(5), atol=1e-12)  # rigid motion read exactly
    np.testing.assert_allclose(hm.T @ t_out, np.diag([4, 4, 4, 2, 2]), atol=1e-12)
    np.testing.assert_allclose(WARP @ t_out, 0.0, atol=1e-12)  # no warp currents
    np.testing.assert_allclose(t_in @ WARP, 0.0, atol=1e-12)  # warp readings ignored


def test_closed_loop_is_the_interconnection_of_plant_and_controller() -> None:
    p = Parameters()
    for ctl in (pid_from_parameters(p), modal(p, {"heave": Gains(kp=20, ki=10, kd=0.007)})):
        model = build_linear_model(p, controller=ctl)
        plant = build_plant(p).ss()
        k = ctl.as_statespace()
        kn = k.name
        wiring = [[f"{kn}.e_{c}", f"-maglev_plant.vs_{c}"] for c in CHANNELS]
        wiring += [[f"maglev_plant.uamp_{c}", f"{kn}.uout_{c}"] for c in CHANNELS]
        loop = control.interconnect(
            [plant, k], connections=wiring,
            inplist=[f"{kn}.e_{c}" for c in CHANNELS] + ["maglev_plant.f_z"],
            inputs=[f"ref_{c}" for c in CHANNELS] + ["f_z"],
            outlist=["maglev_plant.z", *(f"maglev_plant.i_{c}" for c in CHANNELS)],
            outputs=["z", *(f"i_{c}" for c in CHANNELS)], check_unused=False)
        lam_ref = np.sort_complex(loop.poles())
        lam = np.sort_complex(np.linalg.eigvals(model.a))
        np.testing.assert_allclose(lam, lam_ref, rtol=1e-7, atol=1e-6)
        ours = model.ss()[["z", *(f"i_{c}" for c in CHANNELS)],
                          [f"ref_{c}" for c in CHANNELS] + ["f_z"]]
        w = 2 * np.pi * np.array([10.0, 300.0, 3000.0])
        np.testing.assert_allclose(control.frequency_response(ours, w).complex,
                                   control.frequency_response(loop, w).complex, rtol=1e-7,
                                   atol=1e-12)


def test_modal_with_the_direction_pid_matches_the_decentralised_heave_and_has_no_warp() -> None:
    p = Parameters()
    dec = [m for m in mode_table(build_linear_model(p), p) if m.label == "heave"]
    mod_model = build_linear_model(p, controller=modal(p, {}))
    mod = [m for m in mode_table(mod_model, p) if m.label == "heave"]
    fast = lambda modes: max(modes, key=lambda m: m.frequency_hz)  # noqa: E731
    assert fast(mod).eigenvalue == pytest.approx(fast(dec).eigenvalue, rel=1e-9)
    assert structural_zero_count(build_linear_model(p)) == 1  # the warp integrators
    assert structural_zero_count(mod_model) == 0
    assert structural_zero_count(build_linear_model(p.with_gains("vertical", ki=0.0))) == 0


def test_mode_loop_sensitivity_matches_an_independent_calculation() -> None:
    """The issue's independent numbers: a heave-mode PID (20, 10, 0.007 s) has a mode-loop Ms
    near 2.1, set B's K_d = 0.03 s near 9.3; set B's channel loops 3.72."""
    p = Parameters()
    heave = mode_margins(p, modal(p, {"heave": Gains(kp=20, ki=10, kd=0.007)}))[0]
    b_heave = mode_margins(p, modal(p, {}))[0]
    assert heave.channel == "heave" and heave.ms == pytest.approx(2.1, abs=0.05)
    assert b_heave.ms == pytest.approx(9.3, abs=0.1)
    assert channel_margins(p)[0].ms == pytest.approx(3.72, abs=0.01)


def test_shipped_modal_scenario_beats_set_b_on_every_loop_and_lifts_off() -> None:
    sc = load_scenario(SCENARIOS / "modal.toml", duration=0.03)
    p = sc.params
    assert sc.controller.kind == "modal"
    chan = channel_margins(p, sc.controller)
    set_b = channel_margins(p)
    assert all(a.ms < b.ms for a, b in zip(chan, set_b, strict=True))
    modes = mode_margins(p, sc.controller)
    modes_b = mode_margins(p, modal(p, {}))
    assert [m.channel for m in modes] == list(MODES)
    assert all(a.ms < b.ms for a, b in zip(modes, modes_b, strict=True))
    s = run_scenario(sc).summary
    assert s["verdict"] == "levitated" and s["controller"] == "modal"


def test_transfer_function_scenario_twin_linearisation_matches_the_analytic_model() -> None:
    sc = load_scenario(SCENARIOS / "pid_notch.toml")
    assert sc.controller.kind == "transfer_function"
    lam = cmp.twin_eigenvalues(sc)
    matches = cmp.match_eigenvalues(sc.params, sc.controller, lam)
    worst = max(m["rel_err"] for m in matches if m["rel_err"] is not None)
    assert worst < 1e-6
    modes = mode_table(build_linear_model(sc.params, controller=sc.controller), sc.params)
    assert max(m.eigenvalue.real for m in modes if not m.structural) < 0
    # the law's only integrator is the PID's: the 500 Hz notch poles (|s| = 3142 1/s, once
    # within the old 1e-9 x max|A| = 3290 of zero) are controller states, not integrators
    assert [b.integrating for b in sc.controller.blocks[:4]] == [(True, False, False, False)] * 4
    integrators = [m for m in modes if m.kind == "integrator"]
    assert len(integrators) == 6 and all(abs(m.eigenvalue) < 1.0 for m in integrators)
    notch = [m for m in modes if abs(m.frequency_hz - 500.0) < 1.0]
    assert notch and all(m.kind == "controller" for m in notch)
    short = load_scenario(SCENARIOS / "pid_notch.toml", duration=0.02)
    assert run_scenario(short).summary["verdict"] == "levitated"


def test_a_controller_designed_with_python_control_runs_in_the_twin(tmp_path: Path) -> None:
    """LQG from the public plant (LQR on the pose, Kalman filter on the sensor voltages),
    written as an npz, read by a state_space scenario, levitates the table."""
    p = Parameters()
    g = build_plant(p).ss()[[f"vs_{c}" for c in CHANNELS], [f"uamp_{c}" for c in CHANNELS]]
    scale = np.r_[np.full(5, 1e-6), np.full(5, 1e-3), np.ones(12)]  # um, mm/s, V, A
    gs = control.similarity_transform(g, np.diag(1 / scale))
    q = np.diag(np.r_[np.ones(5), 1e-3 * np.ones(5), np.zeros(12)])
    k, _, _ = control.lqr(gs, q, 1e-3 * np.eye(6))
    ell, _, _ = control.lqe(gs.A, np.eye(gs.nstates), gs.C, np.eye(gs.nstates),
                            1e-6 * np.eye(6))
    law = control.ss(gs.A - gs.B @ k - ell @ gs.C, -ell, -k, np.zeros((6, 6)))  # e = -v_s
    np.savez(tmp_path / "lqg.npz", A=law.A, B=law.B, C=law.C, D=law.D)
    (tmp_path / "lqg.toml").write_text('[simulation]\nduration = 0.01\n[initial]\n'
                                       'pose = [0, 0, 5e-6, 0, 0, 0]\n[controller]\n'
                                       'kind = "state_space"\nfile = "lqg.npz"\n')
    sc = load_scenario(tmp_path / "lqg.toml")
    assert sc.controller.blocks[0].system.nstates == 22
    model = build_linear_model(p, controller=sc.controller)
    assert max(m.eigenvalue.real for m in mode_table(model, p)) < 0
    r = run_scenario(sc)
    assert r.summary["verdict"] == "levitated"
    assert np.abs(r.timeseries["u_magnet"][-1]).max() < 1e-6


def test_anti_windup_leaves_a_run_alone_while_no_current_is_at_its_limit() -> None:
    """5 um and 5 urad off nominal at K_p = 20: every current stays inside its limits, so the
    conditional rule never freezes an integrator (the run equals one without anti-windup);
    a lift-off that saturates is changed by it."""
    sets = ["initial.pose=[0, 0, 5e-6, 5e-6, 5e-6, 0]"]
    runs = {aw: run_scenario(load_scenario(SCENARIOS / "liftoff_B.toml",
                                           [*sets, "initial.on_pads=false",
                                            f'controller.anti_windup="{aw}"'], duration=0.01))
            for aw in ("conditional", "none")}
    assert np.abs(runs["none"].timeseries["current"]).max() < 0.95
    np.testing.assert_array_equal(runs["conditional"].timeseries["current"],
                                  runs["none"].timeseries["current"])
    lift = {aw: run_scenario(load_scenario(SCENARIOS / "liftoff_B.toml",
                                           [f'controller.anti_windup="{aw}"'], duration=0.01))
            for aw in ("conditional", "none")}
    assert not np.array_equal(lift["conditional"].timeseries["current"],
                              lift["none"].timeseries["current"])


@pytest.mark.parametrize("method", ["zoh", "tustin"])
def test_digital_controller_at_its_own_rate(method: str) -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml",
                       ["controller.sample_time=4e-6", f'controller.discretisation="{method}"',
                        "parameters.control.vertical.kp=30",
                        "parameters.control.vertical.kd=0.015"], duration=0.02)
    assert sc.controller.digital and sc.controller.sample_time == 4e-6
    assert run_scenario(sc).summary["verdict"] == "levitated"


def test_older_digital_keys_still_select_a_digital_pid() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml",
                       ["simulation.controller_rate=digital",
                        "simulation.controller_sample_steps=5"], duration=0.001)
    assert sc.controller.sample_time == pytest.approx(5 * sc.simulation.timestep)


@pytest.mark.parametrize(("sets", "needle"), [
    (['controller.kind="lqr"'], "controller.kind: unknown kind 'lqr'"),
    (['controller.kind="modal"', "controller.modes.bounce.kp=2"],
     "controller.modes.bounce: unknown key"),
    (['controller.kind="transfer_function"', "controller.vertical.num=[1]"],
     "controller.vertical.den: missing"),
    (['controller.kind="transfer_function"', "controller.vertical.num=[1, 2, 3]",
      "controller.vertical.den=[1, 2]"], "improper"),
    (['controller.kind="transfer_function"', "controller.vertical.num=[1]",
      "controller.vertical.den=[1, 2]"], "no law for channel y1"),
    (['controller.kind="state_space"', "controller.A=[[1]]", "controller.B=[[1]]",
      "controller.C=[[1]]", "controller.D=[[0]]"], "controller.B: expected shape (1, 6)"),
    (['controller.kind="state_space"', 'controller.file="nowhere.npz"'],
     "controller.file: cannot read"),
    (["controller.delay=true"], "controller.delay: only for a digital controller"),
    (['controller.kind="state_space"', "controller.A=[[-1e300]]",
      "controller.B=[[1, 1, 1, 1, 1, 1]]", "controller.C=[[1], [1], [1], [1], [1], [1]]",
      "controller.D=[[0, 0, 0, 0, 0, 0]]"], "controller.A: entries must be within"),
    (["controller.sample_time=1e300"], "must lie between the physics step"),
    (['controller.kind="state_space"', 'controller.A=[["1"]]', "controller.B=[[1]]",
      "controller.C=[[1]]", "controller.D=[[0]]"], "controller.A: expected a matrix of numbers"),
    (['controller.kind="state_space"', "controller.A=[[true]]", "controller.B=[[1]]",
      "controller.C=[[1]]", "controller.D=[[0]]"], "controller.A: expected a matrix of numbers"),
    (["controller.output_limit=5"], "controller.output_limit: only for a digital controller"),
    (['controller.discretisation="tustin"'],
     "controller.discretisation: only for a digital controller"),
    (["controller.sample_time=0.01"], "is longer than the run"),
    (["controller.sample_time=3e-6"], "not a whole number of physics steps"),
    (['controller.discretisation="euler"', "controller.sample_time=4e-6"],
     "controller.discretisation: expected one of"),
    (["controller.output_limit=0", "controller.sample_time=4e-6"],
     "controller.output_limit: must be > 0"),
    (["controller.sample_time=1e-5", "simulation.controller_rate=digital"],
     "give one of them"),
    # another kind's table: named with its kind, not "unknown key (valid: num, den, dt)"
    (["controller.vertical.kp=20"], "controller.vertical: only for kind 'transfer_function' "
                                    "(this controller is 'pid') (a PID's gains are "
                                    "[parameters.control.vertical|lateral]"),
    (['controller.kind="modal"', "controller.channels.z1.kd=0.01"],
     "controller.channels: only for kind 'transfer_function' (this controller is 'modal')"),
    (['controller.kind="transfer_function"', "controller.vertical.kp=20"],
     "controller.vertical.kp: unknown key (valid: num, den, dt)"),
])
def test_bad_controller_tables_name_the_key(sets: list[str], needle: str) -> None:
    with pytest.raises(ParameterError, match=None) as err:
        sc = load_scenario(SCENARIOS / "liftoff_B.toml", sets, duration=0.001)
        run_scenario(sc)
    assert needle in str(err.value)


def test_a_modal_controllers_mode_plane_has_the_hand_computed_lower_bound(
        capsys: pytest.CaptureFixture[str]) -> None:
    """Heave mode plane: K_p,min = k_s / (k_i A_s A_a) (the loop's static stiffness balance),
    0.3363 for Table 1; the CLI refuses a plane for other controllers."""
    from maglev_twin.analysis.stability import Direction, stability_bounds
    from maglev_twin.cli import main

    sc = load_scenario(SCENARIOS / "modal.toml", duration=0.001)
    p, e = sc.params, sc.params.electronics
    bound = stability_bounds(p, Direction.VERTICAL, controller=sc.controller, mode="heave",
                             names=("kp_min",))["kp_min"]
    want = p.position_stiffness / (p.current_stiffness * e.sensor_gain * e.amplifier_gain)
    assert bound.value == pytest.approx(want, rel=2e-3) and bound.limiting_mode == "heave"
    for args in (["--scenario", str(SCENARIOS / "pid_notch.toml")],
                 ["--scenario", str(SCENARIOS / "modal.toml")],
                 ["--scenario", str(SCENARIOS / "modal.toml"), "--mode", "yaw"],
                 ["--mode", "heave"]):
        assert main(["stability", "--direction", "vertical", *args]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_controller_over_max_states_is_refused_before_it_is_realised():
    """Order MAX_STATES + 1 on one channel is refused by its degree, before python-control
    builds the realisation (an order-2000 law took 175 s for 500 steps); six laws within the
    bound each but over it together are refused as a whole; MAX_STATES itself is accepted."""
    from maglev_twin.controllers.controller import MAX_STATES, from_lti

    def lowpass(order: int) -> control.TransferFunction:
        return control.tf([1.0], np.poly(-np.linspace(0.5, 1.5, order)))

    with pytest.raises(ParameterError, match=rf"order {MAX_STATES + 1}, at most {MAX_STATES}"):
        from_lti([lowpass(MAX_STATES + 1)] + [lowpass(1)] * 5)
    per = MAX_STATES // 6 + 1
    with pytest.raises(ParameterError, match=rf"{6 * per} states, at most {MAX_STATES}"):
        from_lti([lowpass(per)] * 6)
    rng = np.random.default_rng(0)
    a = -np.eye(MAX_STATES) * 1e3 + rng.standard_normal((MAX_STATES, MAX_STATES))
    mimo = control.ss(a, rng.standard_normal((MAX_STATES, 6)), rng.standard_normal((6, MAX_STATES)),
                      np.zeros((6, 6)))
    assert from_lti(mimo, "state_space").nstates == MAX_STATES
