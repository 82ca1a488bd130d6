"""Linear model: named python-control object, modal labels, paper's descriptor agrees."""

import dataclasses

import control
import numpy as np
import pytest

from maglev_twin.analysis.descriptor import (
    descriptor_eigenvalues,
    paper_descriptor,
    paper_mass_matrix,
)
from maglev_twin.analysis.linear_model import build_linear_model, structural_zero_count
from maglev_twin.analysis.modes import mode_table
from maglev_twin.model.geometry import build_geometry
from maglev_twin.model.parameters import Parameters


def test_statespace_is_named_and_stable_for_gains_b():
    p = Parameters()
    sys = build_linear_model(p).ss()
    assert isinstance(sys, control.StateSpace)
    assert sys.nstates == 34
    assert "z1.current" in sys.state_labels and "v_beta" in sys.state_labels
    assert "f_z" in sys.input_labels and "i_y2" in sys.output_labels
    modes = mode_table(build_linear_model(p), p)
    assert sum(m.structural for m in modes) == 1
    assert all(m.eigenvalue.real < 0 for m in modes if not m.structural)


def test_dc_stiffness_of_heave_matches_hand_computation():
    """A static force f_z on the table with K_i = 0: z = f / (4 (k_i A_s A_a K_p - k_s))."""
    p = Parameters().with_gains("vertical", ki=0.0).with_gains("lateral", ki=0.0)
    model = build_linear_model(p)
    a, b, c = model.a, model.b, model.c
    keep = [k for k, s in enumerate(model.states) if not s.endswith(".integral")]
    a, b, c = a[np.ix_(keep, keep)], b[keep], c[:, keep]
    z = -(c @ np.linalg.solve(a, b))[model.outputs.index("z"), model.inputs.index("f_z")]
    e = p.electronics
    k_closed = p.current_stiffness * e.sensor_gain * e.amplifier_gain * 20.0
    assert z == pytest.approx(1.0 / (4 * (k_closed - p.position_stiffness)), rel=1e-9)


def test_structural_zero_is_the_warp_integrator():
    p = Parameters()
    modes = mode_table(build_linear_model(p), p)
    structural = [m for m in modes if m.structural]
    assert [m.label for m in structural] == ["warp integrator (structural)"]
    assert abs(structural[0].eigenvalue) < 1e-8
    # PD on the vertical channels: no integrator states, no structural zero at all
    assert structural_zero_count(build_linear_model(p.with_gains("vertical", ki=0.0))) == 0


@pytest.mark.parametrize(("k0", "growing"), [(-1800.0, True), (1.0, False)])
def test_a_double_integrator_leaves_only_the_warp_force_fight_structural(k0, growing):
    """Set B's vertical PID times 1/s, plus k0 (V/(V s^2)): the warp pair of integrators is
    the one structural (defective) pair; the slow heave, roll and pitch roots the extra
    integrator makes (three) are not, so k0 < 0 (roots near +5.4e-4 1/s: a slow drift the wrong way)
    is unstable, and a 1e-6-of-scale tolerance on |lambda| used to call it stable."""
    from maglev_twin.controllers.controller import from_lti

    vertical = control.tf([10020.0, 6666676.667, 3333333.333, k0], [1.0, 333333.3333, 0, 0])
    lateral = control.tf([10020.0, 6666676.667, 3333333.333], [1.0, 333333.3333, 0.0])
    p = Parameters()
    model = build_linear_model(p, controller=from_lti({"vertical": vertical,
                                                       "lateral": lateral}))
    assert structural_zero_count(model) == 2
    modes = mode_table(model, p)
    assert {m.shape for m in modes if m.structural} == {"warp"}
    slow = sorted((m for m in modes if not m.structural and abs(m.eigenvalue) < 1e-2),
                  key=lambda m: m.eigenvalue.real)
    assert len(slow) == 3 and {m.shape for m in slow} <= {"heave", "roll", "pitch"}
    assert (max(m.eigenvalue.real for m in slow) > 1e-4) is growing


def test_labels_name_the_rigid_body_modes():
    p = Parameters()
    labels = {m.label for m in mode_table(build_linear_model(p), p)}
    assert {"heave", "roll", "pitch", "lateral", "yaw"} <= labels


@pytest.mark.parametrize("delta", [0.0, 0.01])
def test_paper_mass_matrix_equals_rigid_kinematics(delta, with_delta):
    p = with_delta(delta)
    g = build_geometry(p)
    t = p.table
    mq = np.diag([t.mass, t.mass, t.inertia_x, t.inertia_y, t.inertia_z])
    m = paper_mass_matrix(p)
    np.testing.assert_allclose(m, g.pose_from_gaps.T @ mq @ g.pose_from_gaps, rtol=1e-12,
                               atol=1e-12)
    assert np.linalg.matrix_rank(m) == 5
    np.testing.assert_allclose(m @ [1, -1, -1, 1, 0, 0], 0, atol=1e-12)


@pytest.mark.parametrize(("delta", "kp", "kd"), [(0.0, 20.0, 0.03), (0.01, 20.0, 0.03),
                                                   (0.0, 150.0, 0.03), (0.005, 5.0, 0.01)])
def test_descriptor_and_state_space_agree_on_every_finite_mode(delta, kp, kd, with_delta):
    p = with_delta(delta).with_gains("vertical", kp=kp, kd=kd)
    finite, n_infinite, deflated = descriptor_eigenvalues(paper_descriptor(p))
    rigid = np.linalg.eigvals(build_linear_model(p).a)
    assert (finite.size, n_infinite, deflated) == (34, 1, 1)
    for lam in rigid:
        nearest = np.min(np.abs(finite - lam))
        assert nearest <= 1e-5 * max(abs(lam), 1.0)


def test_literal_paper_signs_give_positive_feedback():
    """With row 4 of B as printed (+A_a) the loop cannot be stabilised by these gains."""
    p = Parameters()
    sys = paper_descriptor(p)
    b = sys.b.copy()
    b[18:24, 30:36] *= -1  # undo the correction
    literal = dataclasses.replace(sys, b=b)
    finite, _, _ = descriptor_eigenvalues(literal)
    assert finite.real.max() > 100.0

