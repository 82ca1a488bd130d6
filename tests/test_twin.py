"""The MuJoCo twin against hand computation and physics (real MuJoCo, no mocks)."""

import itertools
import threading
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from maglev_twin.io.scenario import Scenario, load_scenario, scenario_from_dict
from maglev_twin.model.geometry import build_geometry
from maglev_twin.model.parameters import Parameters
from maglev_twin.sim import kernel as kn
from maglev_twin.sim import mjcf
from maglev_twin.sim.twin import CHECK_STEPS, Twin, _Monitor, run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def scenario(data: dict, duration: float) -> Scenario:
    data = {**data, "simulation": {**data.get("simulation", {}), "duration": duration}}
    return scenario_from_dict(data, "test")


def test_committed_model_is_the_export_of_the_defaults() -> None:
    assert mjcf.MODEL_PATH.read_text() == mjcf.export()
    stock = mujoco.MjModel.from_xml_path(str(mjcf.MODEL_PATH))  # loads as it is
    assert stock.nu == 7 and stock.body_mass[1] == pytest.approx(Parameters().table.mass, 1e-5)


def test_model_mass_inertia_and_com_offset_from_parameters() -> None:
    p = scenario({"parameters": {"geometry": {"delta": 0.01}}}, 0.001).params
    m = mjcf.build_model(p)
    assert m.body_mass[1] == p.table.mass
    np.testing.assert_array_equal(m.body_inertia[1], [0.053, 0.066, 0.066])
    np.testing.assert_allclose(m.body_ipos[1], [0, 0, 0.01])


def test_pair_force_and_moment_match_hand_computation() -> None:
    delta = 0.01
    tw = Twin(scenario({"parameters": {"geometry": {"delta": delta}}}, 0.001))
    m, d = tw.model, tw.data
    geo = build_geometry(tw.params)
    origin_from_com = np.array([0.0, 0.0, -delta])  # the body origin is the magnet plane
    for k, force in ((0, 10.0), (4, 7.0)):  # z1 and y1
        d.ctrl[:] = 0.0
        d.ctrl[k] = force
        mujoco.mj_forward(m, d)
        f = force * geo.axes[k]
        # free joint: force, then torque about the body origin (body frame = world here)
        np.testing.assert_allclose(d.qfrc_actuator[:3], f, atol=1e-12)
        torque_com = d.qfrc_actuator[3:] + np.cross(origin_from_com, f)
        np.testing.assert_allclose(torque_com, np.cross(geo.magnet_positions[k], f), atol=1e-12)
        expected = np.zeros(6)
        expected[k] = force
        np.testing.assert_allclose([*f, *torque_com], geo.wrench(expected), atol=1e-12)
    # the lateral pair acts delta below the CoM: its roll moment about the CoM is +delta F
    assert torque_com[0] == pytest.approx(delta * 7.0)


def test_levitated_table_with_linear_law_stays_at_nominal_gap() -> None:
    r = run_scenario(scenario({}, 0.01))
    assert np.abs(r.timeseries["u_magnet"]).max() < 1e-12
    assert np.abs(r.timeseries["current"]).max() < 1e-9
    np.testing.assert_allclose(r.timeseries["force"][:, :4].sum(axis=1),
                               r.params.table.mass * r.params.table.gravity, rtol=1e-9)


def test_table_on_pads_sits_within_microns() -> None:
    tw = Twin(scenario({"initial": {"on_pads": True}}, 0.001))
    m, d = tw.model, tw.data
    for _ in range(5000):  # 10 ms resting under its weight, no magnet force
        mujoco.mj_step(m, d)
    u = tw.magnet_displacement()[:4]
    np.testing.assert_allclose(u, -mjcf.stop_distance(tw.params)[:4], atol=2e-6)


def test_liftoff_b_levitates_and_settles_to_nominal() -> None:
    r = run_scenario(load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.03))
    s = r.summary
    assert s["verdict"] == "levitated"
    assert s["settling_time_s"] < 0.015
    assert max(abs(v) for v in s["steady_state_gap_error_m"].values()) < 1e-6
    assert s["peak_current_A"]["z1"] == pytest.approx(1.0)  # saturated at first
    assert r.timeseries["contact"][0] and not r.timeseries["contact"][-1]


