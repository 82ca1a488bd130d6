"""Frequency-domain views of the closed loop, for any (analog) controller.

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
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
from scipy.optimize import minimize_scalar

from ..controllers.controller import Controller
from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, Parameters
from .linear_model import LinearModel, build_linear_model
from .margins import (
    Margins,
    broken_at,
    channel_cut,
    closed_loop_stable,
    frequency_response,
    loop_margins,
    mode_cut,
    responses,
)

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
    """The closed loop from the wrench on `dof` (a COMPLIANCE_DOFS name) to its displacement."""
    _, out, inp = next(x for x in COMPLIANCE_DOFS if x[0] == dof)
    j = model.inputs.index(inp)
    i = model.outputs.index(out)
    return control.ss(model.a, model.b[:, [j]], model.c[[i]], model.d[[i]][:, [j]])


def pair_stiffness(p: Parameters, controller: Controller, omega: np.ndarray) -> np.ndarray:
    """K(jω) (N/m, complex, shape (6, len(ω))) of each pair, CHANNELS order (module docstring):
    k(ω) = K.real, c(ω) = K.imag / ω."""
    k = controller.as_statespace()
    g = responses(np.asarray(k.A, float).reshape(k.nstates, k.nstates),
                  np.asarray(k.B, float).reshape(k.nstates, 6),
                  np.asarray(k.C, float).reshape(6, k.nstates), np.asarray(k.D, float),
                  omega)
    gd = np.array([g[n, n] for n in range(len(CHANNELS))])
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
                           "magnitude_db": num(20 * np.log10(np.abs(lw))),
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
        return {"scenario": self.scenario, "stable": self.stable, "frequency_hz": num(f),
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
    """Poles of the closed loop, of each broken loop and of the controller (the grid's seeds)."""
    ctl = model.controller.as_statespace()
    return [np.linalg.eigvals(model.a), *(np.linalg.eigvals(s.A) for s in loops.values()),
            np.linalg.eigvals(np.asarray(ctl.A, float).reshape(ctl.nstates, ctl.nstates))
            if ctl.nstates else np.zeros(0)]


def compliances(model: LinearModel, omega: np.ndarray
                ) -> tuple[dict[str, np.ndarray], dict[str, Peak]]:
    """Compliance of each DOF on `omega` (rad/s), and its peak refined off the grid."""
    comp, peaks = {}, {}
    for dof, _, _ in COMPLIANCE_DOFS:
        sys = compliance_system(model, dof)
        h = siso_response(sys, omega)
        comp[dof] = h
        value, w = refine_peak(lambda w, s=sys: np.abs(siso_response(s, w)), omega, np.abs(h))
        peaks[dof] = Peak(value, w / (2 * np.pi))
    return comp, peaks


def frequency_views(p: Parameters, controller: Controller, name: str = "",
                    omega: np.ndarray | None = None) -> FrequencyViews:
    """All views of parameters `p` with `controller`, on `omega` (rad/s; default: the
    adaptive grid of this loop's poles)."""
    model = build_linear_model(p, controller=controller)
    loops = named_loops(model)
    poles = loop_poles(model, loops)
    if omega is None:
        omega = frequency_grid(poles)
    stable = closed_loop_stable(model)
    lw = {k: siso_response(s, omega) for k, s in loops.items()}
    margins = {k: loop_margins(s, k, closed_loop_stable=stable) for k, s in loops.items()}
    comp, peaks = compliances(model, omega)
    kw = pair_stiffness(p, controller, omega)
    stiffness = {ch: kw[n] for n, ch in enumerate(CHANNELS)}
    return FrequencyViews(name, omega, lw, margins, comp, peaks, stiffness, stable)


__all__ = ["COMPLIANCE_DOFS", "COMPLIANCE_UNITS", "FrequencyViews", "Peak", "compliance_system",
           "compliances",
           "frequency_grid", "frequency_views", "named_cuts", "named_loops", "pair_stiffness",
           "refine_peak", "siso_response"]
