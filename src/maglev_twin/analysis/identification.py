"""Parameter identification: weighted least squares of a model's response against measured data.

Pure numerics: the model is a callable that maps a batch of parameter vectors (SI, in the order
of the fitted keys) to predicted signals, so the same code fits the MuJoCo twin to time series
and the linear model to frequency responses (:mod:`maglev_twin.sim.calibration` builds both).

Method
  * Variables are scaled, z_k = value_k / scale_k (scale: |start value|, or a stated fallback
    when the start is 0), and bounded by each key's Spec range.
  * ``scipy.optimize.least_squares`` (trust-region reflective, bounded) of the stacked,
    weighted residuals with a forward-difference Jacobian in z of relative step `step`
    (default 1e-3); the p+1 evaluations of one Jacobian are handed to the model as one batch
    (the twin runs them on two threads).

  With a noise model (the model with the machine's noise at fresh seeds: the twin with the
  scenario's ``sensor_noise``), weights, screening and covariance come from simulated noise:

  * Why. The sensor noise acts inside the loop: the residual of the noise-free model is the
    loop's response to the noise (ringing, correlated over ~2 ms, not stationary through a
    lift-off, clipped by the current limit), not white measurement noise. Measured over 24
    seeds (scripts/ident_coverage.py) on an 8 ms lift-off, a Newey-West sandwich from the
    residual was 1.5-2.8 times too narrow (coverage 42-67 %): its lag (2x the first
    crossing of an oscillating autocorrelation, ~60 samples) is far too short, and even at a
    lag of a quarter of the record it stays 1.3-3 times too narrow, because the fitted
    residual is orthogonal to J (J'r = 0) and the record holds only a few correlation times.
    Also, the noise-free twin is not the mean response: the noise shifts the fitted lags by
    +1.1 % (T_a) and -1.8 % (T_s), 0.6-1 times their spread.
  * At the start: M realisations of the noise e_j = y_j - f (every signal the model gives).
    Each signal's sigma is the RMS of its e; a weighting per signal family (multipliers
    WEIGHT_GRID) is chosen for the least sum of log variances of the linearised estimate
    dz_j = (J'WJ)^-1 J'W e_j. A key whose predicted 95 % half-interval exceeds POORLY of its
    scale is not fitted: it is held at its start value and reported (with the unmeasured
    signal family that would bring it within POORLY, if one would, else a record that
    excites it more).
  * At the estimate: M fresh realisations. The covariance is the sample covariance of
    dz_j, times (1 + 1/M); the estimate is moved by minus their mean (the first-order bias of
    fitting the noise-free model to noisy data), whose own scatter the 1/M counts. 95 %
    intervals: +- t(0.975, M - 1) standard errors (the variance is estimated from M runs).
    Each record draws its own realisations (seeded from a hash of the data).

  Without one (frequency responses, or a scenario that states no noise), the residual is
  taken as measurement noise outside the loop:

  * Residuals are divided by each signal's noise level: its RMS misfit at the start (at least
    the scatter of the data's first differences, MAD/(0.6745 sqrt 2)), then, in a second
    pass, its RMS residual at the first optimum.
  * Covariance: the sandwich (J'J)^-1 (J' Omega J) (J'J)^-1 with Omega the Bartlett-weighted
    (Newey-West) autocovariance of the scores J_t r_t, summed over the signals at each sample,
    bandwidth twice the lag at which an autocorrelation first falls below 0.05; 95 %
    intervals +- t(0.975, N-p) standard errors. For noise inside the loop these are too
    narrow (above).

  Identifiability, from the Jacobian with unit-norm columns: a key whose column is zero has
  no effect on the data; a singular value below RCOND times the largest (structural: the data
  see only a combination), or a correlation |r| > MAX_CORRELATION, makes a group, and a key
  whose 95 % interval is wider than POORLY times its scale is undetermined. The group is the
  keys with the largest entries of that right singular vector. Before fitting, each
  structural group is reduced to its first key (the others held at their start values), so a
  combination is never fitted to noise; the held keys have no estimate. For each group the
  unmeasured signals that change most along the group's null direction are named as the
  measurement that would separate its keys.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats
from scipy.optimize import least_squares

from ..model.parameters import ParameterError

RCOND = 1e-6
"""Singular value (of the unit-column Jacobian) below this times the largest: a combination of
keys the data cannot resolve."""
MAX_CORRELATION = 0.999
"""|correlation| of two estimates above which they are reported as not identifiable."""
ZERO_SCALE = 1e-3
"""Scale of a variable whose start value is 0 (SI units: 1 mm, 1 ms, ...)."""
DEFAULT_STEP = 1e-3
"""Forward-difference step in scaled variables (relative to each key's scale)."""
POORLY = 0.1
"""A key whose 95 % half-interval exceeds this times its scale (10 %) is reported as
undetermined (with a noise model it is found before the fit and held, not fitted to noise);
a key that starts at 0 when it exceeds ZERO_SCALE (FitKey.poorly)."""
NOISE_RUNS = 32
"""Noise realisations simulated at the start and again at the estimate (each)."""
MIN_NOISE_RUNS = 4
"""Fewest noise realisations (the interval's t quantile has M - 1 degrees of freedom)."""
MAX_NOISE_RUNS = 256
"""Most noise realisations: each is a twin run (reduced as it arrives to p numbers a signal,
_NoiseSummary), and the interval's t quantile gains nothing past a few dozen."""
WEIGHT_GRID = (1.0, 0.3, 0.1, 0.0)
"""Multipliers tried per signal family for the weighting (the largest is 1)."""
REWEIGHT = 1.5
"""Stage 2 (re-weighting) runs when some signal's noise estimate moved by more than this
factor."""
SEPARATES = 1e-3
"""Relative change (RMS along the null direction over the signal's RMS) above which an
unmeasured signal is named as separating a group."""

Model = Callable[[Sequence[np.ndarray]], list[dict[str, np.ndarray]]]
"""Parameter vectors (SI, fitted-key order) -> per vector, a prediction for every signal the
model can give (measured or not), each shaped as the measured one."""
NoiseModel = Callable[[np.ndarray, Sequence[int]], Iterable[dict[str, np.ndarray]]]
"""One parameter vector and realisation indices -> per index (a list, or a generator that
yields them one at a time, so that only a few are held at once), with the machine's noise drawn
afresh (a different noise sequence per index), the deviation of the data the machine would
give from the model's prediction for those data, for every signal the model gives (shaped as
Model's). For an output-error signal that is the noisy run minus the noise-free one; for a
signal predicted from other measured signals (currents from the sensor voltages), the noisy
run's signal minus its prediction from that run's own measured signals, and then also, under
the name signal + JAC, that prediction's derivative (n, p) with respect to the parameter
values (SI): such a prediction's Jacobian changes with the data."""
JAC = ":jac"
"""Suffix of a NoiseModel entry holding a realisation's own prediction derivative."""


@dataclass(frozen=True)
class FitKey:
    """One fitted parameter: dotted key, start value and bounds (SI), scale of its variable."""

    key: str
    start: float
    low: float
    high: float
    scale: float = 0.0

    @property
    def unit_scale(self) -> float:
        """The scale used: `scale`, else |start|, else ZERO_SCALE."""
        return self.scale or abs(self.start) or ZERO_SCALE

    @property
    def poorly(self) -> float:
        """The largest 95 % half-interval (in units of unit_scale) of a determined key: POORLY
        of its value; for a key that starts at 0 (no value to be relative to) the whole
        fallback scale, ZERO_SCALE."""
        return POORLY if (self.scale or self.start) else 1.0


@dataclass(frozen=True)
class Estimate:
    """One key's result: value (SI) and, if identified, its standard error and 95 % interval."""

    value: float
    stderr: float | None
    ci95: tuple[float, float] | None
    identifiable: bool
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "stderr": self.stderr,
                "ci95": list(self.ci95) if self.ci95 is not None else None,
                "identifiable": self.identifiable, "note": self.note}