def test_liftoff_a_does_not_levitate() -> None:
    s = run_scenario(load_scenario(SCENARIOS / "liftoff_A.toml", duration=0.06)).summary
    assert s["verdict"] != "levitated"


def test_diverging_run_ends_early_without_nan() -> None:
    """K_d = 0 is never stable: the run stops at the first block that shows it, and reports
    the steps of every block it ran (progress), that one included."""
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", ["parameters.control.vertical.kd=0.0"],
                       duration=0.1)
    blocks: list[int] = []
    r = run_scenario(sc, blocks.append)
    assert r.summary["verdict"] == "unstable"
    assert r.summary["steps"] < sc.simulation.steps and r.summary["event_time_s"] is not None
    assert all(np.isfinite(v).all() for v in r.timeseries.values() if v.dtype.kind == "f")
    assert sum(blocks) == r.summary["steps"] and max(blocks) <= CHECK_STEPS + 1


def test_a_digital_law_that_overflows_is_unstable_where_it_overflows() -> None:
    """A digital law with no output limit whose state grows by e^10 a sample (A = 1e6 /s at
    10 us, ZOH) overflows to inf after about 31 samples (e^(10 n) > 1.8e308): its output is
    logged as inf (not clipped to a finite stand-in for "no limit"), so the run ends unstable
    there, before the table could land, and the logged series stop before it."""
    sc = scenario_from_dict({
        "simulation": {"duration": 0.02},
        "initial": {"on_pads": False, "pose": [0, 0, 1e-6, 0, 0, 0]},
        "controller": {"kind": "state_space", "sample_time": 1e-5, "A": [[1e6]],
                       "B": [[1.0] * 6], "C": [[1.0]] * 6, "D": [[0.0] * 6] * 6}}, "overflow")
    r = run_scenario(sc)
    assert r.summary["verdict"] == "unstable" and r.summary["event_time_s"] < 1e-3
    assert all(np.isfinite(v).all() for v in r.timeseries.values() if v.dtype.kind == "f")


def test_a_force_mujoco_rejects_ends_the_run_where_it_arises() -> None:
    """A 10 um gap with its stop 1 nm away: seated on the pads the force law gives more than
    MuJoCo's 1e10 limit, so MuJoCo zeroes every control (mjWARN_BADCTRL) and the table,
    unheld, leaves. The run ends unstable at the first logged row with such a force, says
    why, and keeps no row after it (they ran to metres of travel at the block's end)."""
    data = {"simulation": {"duration": 0.03}, "initial": {"on_pads": True},
            "parameters": {"magnet": {"vertical_gap": 1e-5, "lateral_gap": 1e-5},
                           "geometry": {"landing_clearance": 9.999e-6}}}
    r = run_scenario(scenario_from_dict(data, "tiny gap"))
    s, ts = r.summary, r.timeseries
    assert s["verdict"] == "unstable" and s["event_time_s"] < 1e-3
    assert s["events"][-1]["detail"].startswith("a force beyond MuJoCo's limit of 1e+10 N")
    assert ts["t"][-1] < s["event_time_s"] and np.abs(ts["force"]).max() <= mujoco.mjMAXVAL
    assert np.abs(ts["u_magnet"]).max() < 1e-5 + mjcf.CONTACT_ALLOWANCE
    # logged every 12 000 steps, no row dates it: reported from the block's first row (t =
    # 0), with the span it lies in, never later than the steps run; only row 0 is kept
    data["simulation"]["log_interval"] = 12_000
    r = run_scenario(scenario_from_dict(data, "tiny gap, sparse log"))
    s, ts = r.summary, r.timeseries
    assert s["verdict"] == "unstable" and s["event_time_s"] == 0.0 <= s["sim_time_s"]
    assert s["events"][-1]["detail"].endswith("between 0 and 20 ms (no logged row dates it)")
    assert ts["t"].tolist() == [0.0]


def test_a_run_reports_its_steps_block_by_block() -> None:
    """on_steps gets each block's steps as it is done: CHECK_STEPS + 1 first (a check after
    every CHECK_STEPS steps), then CHECK_STEPS, the rest last, summing to the run's steps."""
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.05)  # 25 000 steps
    blocks: list[int] = []
    r = Twin(sc).run(blocks.append)
    assert r.summary["verdict"] == "levitated" and sum(blocks) == sc.simulation.steps == 25_000
    assert blocks == [CHECK_STEPS + 1, CHECK_STEPS, 25_000 - 2 * CHECK_STEPS - 1]


