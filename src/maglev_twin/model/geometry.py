"""Where the six pairs and six sensors sit, and the kinematic maps between pose and gaps.

The only place any position is defined. Frame: table frame, origin at the CoM, x along the
rails, z up, right-handed. Pose q = [x, y, z, alpha, beta, omega]: translations of the CoM (m)
and small right-hand rotations about x, y, z (rad). The paper's beta has the opposite sign (its
eq. 4 is a left-hand rotation about y); this twin uses right-hand rotations throughout.

A pair's "displacement" u is the motion of its point along the pair's axis: +z for pairs 1-4
(towards the upper core), +y for pairs 5-6. To first order u = H q with row k of H equal to
[n_k, r_k x n_k], and the wrench of pair forces F is H^T F (virtual work), so one matrix gives
both the kinematics and the moments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .parameters import LATERAL, VERTICAL, Parameters, half_extents

POSE: tuple[str, ...] = ("x", "y", "z", "alpha", "beta", "omega")
SUSPENDED = slice(1, 6)
"""The five magnetically suspended DOF (y, z, alpha, beta, omega) within POSE."""
WARP = np.array([1.0, -1.0, -1.0, 1.0, 0.0, 0.0])
"""Gap pattern z1 - z2 - z3 + z4: no rigid motion produces it, no net wrench comes from it."""


@dataclass(frozen=True)
class TableGeometry:
    """Positions (m, table frame) and unit axes of magnets and sensors, with the maps."""

    magnet_positions: np.ndarray  # (6, 3)
    sensor_positions: np.ndarray  # (6, 3)
    axes: np.ndarray  # (6, 3) unit axis of each pair (the same for its sensor)
    motor_position: np.ndarray  # (3,) a point on the linear motor's force line
    half_extents: np.ndarray  # (3,) half-sizes of the equivalent box

    @property
    def magnet_map(self) -> np.ndarray:
        """H (6 x 6): pair displacements u = H q for a small pose q (POSE order)."""
        return _map(self.magnet_positions, self.axes)

    @property
    def sensor_map(self) -> np.ndarray:
        """H_s (6 x 6): sensor-point displacements u_s = H_s q."""
        return _map(self.sensor_positions, self.axes)

    @property
    def pose_from_gaps(self) -> np.ndarray:
        """G (5 x 6): suspended pose [y, z, alpha, beta, omega] from the six magnet gaps (eq. 4).

        The pseudo-inverse of H restricted to the suspended DOF; it ignores the warp pattern.
        """
        return np.linalg.pinv(self.magnet_map[:, SUSPENDED])

    @property
    def sensor_from_magnet(self) -> np.ndarray:
        """L_SB (6 x 6): sensor displacements from magnet displacements of a rigid table (eq. 3)."""
        return self.sensor_map[:, SUSPENDED] @ self.pose_from_gaps

    def wrench(self, forces: np.ndarray) -> np.ndarray:
        """Generalised force (N, N m) on POSE from pair forces F (N) along their axes: H^T F."""
        return self.magnet_map.T @ forces


def _map(positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
    return np.hstack([axes, np.cross(positions, axes)])


def build_geometry(p: Parameters) -> TableGeometry:
    """Place pairs 1-4 at (+a,-b), (-a,-b), (+a,+b), (-a,+b); 5-6 at x = +a, -a, y = 0.

    All magnets and sensors lie in one plane a height delta below the CoM (the paper: the
    lateral sensor group's centre sits delta from the CoM, sensors and poles in one plane).
    Sensors share their pair's row but sit at x = +-a1.
    """
    g = p.geometry
    h = -g.delta
    xs = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    ys = np.array([-g.b, -g.b, g.b, g.b, 0.0, 0.0])
    magnets = np.column_stack([xs * g.a, ys, np.full(6, h)])
    sensors = np.column_stack([xs * g.a1, ys, np.full(6, h)])
    axes = np.zeros((6, 3))
    axes[VERTICAL, 2] = 1.0
    axes[LATERAL, 1] = 1.0

    return TableGeometry(
        magnet_positions=magnets,
        sensor_positions=sensors,
        axes=axes,
        motor_position=np.array([0.0, 0.0, g.motor_height]),
        half_extents=half_extents(p),
    )


def paper_pose_from_gaps(p: Parameters) -> np.ndarray:
    """Eq. 4 as printed (5 x 6), rows y, z, alpha, beta_paper, omega; for comparison only."""
    a, b, d = p.geometry.a, p.geometry.b, p.geometry.delta
    return np.array([
        [d / (4 * b), d / (4 * b), -d / (4 * b), -d / (4 * b), 0.5, 0.5],
        [0.25, 0.25, 0.25, 0.25, 0.0, 0.0],
        [-1 / (4 * b), -1 / (4 * b), 1 / (4 * b), 1 / (4 * b), 0.0, 0.0],
        [1 / (4 * a), -1 / (4 * a), 1 / (4 * a), -1 / (4 * a), 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1 / (2 * a), -1 / (2 * a)],
    ])


def paper_sensor_from_magnet(p: Parameters) -> np.ndarray:
    """L_SB as printed (eq. 3) with its l_ij; for comparison only."""
    r = p.geometry.a1 / p.geometry.a
    l11, l12, l13, l14 = 0.5 + r / 4, 0.5 - r / 4, r / 4, -r / 4
    l55, l56 = 0.5 + r / 2, 0.5 - r / 2
    out = np.zeros((6, 6))
    out[:4, :4] = [
        [l11, l12, l13, l14],
        [l12, l11, l14, l13],
        [l13, l14, l11, l12],
        [l14, l13, l12, l11],
    ]
    out[4:, 4:] = [[l55, l56], [l56, l55]]
    return out
