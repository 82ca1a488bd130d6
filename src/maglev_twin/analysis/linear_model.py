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
``derivative filter``, ``controller``, ``delay``) and the channel or mode it belongs to (or
None), which the mode table uses to name the modes.

**Digital controllers.** For a controller with a sample time T the loop is the discrete-time
one the twin runs, x[k+1] = A x[k] + B w[k] at the sample instants t_k = k T (``dt = T``): the
analog plant (mechanics, sensor and amplifier lags) discretised exactly by zero-order hold over
T (the held controller output drives the amplifiers; wrench and reference inputs are held over
the sample too), the controller sampling the sensor voltages at t_k with the matrices the twin
runs (:meth:`Controller.discretised`), and with ``delay`` one state ``<ch>.delay`` per output
holding the previous sample's command (the computation delay). ``uout_<ch>`` is the command
applied to the amplifier over [t_k, t_k+1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import control
import numpy as np
import scipy.linalg

from ..controllers.controller import Controller, pid_from_parameters
from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, ParameterError, Parameters
from ..model.plant import Plant, build_plant, dof_indices

N_CH = len(CHANNELS)
_KIND_OF_SUFFIX = {"integral": "integrator", "dfilter": "derivative filter"}

__all__ = ["LinearModel", "build_linear_model", "continuous_equivalent", "dof_indices",
           "loop_description", "loop_eigenvalues", "structural_zero_count"]
Z_FLOOR = 1e-12
"""Discrete eigenvalues with |z| below this (the computation delay's z = 0, or lags 28 times
faster than the sample rate) have no meaningful continuous equivalent log(z)/T: dropped."""


@dataclass(frozen=True)
class LinearModel(Plant):
    """Matrices and signal names of the closed loop; `.ss()` gives a python-control object."""

    state_kinds: tuple[str, ...]
    state_keys: tuple[str | None, ...]
    controller: Controller
    b_amp: np.ndarray
    """(n, 6): where a voltage added at each amplifier input enters the closed loop (digital:
    held over the sample)."""
    dt: float = 0.0
    """0 for the continuous loop; the sample time T (s) of a digital controller's loop."""
    b_out: np.ndarray | None = None
    """(n, 6): where a voltage added at each controller output, before the computation delay,
    enters (None: at the amplifier input, b_amp)."""
    plant: Plant | None = None
    """The continuous-time plant a digital loop samples (None for the continuous loop, whose
    plant is part of a): the intersample views (compliance) need it."""
    name: ClassVar[str] = "maglev_table"

    @property
    def discrete(self) -> bool:
        return self.dt > 0

    @property
    def b_command(self) -> np.ndarray:
        """b_out if the loop has a computation delay, else b_amp."""
        return self.b_amp if self.b_out is None else self.b_out

    def ss(self) -> control.StateSpace:
        """python-control StateSpace with named signals (discrete with dt = T if digital)."""
        return control.ss(self.a, self.b, self.c, self.d, self.dt, states=list(self.states),
                          inputs=list(self.inputs), outputs=list(self.outputs),
                          name=self.name)

    def describe(self) -> str:
        """What loop this is, in words (:func:`loop_description`)."""
        return loop_description(self.controller)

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


def loop_description(ctl: Controller | None) -> str:
    """'continuous-time loop' (analog controller, or None: the analog PID), or e.g.
    'discrete-time loop at 20 kHz, zoh, delay 1 sample' (digital)."""
    if ctl is None or not ctl.digital:
        return "continuous-time loop"
    delay = "delay 1 sample" if ctl.delay else "no delay"
    return (f"discrete-time loop at {_rate(1.0 / ctl.sample_time)}, {ctl.discretisation}, "
            f"{delay}")


def _rate(hz: float) -> str:
    """A sample rate for people: '20 kHz', '250 kHz', '1.5 MHz'."""
    for scale, unit in ((1e6, "MHz"), (1e3, "kHz")):
        if hz >= scale:
            return f"{hz / scale:.4g} {unit}"
    return f"{hz:.4g} Hz"


def _controller_matrices(ctl: Controller) -> tuple[np.ndarray, ...]:
    """(A, B, C, D) of the whole law as float arrays (discrete at T if digital)."""
    k = ctl.as_statespace()
    return (np.asarray(k.A, dtype=float).reshape(k.nstates, k.nstates),
            np.asarray(k.B, dtype=float).reshape(k.nstates, N_CH),
            np.asarray(k.C, dtype=float).reshape(N_CH, k.nstates),
            np.asarray(k.D, dtype=float).reshape(N_CH, N_CH))


def _plant_kinds(plant: Plant) -> tuple[list[str], list[str | None]]:
    """Kind and channel of each plant state."""
    kinds, keys = [], []
    for s in plant.states:
        owner, _, suffix = s.partition(".")
        if suffix == "sensor_v":
            kinds.append("sensor lag")
            keys.append(owner)
        elif suffix == "current":
            kinds.append("amplifier")
            keys.append(owner)
        else:
            kinds.append("mechanical")
            keys.append(None)
    return kinds, keys


MAX_GROWTH_PER_SAMPLE = 15.0
"""Largest p T (p the open-loop plant's most unstable pole) the sampled loop is built for:
e^15 = 3e6 per sample. The transition matrix's growth costs the loop's frequency responses
their digits: measured on gain set B's channel loop against 30-digit solves (zoh, with and
without the delay; Tustin loses fewer), 9e-10 relative at p T = 5.9, 9e-8 at 11.8, 1.1e-6 at
14.8, 4e-5 at 17.7 and 1.5e-2 at 30 (a 1 s sample: e^590, inf at 10 s)."""


def zoh(a: np.ndarray, b: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation (e^{a t}, int_0^t e^{a s} ds b) of dx/dt = a x + b w."""
    n, m = a.shape[0], b.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a * t
    block[:n, n:] = b * t
    phi = scipy.linalg.expm(block)
    return phi[:n, :n], phi[:n, n:]


def _close_loop_discrete(plant: Plant, ctl: Controller) -> LinearModel:
    """The sampled loop of a digital controller at its sample time (module docstring).

    x = [plant, controller, (delay)]; e[k] = U_r - v_s(t_k), y[k] = C_k x_k + D_k e[k],
    x_k <- A_k x_k + B_k e[k]; the amplifiers get u[k] = y[k], or with the delay u[k] = h[k],
    h <- y[k]; the plant advances by its exact ZOH transition over T with u[k] held.
    """
    t = float(ctl.sample_time)
    growth = float(np.linalg.eigvals(plant.a).real.max()) * t
    if growth > MAX_GROWTH_PER_SAMPLE:
        raise ParameterError(
            f"controller.sample_time: {t:g} s is too long for the sampled-loop analysis: the "
            f"open-loop table's unstable pole ({growth / t:.4g} 1/s) grows by e^{growth:.5g} "
            f"over a sample (at most e^{MAX_GROWTH_PER_SAMPLE:g}, T <= "
            f"{MAX_GROWTH_PER_SAMPLE * t / growth:.6g} s here); no loop sampled this slowly "
            f"holds the table")
    ak, bk, ck, dk = _controller_matrices(ctl)
    npl, nk = plant.a.shape[0], ak.shape[0]
    phi, gam = zoh(plant.a, plant.b, t)
    vs = plant.c[plant.rows([f"vs_{ch}" for ch in CHANNELS])]
    amp = plant.columns([f"uamp_{ch}" for ch in CHANNELS])
    wrench_cols = [j for j, name in enumerate(plant.inputs) if not name.startswith("uamp_")]
    motor = [j for j in wrench_cols if plant.inputs[j] == "f_motor"]
    order = [j for j in wrench_cols if j not in motor]
    gu = gam[:, amp]
    nd = N_CH if ctl.delay else 0
    n = npl + nk + nd
    p_, k_, h_ = slice(0, npl), slice(npl, npl + nk), slice(npl + nk, n)
    y_x = np.zeros((N_CH, n))  # controller output y[k] = y_x x + D_k ref
    y_x[:, p_] = -dk @ vs
    y_x[:, k_] = ck
    u_x = np.zeros((N_CH, n))  # command applied over the sample
    if ctl.delay:
        u_x[:, h_] = np.eye(N_CH)
    else:
        u_x[:] = y_x
    a = np.zeros((n, n))
    a[p_, p_] = phi
    a[p_] += gu @ u_x
    a[k_, p_] = -bk @ vs
    a[k_, k_] = ak
    n_in = len(wrench_cols) + N_CH
    b = np.zeros((n, n_in))
    b[p_, :len(order)] = gam[:, order]
    refs = slice(len(order), len(order) + N_CH)
    b[k_, refs] = bk
    if ctl.delay:
        a[h_] = y_x
        b[h_, refs] = dk
    else:
        b[p_, refs] = gu @ dk
    if motor:
        b[p_, -1] = gam[:, motor[0]]
    dofs = plant.dofs
    keep = [*dofs, *(f"u_{ch}" for ch in CHANNELS), *(f"us_{ch}" for ch in CHANNELS),
            *(f"i_{ch}" for ch in CHANNELS)]
    c = np.vstack([np.hstack([plant.c[plant.rows(keep)], np.zeros((len(keep), n - npl))]),
                   u_x])
    d = np.zeros((c.shape[0], n_in))
    if not ctl.delay:
        d[-N_CH:, refs] = dk
    inputs = (*[plant.inputs[j] for j in order], *(f"ref_{ch}" for ch in CHANNELS),
              *(["f_motor"] if motor else []))
    outputs = (*keep, *(f"uout_{ch}" for ch in CHANNELS))
    names, kinds, keys = _controller_states(ctl)
    plant_kinds, plant_keys = _plant_kinds(plant)
    delay_names = [f"{ch}.delay" for ch in CHANNELS] if ctl.delay else []
    b_amp = np.zeros((n, N_CH))
    b_amp[p_] = gu
    b_out = None
    if ctl.delay:
        b_out = np.zeros((n, N_CH))
        b_out[h_] = np.eye(N_CH)
    return LinearModel(a, b, c, d, (*plant.states, *names, *delay_names), inputs, outputs,
                       dofs, (*plant_kinds, *kinds, *(["delay"] * nd)),
                       (*plant_keys, *keys, *(CHANNELS if nd else ())), ctl, b_amp, t, b_out,
                       plant)


def close_loop(plant: Plant, ctl: Controller) -> LinearModel:
    """The plant with `ctl` in the loop, e = U_r - v_s, u_amp = U_out (closed form); for a
    digital controller the sampled loop at its sample time (module docstring)."""
    if ctl.digital:
        return _close_loop_discrete(plant, ctl)
    ak, bk, ck, dk = _controller_matrices(ctl)
    npl, nk = plant.a.shape[0], ak.shape[0]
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
    plant_kinds, plant_keys = _plant_kinds(plant)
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
    modal controller). Counted as the eigenvalues that are zero (z = 1 for a discrete loop)
    to round-off and in which the mechanical states take no part (participation factors).

    "Zero to round-off": |lambda| <= n kappa eps ||A_b||, with A_b the balanced loop matrix
    (n states), kappa the eigenvalue's condition number there and eps the double precision:
    the first-order bound on how far a computed eigenvalue lies from the exact one. Measured
    on the shipped scenarios, the structural zeros sit at 0.001-1 of that bound (a double
    integrator's force fight, a defective pair, at 0.01) and every other eigenvalue at 15 or
    more of it. A tolerance on |lambda| alone (it was 1e-6 of the square root of the loop's
    largest |lambda|, 6e-4 1/s for Table 1) also took slow modes of a controller with a
    double integrator for structural zeros, growing ones included (+5e-4 1/s).
    """
    with np.errstate(invalid="ignore"):  # scipy casts its unused permutation to int: a
        # warning once the scales reach 2^+-300 (gains near 1e-300), the scales still right
        balanced, _ = scipy.linalg.matrix_balance(model.a, permute=False)
    lam, w, v = scipy.linalg.eig(balanced, left=True, right=True)
    n = lam.size
    kappa = (np.linalg.norm(w, axis=0) * np.linalg.norm(v, axis=0)
             / np.maximum(np.abs(np.sum(w.conj() * v, axis=0)), np.finfo(float).tiny))
    bound = n * kappa * np.finfo(float).eps * np.linalg.norm(balanced, 2)
    near = np.flatnonzero(np.abs(lam - (1.0 if model.discrete else 0.0)) <= bound)
    if near.size == 0:
        return 0
    mech = np.array([k == "mechanical" for k in model.state_kinds])
    part = np.abs(v[:, near] * w[:, near].conj())  # invariant under the balancing
    part /= part.sum(axis=0, keepdims=True)
    return int(np.sum(part[mech].sum(axis=0) < 1e-6))


def continuous_equivalent(z: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """s = log(z)/dt (1/s) of discrete eigenvalues z at sample time dt (s), and the mask of the
    z kept (|z| > Z_FLOOR; the others are dropped from s)."""
    z = np.asarray(z).astype(complex)
    keep = np.abs(z) > Z_FLOOR
    return np.log(z[keep]) / dt, keep


def loop_eigenvalues(model: LinearModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (1/s) of the loop with left and right eigenvectors (columns).

    Continuous loop: those of A. Discrete loop: the continuous equivalents s = log(z)/T, the
    z ~ 0 dropped (with their vectors); a structural z = 1 is s = 0.
    """
    lam, w, v = scipy.linalg.eig(model.a, left=True, right=True)
    if model.discrete:
        lam, keep = continuous_equivalent(lam, model.dt)
        w, v = w[:, keep], v[:, keep]
    return lam, w, v