def test_divergence_check_finds_the_first_bad_row_of_a_block() -> None:
    """The monitor's verdict on logged rows: the first row holding a non-finite entry (any
    column), else the first row with a magnet point past its bound (either sign, any
    channel, a NaN beside it or not), else nothing; an empty block passes."""
    tw = Twin(load_scenario(SCENARIOS / "liftoff.toml", duration=0.001))
    bound = np.full(6, 2e-4)
    t = np.arange(8) * 1e-5

    def verdict(edit) -> tuple[float, str] | None:
        log = np.zeros((8, kn.N_LOG))
        edit(log)
        u = log[:, kn.L_UM:kn.L_UM + 6]
        return _Monitor(bound).check(tw.data, t, log, u, np.zeros(8, bool), 2, 8)

    def put(row: int, col: int, value: float):
        return lambda log: log.__setitem__((row, col), value)

    assert verdict(lambda log: None) is None
    assert verdict(put(5, kn.L_UM + 3, -2.5e-4)) == (t[5], "a magnet point passed its pad "
                                                           "(contact failed)")
    assert verdict(put(3, kn.L_UM, 2.0000001e-4))[0] == t[3]
    assert verdict(put(3, kn.L_UM, 2e-4)) is None  # at the bound: not past it
    assert verdict(put(1, kn.L_UM, 1.0)) is None  # before the block
    for col in (0, kn.L_UM + 1, kn.N_LOG - 1):
        for value in (np.nan, np.inf, -np.inf):
            assert verdict(put(4, col, value)) == (t[4], "non-finite state")

    def past_then_nan(log: np.ndarray) -> None:
        log[3, kn.L_UM] = 1.0
        log[6, kn.L_UM] = np.nan

    assert verdict(past_then_nan) == (t[6], "non-finite state")  # non-finite first

    def huge(log: np.ndarray) -> None:  # finite, though their sum overflows
        log[2:, :] = 1e308

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning from the quick test's sum
        assert verdict(huge) == (t[2], "a magnet point passed its pad (contact failed)")
    assert _Monitor(bound).check(tw.data, t, np.zeros((8, kn.N_LOG)),
                                 np.zeros((8, 6)), np.zeros(8, bool), 4, 4) is None


@pytest.mark.parametrize("height", [-0.03, 0.03])
def test_x_acceleration_pitches_the_table_with_the_expected_sign(height: float) -> None:
    r = run_scenario(scenario({"parameters": {"geometry": {"motor_height": height}},
                               "motor": {"distance": 0.01, "vmax": 0.1, "amax": 5.0}}, 0.01))
    ts = r.timeseries
    accelerating = ts["x_reference"] > 0  # the first 10 ms are the acceleration phase
    beta = ts["pose"][accelerating, 4]
    # force F > 0 along x at height h above the CoM: moment h F about +y
    assert ts["motor_force"][accelerating].mean() > 0
    assert np.sign(beta.mean()) == np.sign(height) and abs(beta).max() > 1e-7


def test_delta_couples_lateral_motion_into_roll() -> None:
    push = {"events": [{"time": 0.001, "kind": "force", "value": [0.0, 50.0, 0.0],
                        "duration": 1e-3}]}
    roll = {}
    for delta in (0.0, 0.01):
        r = run_scenario(scenario({**push, "parameters": {"geometry": {"delta": delta}}}, 0.006))
        assert np.abs(r.timeseries["pose"][:, 1]).max() > 1e-8  # it moved sideways
        roll[delta] = np.abs(r.timeseries["pose"][:, 3]).max()
    assert roll[0.0] < 1e-12
    assert roll[0.01] > 1e-3 * np.abs(r.timeseries["pose"][:, 1]).max() / 0.01


