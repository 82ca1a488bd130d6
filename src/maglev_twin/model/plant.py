"""The open-loop plant about the levitated equilibrium: rigid table, magnets, sensors, amplifiers.

Inputs: the six amplifier input voltages ``uamp_<ch>`` (V), the external wrench on each
modelled DOF (``f_y``, ``f_z`` N; ``tau_alpha``, ``tau_beta``, ``tau_omega`` N m; with the travel
DOF also ``f_x``), and with ``include_x`` the linear motor force ``f_motor`` (N, on its force
line). States: the pose q (``y``, ``z``, ``alpha``, ``beta``, ``omega``; m, rad), its rates
``v_<q>``, the sensor voltages ``<ch>.sensor_v`` (V) and the coil control currents
``<ch>.current`` (A). Outputs: the sensor voltages ``vs_<ch>`` (V), the pose, the currents
``i_<ch>`` (A), and the magnet and sensor-point displacements ``u_<ch>``, ``us_<ch>`` (m).

    M q'' = H^T (k_s (H q) + k_i i) + w_ext
    T_s dv_s/dt = diag(A_s s_k) H_s q - v_s     (s_k: electronics.sensor_scale)
    T_a di/dt = A_a u_amp - i

A controller closes the loop from e = U_r - v_s to u_amp (see
:func:`maglev_twin.analysis.linear_model.build_linear_model`); this plant is what a user designs
against (python-control ``lqr``, ``place``, loop shaping).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import control
import numpy as np

from .geometry import POSE, build_geometry
from .parameters import CHANNELS, Parameters

N_CH = len(CHANNELS)
WRENCH_INPUTS = {"x": "f_x", "y": "f_y", "z": "f_z", "alpha": "tau_alpha", "beta": "tau_beta",
                 "omega": "tau_omega"}


@dataclass(frozen=True)
class Plant:
    """Plant matrices with signal names; `.ss()` gives the python-control object."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    dofs: tuple[str, ...]
    name: ClassVar[str] = "maglev_plant"

    def ss(self) -> control.StateSpace:
        """python-control StateSpace with named states, inputs and outputs."""
        return control.ss(self.a, self.b, self.c, self.d, states=list(self.states),
                          inputs=list(self.inputs), outputs=list(self.outputs),
                          name=self.name)

    def rows(self, names: list[str]) -> list[int]:
        return [self.outputs.index(n) for n in names]

    def columns(self, names: list[str]) -> list[int]:
        return [self.inputs.index(n) for n in names]


def dof_indices(include_x: bool) -> list[int]:
    """Indices into POSE of the modelled DOF."""
    return list(range(0 if include_x else 1, 6))


def build_plant(p: Parameters, include_x: bool = False) -> Plant:
    """The open-loop plant of parameters `p` (module docstring for its signals)."""
    geo = build_geometry(p)
    idx = dof_indices(include_x)
    n = len(idx)
    h = geo.magnet_map[:, idx]
    hs = geo.sensor_map[:, idx]
    t = p.table
    inertia = np.array([t.mass] * 3 + [t.inertia_x, t.inertia_y, t.inertia_z])[idx]
    minv = 1.0 / inertia
    consts = p.channel_arrays()
    e = p.electronics
    nm = 2 * n
    vs = slice(nm, nm + N_CH)
    cur = slice(nm + N_CH, nm + 2 * N_CH)
    nx = nm + 2 * N_CH
    a = np.zeros((nx, nx))
    a[:n, n:nm] = np.eye(n)
    a[n:nm, :n] = minv[:, None] * (h.T @ (consts["ks"][:, None] * h))
    a[n:nm, cur] = minv[:, None] * (h.T * consts["ki"][None, :])
    a[vs, :n] = (e.sensor_gains / e.sensor_time_constant)[:, None] * hs
    a[vs, vs] = -np.eye(N_CH) / e.sensor_time_constant
    a[cur, cur] = -np.eye(N_CH) / e.amplifier_time_constant

    n_in = N_CH + n + (1 if include_x else 0)
    b = np.zeros((nx, n_in))
    b[cur, :N_CH] = np.eye(N_CH) * e.amplifier_gain / e.amplifier_time_constant
    b[n:nm, N_CH:N_CH + n] = np.diag(minv)
    if include_x:
        motor_wrench = np.zeros(6)
        motor_wrench[0] = 1.0
        motor_wrench[3:] = np.cross(geo.motor_position, [1.0, 0.0, 0.0])
        b[n:nm, -1] = minv * motor_wrench[idx]

    pad = np.zeros((N_CH, nx - n))
    c = np.vstack([
        np.eye(N_CH, nx, nm),  # sensor voltages
        np.eye(n, nx),  # pose
        np.eye(N_CH, nx, nm + N_CH),  # currents
        np.hstack([h, pad]), np.hstack([hs, pad]),
    ])
    d = np.zeros((c.shape[0], n_in))
    dofs = tuple(POSE[j] for j in idx)
    states = dofs + tuple(f"v_{q}" for q in dofs) + tuple(
        f"{ch}.sensor_v" for ch in CHANNELS) + tuple(f"{ch}.current" for ch in CHANNELS)
    inputs = tuple(f"uamp_{ch}" for ch in CHANNELS) + tuple(WRENCH_INPUTS[q] for q in dofs)
    if include_x:
        inputs += ("f_motor",)
    outputs = tuple(f"vs_{ch}" for ch in CHANNELS) + dofs + tuple(
        f"i_{ch}" for ch in CHANNELS) + tuple(f"u_{ch}" for ch in CHANNELS) + tuple(
        f"us_{ch}" for ch in CHANNELS)
    return Plant(a, b, c, d, states, inputs, outputs, dofs)


__all__ = ["WRENCH_INPUTS", "Plant", "build_plant", "dof_indices"]
