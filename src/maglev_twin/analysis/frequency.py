"""Frequency-domain views of the closed loop, for any controller, analog or digital.

- **Loops.** L(jω) of each channel loop (broken at its amplifier input, the others closed:
  :func:`~maglev_twin.analysis.margins.channel_loop`) and, for a modal controller, of each
  mode loop (:func:`~maglev_twin.analysis.margins.mode_loop`); S = 1/(1 + L).
- **Compliance** of each rigid-body DOF: the closed-loop transfer from the external wrench
  on that DOF to its displacement (heave z and lateral y in m/N; roll α, pitch β, yaw ω in
  rad/(N m)), the diagonal of the 5 x 5 compliance matrix.
- **Dynamic stiffness** of each magnet pair, the convention of AMB engineers and ROSS's
  ``MagneticBearingElement``: the restoring force of a pair per displacement u of that pair,
  read by a sensor at the pair (collocated) with every other reading zero,

      K(jω) = k_i A_a A_s G(jω) / ((1 + jω T_s)(1 + jω T_a)) - k_s = k(ω) + jω c(ω),

  k = Re K (N/m), c = Im K / ω (N s/m). G is the controller's own transfer from the pair's
  error voltage to its command (the diagonal element for a MIMO law). The negative
  stiffness -k_s of the bias flux is part of k at every frequency (ROSS: k_eq = k_s + k_i
  k_amp k_sense Re C with its k_s < 0); unlike ROSS the sensor and amplifier lags are in the
  chain (with T_s = T_a = 0 the two agree). The integral action makes c negative and large
  below the integrator corner (K_i/jω is a negative damping term, -k_i A K_i/ω²).

The frequency grid (:func:`frequency_grid`) is a log grid refined around every lightly damped
pole of the systems whose responses are drawn: a lightly damped peak is at most a few ζω wide,
so points are added at a spacing of PEAK_SPACING ζω_n across ±PEAK_HALF_WIDTH ζω_n of its
damped frequency; the log grid alone resolves the broad peaks of well-damped poles. Peaks
reported in numbers are then refined by a bounded search between the grid neighbours.

**Digital controllers** (sample time T, optional one-sample delay; the sampled loop of
:mod:`.linear_model`). The loops are L(z) of the same cuts, on z = e^{jωT}; the grid stops at
the Nyquist frequency π/T (1/(2T) Hz), and its refinement seeds are the sampled loop's poles
mapped by s = ln(z)/T (:func:`~.linear_model.continuous_equivalent`). The two views that
involve the continuous machine are defined by the *fundamental harmonic* of the sampled-data
system, the response a shaker and a lock-in analyser (or an H1 estimate) would measure:

- A force F e^{jωt} on the continuous plant gives, in steady state, samples x(kT) = X e^{jωkT}
  exactly (the loop is T-periodic). Over one sample the plant integrates the sinusoid exactly,
  x_p[k+1] = Φ x_p[k] + Γ_u u[k] + Γ_F(ω) e^{jωkT} with Φ = e^{AT} and Γ_F(ω) =
  (jωI - A)^-1 (e^{jωT} I - Φ) B_F (not the ZOH Γ: the force is not held), so X =
  (e^{jωT} I - A_loop)^-1 [Γ_F; 0] and the command U = u_x X. The held staircase u(t) has the
  fundamental H0(ω) U with the hold's H0(ω) = (1 - e^{-jωT})/(jωT) = e^{-jωT/2} sinc(ωT/2), so
  the displacement's component at ω is exactly (:func:`sampled_compliance`)

      Y(ω) = C_y (jωI - A)^-1 (B_F + B_u H0(ω) U).

  The aliases at ω + 2πm/T (m ≠ 0) that the hold also puts into the displacement are other
  frequencies and not part of the compliance at ω. As T -> 0 this tends to the continuous
  compliance (tested at 1 MHz). The transfer from a ZOH'd force to the sampled displacement
  (the discrete model's own wrench input) was not chosen: a shaker's force is not held, and
  the samples miss what happens between them; the two agree well below Nyquist.
- A pair's stiffness: the collocated sensor sees the pure sinusoid, so its samples are exact
  and unaliased; the chain is A_s/(1 + jωT_s), the controller's discrete G(e^{jωT}), the
  delay e^{-jωT} (if any), the hold's H0(ω), A_a/(1 + jωT_a): K = k_i A_a A_s G(e^{jωT})
  e^{-jωT} H0(ω)/((1 + jωT_s)(1 + jωT_a)) - k_s, the force's fundamental per displacement.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import scipy.linalg
from scipy.optimize import minimize_scalar

from ..controllers.controller import Controller
from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, Parameters
from .linear_model import LinearModel, build_linear_model, continuous_equivalent
from .margins import (
    Margins,
    broken_at,
    channel_cut,
    closed_loop_stable,
    decibels,
    frequency_response,
    loop_margins,
    mode_cut,
)
from .response import RESPONSE_CHUNK, responses

F_MIN_HZ = 0.1
"""Lowest frequency of the default grid (Hz): below the integral corners of the shipped gains."""
F_MAX_HZ = 1e5
"""Highest frequency of the default grid (Hz): above the sensor and amplifier corners."""
PER_DECADE = 100
"""Points per decade of the log grid (relative spacing 2.3 %)."""
ZETA_REFINE = 0.3
"""Poles with damping ratio below this get refinement points (the log grid resolves the peak of
a better damped pole to better than 0.1 %)."""
PEAK_SPACING = 0.05
"""Refinement spacing in units of ζω_n: the grid misses a resonance peak by at most
(PEAK_SPACING/2)²/2 = 3·10⁻⁴ relative."""
PEAK_HALF_WIDTH = 3.0
"""Half-width of the refined window around a damped frequency, in units of ζω_n."""
MIN_RELATIVE_SPACING = 1e-7
"""Floor on the refinement spacing relative to ω (an undamped pole would need none)."""

COMPLIANCE_DOFS: tuple[tuple[str, str, str], ...] = (
    ("heave", "z", "f_z"), ("roll", "alpha", "tau_alpha"), ("pitch", "beta", "tau_beta"),
    ("lateral", "y", "f_y"), ("yaw", "omega", "tau_omega"))
"""(name, pose output, wrench input) of each rigid-body DOF's compliance, MODES order."""
COMPLIANCE_UNITS = {"heave": "m/N", "roll": "rad/(N m)", "pitch": "rad/(N m)",
                    "lateral": "m/N", "yaw": "rad/(N m)"}


