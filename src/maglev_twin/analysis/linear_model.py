"""Closed-loop linear model of the levitated table with its six channels, about equilibrium.

Rigid body (5 suspended DOF, x optional): M q'' = H^T (k_s * (H q) + k_i * i) + w_ext, where H is
the geometry's pair map, i the channel currents and w_ext an external wrench. Each channel reads
its sensor point, u_s = H_s q. State order: q (POSE names), q' ("v_" + name), then the channel
states "<channel>.<state>" (controller.CHANNEL_STATES), channel-major.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from ..controllers.controller import CHANNEL_STATES, N_CH, N_CS, channel_matrices
from ..model.geometry import POSE, build_geometry
from ..model.parameters import CHANNELS, Parameters

WRENCH_INPUTS = {"x": "f_x", "y": "f_y", "z": "f_z", "alpha": "tau_alpha", "beta": "tau_beta",
                 "omega": "tau_omega"}


@dataclass(frozen=True)
class LinearModel:
    """Matrices and signal names of the closed loop; `.ss()` gives a python-control object."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    dofs: tuple[str, ...]

    def ss(self) -> control.StateSpace:
        """python-control StateSpace with named states, inputs and outputs."""
        return control.ss(self.a, self.b, self.c, self.d, states=list(self.states),
                          inputs=list(self.inputs), outputs=list(self.outputs),
                          name="maglev_table")


def dof_indices(include_x: bool) -> list[int]:
    """Indices into POSE of the modelled DOF."""
    return list(range(0 if include_x else 1, 6))


def build_linear_model(p: Parameters, include_x: bool = False) -> LinearModel:
    """Assemble the closed loop from geometry, force-law constants and channel matrices.

    Inputs: the external wrench on each modelled DOF (N or N m), then the six reference
    voltages U_r (V); with x, also the linear motor force f_motor (N), applied on its force line.
    Outputs: pose, magnet displacements u_<ch>, sensor displacements us_<ch> (m), currents
    i_<ch> (A) and PID outputs uout_<ch> (V).
    """
    geo = build_geometry(p)
    idx = dof_indices(include_x)
    n = len(idx)
    h = geo.magnet_map[:, idx]
    hs = geo.sensor_map[:, idx]
    inertia = np.array([p.table.mass] * 3 + [p.table.inertia_x, p.table.inertia_y,
                                              p.table.inertia_z])[idx]
    consts = p.channel_arrays()
    mats = channel_matrices(p)

    nm = 2 * n
    nx = nm + N_CH * N_CS
    a = np.zeros((nx, nx))
    a[:n, n:nm] = np.eye(n)
    minv = 1.0 / inertia
    a[n:nm, :n] = minv[:, None] * (h.T @ (consts["ks"][:, None] * h))
    current_cols = nm + np.arange(N_CH) * N_CS + 3
    a[n:nm, current_cols] = minv[:, None] * (h.T * consts["ki"][None, :])
    for k in range(N_CH):
        rows = slice(nm + k * N_CS, nm + (k + 1) * N_CS)
        a[rows, rows] = mats.a[k]
        a[rows, :n] += np.outer(mats.b[k][:, 0], hs[k])

    n_in = n + N_CH + (1 if include_x else 0)
    b = np.zeros((nx, n_in))
    b[n:nm, :n] = np.diag(minv)
    for k in range(N_CH):
        b[nm + k * N_CS:nm + (k + 1) * N_CS, n + k] = mats.b[k][:, 1]
    if include_x:
        motor_wrench = np.zeros(6)
        motor_wrench[0] = 1.0
        motor_wrench[3:] = np.cross(geo.motor_position, [1.0, 0.0, 0.0])
        b[n:nm, -1] = minv * motor_wrench[idx]

    out_rows = [np.eye(n, nx)]
    pad = np.zeros((N_CH, nx - n))
    out_rows += [np.hstack([h, pad]), np.hstack([hs, pad])]
    cur = np.zeros((N_CH, nx))
    cur[np.arange(N_CH), current_cols] = 1.0
    uout = np.zeros((N_CH, nx))
    for k in range(N_CH):
        uout[k, nm + k * N_CS:nm + (k + 1) * N_CS] = mats.c_out[k]
    out_rows += [cur, uout]
    c = np.vstack(out_rows)
    d = np.zeros((c.shape[0], n_in))
    d[-N_CH:, n:n + N_CH] = np.diag(mats.d_out[:, 1])

    dofs = tuple(POSE[j] for j in idx)
    states = dofs + tuple(f"v_{q}" for q in dofs) + tuple(
        f"{ch}.{s}" for ch in CHANNELS for s in CHANNEL_STATES)
    inputs = tuple(WRENCH_INPUTS[q] for q in dofs) + tuple(f"ref_{ch}" for ch in CHANNELS)
    if include_x:
        inputs += ("f_motor",)
    outputs = dofs + tuple(f"u_{ch}" for ch in CHANNELS) + tuple(
        f"us_{ch}" for ch in CHANNELS) + tuple(f"i_{ch}" for ch in CHANNELS) + tuple(
        f"uout_{ch}" for ch in CHANNELS)
    return LinearModel(a, b, c, d, states, inputs, outputs, dofs)


def structural_zero_count(p: Parameters) -> int:
    """How many exact zero eigenvalues the loop has by construction, not by instability.

    One per channel with K_i = 0 (a disconnected integrator), plus one when all four vertical
    channels integrate: the integrators' warp combination z1 - z2 - z3 + z4 drives currents that
    make no net wrench and that no sensor sees (a force fight).
    """
    ki = p.control.arrays()["ki"]
    return int(np.sum(ki == 0.0)) + int(np.all(ki[:4] > 0.0))
