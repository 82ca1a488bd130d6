"""Loop-at-a-time margins of the six channels, and their ISO 14839-3 sensitivity zones.

Each channel's loop is broken at its amplifier input (the controller output U_out, V) with the
other five channels closed. The injected voltage w drives that amplifier and the controller
computes y from the sensors; the loop transfer is L(s) = -y/w, so the closed loop is 1 + L = 0
and the sensitivity S = 1/(1 + L) is the transfer from a voltage added at the amplifier input
to the total amplifier input. This works for any controller (a MIMO law's other outputs stay
connected). For a modal controller each mode loop is broken the same way at its mode command
(between the mode's law and the magnet map). Gain margins are the factors on L at its phase
crossovers: the open loop has the magnets' unstable poles, so the loop is stable for a gain
*window*, (gm_low, gm_high) with gm_low < 1 < gm_high. Phase margin: 180 deg + angle L at the gain
crossovers (the smallest). Peak sensitivity Ms = max over frequency of |S(j omega)|.

Zones of ISO 14839-3:2006 (Mechanical vibration - Vibration of rotating machinery equipped
with active magnetic bearings - Part 3: Evaluation of stability), by the peak of the
sensitivity function: A below 3 (9.5 dB), B below 4 (12 dB), C below 5 (14 dB), D otherwise.
The limits are taken as the standard states them (ISO_ZONE_LIMITS); they are applied here to
a magnetically levitated table, which the standard (written for rotor bearings) does not
cover.

A digital controller's loop is discrete-time (sample time T, see :mod:`.linear_model`): the
loops are broken at the same places, L(z) is a discrete StateSpace (``dt = T``), evaluated on
the unit circle z = e^{j omega T} from the grid's lowest frequency up to the Nyquist frequency
pi/T (where L is real, so a negative L there is a phase crossover), and a loop is stable when
every |z| < 1. With a computation delay the mode loops are broken before it (at the mode
command); for a channel the delay is in series with the loop, so L is the same either side.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import control
import numpy as np
from scipy.optimize import minimize_scalar

from ..controllers.controller import Controller
from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, Parameters
from .linear_model import LinearModel, build_linear_model, structural_zero_count
from .modes import spectral_abscissa
from .response import FrequencyResponse

ISO_ZONE_LIMITS: tuple[tuple[float, str], ...] = ((3.0, "A"), (4.0, "B"), (5.0, "C"))
"""ISO 14839-3:2006 peak-sensitivity limits: zone A below 3 (9.5 dB), B below 4 (12 dB),
C below 5 (14 dB), otherwise D."""
OMEGA = 2 * np.pi * np.geomspace(1.0, 1e6, 3000)
"""Frequency grid (rad/s), 1 Hz to 1 MHz, refined locally around the sensitivity peak."""


def iso_zone(ms: float) -> str:
    """ISO 14839-3 zone of a peak sensitivity Ms (absolute, not dB)."""
    if not np.isfinite(ms):
        return "D"
    for limit, zone in ISO_ZONE_LIMITS:
        if ms < limit:
            return zone
    return "D"


@dataclass(frozen=True)
class Margins:
    """Margins of one loop (gains absolute, phase deg, frequencies Hz)."""

    channel: str
    gm_high: float  # factor on L that destabilises upwards (inf if none)
    gm_low: float  # factor below which it destabilises (0 if none)
    pm_deg: float
    pm_frequency_hz: float
    ms: float
    ms_db: float
    ms_frequency_hz: float
    zone: str
    closed_loop_stable: bool

    def as_dict(self) -> dict[str, Any]:
        """The fields and the gain window in dB; infinite values stay floats (the JSON
        writers, io.files.json_safe, write them as "inf" and "-inf")."""
        return {**asdict(self), "gm_high_db": float(decibels(self.gm_high)),
                "gm_low_db": float(decibels(self.gm_low))}


def _gain_to_one(value: complex) -> float:
    """1/|value|: the gain that brings a loop value to magnitude 1 (inf, without an overflow
    warning, for a subnormal or zero |value|: a loop with next to no gain)."""
    with np.errstate(over="ignore", divide="ignore"):
        return float(np.float64(1.0) / np.abs(value))


def decibels(x: np.ndarray | float) -> np.ndarray:
    """20 log10 |x| (dB), elementwise: -inf for a gain of 0 (a loop with no gain), inf for an
    infinite or undefined (NaN) one, without a warning."""
    mag = np.abs(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isnan(mag), np.inf, 20.0 * np.log10(mag))


def broken_at(model: LinearModel, inject: np.ndarray, command: np.ndarray
              ) -> control.StateSpace:
    """L(s) = -y/w with the loop cut where command row `command` (y = command @ x) is added
    to the plant through `inject` (n,): the closed loop less that one feedback path (L(z),
    discrete at the model's dt, for a digital loop)."""
    a = model.a - np.outer(inject, command)
    return control.ss(a, inject[:, None], -command[None, :], 0.0, model.dt)


def channel_cut(model: LinearModel, channel: int) -> tuple[np.ndarray, np.ndarray]:
    """(inject, command) of channel `channel`'s cut at its amplifier input (see broken_at)."""
    return model.b_amp[:, channel], model.output_row(f"uout_{CHANNELS[channel]}")


def channel_loop(model: LinearModel, channel: int) -> control.StateSpace:
    """L(s) of channel `channel`, cut at its amplifier input, the others closed."""
    return broken_at(model, *channel_cut(model, channel))


def sensor_loop(model: LinearModel, channel: int) -> control.StateSpace:
    """L(s) of channel `channel` cut at its sensor output (ISO 14839-3's injection point),
    the others closed.

    The controller reads w in place of that channel's sensor voltage v_s (e = U_r - w) and L =
    -v_s/w, so a voltage E added at the sensor output gives the controller v_s + E =
    E/(1 + L) = S E. For a decentralised controller this is the loop of :func:`channel_loop`
    (one scalar path, cut at another point); for a MIMO law it differs.
    """
    ref = model.b[:, model.inputs.index(f"ref_{CHANNELS[channel]}")]
    vs = np.eye(1, model.a.shape[0], model.states.index(f"{CHANNELS[channel]}.sensor_v"))[0]
    return broken_at(model, -ref, vs)


def mode_cut(model: LinearModel, mode: int) -> tuple[np.ndarray, np.ndarray]:
    """(inject, command) of mode `mode`'s cut at its mode command (modal controller)."""
    ctl = model.controller
    if ctl.modal is None:
        raise ValueError("mode loops need a modal controller")
    st = ctl.modal
    law = st.laws[mode]
    _, _, lc, ld = law.matrices()
    first = model.states.index(law.system.state_labels[0]) if law.system.nstates else 0
    vs = np.vstack([np.eye(1, model.a.shape[0], model.states.index(f"{ch}.sensor_v"))[0]
                    for ch in CHANNELS])
    command = -float(ld[0, 0]) * (st.sensor_to_mode[mode] @ vs)
    command[first:first + lc.shape[1]] += lc[0]
    return model.b_command @ st.mode_to_channel[:, mode], command


def mode_loop(model: LinearModel, mode: int) -> control.StateSpace:
    """L(s) of mode `mode` (MODES order) of a modal controller, cut at its mode command."""
    return broken_at(model, *mode_cut(model, mode))


def frequency_response(sys: control.StateSpace, omega: np.ndarray) -> np.ndarray:
    """SISO response at j omega (rad/s); for a discrete system (dt > 0) at z = e^{j omega dt}."""
    return response_of(sys)(omega)[0, 0]


def response_of(sys: control.StateSpace) -> FrequencyResponse:
    """The frequency response of a StateSpace, factored once (analysis.response)."""
    return FrequencyResponse(sys.A, sys.B, sys.C, sys.D, float(sys.dt) if sys.dt else 0.0)


def nyquist_grid(omega: np.ndarray, dt: float) -> np.ndarray:
    """`omega` (rad/s) for a continuous loop (dt = 0); for a discrete one its points below
    the Nyquist frequency pi/dt, and pi/dt itself as the last point."""
    if not dt:
        return omega
    top = np.pi / dt
    return np.append(omega[omega < top * (1 - 1e-9)], top)


def loop_margins(loop: control.LTI, channel: str = "", omega: np.ndarray = OMEGA,
                 closed_loop_stable: bool | None = None) -> Margins:
    """Gain window, phase margin and peak sensitivity of a SISO loop transfer L(s).

    Crossings are found on the grid and refined by linear interpolation; the sensitivity peak
    is refined by a bounded search in log frequency. A discrete L(z) is evaluated up to its
    Nyquist frequency (:func:`nyquist_grid`).
    """
    sys = control.ss(loop)
    dt = float(sys.dt) if sys.dt else 0.0
    omega = nyquist_grid(omega, dt)

    evaluate = response_of(sys)

    def resp(w: np.ndarray) -> np.ndarray:
        return evaluate(w)[0, 0]

    lw = resp(omega)
    # phase crossovers: Im L changes sign where Re L < 0
    gm_high, gm_low = np.inf, 0.0
    im = lw.imag
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        f = im[k] / (im[k] - im[k + 1])
        w = omega[k] * (omega[k + 1] / omega[k]) ** f
        val = resp(w)[0]
        if val.real < 0:
            factor = _gain_to_one(val)
            if factor > 1:
                gm_high = min(gm_high, factor)
            else:
                gm_low = max(gm_low, factor)
    if dt and abs(lw[-1].imag) <= 1e-9 * abs(lw[-1]) and lw[-1].real < 0:
        factor = _gain_to_one(lw[-1])  # L is real at Nyquist: a crossover without a sign change
        if factor > 1:
            gm_high = min(gm_high, factor)
        else:
            gm_low = max(gm_low, factor)
    # gain crossovers
    mag = np.abs(lw)
    pm, pm_w = np.inf, np.nan
    for k in np.flatnonzero(np.sign(mag[:-1] - 1) != np.sign(mag[1:] - 1)):
        lo, hi = np.log(omega[k]), np.log(omega[k + 1])
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if (abs(resp(np.exp(mid))[0]) - 1) * (mag[k] - 1) > 0:
                lo = mid
            else:
                hi = mid
        w = np.exp(0.5 * (lo + hi))
        margin = (np.degrees(np.angle(resp(w)[0])) + 180.0 + 180.0) % 360.0 - 180.0
        if abs(margin) < abs(pm):
            pm, pm_w = margin, w
    sens = 1.0 / np.abs(1.0 + lw)
    k = int(np.argmax(sens))
    a, b = np.log(omega[max(k - 1, 0)]), np.log(omega[min(k + 1, omega.size - 1)])
    res = minimize_scalar(lambda x: -1.0 / abs(1.0 + resp(np.exp(x))[0]), bounds=(a, b),
                          method="bounded", options={"xatol": 1e-8})
    ms, ms_w = (float(-res.fun), float(np.exp(res.x))) if -res.fun > sens[k] else (
        float(sens[k]), float(omega[k]))
    if closed_loop_stable is None:
        poles = control.poles(control.feedback(sys, 1))
        closed_loop_stable = bool(np.all(np.abs(poles) < 1) if dt else np.all(poles.real < 0))
    return Margins(channel, float(gm_high), float(gm_low), float(pm),
                   float(pm_w / (2 * np.pi)), ms, float(decibels(ms)),
                   ms_w / (2 * np.pi), iso_zone(ms) if closed_loop_stable else "D",
                   closed_loop_stable)


def closed_loop_stable(model: LinearModel) -> bool:
    """True if every eigenvalue but the structural zeros has a negative real part (a
    discrete loop: every |z| < 1, the structural z = 1 excepted)."""
    return spectral_abscissa(model.a, structural_zero_count(model), model.dt) < 0


def channel_margins(p: Parameters, controller: Controller | None = None) -> list[Margins]:
    """Margins of each of the six channels with the other five closed."""
    model = build_linear_model(p, controller=controller)
    stable = closed_loop_stable(model)
    return [loop_margins(channel_loop(model, k), c, closed_loop_stable=stable)
            for k, c in enumerate(CHANNELS)]


def mode_margins(p: Parameters, controller: Controller) -> list[Margins]:
    """Margins of each mode loop of a modal controller, the other modes closed."""
    model = build_linear_model(p, controller=controller)
    stable = closed_loop_stable(model)
    return [loop_margins(mode_loop(model, m), name, closed_loop_stable=stable)
            for m, name in enumerate(MODES)]


def worst_zone(zones: list[str]) -> str:
    return max(zones)


def sensitivity_peaks(a_cl: np.ndarray, model: LinearModel, channels: list[int],
                      omega: np.ndarray, n_structural: int = 0) -> np.ndarray:
    """Peak |S| of each listed channel from the closed-loop matrix, by modal decomposition.

    S_k(s) = 1 + c_k (sI - A)^-1 b_k with b_k the channel's amplifier input and c_k its
    controller output: the transfer from a voltage added at the amplifier input to the
    amplifier input. Fast (one eigendecomposition for all channels and frequencies) for maps;
    the structural modes (uncontrollable from any amplifier input) are dropped. A discrete loop
    (model.dt > 0): z = e^{j omega T} up to the Nyquist frequency, structural modes at z = 1.
    """
    dt = model.dt
    lam, v = np.linalg.eig(a_cl)
    vinv = np.linalg.inv(v)
    keep = np.ones(lam.size, bool)
    if n_structural:
        keep[np.argsort(np.abs(lam - (1.0 if dt else 0.0)))[:n_structural]] = False
    omega = nyquist_grid(omega, dt)
    points = np.exp(1j * omega * dt) if dt else 1j * omega
    out = np.empty(len(channels))
    for j, k in enumerate(channels):
        c = model.output_row(f"uout_{CHANNELS[k]}")
        left = (c @ v)[keep]
        right = (vinv @ model.b_amp[:, k])[keep]
        s = 1.0 + (left * right) @ (1.0 / (points[None, :] - lam[keep, None]))
        out[j] = float(np.max(np.abs(s)))
    return out


MAP_OMEGA = 2 * np.pi * np.geomspace(10.0, 1e6, 800)
"""Coarser frequency grid (rad/s) for sensitivity maps (peaks within ~1 % of the refined)."""


def sensitivity_map(p: Parameters, direction: Any, kp: np.ndarray, kd: np.ndarray,
                    omega: np.ndarray = MAP_OMEGA, controller: Controller | None = None
                    ) -> np.ndarray:
    """Worst peak sensitivity over the direction's channels, (len(kd), len(kp)); NaN where the
    closed loop is unstable (the other direction keeps p's gains). `controller`: a (digital)
    PID whose rate options the map keeps (default: the analog PID)."""
    from ..model.parameters import LATERAL, VERTICAL
    from .stability import Direction, pid_at

    chans = list(range(6))[VERTICAL if direction is Direction.VERTICAL else LATERAL]
    base = build_linear_model(p, controller=pid_at(p, controller))
    n_struct = structural_zero_count(base)
    out = np.full((len(kd), len(kp)), np.nan)
    for i, b in enumerate(kd):
        for j, a in enumerate(kp):
            q = p.with_gains(direction.gains_key, kp=float(a), kd=float(b))
            model = build_linear_model(q, controller=pid_at(q, controller))
            if spectral_abscissa(model.a, n_struct, model.dt) < 0:
                out[i, j] = sensitivity_peaks(model.a, model, chans, omega, n_struct).max()
    return out
