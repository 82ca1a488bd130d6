"""Sensitivity S(j omega) at a sensor output, measured as ISO 14839-3 commissioning does it.

Definition (the same for the measurement and the linear model): a voltage E is added to one
channel's sensor voltage v_s, so that channel's controller reads E_c = v_s + E, with the other
channels closed. The sensitivity is S = E_c / E = 1/(1 + L), with L that channel's loop cut at
its sensor output (:func:`maglev_twin.analysis.margins.sensor_loop`). The standard's zones
(:func:`maglev_twin.analysis.margins.iso_zone`) take its peak M_s = max |S|.

Estimators (pure numpy/scipy; the twin runs are in :mod:`maglev_twin.sim.sensitivity`):

- stepped sine, :func:`lock_in`: least-squares fit of cos, sin, a constant and a ramp to v_s
  over whole periods after the settling time (the ramp takes up the drift of the slow
  integrator mode), S = 1 + V/E with V, E the phasors; the share of v_s's variance the fit
  explains is reported as the point's fundamental fraction (1 for a linear loop; harmonics
  from a clipped current lower it);
- broadband noise, :func:`h1_estimate`: H1 = P_{E E_c}/P_{EE} with Welch averaging
  (``scipy.signal.csd``, ``welch``, ``coherence``).

Frequencies: :func:`log_grid` and :func:`refine_grid` (log-spaced, then denser around the
measured maximum); :func:`peak` interpolates the maximum of |S| by a parabola in log f.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from ..model.parameters import CHANNELS, ParameterError
from .linear_model import LinearModel
from .margins import Margins, frequency_response, loop_margins, sensor_loop


def analytic_sensitivity(model: LinearModel, channel: int, frequency_hz: np.ndarray
                         ) -> np.ndarray:
    """S(j 2 pi f) of channel `channel` (CHANNELS index) at its sensor output (complex)."""
    loop = sensor_loop(model, channel)
    return 1.0 / (1.0 + frequency_response(loop, 2 * np.pi * np.asarray(frequency_hz, float)))


def analytic_margins(model: LinearModel, channel: int, stable: bool) -> Margins:
    """Margins (M_s, its frequency, zone) of the loop cut at the sensor output."""
    return loop_margins(sensor_loop(model, channel), CHANNELS[channel],
                        closed_loop_stable=stable)


def settling_time(eigenvalues: np.ndarray, cycles: float = 5.0, slowest_hz: float = 1.0
                  ) -> float:
    """Time (s) for a closed loop's transients to fall by e^-cycles: `cycles` times the slowest
    decay time among its (continuous-time) eigenvalues faster than 2 pi slowest_hz (the slower
    ones, the integrators' real poles near the PID zero, leave a drift the lock-in's ramp
    takes up). A digital loop's eigenvalues z give log(z)/T."""
    lam = np.asarray(eigenvalues)
    fast = lam[(np.abs(lam) > 2 * np.pi * slowest_hz) & (lam.real < 0)]
    return cycles / float(np.min(-fast.real)) if fast.size else 0.0


def lock_in(t: np.ndarray, y: np.ndarray, frequency_hz: float) -> tuple[complex, float]:
    """The phasor Y of y(t) at frequency_hz (y ~ Re(Y e^{j omega t}) + a + b t), and the share
    of y's variance about the constant and ramp that the sinusoid explains (0..1).

    t must span whole periods (s); y in any unit.
    """
    w = 2 * np.pi * frequency_hz
    tc = t - t.mean()
    x = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t), tc])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    trend = x[:, 2:] @ coef[2:]
    rest = y - trend
    total = float(rest @ rest)
    fit = x[:, :2] @ coef[:2]
    resid = rest - fit
    fraction = 1.0 - float(resid @ resid) / total if total > 0 else 0.0
    return complex(coef[0], -coef[1]), max(fraction, 0.0)


def sine_sensitivity(t: np.ndarray, vs: np.ndarray, frequency_hz: float,
                     e_phasor: complex) -> tuple[complex, float]:
    """S = 1 + V_s/E from the sensor voltage v_s (V) sampled at t (s) over whole periods, and
    the phasor E (V) of the injected fundamental; also the fundamental fraction of v_s."""
    v, fraction = lock_in(t, vs, frequency_hz)
    return 1.0 + v / e_phasor, fraction


def h1_estimate(e: np.ndarray, ec: np.ndarray, fs: float, nperseg: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H1 = P_{e ec}/P_{ee} and the coherence of ec with e, both sampled at fs (Hz);
    (frequency Hz, H, coherence) with Hann windows of nperseg samples, half overlapping."""
    f, pxy = signal.csd(e, ec, fs=fs, nperseg=nperseg)
    _, pxx = signal.welch(e, fs=fs, nperseg=nperseg)
    _, coh = signal.coherence(e, ec, fs=fs, nperseg=nperseg)
    return f, pxy / pxx, coh


def log_grid(f_low: float, f_high: float, per_decade: int) -> np.ndarray:
    """Log-spaced frequencies (Hz) from f_low to f_high, `per_decade` a decade."""
    if not 0 < f_low < f_high or per_decade < 1:
        raise ParameterError(f"frequencies: need 0 < low < high and >= 1 point a decade, got "
                             f"{f_low:g}..{f_high:g} Hz at {per_decade}")
    n = max(2, round(per_decade * np.log10(f_high / f_low)) + 1)
    return np.geomspace(f_low, f_high, n)


def refine_grid(frequency_hz: np.ndarray, magnitude: np.ndarray, points: int = 7
                ) -> np.ndarray:
    """`points` log-spaced frequencies (Hz) across the neighbours of the largest |S|, not
    already in frequency_hz (sorted input)."""
    k = int(np.argmax(magnitude))
    lo = frequency_hz[max(k - 1, 0)]
    hi = frequency_hz[min(k + 1, frequency_hz.size - 1)]
    new = np.geomspace(lo, hi, points + 2)[1:-1]
    return new[~np.isclose(new[:, None], frequency_hz[None, :], rtol=1e-9).any(axis=1)]


def peak(frequency_hz: np.ndarray, magnitude: np.ndarray) -> tuple[float, float]:
    """(M_s, its frequency Hz): the largest |S|, refined by a parabola in log f through it and
    its neighbours (the sampled maximum itself at an end of the grid)."""
    order = np.argsort(frequency_hz)
    f, m = frequency_hz[order], magnitude[order]
    k = int(np.argmax(m))
    if k == 0 or k == f.size - 1:
        return float(m[k]), float(f[k])
    x = np.log(f[k - 1:k + 2])
    c = np.polyfit(x - x[1], m[k - 1:k + 2], 2)
    if c[0] >= 0:
        return float(m[k]), float(f[k])
    xm = -c[1] / (2 * c[0])
    return float(np.polyval(c, xm)), float(np.exp(x[1] + xm))


__all__ = ["analytic_margins", "analytic_sensitivity", "h1_estimate", "lock_in", "log_grid",
           "peak", "refine_grid", "settling_time", "sine_sensitivity"]
