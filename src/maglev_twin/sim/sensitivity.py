"""The twin's side of the ISO 14839-3 sensitivity measurement: injection runs and estimates.

Every measurement point is its own short twin run from the levitated equilibrium
(``initial.on_pads = false``, no offsets, no events, the motor holding x): a test voltage E
is added at one channel's sensor output from t = 0 (:class:`~maglev_twin.sim.injection.
Injection`), the first `settle` seconds are discarded, and the estimate is taken over whole
periods after it (:mod:`maglev_twin.analysis.sensitivity`). The settling time is five decay
times of the closed loop's slowest mode above 1 Hz (7.5 ms for gain set B), whatever the
frequency: the cycles in it are discarded (at 10 Hz, with the lock-in's ramp taking up the
integrator's slow drift, the measured S is within 5e-6 of the analytic one).

- Stepped sine: log-spaced frequencies, then REFINE_PASSES passes of REFINE_POINTS points
  between the neighbours of each channel's measured maximum (every channel is measured at
  every frequency, so all share one grid). Analog controller: E is the sine at each step's
  midpoint, held over the step, whose fundamental is A sinc(omega dt/2) sin(omega t) (no
  phase shift). Digital: E is sampled with v_s at the controller's sample instants, and S is
  the sampled loop's.
- Broadband noise: Gaussian E, each value held `hold` steps (the log interval), H1 with
  Welch averaging. Analog: the held E's fundamental is sinc(omega T_h/2) e^{-j omega T_h/2}
  times its samples, so S = 1 + (H - 1)/that (the remaining error is the aliasing of v_s above
  the Nyquist frequency).

Saturation: each run counts the channel-steps whose current state was clipped (kernel) and the
largest logged current as a fraction of its limit, over the whole run.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..analysis import sensitivity as sen
from ..analysis.linear_model import build_linear_model, loop_eigenvalues
from ..analysis.margins import closed_loop_stable, iso_zone
from ..controllers.controller import Controller
from ..io.scenario import Scenario
from ..model.parameters import CHANNELS, ParameterError
from .batch import map_runs
from .compare import scenario_variant
from .injection import Injection
from .realisation import sample_steps_of
from .twin import RunResult, Twin

SAMPLES_PER_PERIOD = 40
"""Logged samples per period of the injected sine, at least (every step at high frequency)."""
MEASURE_CYCLES = 2
MEASURE_FLOOR_S = 2e-3
"""Measurement window: MEASURE_CYCLES periods, or whole periods filling MEASURE_FLOOR_S."""
DEFAULT_SETTLE_S = 0.02
"""Settling time (s) when no continuous linear model gives one (a discrete law)."""
F_LOW, F_HIGH, PER_DECADE = 10.0, 20_000.0, 8
REFINE_PASSES, REFINE_POINTS = 3, 5
NOISE_DURATION_S = 0.4
"""Length (s) of a noise run after settling."""
NOISE_HOLD_STEPS = 5
"""Physics steps each noise value is held (analog controller): 100 kHz at dt = 2 us."""
NOISE_RESOLUTION_HZ = 10.0
"""Welch frequency resolution (Hz) of the noise method."""


def continuous_counterpart(ctl: Controller) -> Controller | None:
    """The analog controller a digital one samples (None if a block is given in discrete
    time)."""
    if any(b.discrete for b in ctl.blocks):
        return None
    return dataclasses.replace(ctl, sample_time=None, delay=False, output_limit=math.inf)


class Peak(NamedTuple):
    """An analytic sensitivity peak: M_s, its frequency (Hz), ISO zone."""

    ms: float
    frequency_hz: float
    zone: str


@dataclass(frozen=True)
class Plan:
    """What every run of a measurement shares: the levitated scenario, step (s), sample steps
    (0: analog) and settling time (s)."""

    scenario: Scenario
    dt: float
    sample_steps: int
    settle_s: float

    @property
    def analytic_kind(self) -> str:
        """What the analytic S is."""
        return ("sampled loop: the plant ZOH-discretised at the sample time, the law as run"
                if self.sample_steps else "continuous loop (the twin's analog loop)")

    def log_every(self, frequency_hz: float) -> int:
        """Log interval (steps) with at least SAMPLES_PER_PERIOD samples a period (digital:
        a whole number of samples)."""
        unit = self.sample_steps or 1
        return unit * max(1, int(1.0 / (frequency_hz * self.dt * unit * SAMPLES_PER_PERIOD)))

    def nyquist_hz(self) -> float:
        """Half the rate the loop is sampled at (Hz): the controller's (digital) or the physics
        step's (analog); nothing above it can be measured."""
        return 0.5 / ((self.sample_steps or 1) * self.dt)


