"""Parameters: hand-computed derived values, TOML round trip, validation naming the key."""

import math

import pytest

from maglev_twin.model.parameters import (
    ParameterError,
    Parameters,
    dump_parameters,
    half_extents,
    parameters_from_dict,
)


def test_hand_computed_stiffnesses_and_weight_current():
    p = Parameters()
    mu0_a_n2 = 4e-7 * math.pi * 2.37e-4 * 300**2  # N m^2 / A^2
    ki = mu0_a_n2 * 1.0 / 0.3e-3**2
    i0 = 11.49855 * 9.81 / (4 * ki)
    assert p.current_stiffness == pytest.approx(ki, rel=1e-12)
    assert ki == pytest.approx(297.82, rel=1e-4)
    assert p.weight_current == pytest.approx(i0, rel=1e-12)
    assert p.weight_current == pytest.approx(0.094688, rel=1e-4)
    assert p.position_stiffness == pytest.approx(mu0_a_n2 * (1 + i0**2) / 0.3e-3**3, rel=1e-12)
    assert p.lateral_position_stiffness == pytest.approx(mu0_a_n2 / 0.3e-3**3, rel=1e-12)
    # the paper's printed i0 = 0.09657 A carries the weight only if g is about 10 m/s^2
    assert p.gravity_implied_by_paper_i0 == pytest.approx(10.005, abs=1e-3)


def test_equilibrium_force_balance_of_nonlinear_law():
    """At the nominal gap with i = 0 the four vertical pairs carry m g exactly."""
    import numpy as np

    from maglev_twin.model.forces import ForceLaw, PairForces

    p = Parameters()
    for law in ForceLaw:
        f = PairForces.from_parameters(p, law)(np.zeros(6), np.zeros(6))
        assert f[:4].sum() == pytest.approx(p.table.mass * p.table.gravity, rel=1e-12)
        assert f[4:] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_linearised_law_is_the_tangent_of_the_nonlinear_law():
    import numpy as np

    from maglev_twin.model.forces import ForceLaw, PairForces

    p = Parameters()
    nl = PairForces.from_parameters(p, ForceLaw.NONLINEAR)
    h = 1e-9
    ks = (nl(np.full(6, h), np.zeros(6)) - nl(np.full(6, -h), np.zeros(6))) / (2 * h)
    ki = (nl(np.zeros(6), np.full(6, 1e-6)) - nl(np.zeros(6), np.full(6, -1e-6))) / 2e-6
    assert ks == pytest.approx(p.channel_arrays()["ks"], rel=1e-6)
    assert ki == pytest.approx(p.channel_arrays()["ki"], rel=1e-6)


def test_equivalent_box_reproduces_inertias():
    p = Parameters()
    length, width, height = 2 * half_extents(p)
    m = p.table.mass
    assert m * (width**2 + height**2) / 12 == pytest.approx(p.table.inertia_x)
    assert m * (length**2 + height**2) / 12 == pytest.approx(p.table.inertia_y)
    assert m * (length**2 + width**2) / 12 == pytest.approx(p.table.inertia_z)


def test_toml_round_trip():
    import tomllib

    p = Parameters().with_gains("vertical", kp=33.0)
    p = parameters_from_dict({"control": {"channels": {"z3": {"kd": 0.02}}}}, base=p)
    q = parameters_from_dict(tomllib.loads(dump_parameters(p)))
    assert q == p
    assert q.control.arrays()["kd"][2] == 0.02
    assert q.control.arrays()["kp"][2] == 33.0


