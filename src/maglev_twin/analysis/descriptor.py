"""The paper's own formulation: M (eq. 9), K_B, K_I (eq. 11), L_SB (eq. 3), and the descriptor
system A J' + B J = 0 of eq. 17-19, solved as a generalised eigenproblem.

Two corrections, both explained in the README:

* Sign. Eq. 10 with k_xx, k_xi < 0 and eq. 12-19 as printed close a positive-feedback loop
  (i = -A_a U_out / (1 + T_a s) in row 4). The one flip made here is in row 4 of B
  (A_a -> -A_a), which restores i = +A_a U_out / (1 + T_a s), the amplifier of eq. 12.
* Singularity. M has the warp vector w = [1, -1, -1, 1, 0, 0] in its null space, so the warp
  part of the velocity block of J appears in no equation: the pencil (A, B) is singular
  (det(sA + B) = 0 for every s) and a plain QZ returns arbitrary eigenvalues. The common right
  and left null spaces of A and B are removed first; the remaining pencil is regular, with one
  infinite eigenvalue (the warp gap, algebraic: k_s z_w + k_i i_w = 0) and the same finite
  spectrum as the rigid-body state-space model, including the structural zero of the warp
  integrator combination.

Rows 5-6 of eq. 17-19 are correct as printed; eq. 15 as printed drops one derivative on its U_e
and U_out terms (its matrix form in eq. 18-19 has them right).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..model.geometry import paper_sensor_from_magnet
from ..model.parameters import Parameters


def paper_mass_matrix(p: Parameters) -> np.ndarray:
    """M of eq. 9 (kg), in gap coordinates q_B = [z1, z2, z3, z4, y1, y2]."""
    m, t, g = p.table.mass, p.table, p.geometry
    a, b, d = g.a, g.b, g.delta
    ja, jb, jw = t.inertia_x, t.inertia_y, t.inertia_z
    g1 = m / 16 + ja / (16 * b**2) + jb / (16 * a**2)
    g2 = m / 16 + ja / (16 * b**2) - jb / (16 * a**2)
    g3 = m / 16 - ja / (16 * b**2) + jb / (16 * a**2)
    g4 = m / 16 - ja / (16 * b**2) - jb / (16 * a**2)
    g5 = m / 4 + jw / (4 * a**2)
    g6 = m / 4 - jw / (4 * a**2)
    dg1 = m * d**2 / (16 * b**2)
    dg2 = m * d / (8 * b)
    return np.array([
        [g1 + dg1, g2 + dg1, g3 - dg1, g4 - dg1, dg2, dg2],
        [g2 + dg1, g1 + dg1, g4 - dg1, g3 - dg1, dg2, dg2],
        [g3 - dg1, g4 - dg1, g1 + dg1, g2 + dg1, -dg2, -dg2],
        [g4 - dg1, g3 - dg1, g2 + dg1, g1 + dg1, -dg2, -dg2],
        [dg2, dg2, -dg2, -dg2, g5, g6],
        [dg2, dg2, -dg2, -dg2, g6, g5],
    ])


def paper_stiffness(p: Parameters) -> tuple[np.ndarray, np.ndarray]:
    """K_B (N/m) and K_I (N/A) of eq. 11, diagonal, with the paper's negative signs."""
    c = p.channel_arrays()
    return -np.diag(c["ks"]), -np.diag(c["ki"])


@dataclass(frozen=True)
class DescriptorSystem:
    """The pencil of eq. 17: A J' + B J = 0, J = (q_B', I_B', q_B, I_B, U_e', U_out')."""

    a: np.ndarray
    b: np.ndarray


def paper_descriptor(p: Parameters) -> DescriptorSystem:
    """A and B of eq. 18-19 (36 x 36) with the row-4 amplifier sign corrected."""
    n = 6
    e = p.electronics
    g = p.control.arrays()
    kp, ki, kd, td = (np.diag(g[k]) for k in ("kp", "ki", "kd", "td"))
    eye = np.eye(n)
    zero = np.zeros((n, n))
    ts, ta = e.sensor_time_constant * eye, e.amplifier_time_constant * eye
    as_, aa = np.diag(e.sensor_gains), e.amplifier_gain * eye
    m = paper_mass_matrix(p)
    kb, kii = paper_stiffness(p)
    lsb = paper_sensor_from_magnet(p)
    ta_over_aa = ta @ np.linalg.inv(aa)
    a = np.block([
        [zero, zero, m, zero, zero, zero],
        [zero, zero, zero, ta_over_aa, zero, zero],
        [m, zero, zero, zero, zero, zero],
        [zero, ta, zero, eye, zero, zero],
        [zero, zero, zero, zero, -kd - kp @ td, td],
        [zero, zero, lsb @ as_, zero, ts, zero],
    ])
    b = np.block([
        [-m, zero, zero, zero, zero, zero],
        [zero, -ta_over_aa, zero, zero, zero, zero],
        [zero, zero, kb, kii, zero, zero],
        [zero, zero, zero, zero, zero, -aa],  # the paper prints +A_a: positive feedback
        [zero, zero, ki @ as_ @ lsb, zero, -kp - ki @ td + ki @ ts, eye],
        [zero, zero, zero, zero, eye, zero],
    ])
    return DescriptorSystem(a, b)


def _null(mat: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    _, s, vh = np.linalg.svd(mat)
    rank = int(np.sum(s > rtol * s[0]))
    return vh[rank:].T.conj()


def descriptor_eigenvalues(sys: DescriptorSystem) -> tuple[np.ndarray, int, int]:
    """Finite eigenvalues (1/s) of det(sA + B) = 0 after deflating the singular part.

    Returns (finite eigenvalues, number of infinite ones, dimension removed by deflation).
    Each row and then each column is scaled to unit norm first (rows and unknowns mix kg, m,
    A and V); diagonal scalings leave the eigenvalues of the pencil unchanged.
    """
    scale = 1.0 / np.maximum(np.linalg.norm(np.hstack([sys.a, sys.b]), axis=1), 1e-300)
    a, b = scale[:, None] * sys.a, scale[:, None] * sys.b
    cols = 1.0 / np.maximum(np.linalg.norm(np.vstack([a, b]), axis=0), 1e-300)
    a, b = a * cols[None, :], b * cols[None, :]
    right = _null(np.vstack([a, b]))
    left = _null(np.hstack([a, b]).T)
    z = scipy.linalg.null_space(right.T) if right.size else np.eye(a.shape[1])
    y = scipy.linalg.null_space(left.T) if left.size else np.eye(a.shape[0])
    ar, br = y.T @ a @ z, y.T @ b @ z
    alpha, beta = scipy.linalg.eig(-br, ar, right=False, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-12 * np.abs(alpha).max()
    return alpha[finite] / beta[finite], int(np.sum(~finite)), right.shape[1]
