"""Control currents predicted from measured sensor voltages: a prediction-error model.

The controller and the amplifiers of a machine act on the sensor voltage v_s it measured,
noise included. Driven by the measured v_s, the model of the electronics downstream of the
sensors (the analog controller and the amplifier lags of
:func:`~maglev_twin.sim.realisation.channel_system`, the current limits) predicts the currents
the machine's own noise produced, so a current's residual is no longer the loop's response to
the noise (0.06-0.09 A RMS at 0.1 µm of sensor noise with gain set B) but only what the sampled
v_s misses between samples (0.015 A at 10 µs sampling, measured) and, on a machine, the
current measurement's own noise. It depends only on the keys of that chain (T_a, A_a, the
controller's gains): mass, geometry and the sensor keys leave it unchanged.

Between samples v_s is taken as linear (first-order hold, exact for the chain's linear part;
the data must be uniformly sampled). Where the current is at a limit the model is not used:
each channel's prediction starts COMPARE_AFTER amplifier time constants after the last sample
at which the measured current touched its limit (the state there is the measured current, the
controller's filters have forgotten their start by then), and a constant per channel (the
integrator's state, which anti-windup froze during the clamp) is profiled out: the prediction
is shifted by the mean of measured minus predicted over the compared samples. Outside them the
prediction equals the measurement (no residual, no weight).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg import expm

from ..controllers.controller import Controller
from ..model.parameters import CHANNELS, Parameters
from .realisation import channel_system

COMPARE_AFTER = 10.0
"""Amplifier time constants after the last sample at its limit before a channel is compared."""
AT_LIMIT = 1e-6
"""A measured current within this (A) of a limit counts as at the limit."""


def uniform_interval(t: np.ndarray) -> float | None:
    """The sample interval of `t` (s) if uniform (to 1e-6 relative), else None."""
    d = np.diff(np.asarray(t, dtype=float))
    if d.size == 0 or not np.allclose(d, d.mean(), rtol=1e-6, atol=0.0):
        return None
    return float(d.mean())


def predictable(controller: Controller) -> bool:
    """Whether the currents can be predicted from v_s (an analog controller)."""
    return not controller.digital


def compared_samples(p: Parameters, t: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(n, 6) bool: the samples of each channel compared (module docstring), from the measured
    currents (n, 6) in A at times t (s)."""
    low, high = p.current_limits()
    at = (current >= high - AT_LIMIT) | (current <= low + AT_LIMIT)
    start = np.full(len(CHANNELS), t[0])
    for k in range(len(CHANNELS)):
        hits = np.flatnonzero(at[:, k])
        if hits.size:
            start[k] = t[hits[-1]]
    wait = COMPARE_AFTER * p.electronics.amplifier_time_constant
    return t[:, None] >= start[None, :] + wait


def predict_currents(p: Parameters, controller: Controller, t: np.ndarray, vs: np.ndarray,
                     current: np.ndarray, compared: np.ndarray) -> np.ndarray:
    """The control currents (n, 6, A) of the electronics of `p` and `controller` driven by the
    sensor voltages `vs` (n, 6, V) at the uniform times `t` (s); where not `compared`, the
    measured `current` (n, 6, A) itself (module docstring)."""
    h = uniform_interval(t)
    if h is None:
        raise ValueError("predict_currents: the samples must be uniform in time")
    gain = np.full(len(CHANNELS), p.electronics.amplifier_gain)
    parts = []
    for blk in controller.blocks:
        s = channel_system(p, blk, blk.channels, gain)
        nk = len(blk.channels)
        rest = np.arange(nk, s.a.shape[0])
        parts.append((s, blk, rest, nk))
    nr = sum(r.size for _, _, r, _ in parts)
    a = np.zeros((nr, nr))
    b = np.zeros((nr, len(CHANNELS)))
    x0 = np.zeros(nr)
    cur_rows = np.zeros(len(CHANNELS), dtype=np.int64)
    off = 0
    for s, blk, rest, nk in parts:
        rows = slice(off, off + rest.size)
        a[rows, rows] = s.a[np.ix_(rest, rest)]
        b[rows, list(blk.channels)] = s.a[np.ix_(rest, np.arange(nk))]
        x0[off + s.ctrl.start - nk: off + s.ctrl.stop - nk] = blk.settled_state(
            -vs[0, list(blk.channels)])
        for j, k in enumerate(blk.channels):
            cur_rows[k] = off + s.cur[j] - nk
        off += rest.size
    # first-order hold: x' = A x + B v, v linear over each interval of length h
    m = np.zeros((nr + 2 * len(CHANNELS),) * 2)
    m[:nr, :nr], m[:nr, nr:nr + len(CHANNELS)] = a * h, b * h
    m[nr:nr + len(CHANNELS), nr + len(CHANNELS):] = np.eye(len(CHANNELS))
    e = expm(m)
    phi, g0, g1 = e[:nr, :nr], e[:nr, nr:nr + len(CHANNELS)], e[:nr, nr + len(CHANNELS):]
    low, high = p.current_limits()
    x0[cur_rows] = current[0]
    out = np.zeros(vs.shape)
    _run(np.ascontiguousarray(phi), np.ascontiguousarray(g0 - g1), np.ascontiguousarray(g1),
         x0, np.ascontiguousarray(vs, dtype=float), cur_rows, np.asarray(low, float),
         np.asarray(high, float), out, np.empty(nr))
    out[0] = current[0]
    shift = np.array([np.mean((current - out)[compared[:, k], k]) if compared[:, k].any()
                      else 0.0 for k in range(len(CHANNELS))])
    return np.where(compared, out + shift, current)


@njit(cache=True, nogil=True)
def _run(phi: np.ndarray, ga: np.ndarray, gb: np.ndarray, x: np.ndarray, v: np.ndarray,
         cur: np.ndarray, low: np.ndarray, high: np.ndarray, out: np.ndarray,
         y: np.ndarray) -> None:
    """x_k+1 = phi x_k + ga v_k + gb v_k+1 from x (updated in place), the current states
    clipped to [low, high] after each step, into out[k] (n, 6; out[0] untouched); y is a work
    vector of x's size. Loops, not `@`, and no array made here: numba's BLAS route compiled
    2.2 s and ran 2x slower, and allocating in compiled code tripled the first compile."""
    n, m = v.shape
    nr = x.shape[0]
    for k in range(1, n):
        for i in range(nr):
            acc = 0.0
            for j in range(nr):
                acc += phi[i, j] * x[j]
            for j in range(m):
                acc += ga[i, j] * v[k - 1, j] + gb[i, j] * v[k, j]
            y[i] = acc
        for i in range(nr):
            x[i] = y[i]
        for j in range(m):
            x[cur[j]] = min(max(x[cur[j]], low[j]), high[j])
            out[k, j] = x[cur[j]]


def compile_predictor() -> None:
    """Compile (or load from numba's cache) the predictor, e.g. ahead of parallel workers
    (a first compile in a fresh process: about 0.8 s of CPU)."""
    one = np.ones(1)
    _run(np.eye(1), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros((2, 1)),
         np.zeros(1, dtype=np.int64), -one, one, np.zeros((2, 1)), np.empty(1))


__all__ = ["COMPARE_AFTER", "compared_samples", "compile_predictor", "predict_currents",
           "predictable", "uniform_interval"]
