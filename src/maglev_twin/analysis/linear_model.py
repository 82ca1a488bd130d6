"""The closed loop about the levitated equilibrium: the open-loop plant with any controller.

The plant (:mod:`maglev_twin.model.plant`) is interconnected with a
:class:`~maglev_twin.controllers.Controller` by e = U_r - v_s (the sensor voltages) and
u_amp = U_out. States: the plant's (pose, rates, ``<ch>.sensor_v``, ``<ch>.current``), then the
controller's in block order (``<ch>.integral``, ``<ch>.dfilter`` for the PID). Inputs: the
external wrench on each modelled DOF, the six reference voltages ``ref_<ch>`` (V), and with x
the motor force ``f_motor`` (N). Outputs: pose, ``u_<ch>``, ``us_<ch>`` (m), ``i_<ch>`` (A),
``uout_<ch>`` (V). This is python-control's ``interconnect`` of the two systems with those
names, assembled in closed form (a test checks the two agree).

Each state also carries a kind (``mechanical``, ``sensor lag``, ``amplifier``, ``integrator``,
``derivative filter``, ``controller``) and the channel or mode it belongs to (or None), which the
mode table uses to name the modes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.linalg

from ..controllers.controller import Controller, pid_from_parameters
from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, ParameterError, Parameters
from ..model.plant import Plant, build_plant, dof_indices

N_CH = len(CHANNELS)
_KIND_OF_SUFFIX = {"integral": "integrator", "dfilter": "derivative filter"}

__all__ = ["LinearModel", "build_linear_model", "dof_indices", "structural_zero_count"]


@dataclass(frozen=True)
class LinearModel(Plant):
    """Matrices and signal names of the closed loop; `.ss()` gives a python-control object."""

    state_kinds: tuple[str, ...]
    state_keys: tuple[str | None, ...]
    controller: Controller
    b_amp: np.ndarray
    """(n, 6): where a voltage added at each amplifier input enters the closed loop."""
    name: ClassVar[str] = "maglev_table"

    def state_index(self, name: str) -> int:
        return self.states.index(name)

    def output_row(self, name: str) -> np.ndarray:
        return self.c[self.outputs.index(name)]


def _controller_states(ctl: Controller) -> tuple[list[str], list[str], list[str | None]]:
    """Names, kinds and channel/mode keys of the controller's stacked states."""
    names, kinds, keys = [], [], []
    for blk in ctl.blocks:
        for label in blk.system.state_labels:
            owner, _, suffix = label.partition(".")
            key = owner if owner in CHANNELS or owner in MODES else None
            if suffix in _KIND_OF_SUFFIX:
                kind = _KIND_OF_SUFFIX[suffix]
            elif suffix.startswith("int"):
                kind = "integrator"
            else:
                kind = "controller"
            names.append(label)
            kinds.append(kind)
            keys.append(key)
    return names, kinds, keys


def close_loop(plant: Plant, ctl: Controller) -> LinearModel:
    """The plant with `ctl` in the loop, e = U_r - v_s, u_amp = U_out (closed form)."""
    if ctl.digital:
        raise ParameterError("linear model: a digital controller needs the discrete-time "
                             "analysis (not available for this command yet)")
    k = ctl.as_statespace()
    ak, bk, ck, dk = (np.asarray(m, dtype=float) for m in (k.A, k.B, k.C, k.D))
    ak = ak.reshape(k.nstates, k.nstates)
    bk = bk.reshape(k.nstates, N_CH)
    ck = ck.reshape(N_CH, k.nstates)
    npl, nk = plant.a.shape[0], k.nstates
    vs = plant.c[plant.rows([f"vs_{ch}" for ch in CHANNELS])]  # (6, npl)
    bu = plant.b[:, plant.columns([f"uamp_{ch}" for ch in CHANNELS])]
    wrench_cols = [j for j, name in enumerate(plant.inputs) if not name.startswith("uamp_")]
    bw = plant.b[:, wrench_cols]
    a = np.zeros((npl + nk, npl + nk))
    a[:npl, :npl] = plant.a - bu @ dk @ vs
    a[:npl, npl:] = bu @ ck
    a[npl:, :npl] = -bk @ vs
    a[npl:, npl:] = ak
    n_w = len(wrench_cols)
    wrench_names = [plant.inputs[j] for j in wrench_cols]
    motor = [j for j, nm in enumerate(wrench_names) if nm == "f_motor"]
    order = [j for j in range(n_w) if j not in motor]
    b = np.zeros((npl + nk, n_w + N_CH))
    b[:npl, :len(order)] = bw[:, order]
    b[:npl, len(order):len(order) + N_CH] = bu @ dk
    b[npl:, len(order):len(order) + N_CH] = bk
    if motor:
        b[:npl, -1] = bw[:, motor[0]]
    dofs = plant.dofs
    keep = [*dofs, *(f"u_{ch}" for ch in CHANNELS), *(f"us_{ch}" for ch in CHANNELS),
            *(f"i_{ch}" for ch in CHANNELS)]
    c_pl = plant.c[plant.rows(keep)]
    c = np.vstack([np.hstack([c_pl, np.zeros((len(keep), nk))]),
                   np.hstack([-dk @ vs, ck])])
    d = np.zeros((c.shape[0], b.shape[1]))
    d[-N_CH:, len(order):len(order) + N_CH] = dk
    inputs = (*[wrench_names[j] for j in order], *(f"ref_{ch}" for ch in CHANNELS),
              *(["f_motor"] if motor else []))
    outputs = (*keep, *(f"uout_{ch}" for ch in CHANNELS))
    names, kinds, keys = _controller_states(ctl)
    plant_kinds, plant_keys = [], []
    for s in plant.states:
        owner, _, suffix = s.partition(".")
        if suffix == "sensor_v":
            plant_kinds.append("sensor lag")
            plant_keys.append(owner)
        elif suffix == "current":
            plant_kinds.append("amplifier")
            plant_keys.append(owner)
        else:
            plant_kinds.append("mechanical")
            plant_keys.append(None)
    b_amp = np.vstack([bu, np.zeros((nk, N_CH))])
    return LinearModel(a, b, c, d, (*plant.states, *names), inputs, outputs, dofs,
                       (*plant_kinds, *kinds), (*plant_keys, *keys), ctl, b_amp)


def build_linear_model(p: Parameters, include_x: bool = False,
                       controller: Controller | None = None) -> LinearModel:
    """Closed loop of parameters `p` with `controller` (default: the PID of p.control)."""
    ctl = pid_from_parameters(p) if controller is None else controller
    return close_loop(build_plant(p, include_x), ctl)


def structural_zero_count(model: LinearModel) -> int:
    """How many exact zero eigenvalues the loop has by construction, not by instability.

    These are the integrators' force-fight directions: integrating controller states whose
    combined command makes no wrench and that no sensor sees (for the decentralised PID with
    integral action on all four vertical channels, the warp z1 - z2 - z3 + z4; none for a
    modal controller). Counted as the zero eigenvalues (|lambda| below 1e-6 of the loop's
    scale) in which the mechanical states take no part (participation factors).
    """
    lam, w, v = scipy.linalg.eig(model.a, left=True, right=True)
    scale = max(1.0, float(np.abs(lam).max())) ** 0.5
    near = np.flatnonzero(np.abs(lam) < 1e-6 * scale)
    if near.size == 0:
        return 0
    mech = np.array([k == "mechanical" for k in model.state_kinds])
    part = np.abs(v[:, near] * w[:, near].conj())
    part /= part.sum(axis=0, keepdims=True)
    return int(np.sum(part[mech].sum(axis=0) < 1e-6))
