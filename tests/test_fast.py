"""The compiled step path (fast.py) against the numpy reference loop, on real MuJoCo."""

import ctypes
from pathlib import Path

import mujoco
import numpy as np
import pytest

from maglev_twin.io.scenario import Engine, load_scenario
from maglev_twin.model.parameters import ParameterError
from maglev_twin.sim import fast
from maglev_twin.sim.twin import Twin, run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
RTOL = 1e-12


def both(name: str, sets: list[str], duration: float) -> tuple:
    """(numpy result, compiled result, the numpy twin, the compiled twin) of one scenario."""
    out = []
    for engine in ("numpy", "compiled"):
        sc = load_scenario(SCENARIOS / name, [*sets, f"simulation.engine={engine}"],
                           duration=duration)
        tw = Twin(sc)
        out.append((tw.run(), tw))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def assert_same(a, b) -> None:
    assert a.timeseries.keys() == b.timeseries.keys()
    for key, ref in a.timeseries.items():
        got = b.timeseries[key]
        assert got.shape == ref.shape, key
        if ref.dtype.kind == "f":
            scale = max(np.abs(ref).max(initial=0.0), 1e-300)
            assert np.abs(got - ref).max(initial=0.0) <= RTOL * scale, key
        else:
            np.testing.assert_array_equal(got, ref, err_msg=key)
    sa, sb = dict(a.summary), dict(b.summary)
    for key in ("wall_time_s", "us_per_step"):
        sa.pop(key), sb.pop(key)
    assert sa == sb


@pytest.mark.parametrize(("name", "sets"), [
    ("liftoff_B.toml", []),
    ("liftoff_B.toml", ["simulation.force_law=nonlinear"]),
    ("liftoff_B.toml", ["simulation.controller_rate=digital",
                        "simulation.controller_sample_steps=3"]),
    ("liftoff_B.toml", ["simulation.controller_rate=digital", "simulation.controller_delay=true",
                        "simulation.log_interval=3"]),
    ("liftoff_A.toml", []),  # saturated limit cycle: clamp and anti-windup every cycle
    ("disturbance.toml", []),  # timed force and torque events
    ("x_traverse.toml", []),  # motor move
])
def test_compiled_path_reproduces_numpy_path(name: str, sets: list[str]) -> None:
    a, b, ta, tb = both(name, sets, 0.012)
    assert_same(a, b)
    # the controller ends in the same state (synced back from the kernel)
    np.testing.assert_allclose(tb.controller.state, ta.controller.state, rtol=RTOL, atol=0)
    np.testing.assert_array_equal(tb.data.qpos, ta.data.qpos)


FAULT_CASES = [
    ("faults/sensor_dropout.toml", [], 0.045),
    ("faults/sensor_stuck.toml", [], 0.024),
    ("faults/sensor_bias_warp.toml", [], 0.03),
    ("faults/sensor_noise.toml", [], 0.03),
    ("faults/amplifier_fail.toml", ["simulation.force_law=nonlinear"], 0.03),
    ("faults/amplifier_gain.toml", [], 0.03),
    ("faults/amplifier_gain.toml", ["simulation.controller_rate=digital",
                                    "simulation.controller_sample_steps=2"], 0.03),
    ("faults/current_limit.toml", [], 0.035),
    ("faults/power_loss.toml", [], 0.06),
    ("faults/payload.toml", [], 0.03),
    ("faults/force_step.toml", [], 0.03),
]


@pytest.mark.parametrize(("name", "sets", "duration"), FAULT_CASES,
                         ids=[f"{c[0]}{'+' if c[1] else ''}" for c in FAULT_CASES])
def test_compiled_path_reproduces_numpy_path_with_faults(name: str, sets: list[str],
                                                          duration: float) -> None:
    a, b, ta, tb = both(name, sets, duration)
    assert a.summary["events"] and "fault_active" in a.timeseries
    assert_same(a, b)
    np.testing.assert_allclose(tb.controller.state, ta.controller.state, rtol=RTOL, atol=0)
    np.testing.assert_array_equal(tb.data.qpos, ta.data.qpos)


def test_saturated_run_really_saturates() -> None:
    a, b, _, _ = both("liftoff_A.toml", [], 0.012)
    assert (np.abs(b.timeseries["current"]) >= 1.0 - 1e-12).mean() > 0.05
    assert_same(a, b)


def test_diverging_run_stops_at_the_same_step_on_both_paths() -> None:
    a, b, _, _ = both("liftoff_B.toml", ["parameters.control.vertical.kd=0.0"], 0.1)
    assert a.summary["verdict"] == "unstable" and a.summary["steps"] < 50_000
    assert_same(a, b)


def test_compiled_is_the_default_engine_and_validated() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml")
    assert sc.simulation.engine is Engine.COMPILED
    with pytest.raises(ParameterError, match=r"simulation\.engine"):
        load_scenario(SCENARIOS / "liftoff_B.toml", ["simulation.engine=fortran"])


def test_callback_is_removed_after_a_run_and_ignores_other_data() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.002)
    run_scenario(sc)
    assert mujoco.get_mjcb_control() is None
    # installed but with an unregistered MjData, the callback leaves it alone
    tw = Twin(sc)
    other = Twin(sc)
    ctrl_before = other.data.ctrl.copy()
    fast.compile_callback()
    mujoco.set_mjcb_control(fast._callback.ctypes)
    try:
        mujoco.mj_forward(other.model, other.data)
        np.testing.assert_array_equal(other.data.ctrl, ctrl_before)
    finally:
        mujoco.set_mjcb_control(None)
    assert tw.run().summary["steps"] == sc.simulation.steps


def test_compiled_run_refuses_to_overwrite_a_foreign_callback() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.002)
    foreign = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(lambda m, d: None)
    mujoco.set_mjcb_control(foreign)
    try:
        with pytest.raises(RuntimeError, match="mjcb_control"):
            run_scenario(sc)
        numpy_sc = load_scenario(SCENARIOS / "liftoff_B.toml", ["simulation.engine=numpy"],
                                 duration=0.002)
        assert run_scenario(numpy_sc).summary["steps"] == numpy_sc.simulation.steps
    finally:
        mujoco.set_mjcb_control(None)


def test_fault_hooks_are_identities_by_default() -> None:
    mods = fast.identity_mods()
    u = np.array([-3e-4, -0.0, 1e-9, 2.5e-5, 0.0, 7.0])
    seen = mods[fast.MOD_S_GAIN] * u + mods[fast.MOD_S_BIAS]
    np.testing.assert_array_equal(seen, u)
    assert not mods[fast.MOD_S_FLAG].any() and not mods[fast.MOD_A_DEAD].any()
    assert not mods[fast.MOD_OFF].any()
