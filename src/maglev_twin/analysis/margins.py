"""Loop-at-a-time margins of the six channels, and their ISO 14839-3 sensitivity zones.

Each channel's loop is broken at its amplifier input (the PID output U_out, V) with the other
five channels closed. The injected voltage w drives that amplifier and the channel's own PID
computes y from its sensor; the loop transfer is L(s) = -y/w, so the closed loop is 1 + L = 0
and the sensitivity S = 1/(1 + L) is the transfer from a voltage added at the amplifier input
to the total amplifier input. Gain margins are the factors on L at its phase crossovers: the
open loop has the magnets' unstable poles, so the loop is stable for a gain *window*,
(gm_low, gm_high) with gm_low < 1 < gm_high. Phase margin: 180 deg + angle L at the gain
crossovers (the smallest). Peak sensitivity Ms = max over frequency of |S(j omega)|.

Zones of ISO 14839-3:2006 (Mechanical vibration - Vibration of rotating machinery equipped
with active magnetic bearings - Part 3: Evaluation of stability), by the peak of the
sensitivity function: A below 3 (9.5 dB), B below 4 (12 dB), C below 5 (14 dB), D otherwise.
The limits are taken as the standard states them (ISO_ZONE_LIMITS); they are applied here to
a magnetically levitated table, which the standard (written for rotor bearings) does not
cover.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import control
import numpy as np
from scipy.optimize import minimize_scalar

from ..controllers.controller import N_CS
from ..model.parameters import CHANNELS, Parameters
from .linear_model import LinearModel, build_linear_model, structural_zero_count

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
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float) and not np.isfinite(v):
                d[k] = None if np.isnan(v) else ("inf" if v > 0 else "-inf")
        d["gm_high_db"] = _db(self.gm_high)
        d["gm_low_db"] = _db(self.gm_low)
        return d


def _db(x: float) -> float | str:
    if x == 0:
        return "-inf"
    if not np.isfinite(x):
        return "inf"
    return float(20 * np.log10(x))


def broken_loop(model: LinearModel, channel: int) -> control.StateSpace:
    """L(s) = -y/w with channel `channel`'s loop cut at its amplifier input, others closed."""
    nm = 2 * len(model.dofs)
    rows = slice(nm + channel * N_CS, nm + (channel + 1) * N_CS)
    r = nm + channel * N_CS + 3  # that channel's amplifier (current) state
    a = model.a.copy()
    out_row = model.c[model.outputs.index(f"uout_{CHANNELS[channel]}")]
    amp = _amp_gain(model, channel)
    # the amplifier row is (A_a/T_a) U_out - i/T_a: drop the PID part, keep the lag
    decay = a[r, r] - amp * out_row[r]
    a[r, rows] = 0.0
    a[r, r] = decay
    b = np.zeros((a.shape[0], 1))
    b[r, 0] = amp
    return control.ss(a, b, -out_row[None, :], 0.0)


def _amp_gain(model: LinearModel, channel: int) -> float:
    """A_a / T_a of the channel's amplifier, read off the closed-loop matrix: the ratio of the
    current row to the PID output row on the channel's derivative-filter state."""
    nm = 2 * len(model.dofs)
    r = nm + channel * N_CS + 3
    j = nm + channel * N_CS + 2
    out_row = model.c[model.outputs.index(f"uout_{CHANNELS[channel]}")]
    return float(model.a[r, j] / out_row[j])


def frequency_response(sys: control.StateSpace, omega: np.ndarray) -> np.ndarray:
    """SISO response at j omega by direct solves (accurate for non-normal A)."""
    a, b, c, d = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = a.shape[0]
    eye = np.eye(n)
    out = np.empty(omega.size, complex)
    for k, w in enumerate(omega):
        out[k] = (c @ np.linalg.solve(1j * w * eye - a, b))[0, 0] + d[0, 0]
    return out


