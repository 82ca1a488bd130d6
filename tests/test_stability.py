"""Stability: Routh agrees with eigenvalues, bounds sit on a sign change, known bounds."""

import dataclasses

import numpy as np
import pytest

from maglev_twin.analysis.stability import (
    Direction,
    GainPlane,
    characteristic_coefficients,
    default_grid,
    gain_blocks,
    modal_loops,
    routh_stable,
    stability_bounds,
    stability_map,
)
from maglev_twin.model.parameters import Gains, Parameters, parameters_from_dict


def test_routh_on_known_polynomials():
    assert routh_stable(np.poly([-1, -2, -3 + 4j, -3 - 4j]).real)
    assert not routh_stable(np.poly([-1, 2, -3]).real)
    assert not routh_stable(np.poly([-1, 0.1 + 5j, 0.1 - 5j]).real)


def test_modal_polynomial_roots_are_eigenvalues_of_the_full_model():
    p = Parameters()
    lam = np.linalg.eigvals(GainPlane(p, Direction.VERTICAL).matrix(20.0, 0.03))
    g = p.control.vertical
    for loop in modal_loops(p, Direction.VERTICAL):
        roots = np.roots(characteristic_coefficients(loop, p, 20.0, 0.03, g.ki, g.td))
        for r in roots:
            assert np.min(np.abs(lam - r)) <= 1e-6 * abs(r)


@pytest.mark.parametrize("direction", list(Direction))
def test_routh_and_eigenvalue_verdicts_agree_on_a_grid(direction):
    p = Parameters()
    kp = np.geomspace(0.1, 400.0, 24)
    kd = np.linspace(0.0, 0.1, 21)
    routh, _ = stability_map(p, direction, kp, kd, method="routh")
    eig, _ = stability_map(p, direction, kp, kd, method="eig")
    assert routh.any() and not routh.all()
    assert np.array_equal(routh, eig)


def test_bounds_sit_on_a_sign_change_of_the_largest_real_part():
    p = Parameters()
    bounds = stability_bounds(p, Direction.VERTICAL, ki=10.0)
    plane = GainPlane(p, Direction.VERTICAL)
    kp_scan, kd_scan = np.geomspace(0.05, 1000, 400), np.linspace(0, 0.15, 400)
    step = 1e-5  # the bounds are found to 1e-6 relative
    for b in bounds.values():
        inside = b.value * (1 - step if b.name.endswith("max") else 1 + step)
        outside = b.value * (1 + step if b.name.endswith("max") else 1 - step)
        # inside: some gain near the reported point is stable (a corner bound, such as kp_min
        # at the tip of the region, has only a thin stable sliver next to it)
        if b.name.startswith("kp"):
            near = b.at_kd * np.linspace(0.95, 1.05, 2001)
            assert min(plane.abscissa(inside, kd) for kd in near) < 0
            assert min(plane.abscissa(outside, kd) for kd in kd_scan) > 0
        else:
            near = b.at_kp * np.linspace(0.95, 1.05, 2001)
            assert min(plane.abscissa(kp, inside) for kp in near) < 0
            assert min(plane.abscissa(kp, outside) for kp in kp_scan) > 0


def test_known_bounds_and_limiting_modes():
    """Kp_min of pitch is k_s / ((a1/a) k_i A_s A_a) to within the integrator's effect."""
    p = Parameters()
    bounds = stability_bounds(p, Direction.VERTICAL, ki=0.1)
    e = p.electronics
    static = p.position_stiffness / (p.geometry.a1 / p.geometry.a * p.current_stiffness
                                     * e.sensor_gain * e.amplifier_gain)
    assert bounds["kp_min"].value == pytest.approx(static, rel=2e-3)
    assert bounds["kp_min"].limiting_mode == "pitch"
    assert bounds["kp_max"].limiting_mode == "heave"
    assert 0 < bounds["kd_min"].value < 1e-3


def _unequal(p: Parameters) -> Parameters:
    """p with channel z3 held at its own PID (30, 10 /s, 0.01 s): the plane moves three
    vertical channels, so heave, roll and pitch no longer split."""
    held = Gains(kp=30.0, ki=10.0, kd=0.01, td=3e-6)
    return dataclasses.replace(p, control=dataclasses.replace(p.control, channels={"z3": held}))


BLOCK_CASES = [(0.0, False, Direction.VERTICAL), (0.005, False, Direction.VERTICAL),
               (0.01, False, Direction.VERTICAL), (0.01, False, Direction.HORIZONTAL),
               (0.0, True, Direction.VERTICAL), (0.01, True, Direction.VERTICAL),
               (0.01, True, Direction.HORIZONTAL)]
ABSCISSA_TOL = 1e-3
"""1/s: a cell may differ from the full eigenvalue map only if its largest real part is
within this of zero (none does in these cases)."""