def plan(scenario: Scenario) -> Plan:
    """The levitated version of `scenario` and its settling time; refuses a loop the linear
    model (digital: the sampled one) finds unstable: there is no sensitivity to measure."""
    levitated = scenario_variant(scenario, pose=np.zeros(6), on_pads=False, events=[],
                                 keep_motor=False)
    ctl, p = levitated.controller, levitated.params
    dt = levitated.simulation.timestep
    steps = sample_steps_of(ctl, dt)
    model = build_linear_model(p, controller=ctl)  # digital: the sampled loop
    stable = closed_loop_stable(model)
    lam = loop_eigenvalues(model)[0]
    if not stable:
        raise ParameterError(f"{scenario.source}: the closed loop is unstable (linear "
                             f"{'sampled ' if steps else ''}model): there is no sensitivity "
                             f"to measure")
    return Plan(levitated, dt, steps, sen.settling_time(lam))


@dataclass(frozen=True)
class Point:
    """One measured point: S (complex), its coherence (stepped sine: the fundamental
    fraction), the largest current as a fraction of its limit and in A (peak_current), clipped
    channel-steps, physics steps run."""

    channel: int
    frequency_hz: float
    s: complex
    coherence: float
    limit_fraction: float
    peak_current: float
    clamped: int
    steps: int


def _limit_fraction(result: RunResult) -> tuple[float, float]:
    """(max over channels and samples of i/high or i/low, max |i| A) of a run."""
    low, high = result.params.current_limits()
    i = result.timeseries["current"]
    frac = np.where(i >= 0, i / high, i / low)
    return float(frac.max()), float(np.abs(i).max())


def _check_run(result: RunResult, what: str) -> None:
    s = result.summary
    if s["verdict"] not in ("levitated", "saturated"):
        raise ParameterError(f"{result.scenario.source}: the twin did not stay levitated "
                             f"while injecting {what} ({s['verdict']}): the loop cannot be "
                             f"measured there (lower --amplitude)")


def settle_rows(pl: Plan, every: int) -> int:
    """Logged rows (every `every` steps) within the settling time: the first measured row."""
    return math.ceil(pl.settle_s / (every * pl.dt))


def sine_run(pl: Plan, channel: int, frequency_hz: float, amplitude: float
             ) -> tuple[Scenario, Injection]:
    """(scenario, injection) of one stepped-sine point."""
    every = pl.log_every(frequency_hz)
    row_dt = every * pl.dt
    first = settle_rows(pl, every)
    periods = max(MEASURE_CYCLES, math.ceil(MEASURE_FLOOR_S * frequency_hz))
    measure_rows = max(1, round(periods / (frequency_hz * row_dt)))
    steps = (first + measure_rows) * every
    sc = scenario_variant(pl.scenario, duration=steps * pl.dt, log_interval=every,
                          name=f"{pl.scenario.name}_{CHANNELS[channel]}_{frequency_hz:.6g}Hz")
    inj = Injection(channel, 0, amplitude, frequency_hz, 0.0 if pl.sample_steps else 0.5)
    return sc, inj