def loop_margins(loop: control.LTI, channel: str = "", omega: np.ndarray = OMEGA,
                 closed_loop_stable: bool | None = None) -> Margins:
    """Gain window, phase margin and peak sensitivity of a SISO loop transfer L(s).

    Crossings are found on the grid and refined by linear interpolation; the sensitivity peak
    is refined by a bounded search in log frequency.
    """
    sys = control.ss(loop)

    def resp(w: np.ndarray) -> np.ndarray:
        return frequency_response(sys, np.atleast_1d(w))

    lw = resp(omega)
    # phase crossovers: Im L changes sign where Re L < 0
    gm_high, gm_low = np.inf, 0.0
    im = lw.imag
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        f = im[k] / (im[k] - im[k + 1])
        w = omega[k] * (omega[k + 1] / omega[k]) ** f
        val = resp(w)[0]
        if val.real < 0:
            factor = 1.0 / abs(val)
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
        closed_loop_stable = bool(np.all(control.poles(control.feedback(sys, 1)).real < 0))
    return Margins(channel, float(gm_high), float(gm_low), float(pm),
                   float(pm_w / (2 * np.pi)), ms, float(20 * np.log10(ms)),
                   ms_w / (2 * np.pi), iso_zone(ms) if closed_loop_stable else "D",
                   closed_loop_stable)


def channel_margins(p: Parameters) -> list[Margins]:
    """Margins of each of the six channels with the other five closed."""
    model = build_linear_model(p)
    lam = np.linalg.eigvals(model.a)
    n_struct = structural_zero_count(p)
    lam = np.delete(lam, np.argsort(np.abs(lam))[:n_struct]) if n_struct else lam
    stable = bool(lam.real.max() < 0)
    return [loop_margins(broken_loop(model, k), c, closed_loop_stable=stable)
            for k, c in enumerate(CHANNELS)]


def worst_zone(zones: list[str]) -> str:
    return max(zones)


def sensitivity_peaks(a_cl: np.ndarray, model: LinearModel, channels: list[int],
                      omega: np.ndarray, n_structural: int = 0) -> np.ndarray:
    """Peak |S| of each listed channel from the closed-loop matrix, by modal decomposition.

    S_k(s) = 1 + c_k (sI - A)^-1 b_k with b_k the channel's amplifier input and c_k its PID
    output: the transfer from a voltage added at the amplifier input to the amplifier input.
    Fast (one eigendecomposition for all channels and frequencies) for maps; the structural
    modes (uncontrollable from any amplifier input) are dropped.
    """
    nm = 2 * len(model.dofs)
    lam, v = np.linalg.eig(a_cl)
    vinv = np.linalg.inv(v)
    keep = np.ones(lam.size, bool)
    if n_structural:
        keep[np.argsort(np.abs(lam))[:n_structural]] = False
    out = np.empty(len(channels))
    for j, k in enumerate(channels):
        r = nm + k * N_CS + 3
        amp = _amp_gain(model, k)
        c = model.c[model.outputs.index(f"uout_{CHANNELS[k]}")]
        left = (c @ v)[keep]
        right = (vinv[:, r] * amp)[keep]
        s = 1.0 + (left * right) @ (1.0 / (1j * omega[None, :] - lam[keep, None]))
        out[j] = float(np.max(np.abs(s)))
    return out


MAP_OMEGA = 2 * np.pi * np.geomspace(10.0, 1e6, 800)
"""Coarser frequency grid (rad/s) for sensitivity maps (peaks within ~1 % of the refined)."""


def sensitivity_map(p: Parameters, direction: Any, kp: np.ndarray, kd: np.ndarray,
                    omega: np.ndarray = MAP_OMEGA) -> np.ndarray:
    """Worst peak sensitivity over the direction's channels, (len(kd), len(kp)); NaN where the
    closed loop is unstable (the other direction keeps p's gains)."""
    from ..model.parameters import LATERAL, VERTICAL
    from .stability import Direction

    chans = list(range(6))[VERTICAL if direction is Direction.VERTICAL else LATERAL]
    n_struct = structural_zero_count(p)
    out = np.full((len(kd), len(kp)), np.nan)
    for i, b in enumerate(kd):
        for j, a in enumerate(kp):
            q = p.with_gains(direction.gains_key, kp=float(a), kd=float(b))
            model = build_linear_model(q)
            lam = np.linalg.eigvals(model.a)
            lam = np.delete(lam, np.argsort(np.abs(lam))[:n_struct]) if n_struct else lam
            if lam.real.max() < 0:
                out[i, j] = sensitivity_peaks(model.a, model, chans, omega, n_struct).max()
    return out