def frequency_grid(poles: Sequence[np.ndarray], f_min: float = F_MIN_HZ,
                   f_max: float = F_MAX_HZ, per_decade: int = PER_DECADE) -> np.ndarray:
    """Sorted grid (rad/s): log-spaced from f_min to f_max (Hz) plus, for every complex pole
    with damping ratio below ZETA_REFINE whose damped frequency lies in the range, points
    spaced PEAK_SPACING ζω_n across ±PEAK_HALF_WIDTH ζω_n of it."""
    w_lo, w_hi = 2 * np.pi * f_min, 2 * np.pi * f_max
    n_log = max(2, round(per_decade * np.log10(f_max / f_min)) + 1)
    parts = [np.geomspace(w_lo, w_hi, n_log)]
    lam = np.concatenate([np.ravel(np.asarray(p, complex)) for p in poles]) if poles else []
    steps = np.arange(-PEAK_HALF_WIDTH, PEAK_HALF_WIDTH + 1e-9, PEAK_SPACING)
    for pole in np.unique(np.round(np.asarray(lam, complex), 6)):
        wn, wd = abs(pole), abs(pole.imag)
        if wd == 0 or not w_lo <= wd <= w_hi:
            continue
        zeta = -pole.real / wn
        if zeta >= ZETA_REFINE:
            continue
        width = max(abs(zeta), MIN_RELATIVE_SPACING / PEAK_SPACING) * wn
        pts = wd + width * steps
        parts.append(pts[(pts >= w_lo) & (pts <= w_hi)])
    return np.unique(np.concatenate(parts))


def grid_top_hz(dt: float) -> float:
    """Highest frequency (Hz) of the default grid: F_MAX_HZ, or for a sampled loop (dt > 0,
    s) the Nyquist frequency 1/(2 dt) if that is lower."""
    return F_MAX_HZ if not dt else min(F_MAX_HZ, 0.5 / dt)


def hold_gain(omega: np.ndarray, dt: float) -> np.ndarray:
    """Fundamental gain of a zero-order hold of period dt (s) at ω (rad/s): the component at ω
    of the staircase holding the samples of e^{jωt}, (1 - e^{-jωdt})/(jωdt) = e^{-jωdt/2}
    sinc(ωdt/2) (1 at dt = 0)."""
    x = np.asarray(omega, float) * dt
    return np.exp(-0.5j * x) * np.sinc(x / (2 * np.pi))