def sine_estimate(pl: Plan, result: RunResult) -> Point:
    """The stepped-sine point of a finished injection run."""
    inj = result.injection
    _check_run(result, f"{inj.frequency_hz:g} Hz")
    first_row = settle_rows(pl, int(result.summary["log_interval_steps"]))
    ts = result.timeseries
    t, vs = ts["t"][first_row:], ts["sensor_voltage"][first_row:, inj.channel]
    w = 2 * np.pi * inj.frequency_hz
    hold = 1.0 if pl.sample_steps else float(np.sinc(w * pl.dt / (2 * np.pi)))
    e = -1j * inj.amplitude * hold  # phasor of A sin(omega t), times the hold's gain
    s, fraction = sen.sine_sensitivity(t, vs, inj.frequency_hz, e)
    frac, peak = _limit_fraction(result)
    return Point(inj.channel, inj.frequency_hz, s, fraction, frac, peak,
                 int(result.summary["clamped_channel_steps"]), int(result.summary["steps"]))


def measure_sine(pl: Plan, channels: Sequence[int], frequencies: np.ndarray,
                 amplitude: float, refine_passes: int = REFINE_PASSES,
                 nthread: int = 2, tick: Callable[[int], None] | None = None) -> list[Point]:
    """Stepped sine at `frequencies` (Hz) on every channel, then `refine_passes` passes of
    REFINE_POINTS frequencies around each channel's measured maximum (all channels measured
    at each new frequency). Points come back sorted by channel, then frequency."""
    points: list[Point] = []
    todo = np.unique(np.asarray(frequencies, float))
    for _ in range(refine_passes + 1):
        runs = [sine_run(pl, k, f, amplitude) for k in channels for f in todo]
        points += map_runs([r[0] for r in runs], _counted(lambda r: sine_estimate(pl, r), tick),
                           [r[1] for r in runs], nthread)
        done = np.unique([p.frequency_hz for p in points])
        new: list[np.ndarray] = []
        for k in channels:
            mine = sorted((p for p in points if p.channel == k), key=lambda p: p.frequency_hz)
            f = np.array([p.frequency_hz for p in mine])
            new.append(sen.refine_grid(f, np.abs([p.s for p in mine]), REFINE_POINTS))
        cand = np.unique(np.concatenate(new))
        todo = cand[~np.isclose(cand[:, None], done[None, :], rtol=1e-9).any(axis=1)]
        if todo.size == 0:
            break
    return sorted(points, key=lambda p: (p.channel, p.frequency_hz))


def _counted(estimate: Callable[[RunResult], Any], tick: Callable[[int], None] | None
             ) -> Callable[[RunResult], Any]:
    """A run's finish: its estimate (the run's arrays are dropped with it), counted done."""

    def finish(result: RunResult) -> Any:
        out = estimate(result)
        if tick is not None:
            tick(1)
        return out

    return finish


def noise_run(pl: Plan, channel: int, amplitude: float, seed: int,
              duration: float = NOISE_DURATION_S) -> tuple[Scenario, Injection]:
    """(scenario, injection) of a broadband-noise run: E Gaussian with rms `amplitude` (V),
    each value held (and logged) `hold` steps, for the settling time + duration seconds."""
    hold = pl.sample_steps or NOISE_HOLD_STEPS
    rows = settle_rows(pl, hold) + math.ceil(duration / (hold * pl.dt))
    rng = np.random.default_rng([seed, channel])
    inj = Injection(channel, 0, noise=amplitude * rng.standard_normal(rows), hold_steps=hold)
    sc = scenario_variant(pl.scenario, duration=rows * hold * pl.dt, log_interval=hold,
                          name=f"{pl.scenario.name}_{CHANNELS[channel]}_noise")
    return sc, inj


def noise_estimate(pl: Plan, result: RunResult, f_low: float, f_high: float) -> list[Point]:
    """The H1 points (Welch bins within f_low..f_high Hz) of a finished noise run."""
    inj = result.injection
    _check_run(result, "noise")
    first_row = settle_rows(pl, inj.hold_steps)
    ts = result.timeseries
    e = ts["injection"][first_row:]
    ec = ts["sensor_voltage"][first_row:, inj.channel] + e
    fs = 1.0 / (inj.hold_steps * pl.dt)
    nperseg = min(e.size, round(fs / NOISE_RESOLUTION_HZ))
    f, h, coh = sen.h1_estimate(e, ec, fs, nperseg)
    if not pl.sample_steps:  # the held E's fundamental: sinc(w T/2) e^{-j w T/2} x sample
        th = inj.hold_steps * pl.dt
        h = 1.0 + (h - 1.0) / (np.sinc(f * th) * np.exp(-1j * np.pi * f * th))
    keep = (f >= f_low) & (f <= min(f_high, 0.5 * fs))
    frac, peak = _limit_fraction(result)
    clamped, steps = int(result.summary["clamped_channel_steps"]), int(result.summary["steps"])
    return [Point(inj.channel, float(fk), complex(hk), float(ck), frac, peak, clamped, steps)
            for fk, hk, ck in zip(f[keep], h[keep], coh[keep], strict=True)]