def test_two_twins_in_threads_match_each_alone() -> None:
    sa = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.01)
    sb = load_scenario(SCENARIOS / "liftoff_A.toml", duration=0.01)
    alone = [run_scenario(sa).timeseries, run_scenario(sb).timeseries]
    twins = [Twin(sa), Twin(sb)]
    results: list = [None, None]

    def go(k: int) -> None:
        results[k] = twins[k].run().timeseries

    threads = [threading.Thread(target=go, args=(k,)) for k in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for solo, together in zip(alone, results, strict=True):
        np.testing.assert_array_equal(solo["u_magnet"], together["u_magnet"])
        np.testing.assert_array_equal(solo["current"], together["current"])
    assert not np.array_equal(alone[0]["u_magnet"], alone[1]["u_magnet"])


def test_smaller_timestep_converges() -> None:
    """Halving dt shrinks the change in the lift-off. The saturated rise switches its clamp at
    step-quantised times, so one halving need not be smaller than the one before; over three
    halvings the change must fall by more than half, and each stays under 1 % of the lift."""
    z = {}
    steps = (4e-6, 2e-6, 1e-6, 5e-7)
    for dt in steps:
        sets = [f"simulation.timestep={dt}", f"simulation.log_interval={round(4e-6 / dt)}"]
        sc = load_scenario(SCENARIOS / "liftoff_B.toml", sets, duration=0.008)
        z[dt] = run_scenario(sc).timeseries["u_magnet"][:, 0]
    change = [np.abs(z[a] - z[b]).max() for a, b in itertools.pairwise(steps)]
    assert change[-1] < 0.5 * change[0]
    assert max(change) < 2e-6  # under 1 % of the 0.2 mm lift


def test_nonlinear_law_lifts_off_with_gains_b() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", ["simulation.force_law=nonlinear"],
                       duration=0.03)
    assert run_scenario(sc).summary["verdict"] == "levitated"


def test_digital_controller_lifts_off_and_sampling_delay_costs_damping() -> None:
    base = ["simulation.controller_rate=digital"]
    fraction = {}
    for steps in (1, 3):
        sc = load_scenario(SCENARIOS / "liftoff_B.toml",
                           [*base, f"simulation.controller_sample_steps={steps}"], duration=0.03)
        s = run_scenario(sc).summary
        assert s["settling_time_s"] is not None and s["settling_time_s"] < 0.015
        fraction[steps] = s["saturation_fraction_final"]["z1"]
    # B's 2.9 kHz mode has damping ~0.05: a slower sample rate turns it into current chatter
    assert fraction[3] > fraction[1]


def test_step_mean_matrices_are_the_exact_mean_over_the_step() -> None:
    """zoh_mean's Phi_bar, Gamma_bar against the mean of the exact solution over the step
    (Simpson, 200 intervals: its error, about (|a| dt / 200)^4 / 180 < 1e-11 with |a| dt up to
    1.3, is far below the 1e-9 asserted), for the PID channel chain the twin steps."""
    from scipy.integrate import simpson
    from scipy.linalg import expm

    from maglev_twin.controllers.controller import pid_from_parameters
    from maglev_twin.sim.realisation import channel_system, zoh_mean

    p = Parameters()
    ctl = pid_from_parameters(p)
    s = channel_system(p, ctl.blocks[0], (0,), np.ones(6))
    a, b = s.a, s.b
    dt = 4e-6
    ad, bd, phibar, gammabar = zoh_mean(a, b, dt)
    n, m = a.shape[0], b.shape[1]
    tau = np.linspace(0.0, dt, 201)
    blocks = [expm(np.block([[a * t, b * t], [np.zeros((m, n + m))]])) for t in tau]
    x_state = np.stack([blk[:n, :n] for blk in blocks])  # e^{a t}
    x_input = np.stack([blk[:n, n:] for blk in blocks])  # int_0^t e^{a s} ds b
    np.testing.assert_allclose(ad, x_state[-1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bd, x_input[-1], rtol=1e-12, atol=1e-15)
    for got, want in ((phibar, simpson(x_state, x=tau, axis=0) / dt),
                      (gammabar, simpson(x_input, x=tau, axis=0) / dt)):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_logged_pose_belongs_to_its_time_stamp() -> None:
    """Free fall from rest (power off at t = 0): semi-implicit Euler's q_n sit half a step
    ahead of t_n; the logged pose (their midpoint) is the exact -g t^2 / 2 at each stamp."""
    sc = scenario({"events": [{"time": 0.0, "kind": "power_loss"}],
                   "simulation": {"log_interval": 1}}, 0.002)
    r = run_scenario(sc)
    t, z = r.timeseries["t"], r.timeseries["pose"][:, 2]
    g = sc.params.table.gravity
    free = ~r.timeseries["contact"]
    np.testing.assert_allclose(z[free], -0.5 * g * t[free] ** 2, rtol=0, atol=1e-15)