def siso_response(sys: control.StateSpace, omega: np.ndarray) -> np.ndarray:
    """Response (complex, len(ω)) of a SISO StateSpace at jω."""
    return frequency_response(sys, omega)


def refine_peak(fn: Callable[[np.ndarray], np.ndarray], omega: np.ndarray,
                values: np.ndarray) -> tuple[float, float]:
    """(peak, ω at the peak) of a positive response magnitude `fn` (vectorised over ω) that
    takes `values` on the grid `omega`: the grid's maximum, refined by a bounded search in
    log ω between its neighbours (xatol 1e-9 in ln ω)."""
    k = int(np.argmax(values))
    lo, hi = np.log(omega[max(k - 1, 0)]), np.log(omega[min(k + 1, omega.size - 1)])
    if hi <= lo:
        return float(values[k]), float(omega[k])
    res = minimize_scalar(lambda x: -float(fn(np.array([np.exp(x)]))[0]), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-9})
    if -res.fun > values[k]:
        return float(-res.fun), float(np.exp(res.x))
    return float(values[k]), float(omega[k])


def compliance_system(model: LinearModel, dof: str) -> control.StateSpace:
    """The closed loop from the wrench on `dof` (a COMPLIANCE_DOFS name) to its displacement
    (for a sampled loop: from the wrench held over each sample to the sampled displacement,
    not the compliance of the views, see :func:`sampled_compliance`)."""
    _, out, inp = next(x for x in COMPLIANCE_DOFS if x[0] == dof)
    j = model.inputs.index(inp)
    i = model.outputs.index(out)
    return control.ss(model.a, model.b[:, [j]], model.c[[i]], model.d[[i]][:, [j]], model.dt)


def pair_stiffness(p: Parameters, controller: Controller, omega: np.ndarray) -> np.ndarray:
    """K(jω) (N/m, complex, shape (6, len(ω))) of each pair, CHANNELS order (module docstring):
    k(ω) = K.real, c(ω) = K.imag / ω. A digital controller's G is its discrete law at
    e^{jωT}, times the delay's e^{-jωT} and the hold's fundamental gain (:func:`hold_gain`)."""
    k = controller.as_statespace()
    dt = float(controller.sample_time) if controller.digital else 0.0
    g = responses(np.asarray(k.A, float).reshape(k.nstates, k.nstates),
                  np.asarray(k.B, float).reshape(k.nstates, 6),
                  np.asarray(k.C, float).reshape(6, k.nstates), np.asarray(k.D, float),
                  omega, dt)
    gd = np.array([g[n, n] for n in range(len(CHANNELS))])
    if dt:
        gd = gd * (hold_gain(omega, dt) * np.exp(-1j * omega * dt * controller.delay))
    e = p.electronics
    consts = p.channel_arrays()
    chain = (e.sensor_gain * e.amplifier_gain
             / ((1 + 1j * omega * e.sensor_time_constant)
                * (1 + 1j * omega * e.amplifier_time_constant)))
    return consts["ki"][:, None] * chain[None, :] * gd - consts["ks"][:, None]


@dataclass(frozen=True)
class Peak:
    """Peak magnitude of a response and where (Hz)."""

    value: float
    frequency_hz: float