def measure_noise(pl: Plan, channels: Sequence[int], amplitude: float, f_low: float,
                  f_high: float, seed: int = 0, nthread: int = 2,
                  tick: Callable[[int], None] | None = None,
                  duration: float = NOISE_DURATION_S) -> list[Point]:
    """Broadband-noise H1 on every channel, one run each of `duration` s after settling."""
    runs = [noise_run(pl, k, amplitude, seed, duration) for k in channels]
    estimate = _counted(lambda r: noise_estimate(pl, r, f_low, f_high), tick)
    return [pt for pts in map_runs([r[0] for r in runs], estimate, [r[1] for r in runs],
                                   nthread) for pt in pts]


def analytic(pl: Plan, channels: Sequence[int], frequency_hz: np.ndarray) -> np.ndarray:
    """S (len(channels), n) of the linear model at the sensor outputs (digital: the sampled
    loop's, at z = e^{j omega T})."""
    model = build_linear_model(pl.scenario.params, controller=pl.scenario.controller)
    return np.array([sen.analytic_sensitivity(model, k, frequency_hz) for k in channels])


def analytic_peaks(pl: Plan, channels: Sequence[int]) -> list[Peak]:
    """Each channel's analytic peak (digital: the sampled loop's, up to Nyquist)."""
    model = build_linear_model(pl.scenario.params, controller=pl.scenario.controller)
    stable = closed_loop_stable(model)
    return [Peak(m.ms, m.ms_frequency_hz, m.zone) for m in
            (sen.analytic_margins(model, k, stable) for k in channels)]


def continuous_peaks(pl: Plan, channels: Sequence[int]) -> list[Peak] | None:
    """A digital loop's peaks as the continuous loop of its analog counterpart would have
    them (None for an analog loop or a law given in discrete time)."""
    analog = continuous_counterpart(pl.scenario.controller) if pl.sample_steps else None
    if analog is None:
        return None
    model = build_linear_model(pl.scenario.params, controller=analog)
    stable = closed_loop_stable(model)
    return [Peak(m.ms, m.ms_frequency_hz, m.zone) for m in
            (sen.analytic_margins(model, k, stable) for k in channels)]


@dataclass(frozen=True)
class Measurement:
    """A finished measurement on one shared grid: frequency_hz (n,), channel indices (m,),
    measured and analytic S (m, n) complex, coherence (m, n) (stepped sine: the fundamental
    fraction), limit_fraction, peak_current (A) and clamped channel-steps (m, n), the analytic
    peaks (and a digital law's continuous ones)."""

    plan: Plan
    method: str
    amplitude: float
    channels: tuple[int, ...]
    frequency_hz: np.ndarray
    s_measured: np.ndarray
    s_analytic: np.ndarray
    coherence: np.ndarray
    limit_fraction: np.ndarray
    peak_current: np.ndarray
    clamped: np.ndarray
    steps: int
    peaks: tuple[Peak, ...]
    continuous: tuple[Peak, ...] | None