@dataclass
class Identification:
    """The result of :func:`identify` (values SI; residual RMS in each signal's unit)."""

    keys: tuple[str, ...]
    estimates: dict[str, Estimate]
    not_identifiable: list[list[str]]
    suggestions: list[str]
    residual_rms: dict[str, float]
    initial_rms: dict[str, float]
    noise_sigma: dict[str, float]
    correlation: np.ndarray
    condition: float
    singular_values: np.ndarray
    evaluations: int
    converged: bool
    message: str
    prediction: dict[str, np.ndarray] = field(repr=False)
    start_prediction: dict[str, np.ndarray] = field(repr=False)
    covariance: str = "newey-west"
    """How the covariance was found: "noise simulation" or "newey-west" (from the residual)."""
    weights: dict[str, float] = field(default_factory=dict)
    """Multiplier of each signal family's weight (noise simulation only)."""
    noise_runs: int = 0
    """Model runs with simulated noise (included in `evaluations`)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (no NaN or inf: an undefined number is null)."""
        return {
            "estimates": {k: e.as_dict() for k, e in self.estimates.items()},
            "not_identifiable": self.not_identifiable,
            "suggestions": self.suggestions,
            "residual_rms": self.residual_rms,
            "initial_residual_rms": self.initial_rms,
            "noise_sigma": self.noise_sigma,
            "correlation": {"keys": list(self.keys),
                            "matrix": [[_finite(x) for x in row] for row in self.correlation]},
            "condition": _finite(self.condition),
            "singular_values": [_finite(x) for x in self.singular_values],
            "evaluations": self.evaluations,
            "covariance": self.covariance,
            "family_weights": self.weights,
            "noise_runs": self.noise_runs,
            "converged": self.converged,
            "message": self.message,
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def noise_level(y: np.ndarray) -> float:
    """RMS of white noise on a smooth sequence `y`: MAD of its first differences/(0.6745 sqrt 2),
    never below 1e-9 of its RMS (a noise-free signal still gets a finite weight)."""
    y = np.asarray(y, dtype=float).ravel()
    d = np.diff(y)
    mad = float(np.median(np.abs(d - np.median(d)))) / 0.6745 / math.sqrt(2.0) if d.size else 0.0
    floor = 1e-9 * float(np.sqrt(np.mean(y**2))) + 1e-300
    return max(mad, floor)


FAMILY_FLOOR = 1e-4
"""A signal's sigma is at least this times the largest RMS in its family (gap_*, vs_*, i_*,
translations, rotations): a channel that only carries round-off (a lateral voltage of 1e-23 V
in a vertical lift-off) must not get an enormous weight."""

_ROTATIONS = ("alpha", "beta", "omega")

RESOLUTION = {"gap": 1e-12, "translation": 1e-12, "rotation": 1e-12, "vs": 1e-8, "i": 1e-9}
"""Absolute floor of sigma per family (m, m, rad, V, A; others 1e-12 of their unit): far below
any sensor's resolution, above the round-off a noise-free twin record holds (a vertical
lift-off's rotations are 1e-23 rad of round-off, which must not carry the fit)."""


def family(signal: str) -> str:
    """The physical family of a signal name: its prefix before '_' (gap, vs, i, s), or
    'rotation' / 'translation' for the pose components."""
    if "_" in signal:
        return signal.split("_", 1)[0]
    return "rotation" if signal in _ROTATIONS else "translation"


def signal_sigmas(pred: Mapping[str, np.ndarray], measured: Mapping[str, np.ndarray]
                  ) -> dict[str, float]:
    """Each signal's noise level for the weights: its RMS misfit `pred` - `measured`, at least
    its data's white-noise scatter (noise_level), FAMILY_FLOOR of its family's largest RMS and
    its family's RESOLUTION."""
    level: dict[str, float] = {}
    for name, y in measured.items():
        rms = _rms(np.abs(np.asarray(y)))
        level[family(name)] = max(level.get(family(name), 0.0), rms)
    return {name: max(_rms(pred[name] - y), noise_level(y), FAMILY_FLOOR * level[family(name)],
                      RESOLUTION.get(family(name), 1e-12))
            for name, y in measured.items()}


def decorrelation_lag(r: np.ndarray, level: float = 0.05) -> int:
    """First lag (samples) at which the autocorrelation of `r` falls below `level`."""
    r = r - r.mean()
    n = r.size
    spec = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n]
    if acf[0] <= 0:
        return 0
    below = np.flatnonzero(acf / acf[0] < level)
    return int(below[0]) if below.size else n