@dataclass(frozen=True)
class FrequencyViews:
    """Every frequency view of one closed loop, on one grid.

    omega: grid (rad/s); loops: L(jω) by loop name (channels, then modes for a modal
    controller); margins: loop_margins of each loop; compliance: by DOF name (m/N or
    rad/(N m)); compliance_peaks: refined peak of each; stiffness: K(jω) (N/m) by channel.
    """

    scenario: str
    omega: np.ndarray
    loops: dict[str, np.ndarray]
    margins: dict[str, Margins]
    compliance: dict[str, np.ndarray]
    compliance_peaks: dict[str, Peak]
    stiffness: dict[str, np.ndarray]
    stable: bool
    loop: str = "continuous-time loop"
    """Which loop (:func:`~.linear_model.loop_description`)."""
    dt: float = 0.0
    """0, or the sample time T (s) of a digital loop (the grid then ends at π/T)."""
    delay: bool = False
    """A digital loop's one-sample computation delay."""

    @property
    def nyquist_hz(self) -> float | None:
        """1/(2T) (Hz) of a digital loop, None for a continuous one."""
        return 0.5 / self.dt if self.dt else None

    @property
    def sensitivity(self) -> dict[str, np.ndarray]:
        """|S(jω)| of each loop, S = 1/(1 + L)."""
        return {k: 1.0 / np.abs(1.0 + v) for k, v in self.loops.items()}

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: frequencies in Hz; L as Re/Im, |L| dB and phase (deg); |S|; compliance
        magnitude and phase; stiffness k (N/m) and damping c (N s/m); the peaks and margins."""
        f = self.omega / (2 * np.pi)

        def num(x: np.ndarray) -> list[float]:
            return [float(v) for v in x]

        loops = {}
        for name, lw in self.loops.items():
            loops[name] = {"re": num(lw.real), "im": num(lw.imag),
                           "magnitude_db": num(decibels(lw)),
                           "phase_deg": num(np.degrees(np.unwrap(np.angle(lw)))),
                           "sensitivity": num(1.0 / np.abs(1.0 + lw)),
                           "margins": self.margins[name].as_dict()}
        compliance = {name: {"unit": COMPLIANCE_UNITS[name], "magnitude": num(np.abs(h)),
                             "phase_deg": num(np.degrees(np.angle(h))),
                             "peak": self.compliance_peaks[name].value,
                             "peak_frequency_hz": self.compliance_peaks[name].frequency_hz}
                      for name, h in self.compliance.items()}
        stiffness = {ch: {"k_n_per_m": num(kw.real), "c_ns_per_m": num(kw.imag / self.omega)}
                     for ch, kw in self.stiffness.items()}
        return {"scenario": self.scenario, "stable": self.stable, "loop": self.loop,
                "sample_time_s": self.dt or None, "nyquist_hz": self.nyquist_hz,
                "frequency_hz": num(f),
                "loops": loops, "compliance": compliance, "stiffness": stiffness}


def named_cuts(model: LinearModel) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(inject, command) of each channel loop's cut and, for a modal controller, of each mode
    loop's, by name (margins.channel_cut, margins.mode_cut)."""
    cuts = {ch: channel_cut(model, k) for k, ch in enumerate(CHANNELS)}
    if model.controller.modal is not None:
        cuts.update({m: mode_cut(model, k) for k, m in enumerate(MODES)})
    return cuts


def named_loops(model: LinearModel) -> dict[str, control.StateSpace]:
    """L(s) of each channel loop and, for a modal controller, of each mode loop, by name."""
    return {name: broken_at(model, *cut) for name, cut in named_cuts(model).items()}


def loop_poles(model: LinearModel, loops: dict[str, control.StateSpace]) -> list[np.ndarray]:
    """Poles (1/s) of the closed loop, of each broken loop and of the controller (the grid's
    seeds); a sampled loop's z mapped by ln(z)/T (the z ~ 0 dropped)."""
    ctl = model.controller.as_statespace()
    poles = [np.linalg.eigvals(model.a), *(np.linalg.eigvals(s.A) for s in loops.values()),
             np.linalg.eigvals(np.asarray(ctl.A, float).reshape(ctl.nstates, ctl.nstates))
             if ctl.nstates else np.zeros(0)]
    if model.discrete:
        poles = [continuous_equivalent(z, model.dt)[0] for z in poles]
    return poles


def view_grid(model: LinearModel, loops: dict[str, control.StateSpace]) -> np.ndarray:
    """The default grid (rad/s) of `model`'s views: :func:`frequency_grid` of its loop_poles,
    up to grid_top_hz (a sampled loop's Nyquist frequency)."""
    return frequency_grid(loop_poles(model, loops), f_max=grid_top_hz(model.dt))