def assemble(pl: Plan, method: str, amplitude: float, channels: Sequence[int],
             points: Sequence[Point]) -> Measurement:
    """The points of every channel on their common grid, with the analytic S there."""
    f = np.unique([p.frequency_hz for p in points])
    index = {v: j for j, v in enumerate(f)}
    row = {k: i for i, k in enumerate(channels)}
    shape = (len(channels), f.size)
    s, coh, frac, amps = (np.zeros(shape, complex), np.zeros(shape), np.zeros(shape),
                          np.zeros(shape))
    clamped = np.zeros(shape, np.int64)
    seen = np.zeros(shape, bool)
    for p in points:
        i, j = row[p.channel], index[p.frequency_hz]
        s[i, j], coh[i, j], frac[i, j], amps[i, j] = (p.s, p.coherence, p.limit_fraction,
                                                       p.peak_current)
        clamped[i, j] = p.clamped
        seen[i, j] = True
    if not seen.all():
        raise RuntimeError("sensitivity: every channel must be measured at every frequency")
    steps = sum({(p.channel, p.frequency_hz): p.steps for p in points}.values()) if (
        method == "sine") else sum({p.channel: p.steps for p in points}.values())
    sa, peaks = analytic(pl, channels, f), analytic_peaks(pl, channels)
    cont = continuous_peaks(pl, channels)
    return Measurement(pl, method, amplitude, tuple(channels), f, s, sa, coh, frac, amps,
                       clamped, steps, tuple(peaks), None if cont is None else tuple(cont))


def channel_report(m: Measurement, i: int) -> dict[str, Any]:
    """The JSON entry of the i-th measured channel (see the README's commissioning section)."""
    f, s = m.frequency_hz, m.s_measured[i]
    ms, f_peak = sen.peak(f, np.abs(s))
    pk = m.peaks[i]
    saturated = m.clamped[i] > 0
    worst = int(np.argmax(m.limit_fraction[i]))
    dev = np.abs(s) / np.abs(m.s_analytic[i]) - 1.0
    top = int(np.argmax(np.abs(s)))
    entry: dict[str, Any] = {
        "ms_measured": ms, "peak_hz_measured": f_peak, "zone_measured": iso_zone(ms),
        # a maximum on the band's edge, or an analytic peak outside it, is not the peak: the
        # measured M_s and zone are then lower bounds
        "peak_in_band": bool(0 < top < f.size - 1 and f[0] <= pk.frequency_hz <= f[-1]),
        "ms_analytic": pk.ms, "peak_hz_analytic": pk.frequency_hz, "zone_analytic": pk.zone,
        "ms_error_rel": ms / pk.ms - 1.0, "peak_hz_error_rel": f_peak / pk.frequency_hz - 1.0,
        "analytic_model": m.plan.analytic_kind,
        "max_abs_s_deviation_rel": float(np.max(np.abs(dev[~saturated]))) if (
            ~saturated).any() else None,
        "max_coherence_loss": float(np.max(1.0 - m.coherence[i])),
        "max_limit_fraction": float(m.limit_fraction[i, worst]),
        "max_limit_fraction_at_hz": float(f[worst]),
        "max_current_A": float(m.peak_current[i].max()),
        "linear_limit_amplitude_V": m.amplitude / float(m.limit_fraction[i, worst]),
        "saturated_points": [],
    }
    if m.continuous is not None:
        c = m.continuous[i]
        entry["continuous_approximation"] = {"ms": c.ms, "peak_hz": c.frequency_hz,
                                             "zone": c.zone}
    for j in np.flatnonzero(saturated):
        entry["saturated_points"].append({
            "frequency_hz": float(f[j]), "clamped_channel_steps": int(m.clamped[i, j]),
            "limit_fraction": float(m.limit_fraction[i, j]), "abs_s_measured": float(abs(s[j])),
            "abs_s_analytic": float(abs(m.s_analytic[i, j])),
            "abs_s_deviation_rel": float(dev[j])})
    return entry


def injection_run(pl: Plan, channel: int, frequency_hz: float, amplitude: float
                  ) -> RunResult:
    """The full run (all time series) of one stepped-sine point, e.g. for a recording."""
    sc, inj = sine_run(pl, channel, frequency_hz, amplitude)
    return Twin(sc, injection=inj).run()


__all__ = ["Measurement", "Peak", "Plan", "Point", "analytic", "analytic_peaks", "assemble",
           "channel_report", "continuous_counterpart", "continuous_peaks", "injection_run",
           "measure_noise", "measure_sine", "noise_estimate", "noise_run", "plan",
           "settle_rows", "sine_estimate", "sine_run"]