HAC_DIRECT = 256
"""Largest lag (samples) hac_meat sums directly; past it, by FFT (the direct sum costs
n x lag: 13 s for 100 000 samples at lag 25 000 and 4 keys)."""


def hac_meat(jac: np.ndarray, r: np.ndarray, lag: int) -> np.ndarray:
    """Bartlett-weighted sum of the score outer products g_t g_{t-l}' (g_t = jac_t r_t) to
    `lag`: Newey-West's estimate of J' Omega J for one time-ordered signal. Lags past
    HAC_DIRECT are summed from the scores' cross-correlations by FFT (O(p^2 n log n))."""
    g = jac * r[:, None]
    meat = g.T @ g
    top = min(lag, r.size - 1)
    if top > HAC_DIRECT:
        spec = np.fft.rfft(g, 2 * r.size, axis=0)
        w = 1.0 - np.arange(1, top + 1) / (lag + 1.0)
        for a in range(g.shape[1]):
            # cross[l, b] = sum_t g[t + l, a] g[t, b], lags 1..top
            cross = np.fft.irfft(spec[:, [a]] * np.conj(spec), 2 * r.size, axis=0)[1:top + 1]
            c = w @ cross
            meat[a] += c
            meat[:, a] += c
        return meat
    for lg in range(1, top + 1):
        w = 1.0 - lg / (lag + 1.0)
        c = g[lg:].T @ g[:-lg]
        meat += w * (c + c.T)
    return meat


def _groups(jn: np.ndarray, corr: np.ndarray | None) -> tuple[list[list[int]], list[np.ndarray]]:
    """Non-identifiable groups (index lists) and their null directions in unit-column space."""
    p = jn.shape[1]
    norms = np.linalg.norm(jn, axis=0)
    groups: list[list[int]] = [[k] for k in range(p) if norms[k] == 0.0]
    dirs = [np.eye(p)[k] for k in range(p) if norms[k] == 0.0]
    live = [k for k in range(p) if norms[k] > 0.0]
    if live:
        sub = jn[:, live] / norms[live]
        _, s, vt = np.linalg.svd(sub, full_matrices=False)
        for i in np.flatnonzero(s < RCOND * s[0]):
            v = vt[i]
            members = [live[j] for j in np.flatnonzero(np.abs(v) > 0.1 * np.abs(v).max())]
            full = np.zeros(p)
            full[live] = v
            groups.append(members)
            dirs.append(full)
    if corr is not None:
        for a in range(p):
            for b in range(a + 1, p):
                if abs(corr[a, b]) > MAX_CORRELATION and not any(
                        a in g and b in g for g in groups):
                    groups.append([a, b])
                    d = np.zeros(p)
                    d[a], d[b] = 1.0, -math.copysign(1.0, corr[a, b])
                    dirs.append(d / math.sqrt(2))
    return _merge(groups, dirs)