@pytest.mark.parametrize(("data", "message"), [
    ({"table": {"mas": 1.0}}, "table.mas: unknown key (did you mean 'mass'?)"),
    ({"table": {"mass": "heavy"}}, "table.mass: expected a number"),
    ({"table": {"mass": float("nan")}}, "table.mass: must be finite"),
    ({"table": {"mass": -1.0}}, "table.mass: must be in [0.1, 1000] kg, got -1.0"),
    ({"table": {"inertia_y": 0.0}}, "table.inertia_y: must be in [1e-05, 1000] kg m^2"),
    ({"magnet": {"vertical_gap": 0.0}}, "magnet.vertical_gap: must be in [1e-05, 0.01] m"),
    ({"electronics": {"sensor_time_constant": -1e-5}}, "electronics.sensor_time_constant"),
    ({"control": {"vertical": {"kp": -2.0}}}, "control.vertical.kp: must be in [0, 10000] V/V"),
    ({"control": {"channels": {"z9": {"kp": 1.0}}}}, "control.channels.z9: unknown channel"),
    ({"geometry": {"a1": 0.5}}, "geometry.a1: sensor at x = 0.5 m lies outside the table"),
    ({"geometry": {"landing_clearance": 0.4e-3}}, "geometry.landing_clearance: landing "
                                                  "clearance 0.0004 m must be smaller"),
    ({"table": {"inertia_x": 1.0}}, "table.inertia_x: inertias J = (1, 0.066, 0.066) kg m^2 "
                                    "violate the triangle inequality"),
    ({"table": 3}, "table: expected a table"),
])
def test_bad_values_name_the_key(data, message):
    with pytest.raises(ParameterError) as err:
        parameters_from_dict(data)
    assert message in str(err.value)


@pytest.mark.parametrize(("data", "message"), [
    # the equivalent box shrinks as the mass grows: name the mass, not the geometry it hits
    ({"table": {"mass": 30.0}}, "table.mass: magnet at y = 0.0623 m lies outside the table "
                                "(half-width 0.05148 m: the uniform box of mass 30 kg"),
    ({"table": {"mass": 500.0}}, "table.mass: sensor at x = 0.02 m lies outside the table"),
    ({"table": {"inertia_y": 0.027, "inertia_z": 0.027}}, "table.inertia_y/table.inertia_z: "
                                                        "sensor at x = 0.02 m"),
    ({"geometry": {"b": 0.5}}, "geometry.b: magnet at y = 0.5 m lies outside the table "
                               "(half-width 0.08315 m"),
    ({"geometry": {"b": 0.07}, "table": {"mass": 30.0}}, "geometry.b/table.mass: magnet at y"),
    ({"geometry": {"delta": 0.2}}, "geometry.delta: magnet plane (delta = 0.2 m: the CoM's "
                                   "height above it) at z = -0.2 m lies outside the table"),
    ({"geometry": {"delta": -1.0}}, "geometry.delta: magnet plane (delta = -1 m: the CoM's "
                                    "height above it) at z = 1 m lies outside the table"),
    ({"geometry": {"motor_height": -0.1}}, "geometry.motor_height: motor force line at z = "
                                           "-0.1 m lies outside the table (half-height"),
    ({"magnet": {"vertical_gap": 1e-4}}, "magnet.vertical_gap: landing clearance 0.0001 m "
                                         "must be smaller than the nominal gap 0.0001 m"),
    ({"magnet": {"turns": 80.0}}, "magnet.turns: the weight current i0 = m g / (4 k_i) = "
                                  "1.332 A"),
    ({"magnet": {"bias_current": 0.05}}, "magnet.bias_current: the weight current"),
    ({"table": {"gravity": 60.0}, "magnet": {"pole_area": 1e-4}},
     "table.gravity/magnet.pole_area: the weight current"),
])
def test_derived_failures_name_the_key_the_user_set(data, message):
    with pytest.raises(ParameterError) as err:
        parameters_from_dict(data)
    assert message in str(err.value)


def test_prefix_names_keys_as_the_scenario_spells_them():
    with pytest.raises(ParameterError, match=r"^parameters\.table\.mass: magnet at y"):
        parameters_from_dict({"table": {"mass": 30.0}}, prefix="parameters.")
    with pytest.raises(ParameterError, match=r"^parameters: expected a table, got 5"):
        parameters_from_dict(5, prefix="parameters.")  # type: ignore[arg-type]
