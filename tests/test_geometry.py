"""Geometry: the derived maps equal the paper's eq. 3 and eq. 4; warp is invisible."""

import numpy as np
import pytest

from maglev_twin.model.geometry import (
    WARP,
    build_geometry,
    paper_pose_from_gaps,
    paper_sensor_from_magnet,
)


@pytest.mark.parametrize("delta", [0.0, 0.012, -0.02])
def test_maps_equal_paper_equations(delta, with_delta):
    p = with_delta(delta)
    g = build_geometry(p)
    paper = paper_pose_from_gaps(p)
    paper[3] *= -1  # the paper's beta is a left-hand rotation about y
    np.testing.assert_allclose(g.pose_from_gaps, paper, atol=1e-12)
    np.testing.assert_allclose(g.sensor_from_magnet, paper_sensor_from_magnet(p), atol=1e-12)


def test_hand_computed_gaps_and_moments(with_delta):
    """A pitch beta lowers z1 (at x = +a) by a beta; a force at pair 1 makes the hand moment."""
    p = with_delta(0.01)
    g = build_geometry(p)
    a, b, d = p.geometry.a, p.geometry.b, p.geometry.delta
    beta = 1e-4
    u = g.magnet_map @ np.array([0, 0, 0, 0, beta, 0])
    np.testing.assert_allclose(u[:4], [-a * beta, a * beta, -a * beta, a * beta])
    alpha = 1e-4
    u = g.magnet_map @ np.array([0, 0, 0, alpha, 0, 0])
    np.testing.assert_allclose(u, [-b * alpha, -b * alpha, b * alpha, b * alpha,
                                   d * alpha, d * alpha])
    forces = np.array([10.0, 0, 0, 0, 0, 3.0])
    w = g.wrench(forces)
    # pair 1 at (+a, -b, -d) pushing +z; pair 6 at (-a, 0, -d) pushing +y
    r1, r6 = np.array([a, -b, -d]), np.array([-a, 0, -d])
    torque = np.cross(r1, [0, 0, 10.0]) + np.cross(r6, [0, 3.0, 0])
    np.testing.assert_allclose(w, [0, 3.0, 10.0, *torque], atol=1e-12)


def test_warp_is_neither_made_by_rigid_motion_nor_seen_nor_felt(with_delta):
    g = build_geometry(with_delta(0.01))
    np.testing.assert_allclose(WARP @ g.magnet_map, 0, atol=1e-15)
    np.testing.assert_allclose(WARP @ g.sensor_map, 0, atol=1e-15)
    np.testing.assert_allclose(g.wrench(WARP), 0, atol=1e-15)