def sampled_compliance(model: LinearModel, omega: np.ndarray,
                       dofs: Sequence[int] | None = None) -> np.ndarray:
    """Compliance (m/N or rad/(N m)) of each DOF of a sampled loop at ω (rad/s), shape
    (len(dofs), len(ω)); dofs: COMPLIANCE_DOFS indices (default all, in that order): the
    fundamental harmonic of the continuous displacement per sinusoidal force on the
    continuous plant (module docstring), by direct solves, RESPONSE_CHUNK frequencies at a
    time."""
    plant, t = model.plant, model.dt
    if plant is None:
        raise ValueError("sampled_compliance: needs a sampled loop (model.dt > 0)")
    picked = [COMPLIANCE_DOFS[k] for k in (range(len(COMPLIANCE_DOFS)) if dofs is None
                                           else dofs)]
    n_pl, n = plant.a.shape[0], model.a.shape[0]
    b_f = plant.b[:, plant.columns([inp for _, _, inp in picked])]
    b_u = plant.b[:, plant.columns([f"uamp_{ch}" for ch in CHANNELS])]
    c_y = plant.c[plant.rows([out for _, out, _ in picked])]
    u_x = model.c[[model.outputs.index(f"uout_{ch}") for ch in CHANNELS]]
    phi_bf = scipy.linalg.expm(plant.a * t) @ b_f
    n_f = b_f.shape[1]
    out = np.empty((n_f, omega.size), complex)
    for start in range(0, omega.size, RESPONSE_CHUNK):
        w = omega[start:start + RESPONSE_CHUNK]
        z = np.exp(1j * w * t)[:, None, None]
        # one solve with (jωI - A) for the force's and the commands' continuous paths and
        # for Γ_F(ω) = (jωI - A)^-1 (z I - Φ) B_F
        shape = (w.size, n_pl)
        rhs = np.concatenate([np.broadcast_to(b_f, (*shape, n_f)), z * b_f - phi_bf,
                              np.broadcast_to(b_u, (*shape, b_u.shape[1]))], axis=2)
        res = np.linalg.solve(1j * w[:, None, None] * np.eye(n_pl) - plant.a, rhs)
        gamma = np.zeros((w.size, n, n_f), complex)
        gamma[:, :n_pl] = res[:, :, n_f:2 * n_f]
        x = np.linalg.solve(z * np.eye(n) - model.a, gamma)  # the samples' amplitude X
        u = np.einsum("ij,wjk->wik", u_x, x) * hold_gain(w, t)[:, None, None]
        path = res[:, :, :n_f] + np.einsum("wij,wjk->wik", res[:, :, 2 * n_f:], u)
        out[:, start:start + w.size] = np.einsum("ij,wjk->wik", c_y, path).diagonal(
            axis1=1, axis2=2).T
    return out


def compliances(model: LinearModel, omega: np.ndarray
                ) -> tuple[dict[str, np.ndarray], dict[str, Peak]]:
    """Compliance of each DOF on `omega` (rad/s), and its peak refined off the grid: that of
    compliance_system for a continuous loop, sampled_compliance for a sampled one."""
    fns: list[Callable[[np.ndarray], np.ndarray]]
    if model.discrete:
        fns = [lambda w, r=row: sampled_compliance(model, w, [r])[0]
               for row in range(len(COMPLIANCE_DOFS))]
        h = sampled_compliance(model, omega)
    else:
        systems = [compliance_system(model, dof) for dof, _, _ in COMPLIANCE_DOFS]
        fns = [lambda w, s=s: siso_response(s, w) for s in systems]
        h = np.array([fn(omega) for fn in fns])
    comp, peaks = {}, {}
    for row, (dof, _, _) in enumerate(COMPLIANCE_DOFS):
        comp[dof] = h[row]
        value, w = refine_peak(lambda w, f=fns[row]: np.abs(f(w)), omega, np.abs(h[row]))
        peaks[dof] = Peak(value, w / (2 * np.pi))
    return comp, peaks


def frequency_views(p: Parameters, controller: Controller, name: str = "",
                    omega: np.ndarray | None = None) -> FrequencyViews:
    """All views of parameters `p` with `controller`, on `omega` (rad/s; default: the
    adaptive grid of this loop's poles)."""
    model = build_linear_model(p, controller=controller)
    loops = named_loops(model)
    if omega is None:
        omega = view_grid(model, loops)
    stable = closed_loop_stable(model)
    lw = {k: siso_response(s, omega) for k, s in loops.items()}
    margins = {k: loop_margins(s, k, closed_loop_stable=stable) for k, s in loops.items()}
    comp, peaks = compliances(model, omega)
    kw = pair_stiffness(p, controller, omega)
    stiffness = {ch: kw[n] for n, ch in enumerate(CHANNELS)}
    return FrequencyViews(name, omega, lw, margins, comp, peaks, stiffness, stable,
                          model.describe(), model.dt, controller.delay)


__all__ = ["COMPLIANCE_DOFS", "COMPLIANCE_UNITS", "FrequencyViews", "Peak", "compliance_system",
           "compliances", "frequency_grid", "frequency_views", "grid_top_hz", "hold_gain",
           "named_cuts", "named_loops", "pair_stiffness", "refine_peak", "sampled_compliance",
           "siso_response", "view_grid"]