def _merge(groups: list[list[int]], dirs: list[np.ndarray]
           ) -> tuple[list[list[int]], list[np.ndarray]]:
    """Groups sharing a key joined (their first direction kept)."""
    out: list[list[int]] = []
    out_dirs: list[np.ndarray] = []
    for g, d in zip(groups, dirs, strict=True):
        for k, h in enumerate(out):
            if set(g) & set(h):
                out[k] = sorted(set(h) | set(g))
                break
        else:
            out.append(sorted(g))
            out_dirs.append(d)
    return out, out_dirs


CACHE_ENTRIES = 64
"""Most model evaluations the evaluation cache keeps (least recently used dropped first)."""
CACHE_BYTES = 128 * 2**20
"""Most bytes of predictions the evaluation cache keeps (128 MiB; more only while the latest
call's own evaluations need more): an evaluation of a long record is every signal at every
sample (36 signals x 8 B = 288 B a sample), and 64 of 200 000 samples were 3.7 GB."""


class _Evaluator:
    """Model evaluations with a cache by parameter vector, counted, reported to `on_eval`.

    The cache keeps the most recently used evaluations, at most CACHE_ENTRIES and CACHE_BYTES
    (the latest call's always: a Jacobian's base point is the last residual's point)."""

    def __init__(self, model: Model, on_eval: Callable[[int], None] | None) -> None:
        self.model = model
        self.on_eval = on_eval
        self.cache: dict[bytes, dict[str, np.ndarray]] = {}
        self.nbytes: dict[bytes, int] = {}
        self.count = 0

    def __call__(self, values: Sequence[np.ndarray]) -> list[dict[str, np.ndarray]]:
        names = [v.tobytes() for v in values]
        unique = list({k: v for k, v in zip(names, values, strict=True)
                       if k not in self.cache}.items())
        if unique:
            for (k, _), out in zip(unique, self.model([v for _, v in unique]), strict=True):
                self.cache[k] = out
                self.nbytes[k] = sum(np.asarray(y).nbytes for y in out.values())
            self.count += len(unique)
            if self.on_eval is not None:
                self.on_eval(len(unique))
        out = [self.cache[k] for k in names]
        for k in dict.fromkeys(names):  # most recently used last
            self.cache[k] = self.cache.pop(k)
        self._trim(set(names))
        return out

    def _trim(self, keep: set[bytes]) -> None:
        """Drop the least recently used entries not in `keep` while over either bound."""
        total = sum(self.nbytes.values())
        for k in list(self.cache):
            if len(self.cache) <= CACHE_ENTRIES and total <= CACHE_BYTES:
                break
            if k not in keep:
                total -= self.nbytes.pop(k)
                del self.cache[k]