@pytest.mark.parametrize(("delta", "unequal", "direction"), BLOCK_CASES)
def test_block_map_classifies_every_cell_as_full_eigenvalues_do(delta, unequal, direction):
    """The block route (Routh-Hurwitz on the modal blocks, eigenvalues at the boundary)
    against eigenvalues of the full closed loop at each of 40 x 40 cells of Table 1's range,
    for three delta values and more, both directions, and a channel held at unequal gains."""
    p = parameters_from_dict({"geometry": {"delta": delta}})
    p = _unequal(p) if unequal else p
    kp, kd = default_grid(40)
    blocks, method = stability_map(p, direction, kp, kd, method="blocks")
    full, _ = stability_map(p, direction, kp, kd, method="eig")
    assert method == "blocks" and 0 < full.sum() < full.size
    differ = np.argwhere(blocks != full)
    plane = GainPlane(p, direction)
    near = [abs(plane.abscissa(kp[j], kd[i])) < ABSCISSA_TOL for i, j in differ]
    assert all(near), f"{len(differ)} cells differ, {sum(near)} of them near the boundary"
    assert len(differ) == 0  # counted: none differ here, not even at the tolerance


def test_blocks_follow_the_physics_of_delta():
    """delta = 0: heave, roll, pitch each a 6-state loop affine in the gains; delta != 0 couples
    roll with lateral (one 12-state block, the lateral gains fixed in it); a channel held at
    its own gains couples every vertical shape (the gains then enter in three directions)."""
    def shapes(p):
        return sorted((b.a0.shape[0], b.rank)
                      for b in gain_blocks(GainPlane(p, Direction.VERTICAL))[0])

    assert shapes(Parameters()) == [(6, 1)] * 3
    delta = parameters_from_dict({"geometry": {"delta": 0.01}})
    assert shapes(delta) == [(6, 1), (6, 1), (12, 1)]
    assert shapes(_unequal(delta)) == [(24, 3)]


def test_delta_couples_lateral_and_roll_in_the_horizontal_map():
    p = Parameters()
    q = dataclasses.replace(p, geometry=dataclasses.replace(p.geometry, delta=0.02))
    kp, kd = np.geomspace(0.2, 300, 8), np.linspace(0.001, 0.08, 6)
    mask, method = stability_map(q, Direction.HORIZONTAL, kp, kd)
    assert method == "blocks" and mask.any()
    flat, _ = stability_map(p, Direction.HORIZONTAL, kp, kd)
    assert not np.array_equal(mask, flat)


def test_pd_control_has_a_stable_region(capsys) -> None:
    """K_i = 0 (PD) has no integrator state: its region is found (it was 'no stable gains')."""
    import json

    from maglev_twin.cli import main

    assert main(["stability", "--direction", "vertical", "--ki", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kp_min"] == pytest.approx(0.5575, rel=1e-3)  # pitch, as at K_i = 10 less a hair
    assert out["kp_max"] == pytest.approx(108.13, rel=1e-3)


def test_block_map_of_a_mode_plane_equals_full_eigenvalues():
    """The roll-mode plane of scenarios/modal.toml at delta = 0.01 m: the modal controller's
    roll law moves, the other laws stay; 20 x 20 cells against full eigenvalues."""
    from pathlib import Path

    from maglev_twin.io.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "modal.toml",
                       ["parameters.geometry.delta=0.01"])
    kp, kd = default_grid(20)
    args = (sc.params, Direction.VERTICAL, kp, kd)
    blocks, method = stability_map(*args, controller=sc.controller, mode="roll")
    full, _ = stability_map(*args, controller=sc.controller, mode="roll", method="eig")
    assert method == "blocks" and 0 < full.sum() < full.size
    assert np.array_equal(blocks, full)


def test_edge_settling_redecides_single_cell_islands():
    """A one-cell verdict island (a wrong stable cell among unstable ones, and the reverse) is
    next to a verdict change on every side, so the eigenvalues decide it: the 1 x 1 block
    a = K_p - 1 is stable exactly for K_p < 1."""
    from maglev_twin.analysis.stability import GainBlock, _settle_edges

    blk = GainBlock(np.array([[-1.0]]), np.array([[1.0]]), np.zeros((1, 1)), rank=1)
    kpg, kdg = np.meshgrid(np.linspace(0.0, 2.0, 9), np.linspace(0.0, 1.0, 5))
    verdict = kpg < 1
    verdict[2, 7], verdict[2, 1] = True, False
    _settle_edges(verdict, np.ones_like(verdict), blk, kpg, kdg)
    assert np.array_equal(verdict, kpg < 1)


def test_each_explanation_moves_the_bound_onto_the_paper_value():
    """reproduce's explanation of vertical K_p,max (twin 108.1 against the paper's 141.5): each
    change it reports, applied as printed (3 digits), gives the paper's bound; T_d cannot."""
    from maglev_twin.analysis.reproduction import CANDIDATES, explain

    p = Parameters()
    found = explain(p, Direction.VERTICAL, "kp_max", 141.5)
    assert [text.split(" x ")[0] for text in found] == ["all masses and inertias",
                                                        "loop gain k_i A_s A_a"]
    for text, (_, change, _) in zip(found, [CANDIDATES["inertia"], CANDIDATES["loop_gain"]],
                                    strict=True):
        x = float(text.rsplit(" ", 1)[1])
        bound = stability_bounds(change(p, Direction.VERTICAL, x), Direction.VERTICAL,
                                 names=("kp_max",), label=False)["kp_max"].value
        assert bound == pytest.approx(141.5, rel=3e-3)