@dataclass
class _Problem:
    """Scaled least squares over the free keys (the others held at their start values)."""

    evaluate: _Evaluator
    keys: Sequence[FitKey]
    free: list[int]
    measured: Mapping[str, np.ndarray]
    sigma: dict[str, float]
    step: float
    factor: dict[str, float] = field(default_factory=dict)
    """Per-signal multiplier of the weight 1/sigma (the chosen family weighting; default 1)."""

    @property
    def scales(self) -> np.ndarray:
        return np.array([k.unit_scale for k in self.keys])

    def values(self, z: np.ndarray) -> np.ndarray:
        full = np.array([k.start for k in self.keys], dtype=float)
        full[self.free] = z * self.scales[self.free]
        return full

    def residual(self, pred: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([((pred[s] - y) * (self.factor.get(s, 1.0) / self.sigma[s])
                                ).ravel() for s, y in self.measured.items()])

    def fun(self, z: np.ndarray) -> np.ndarray:
        return self.residual(self.evaluate([self.values(z)])[0])

    def steps(self, z: np.ndarray, high: np.ndarray) -> np.ndarray:
        h = np.full(z.size, self.step)
        return np.where(z + h > high, -h, h)  # step inwards at an upper bound

    def jac_all(self, z: np.ndarray, high: np.ndarray, signals: bool = True
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Jacobian of the residual, and (if `signals`, else {}) of every predicted signal
        (n, p each), in z (forward differences)."""
        h = self.steps(z, high)
        points = [self.values(z)] + [self.values(z + h[i] * np.eye(z.size)[i])
                                     for i in range(z.size)]
        preds = self.evaluate(points)
        r0 = self.residual(preds[0])
        jac = np.column_stack([(self.residual(p) - r0) / h[i]
                               for i, p in enumerate(preds[1:])])
        if not signals:
            return jac, {}
        return jac, {s: np.column_stack([((p[s] - preds[0][s]) / h[i]).ravel()
                                         for i, p in enumerate(preds[1:])]) for s in preds[0]}


@dataclass
class _NoiseSummary:
    """What the fit keeps of M noise realisations e_j at one point, per signal s (every signal
    the noise model gives): the sum of squares and the count of its e_j (its RMS), and its raw
    scores (p, M), column j = J_s' e_j with J_s the model's signal Jacobian in the scaled
    variables (n, p), or, for a signal the noise model gives its own derivative D_j (SI) of,
    D_j' e_j (`own`). O(p M) numbers a signal, whatever the record's length: the deviations
    themselves (M x 36 signals x 8 B = 9 kB a sample at M = 32) are not kept."""

    sumsq: dict[str, float] = field(default_factory=dict)
    size: dict[str, int] = field(default_factory=dict)
    score: dict[str, np.ndarray] = field(default_factory=dict)
    own: set[str] = field(default_factory=set)

    def __contains__(self, signal: object) -> bool:
        return signal in self.size

    def rms(self, signal: str) -> float:
        """RMS of the signal's deviations over every realisation and sample (its unit)."""
        return math.sqrt(self.sumsq[signal] / max(self.size[signal], 1))


class _NoiseRuns:
    """The model run with the stated noise at fresh seeds: each realisation's deviations
    (NoiseModel), per signal (every signal the model gives, measured or not), reduced to a
    _NoiseSummary as they arrive."""

    def __init__(self, model: NoiseModel, runs: int, on_eval: Callable[[int], None] | None
                 ) -> None:
        self.model, self.runs, self.on_eval = model, runs, on_eval
        self.count = 0

    def deviations(self, values: np.ndarray, first: int, sig: Mapping[str, np.ndarray]
                   ) -> _NoiseSummary:
        """The summary of realisations first.. at parameter `values`, whose signal Jacobian
        (jac_all, every key) is `sig`."""
        out = _NoiseSummary()
        cols: dict[str, list[np.ndarray]] = {}
        for d in self.model(values, range(first, first + self.runs)):
            for s, y in d.items():
                if s.endswith(JAC):
                    continue
                e = np.asarray(y, dtype=float).ravel()
                out.sumsq[s] = out.sumsq.get(s, 0.0) + float(e @ e)
                out.size[s] = out.size.get(s, 0) + e.size
                if s + JAC in d:
                    out.own.add(s)
                    cols.setdefault(s, []).append(np.asarray(d[s + JAC]).T @ e)
                elif s in sig:
                    cols.setdefault(s, []).append(sig[s].T @ e)
            self.count += 1
            if self.on_eval is not None:
                self.on_eval(1)
        out.score = {s: np.column_stack(c) for s, c in cols.items()}
        return out


def _noise_sigmas(dev: _NoiseSummary, names: Sequence[str]) -> dict[str, float]:
    """Each signal's simulated noise RMS (its deviation from the noise-free response), floored
    by FAMILY_FLOOR of its family's largest and by RESOLUTION (a signal the noise leaves
    untouched still gets a finite weight)."""
    rms = {s: dev.rms(s) for s in names}
    top: dict[str, float] = {}
    for s, v in rms.items():
        top[family(s)] = max(top.get(family(s), 0.0), v)
    return {s: max(v, FAMILY_FLOOR * top[family(s)], RESOLUTION.get(family(s), 1e-12))
            for s, v in rms.items()}


@dataclass
class _Moments:
    """Per signal family, in the scaled variables of the free keys: A_f = sum J_s'J_s/sigma_s^2
    and C_f = sum J_s' e_s/sigma_s^2 (one column per noise realisation e; J_s that
    realisation's own where the noise model gives it, signal + JAC)."""

    a: dict[str, np.ndarray]
    c: dict[str, np.ndarray]

    @classmethod
    def of(cls, sig: Mapping[str, np.ndarray], dev: _NoiseSummary,
           sigma: Mapping[str, float], cols: Sequence[int], scales: np.ndarray) -> _Moments:
        a: dict[str, np.ndarray] = {}
        c: dict[str, np.ndarray] = {}
        for s, w in sigma.items():
            j = sig[s][:, cols] / w
            f = family(s)
            a[f] = a.get(f, 0.0) + j.T @ j
            score = dev.score[s][cols] / w**2
            if s in dev.own:  # each realisation's score with its own Jacobian (SI -> scaled)
                score = score * scales[cols][:, None]
            c[f] = c.get(f, 0.0) + score
        return cls(a, c)

    def covariance(self, weights: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """Sample covariance of the estimate (scaled variables) under family `weights`, and
        the mean shift the noise causes (the first-order bias, B J'W mean(e))."""
        bread = np.linalg.pinv(sum(w**2 * self.a[f] for f, w in weights.items()))
        d = bread @ sum(w**2 * self.c[f] for f, w in weights.items())
        return np.atleast_2d(np.cov(d)), d.mean(axis=1)


def _best_weights(mom: _Moments, families: Sequence[str]) -> dict[str, float]:
    """The family weighting (multipliers from WEIGHT_GRID, the largest 1) whose simulated
    covariance has the least sum of log variances (the smallest intervals overall)."""
    best, score = {f: 1.0 for f in families}, math.inf
    for combo in itertools.product(WEIGHT_GRID, repeat=len(families)):
        if max(combo) != 1.0:
            continue
        w = dict(zip(families, combo, strict=True))
        var = np.diag(mom.covariance(w)[0])
        value = float(np.sum(np.log(var))) if np.all(var > 0) else math.inf
        if value < score:
            best, score = w, value
    return best


def identify(model: Model, measured: Mapping[str, np.ndarray], keys: Sequence[FitKey], *,
             noise_model: NoiseModel | None = None, noise_runs: int = NOISE_RUNS,
             step: float = DEFAULT_STEP, max_evaluations: int = 200,
             on_eval: Callable[[int], None] | None = None) -> Identification:
    """Fit `keys` so that `model` reproduces `measured` (signal -> array, any shape, ordered
    in time or frequency when raveled). With `noise_model` (the model with the machine's
    noise, at given seeds) the weights, the screening and the covariance come from
    `noise_runs` simulated noise realisations; without it, from the residual (Newey-West).
    See the module docstring for the method."""
    # Longer than ~80 lines on purpose: the stages (start and screening, fit, covariance and
    # bias, groups, report) run once each in this order and share the problem's state (free
    # keys, weights, Jacobians, realisations); split, each would pass a dozen arrays along.
    if noise_model is not None and not MIN_NOISE_RUNS <= noise_runs <= MAX_NOISE_RUNS:
        raise ParameterError(f"noise_runs: must be in [{MIN_NOISE_RUNS}, {MAX_NOISE_RUNS}], "
                             f"got {noise_runs}")
    evaluate = _Evaluator(model, on_eval)
    noise = None if noise_model is None else _NoiseRuns(noise_model, noise_runs, on_eval)
    p = len(keys)
    prob = _Problem(evaluate, keys, list(range(p)), measured, {}, step)
    scales = prob.scales
    z0 = np.array([k.start for k in keys]) / scales
    bounds = (np.array([k.low for k in keys]) / scales, np.array([k.high for k in keys]) / scales)
    initial = evaluate([prob.values(z0)])[0]
    prob.sigma = signal_sigmas(initial, measured)
    jac0, sig0 = prob.jac_all(z0, bounds[1])
    dev0 = _NoiseSummary()
    if noise is not None:  # the signals' Jacobian needs no weights; the residual's does
        dev0 = noise.deviations(prob.values(z0), 0, sig0)
        prob.sigma = _noise_sigmas(dev0, list(measured))
        jac0 = prob.jac_all(z0, bounds[1], signals=False)[0]  # the evaluations are cached
    groups, dirs = _groups(jac0, None)
    held = sorted({k for g in groups for k in g[1:]} | {g[0] for g in groups if len(g) == 1})
    prob.free = [k for k in range(p) if k not in held]
    suggestions: dict[int, str] = {}
    weights: dict[str, float] = {}
    if noise is not None and prob.free:
        weights, poor = _screen(prob, sig0, dev0, initial, noise_runs)
        for k, text in poor.items():
            groups.append([k])
            dirs.append(np.eye(p)[k])
            suggestions[k] = text
        held = sorted(set(held) | set(poor))
        prob.free = [k for k in range(p) if k not in held]
        prob.factor = {s: weights[family(s)] for s in measured}
    # what the unmeasured signals do along each direction found so far, for the suggestions:
    # the start's Jacobians (every signal at every sample) need not be kept through the fit
    start_changes = {id(d): _changes(d, sig0, jac0, set(measured)) for d in dirs}
    del jac0, sig0
    z_fit, message, converged = _fit(prob, z0, bounds, max_evaluations, noise is None)
    zf = prob.values(z_fit) / scales
    free, prob.free = prob.free, list(range(p))  # the final Jacobian over every key
    jac, sig = prob.jac_all(zf, bounds[1])
    pred = evaluate([prob.values(zf)])[0]
    r = prob.residual(pred)
    cov = np.full((p, p), np.nan)
    dof = 1
    if noise is None:
        cov[np.ix_(free, free)] = _covariance(jac[:, free], r, measured)
        dof = max(r.size - len(free), 1)
    elif free:
        dev = noise.deviations(prob.values(zf), noise_runs, sig)
        mom = _Moments.of(sig, dev, prob.sigma, free, scales)
        spread, shift = mom.covariance(weights)
        # the noise-free twin is not the mean response (the loop's noise meets the current
        # clamp and the force law): move the estimate by the mean shift the simulated noise
        # causes, and count that estimate's own scatter (1/M of the spread)
        cov[np.ix_(free, free)] = spread * (1.0 + 1.0 / noise_runs)
        zf[free] = np.clip(zf[free] - shift, bounds[0][free], bounds[1][free])
        pred = evaluate([prob.values(zf)])[0]
        dof = noise_runs - 1
    sd = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    for g, d in zip(*_groups(jac[:, free], corr[np.ix_(free, free)]), strict=True):
        full = np.zeros(p)
        full[free] = d
        groups.append([free[k] for k in g])
        dirs.append(full)
    values = prob.values(zf)
    half = float(stats.t.ppf(0.975, dof)) * sd * scales
    for k in free:  # the data leave it undetermined: its interval is wider than POORLY
        if not any(k in g for g in groups) and \
                not half[k] <= keys[k].poorly * keys[k].unit_scale:
            groups.append([k])
            dirs.append(np.eye(p)[k])
            suggestions[k] = (f"{keys[k].key} is poorly determined by these data: its 95 % "
                              f"half-interval is {100 * half[k] / keys[k].unit_scale:.0f} % "
                              f"of its scale (more than {100 * keys[k].poorly:.0f} %); a "
                              f"record that "
                              f"excites it more would determine it")
    groups, dirs = _merge(groups, dirs)
    texts = [suggestions.get(g[0]) if len(g) == 1 and g[0] in suggestions else
             _suggest([keys[k].key for k in g], start_changes[id(d)]
                      if g[0] in held and id(d) in start_changes
                      else _changes(d, sig, jac, set(measured)), pred)
             for g, d in zip(groups, dirs, strict=True)]
    estimates = _estimates(keys, values, sd * scales, half, held, groups)
    jn = jac / np.where(np.linalg.norm(jac, axis=0) > 0, np.linalg.norm(jac, axis=0), 1.0)
    sv = np.linalg.svd(jn, compute_uv=False) if jn.size else np.zeros(0)
    return Identification(
        keys=tuple(k.key for k in keys), estimates=estimates,
        not_identifiable=[[keys[k].key for k in g] for g in groups],
        suggestions=[t for t in texts if t],
        residual_rms={s: _rms(pred[s] - y) for s, y in measured.items()},
        initial_rms={s: _rms(initial[s] - y) for s, y in measured.items()},
        noise_sigma=prob.sigma, correlation=corr,
        condition=float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else math.inf,
        singular_values=sv, evaluations=evaluate.count + (noise.count if noise else 0),
        converged=converged, message=message, prediction=pred, start_prediction=initial,
        covariance="noise simulation" if noise is not None else "newey-west",
        weights=weights, noise_runs=noise.count if noise else 0)


def _screen(prob: _Problem, sig0: Mapping[str, np.ndarray], dev0: _NoiseSummary,
            initial: Mapping[str, np.ndarray], runs: int
            ) -> tuple[dict[str, float], dict[int, str]]:
    """Before the fit, from the simulated noise at the start: the family weighting, and the
    free keys whose predicted 95 % half-interval exceeds POORLY of their scale (held, with
    what would determine them: an unmeasured signal family whose addition brings the
    interval within POORLY, else a record that excites the key more)."""
    free = prob.free
    families = sorted({family(s) for s in prob.measured})
    mom = _Moments.of(sig0, dev0, prob.sigma, free, prob.scales)
    weights = _best_weights(mom, families)
    tq = float(stats.t.ppf(0.975, runs - 1))
    half = tq * np.sqrt(np.diag(mom.covariance(weights)[0]))
    poor = [j for j, k in enumerate(free) if not half[j] <= prob.keys[k].poorly]
    if not poor:
        return weights, {}
    others = [s for s in sig0 if s not in prob.measured and s in dev0]
    extra = _Moments.of(sig0, dev0, {**prob.sigma, **_noise_sigmas(dev0, others)}, free,
                        prob.scales)
    out: dict[int, str] = {}
    for j in poor:
        key = prob.keys[free[j]].key
        helps = []
        for f in sorted({family(s) for s in others} - set(families)):
            with_f = {**weights, f: 1.0}
            h = tq * math.sqrt(extra.covariance(with_f)[0][j, j])
            if h <= prob.keys[free[j]].poorly:
                helps.append(f"{f}_*" if f in ("gap", "vs", "i", "S") else f)
        way = (f"measuring {' or '.join(helps)} would determine it" if helps else
               "no other signal of this record would: it needs a record that excites it "
               "more (for the mass and the lags a lift-off from the pads, or a larger load "
               "or an injected test signal)")
        out[free[j]] = (f"{key} is not determined by these data: the model with the stated "
                        f"noise predicts a 95 % half-interval of "
                        f"{100 * half[j]:.0f} % "
                        f"of its scale; held at its start value, not fitted to the noise; {way}")
    return weights, out


def _fit(prob: _Problem, z0: np.ndarray, bounds: tuple[np.ndarray, np.ndarray],
         max_evaluations: int, reweight: bool) -> tuple[np.ndarray, str, bool]:
    """Stage 1 from z0 with the starting weights; if `reweight`, stage 2 re-weighted by the
    stage-1 residual RMS per signal (only if some weight changed by more than REWEIGHT). The
    free variables."""
    f = prob.free
    if not f:
        return np.zeros(0), "no identifiable key to fit", True
    low, high = bounds[0][f], bounds[1][f]
    z = z0[f]
    message, converged = "", False
    for _stage in range(2 if reweight else 1):
        budget = max(max_evaluations - prob.evaluate.count, 2 * (len(f) + 1))
        res = least_squares(prob.fun, z, jac=lambda x: prob.jac_all(x, high, False)[0],
                            bounds=(low, high), method="trf", x_scale=1.0,
                            max_nfev=max(budget // (len(f) + 1), 2), xtol=1e-6, ftol=1e-6)
        # keep the outcome, not the result (its Jacobian and residual: a record's size each)
        z, message, converged = res.x, str(res.message), bool(res.status > 0)
        del res
        if not reweight:
            break
        pred = prob.evaluate([prob.values(z)])[0]
        sigma = signal_sigmas(pred, prob.measured)
        ratio = [sigma[s] / prob.sigma[s] for s in sigma]
        prob.sigma = sigma
        if max(ratio) < REWEIGHT and min(ratio) > 1 / REWEIGHT:
            break
    return z, message, converged


def _estimates(keys: Sequence[FitKey], values: np.ndarray, sd: np.ndarray, half: np.ndarray,
               held: Sequence[int], groups: list[list[int]]) -> dict[str, Estimate]:
    """Each key's Estimate (SI): held keys have none; keys in a group are marked."""
    out: dict[str, Estimate] = {}
    for k, key in enumerate(keys):
        v = float(values[k])
        if k in held:
            out[key.key] = Estimate(v, None, None, False,
                                    "held at its start value: not identifiable from these data")
            continue
        ok = math.isfinite(sd[k])
        group = next((g for g in groups if k in g), None)
        edge = 1e-6 * key.unit_scale  # the trust region stops short of a bound
        inside = key.low + edge < v < key.high - edge
        side = "lower" if v <= key.low + edge else "upper"
        if group is not None and len(group) == 1:  # the fit wandered: keep the start value
            out[key.key] = Estimate(
                key.start, None, None, False,
                f"held at its start value: the data leave it undetermined (its 95 % interval "
                f"is wider than its scale; the fit had reached {v:.6g}"
                + ("" if inside else f", its {side} bound") + ")")
            continue
        note = "" if group is None else (
            "fitted for its group (the others held): the value carries the group's "
            "combination" if group[0] == k else
            "strongly correlated with its group: see not_identifiable")
        if group is None and not inside:
            note = (f"at its {side} bound: the fit stopped there (a start nearer the value, "
                    f"or a wider range, may find a better minimum)")
        out[key.key] = Estimate(v, float(sd[k]) if ok else None,
                                (v - float(half[k]), v + float(half[k])) if ok else None,
                                ok and group is None and not note, note)
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.abs(x) ** 2)))


def _covariance(jac: np.ndarray, r: np.ndarray, measured: Mapping[str, np.ndarray]
                ) -> np.ndarray:
    """Sandwich covariance (in z) with a Newey-West estimate of J' Omega J.

    Signals sampled on one axis (every time series at the data's times, every channel at the
    same frequencies) are summed sample by sample before the lags are taken, so residuals
    correlated across signals (a channel's gap, voltage and current all carry its sensor
    noise) count once, not as independent evidence; otherwise each signal on its own.
    """
    bread = np.linalg.pinv(jac.T @ jac)
    sizes = [np.asarray(y).size for y in measured.values()]
    bounds = np.cumsum([0, *sizes])
    parts = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
    lags = [min(2 * decorrelation_lag(r[rows]), n // 4) for rows, n in zip(parts, sizes,
                                                                            strict=True)]
    if len(set(sizes)) == 1:
        g = sum(jac[rows] * r[rows, None] for rows in parts)
        lag = max(2 * decorrelation_lag(g[:, k]) for k in range(g.shape[1]))
        meat = hac_meat(g, np.ones(sizes[0]), min(max(lag, *lags), sizes[0] // 4))
    else:
        meat = sum(hac_meat(jac[rows], r[rows], lag) for rows, lag in zip(parts, lags,
                                                                          strict=True))
    return bread @ meat @ bread


def _changes(direction: np.ndarray, sig: Mapping[str, np.ndarray], jac: np.ndarray,
             measured: set[str]) -> dict[str, float]:
    """RMS change (its unit) of each unmeasured signal along a group's null `direction` (in
    unit-column space of the residual Jacobian `jac`), for a unit change of its dominant key."""
    norms = np.linalg.norm(jac, axis=0)
    dz = direction / np.where(norms > 0, norms, 1.0)
    dz = dz / max(float(np.abs(dz).max()), 1e-300)  # a unit change of the dominant key
    return {s: _rms(j @ dz) for s, j in sig.items() if s not in measured}


def _suggest(group: list[str], changes: Mapping[str, float], pred: Mapping[str, np.ndarray]
             ) -> str:
    """Which unmeasured signals change along the group's null direction (`changes`, relative
    to their size in `pred`), so would separate it."""
    effect = {}
    for s, change in changes.items():
        scale = _rms(pred[s] - np.mean(pred[s])) or _rms(pred[s])
        if scale > 0:
            effect[s] = change / scale
    names = [s for s, e in sorted(effect.items(), key=lambda kv: -kv[1]) if e > SEPARATES]
    if len(group) == 1:
        head = f"{group[0]} has no effect on the measured signals"
    else:
        head = f"{', '.join(group)} enter the measured signals only as a combination"
    if not names:
        return f"{head}; none of the model's other signals separates them either"
    kinds = sorted({_kind(s) for s in names[:6]})
    return f"{head}; measuring {' or '.join(kinds)} would separate them ({', '.join(names[:3])})"


def _kind(signal: str) -> str:
    """'vs_z1' -> 'vs_*' (a signal family), pose names as they are."""
    head, sep, _ = signal.partition("_")
    return f"{head}_*" if sep else signal


__all__ = ["DEFAULT_STEP", "JAC", "MAX_CORRELATION", "RCOND", "ZERO_SCALE", "Estimate",
           "FitKey", "Identification", "Model", "NoiseModel", "decorrelation_lag", "hac_meat",
           "identify", "noise_level"]
