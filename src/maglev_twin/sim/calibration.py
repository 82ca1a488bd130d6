"""Calibrating the twin to a machine: the model responses that identification fits.

Two models of one scenario with some parameter keys changed:

* time series: the compiled MuJoCo twin, every batch of parameter vectors run on `nthread`
  threads (:func:`~maglev_twin.sim.batch.run_batch`), sampled at the data's times (linear
  interpolation of the logged samples; the log interval is the data's sample interval when
  that is a whole number of physics steps). The scenario's ``sensor_noise`` events are left
  out: the deterministic response is fitted, the noise is what the residual is.
* frequency responses: the linear model's loop-at-a-time sensitivity of each channel,
  S = 1/(1 + L) with L cut at the amplifier input (:func:`~maglev_twin.analysis.margins.
  channel_loop`), at the data's frequencies.

:func:`calibrate` fits with :func:`~maglev_twin.analysis.identification.identify` and returns
the estimates, the calibrated scenario (its TOML data) and the measured and calibrated signals.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.identification import (
    DEFAULT_STEP,
    JAC,
    NOISE_RUNS,
    ZERO_SCALE,
    FitKey,
    Identification,
    Model,
    NoiseModel,
    identify,
)
from ..io.measurements import SIGNAL_FAMILIES, FrequencyData, TimeSeriesData
from ..io.scenario import LAG_RESOLUTION, Scenario, scenario_from_dict, set_dotted
from ..model.geometry import POSE
from ..model.parameters import CHANNELS, ParameterError, Parameters, Spec
from .batch import map_runs, run_batch
from .prediction import compared_samples, predict_currents, predictable, uniform_interval
from .twin import RunResult


def _spec_of(p: Parameters, key: str) -> tuple[Spec, float]:
    """The Spec and current value of dotted parameter `key` (control.channels.<ch>.<gain> too)."""
    parts = key.split(".")
    node: Any = p
    if parts[:2] == ["control", "channels"] and len(parts) == 4 and parts[2] in CHANNELS:
        node = p.control.channel_gains()[CHANNELS.index(parts[2])]
        parts = parts[3:]
    for k, part in enumerate(parts):
        if not dataclasses.is_dataclass(node):
            break
        found = {f.name: f for f in dataclasses.fields(node)}.get(part)
        if found is None:
            break
        value = getattr(node, part)
        if k == len(parts) - 1 and "spec" in found.metadata:
            spec = found.metadata["spec"]
            if spec.kind == "number":
                return spec, float(value)
            break
        node = value
    raise ParameterError(f"--fit {key}: not a numeric parameter key (e.g. table.mass, "
                         f"electronics.sensor_time_constant, geometry.delta, "
                         f"electronics.sensor_scale.z1)")


_LAGS = ("electronics.sensor_time_constant", "electronics.amplifier_time_constant")


def fit_keys(scenario: Scenario, keys: Sequence[str]) -> list[FitKey]:
    """FitKeys of dotted parameter keys ("parameters." prefix optional), starting at the
    scenario's values and bounded by their Spec ranges."""
    out = []
    for raw in keys:
        key = raw.removeprefix("parameters.")
        if any(k.key == key for k in out):
            raise ParameterError(f"--fit {raw}: given twice")
        spec, value = _spec_of(scenario.params, key)
        low = math.nextafter(spec.low, math.inf) if spec.low_open else spec.low
        if key in _LAGS:  # the timestep must resolve the lags (io.scenario LAG_RESOLUTION)
            low = max(low, LAG_RESOLUTION * scenario.simulation.timestep)
        out.append(FitKey(key, value, low, spec.high))
    if not out:
        raise ParameterError("--fit: name at least one parameter key")
    return out


NOISE_SEED_BASE = 2**40
"""Noise realisation j of a fit draws event n's sensor noise from seed NOISE_SEED_BASE +
1000 j + n: far from any seed a scenario states, so never the data's own sequence."""
REALISATIONS_PER_SALT = 4096
"""Realisation indices reserved per data record (its salt, a hash of the data)."""


def data_salt(measured: Mapping[str, np.ndarray]) -> int:
    """A number (0 .. 2**20 - 1) from the measured data's bytes: each record draws its own
    noise realisations (independent between records, the same for the same record)."""
    digest = hashlib.sha256()
    for name, y in sorted(measured.items()):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(y, dtype=float).tobytes())
    return int.from_bytes(digest.digest()[:8], "little") % 2**20


def has_noise(scenario: Scenario) -> bool:
    """Whether the scenario states a sensor noise (a sensor_noise event with RMS > 0)."""
    return any(e.get("kind") == "sensor_noise" and float(e.get("value", 0.0)) > 0.0
               for e in scenario.data.get("events", []))


def scenario_with(scenario: Scenario, keys: Sequence[str], values: Sequence[float],
                  simulation: Mapping[str, Any] | None = None, drop_noise: bool = False,
                  noise_realisation: int | None = None) -> Scenario:
    """`scenario` with parameter `keys` set to `values` (and [simulation] keys replaced),
    validated again; `drop_noise` leaves its sensor_noise events out, `noise_realisation` j
    reseeds them (NOISE_SEED_BASE)."""
    data = copy.deepcopy(dict(scenario.data))
    for key, value in zip(keys, values, strict=True):
        set_dotted(data, ["parameters", *key.split(".")], float(value))
    if simulation:
        data.setdefault("simulation", {}).update(simulation)
    if drop_noise:
        data["events"] = [e for e in data.get("events", []) if e.get("kind") != "sensor_noise"]
    elif noise_realisation is not None:
        data["events"] = [{**e, "seed": NOISE_SEED_BASE + 1000 * noise_realisation + n}
                          if e.get("kind") == "sensor_noise" else e
                          for n, e in enumerate(data.get("events", []))]
    return scenario_from_dict(data, scenario.source, scenario.name, base_dir=base_dir(scenario))


def base_dir(scenario: Scenario) -> Path:
    """The folder the scenario's own file names are relative to."""
    source = scenario.source.split(" (with ")[0]
    return Path(source).parent if not source.startswith("<") else Path.cwd()


def log_interval_for(t: np.ndarray, timestep: float) -> int:
    """Physics steps per data sample when the samples are uniform whole steps apart, else 1."""
    if t.size < 2:
        return 1
    d = np.diff(t)
    k = round(float(np.median(d)) / timestep)
    uniform = k >= 1 and np.allclose(d, k * timestep, rtol=1e-6, atol=1e-3 * timestep)
    return k if uniform else 1


def time_signals(ts: Mapping[str, np.ndarray], t: np.ndarray) -> dict[str, np.ndarray]:
    """Every TIME_SIGNALS signal of a run's time series at times `t` (linear interpolation;
    past the end of a run that diverged, its last sample)."""
    t_run = np.asarray(ts["t"])
    out: dict[str, np.ndarray] = {}
    for fam, (key, _, _) in SIGNAL_FAMILIES.items():
        for k, ch in enumerate(CHANNELS):
            out[f"{fam}_{ch}"] = np.interp(t, t_run, ts[key][:, k])
    for k, name in enumerate(POSE):
        out[name] = np.interp(t, t_run, ts["pose"][:, k])
    return out


@dataclass(frozen=True)
class PredictedCurrents:
    """The measured currents predicted from the measured sensor voltages (sim.prediction):
    the channels (indices) whose current is fitted, and the data that drive the prediction."""

    channels: tuple[int, ...]
    t: np.ndarray
    vs: np.ndarray
    current: np.ndarray
    compared: np.ndarray

    def of(self, sc: Scenario, vs: np.ndarray | None = None,
           current: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """i_<ch> of the fitted channels predicted with the electronics of `sc`, driven by the
        data's sensor voltages (or by `vs`, `current` of a simulated record: (n, 6) each)."""
        pred = predict_currents(sc.params, sc.controller, self.t,
                                self.vs if vs is None else vs,
                                self.current if current is None else current, self.compared)
        return {f"i_{CHANNELS[k]}": pred[:, k] for k in self.channels}


def predicted_currents(scenario: Scenario, data: TimeSeriesData, fitted: Sequence[str]
                       ) -> PredictedCurrents | None:
    """The prediction of the fitted currents from the sensor voltages, when it applies: the
    scenario states sensor noise, every channel's vs_<ch> is in the data, some i_<ch> is
    fitted, the samples are uniform and the controller is analog; else None (the currents are
    fitted as output error). Without noise the twin's own currents are exact, while the
    prediction's hold between samples is not (a noise-free lift-off logged every 10 us put
    T_a 0.2 % off, far outside intervals from its tiny residual)."""
    chans = tuple(k for k, ch in enumerate(CHANNELS) if f"i_{ch}" in fitted)
    if not chans or not has_noise(scenario) or \
            not all(f"vs_{ch}" in data.signals for ch in CHANNELS) or \
            uniform_interval(data.t) is None or not predictable(scenario.controller):
        return None
    vs = np.column_stack([data.signals[f"vs_{ch}"] for ch in CHANNELS])
    current = np.column_stack([data.signals[f"i_{ch}"] if k in chans else np.zeros(data.t.size)
                               for k, ch in enumerate(CHANNELS)])
    compared = compared_samples(scenario.params, data.t, current)
    compared[:, [k for k in range(len(CHANNELS)) if k not in chans]] = False
    return PredictedCurrents(chans, data.t, vs, current, compared)


def _blocks(sig: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 6) sensor voltages and currents of a run's signals (time_signals)."""
    return (np.column_stack([sig[f"vs_{ch}"] for ch in CHANNELS]),
            np.column_stack([sig[f"i_{ch}"] for ch in CHANNELS]))


def twin_model(scenario: Scenario, keys: Sequence[str], t: np.ndarray, nthread: int = 2,
               currents: PredictedCurrents | None = None) -> Model:
    """The twin's response at times `t` as a Model (without the scenario's sensor noise);
    with `currents`, those currents predicted from the data's sensor voltages instead."""
    build = _builder(scenario, keys, t)

    def model(vectors: Sequence[np.ndarray]) -> list[dict[str, np.ndarray]]:
        scs = [build(v) for v in vectors]
        out = map_runs(scs, lambda r: time_signals(r.timeseries, t), nthread=nthread)
        if currents is not None:
            for sig, sc in zip(out, scs, strict=True):
                sig.update(currents.of(sc))
        return out

    return model


NOISE_CHUNK = 4
"""Noisy runs at once (two a thread); each run is reduced to its signals at the data's times
as it ends, and the realisations are handed on one at a time (NoiseModel's generator)."""
PREDICTION_STEP = 1e-3
"""Relative step of the currents' prediction derivative per realisation."""


def twin_noise_model(scenario: Scenario, keys: Sequence[str], t: np.ndarray,
                     nthread: int = 2, salt: int = 0,
                     currents: PredictedCurrents | None = None) -> NoiseModel | None:
    """The twin with the scenario's sensor noise, reseeded per realisation (realisation j
    of record `salt` is index salt REALISATIONS_PER_SALT + j), as a NoiseModel: each noisy
    run minus the noise-free run; for `currents`, each noisy run's currents minus their
    prediction from its own sensor voltages, and that prediction's derivative (i_<ch> + JAC)
    with respect to the keys that enter it. None when the scenario states no sensor
    noise."""
    if not has_noise(scenario):
        return None
    build = _builder(scenario, keys, t)

    def signals(run: RunResult) -> dict[str, np.ndarray]:
        return time_signals(run.timeseries, t)

    def model(values: np.ndarray, realisations: Sequence[int]
              ) -> Iterator[dict[str, np.ndarray]]:
        base = build(values)
        clean = map_runs([base], signals, nthread=nthread)[0]
        steps = _prediction_steps(values, base) if currents is not None else {}
        for start in range(0, len(realisations), NOISE_CHUNK):
            scs = [build(values, salt * REALISATIONS_PER_SALT + j)
                   for j in realisations[start:start + NOISE_CHUNK]]
            for sig in map_runs(scs, signals, nthread=nthread):
                dev = {s: sig[s] - clean[s] for s in clean}
                if currents is not None:
                    dev.update(_current_deviations(currents, base, steps, sig, len(keys)))
                yield dev

    def _prediction_steps(values: np.ndarray, base: Scenario) -> dict[int, tuple[float,
                                                                               Scenario]]:
        """key index -> (step, scenario) for the keys that change the currents' prediction
        (found on the measured data)."""
        assert currents is not None
        ref = currents.of(base)
        out = {}
        for k in range(len(keys)):
            h = PREDICTION_STEP * (abs(float(values[k])) or ZERO_SCALE)
            trial = build(values + h * np.eye(len(keys))[k])
            if any(np.any(y != ref[s]) for s, y in currents.of(trial).items()):
                out[k] = (h, trial)
        return out

    return model


def _current_deviations(currents: PredictedCurrents, base: Scenario,
                        steps: Mapping[int, tuple[float, Scenario]],
                        sig: Mapping[str, np.ndarray], nkeys: int) -> dict[str, np.ndarray]:
    """A noisy run's currents minus their prediction from its own v_s, and that prediction's
    derivative per key (n, nkeys; forward differences with `steps`, zero for the others)."""
    vs, current = _blocks(sig)
    pred = currents.of(base, vs, current)
    out: dict[str, np.ndarray] = {}
    jac = {s: np.zeros((y.size, nkeys)) for s, y in pred.items()}
    for k, (h, trial) in steps.items():
        for s, y in currents.of(trial, vs, current).items():
            jac[s][:, k] = (y - pred[s]) / h
    for s, y in pred.items():
        out[s] = current[:, CHANNELS.index(s[2:])] - y
        out[s + JAC] = jac[s]
    return out


def _builder(scenario: Scenario, keys: Sequence[str], t: np.ndarray
             ) -> Callable[..., Scenario]:
    """values (, noise realisation) -> the scenario to run over times `t`, logged at their
    interval; without a realisation, noise-free."""
    dt = scenario.simulation.timestep
    every = log_interval_for(t, dt)
    sim = {"duration": float(t[-1]) + every * dt, "log_interval": every}

    def build(values: Sequence[float], realisation: int | None = None) -> Scenario:
        try:
            return scenario_with(scenario, keys, values, sim, drop_noise=realisation is None,
                                 noise_realisation=realisation)
        except ParameterError as exc:  # a trial point inside the keys' ranges, not a machine
            trial = ", ".join(f"{k} = {v:.6g}" for k, v in zip(keys, values, strict=True))
            raise ParameterError(f"--fit: the search reached parameters that make no machine "
                                 f"({trial}: {exc}); start nearer the data or fit fewer "
                                 f"keys") from None

    return build


def sensitivity(scenario: Scenario, frequency_hz: np.ndarray,
                channels: Sequence[str] = CHANNELS) -> dict[str, np.ndarray]:
    """Loop-at-a-time S = 1/(1 + L) (complex) of each channel of the scenario's linear model."""
    from ..analysis.linear_model import build_linear_model
    from ..analysis.margins import channel_loop, frequency_response

    lm = build_linear_model(scenario.params, controller=scenario.controller)
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    return {f"S_{ch}": 1.0 / (1.0 + frequency_response(channel_loop(lm, CHANNELS.index(ch)),
                                                        omega)) for ch in channels}


def as_real(s: np.ndarray) -> np.ndarray:
    """Complex (n,) -> real (2, n): real part, then imaginary part."""
    return np.vstack([s.real, s.imag])


def frequency_model(scenario: Scenario, keys: Sequence[str], frequency_hz: np.ndarray,
                    channels: Sequence[str]) -> Model:
    """The linear model's sensitivities at `frequency_hz` as a Model (each as_real)."""

    def model(vectors: Sequence[np.ndarray]) -> list[dict[str, np.ndarray]]:
        return [{k: as_real(v) for k, v in sensitivity(
            scenario_with(scenario, keys, x), frequency_hz, channels).items()} for x in vectors]

    return model


@dataclass
class Calibration:
    """identify's result with the calibrated scenario and what the comparison figure draws."""

    identification: Identification
    scenario: Scenario
    data: TimeSeriesData | FrequencyData
    measured: dict[str, np.ndarray]
    axis: np.ndarray

    @property
    def estimates(self) -> dict[str, Any]:
        return self.identification.estimates

    def scenario_data(self) -> dict[str, Any]:
        """The calibrated scenario as TOML-ready data (the input scenario with the estimates,
        a state-space file named absolutely)."""
        data = copy.deepcopy(dict(self.scenario.data))
        ctl = data.get("controller")
        if isinstance(ctl, dict) and isinstance(ctl.get("file"), str):
            ctl["file"] = str((base_dir(self.scenario) / ctl["file"]).resolve())
        head = data.setdefault("scenario", {})
        fitted = ", ".join(f"{k} = {e.value:.6g}" for k, e in self.estimates.items())
        head["description"] = (f"{head.get('description', '')} [calibrated to "
                               f"{self.data.source}: {fitted}]").strip()
        return data


def calibrated_run(cal: Calibration, nthread: int = 2) -> RunResult:
    """The calibrated scenario run in the twin (without its sensor noise) over the measured
    times, logged at their interval (time series only)."""
    if not isinstance(cal.data, TimeSeriesData):
        raise ParameterError(f"{cal.data.source}: a recording needs time-series data")
    t = cal.data.t
    every = log_interval_for(t, cal.scenario.simulation.timestep)
    sim = {"duration": float(t[-1]) + every * cal.scenario.simulation.timestep,
           "log_interval": every}
    return run_batch([scenario_with(cal.scenario, [], [], sim, drop_noise=True)],
                     nthread=nthread)[0]


RECORDED_AS = {"gap": "gap_sensor", "vs": "sensor_voltage", "i": "current"}
"""Time-series key under which a measured signal family is recorded (gap_<ch>: the gap at the
sensor point)."""


def measured_timeseries(cal: Calibration, t: np.ndarray) -> dict[str, np.ndarray]:
    """The measured signals as time-series blocks at times `t` (s; NaN where not measured),
    with `t` itself."""
    assert isinstance(cal.data, TimeSeriesData)
    out = {key: np.full((t.size, len(CHANNELS)), np.nan) for key in RECORDED_AS.values()}
    out["pose"] = np.full((t.size, len(POSE)), np.nan)
    out["pose_names"] = np.array(POSE)
    out["t"] = np.asarray(t, dtype=float)
    for name, y in cal.data.signals.items():
        col = np.interp(t, cal.data.t, y, left=np.nan, right=np.nan)
        if name in POSE:
            out["pose"][:, POSE.index(name)] = col
        else:
            fam, _, ch = name.partition("_")
            out[RECORDED_AS[fam]][:, CHANNELS.index(ch)] = col
    return out


def calibrate(scenario: Scenario, data: TimeSeriesData | FrequencyData, keys: Sequence[str],
              *, signals: Sequence[str] | None = None, nthread: int = 2,
              step: float = DEFAULT_STEP, max_evaluations: int = 200,
              noise_runs: int = NOISE_RUNS,
              on_eval: Callable[[int], None] | None = None) -> Calibration:
    """Fit parameter `keys` of `scenario` to `data` (time series: the twin; frequency: the
    linear model); `signals` picks the measured signals used (default: all in `data`). A
    time series of a scenario that states sensor noise gets its weights, screening and
    covariance from `noise_runs` noisy twin runs at the start and as many at the estimate.
    A time series is checked against the scenario first (check_record: its end, its rate and
    its size)."""
    noise = None
    fkeys = fit_keys(scenario, keys)
    names = [k.key for k in fkeys]
    if isinstance(data, TimeSeriesData):
        check_record(scenario, data, len(fkeys))
        measured = _pick(data.signals, signals, data.source)
        currents = predicted_currents(scenario, data, list(measured))
        model = twin_model(scenario, names, data.t, nthread, currents)
        noise = twin_noise_model(scenario, names, data.t, nthread, data_salt(measured),
                                 currents)
        axis = data.t
    else:
        measured_c = _pick(data.s, signals, data.source)
        measured = {k: as_real(v) for k, v in measured_c.items()}
        model = frequency_model(scenario, names, data.frequency_hz,
                                       [k.removeprefix("S_") for k in measured])
        axis = data.frequency_hz
    result = identify(model, measured, fkeys, noise_model=noise, noise_runs=noise_runs,
                      step=step, max_evaluations=max_evaluations, on_eval=on_eval)
    calibrated = scenario_with(scenario, names, [result.estimates[k].value for k in names])
    return Calibration(result, calibrated, data, measured, axis)


MAX_SAMPLE_KEYS = 500_000
"""Most samples x (fitted keys + 1) of a time series: a Jacobian holds every signal of the
twin (36) at every sample for every key, and one batch of evaluations the keys + 1 runs
(measured 2026-12-24: roughly 2 + 1.2 x keys kB a sample; 100 000 samples and 4 keys peaked
at 1.1-1.2 GB)."""


def check_record(scenario: Scenario, data: TimeSeriesData, nkeys: int) -> None:
    """Refuse (one line naming the file) a time series that runs past the scenario's end
    (each run would be stretched), whose samples are finer on average than the twin's
    timestep (it resolves nothing between its steps), or of more than MAX_SAMPLE_KEYS
    samples x (nkeys + 1); before any run."""
    n, dt = data.t.size, scenario.simulation.timestep
    end = scenario.simulation.duration
    if data.t[-1] > end + dt:
        raise ParameterError(
            f"{data.source}: t: the samples run to {data.t[-1]:g} s, past the end of "
            f"{scenario.source} ({end:g} s); t counts from the scenario's start (shift "
            f"the record, or lengthen simulation.duration)")
    span = float(data.t[-1] - data.t[0])
    if (n - 1) * dt > span * (1 + 1e-6):
        most = math.floor(span / dt * (1 + 1e-6)) + 1
        raise ParameterError(
            f"{data.source}: t: {n} samples in {span:g} s, {span / (n - 1):.3g} s apart on "
            f"average, finer than the twin's timestep {dt:g} s ({scenario.source}), which "
            f"resolves nothing between its steps; decimate the record to at most {most} "
            f"samples (one a step), or shorten simulation.timestep")
    if n * (nkeys + 1) > MAX_SAMPLE_KEYS:
        raise ParameterError(
            f"{data.source}: t: {n} samples x ({nkeys} fitted keys + 1) is more than the "
            f"{MAX_SAMPLE_KEYS} identify holds (every signal's Jacobian); decimate the "
            f"record to {MAX_SAMPLE_KEYS // (nkeys + 1)} samples or fit fewer keys")


def _pick(available: Mapping[str, np.ndarray], wanted: Sequence[str] | None, source: str
          ) -> dict[str, np.ndarray]:
    """The measured signals to fit: `wanted` names or families ('gap_*'), default all."""
    if not wanted:
        return dict(available)
    out: dict[str, np.ndarray] = {}
    for w in wanted:
        hits = [s for s in available if s == w or (w.endswith("*") and s.startswith(w[:-1]))]
        if not hits:
            raise ParameterError(f"--signals {w}: not in {source} (it has "
                                 f"{', '.join(available)})")
        out.update({s: available[s] for s in hits})
    return out


__all__ = ["MAX_SAMPLE_KEYS", "RECORDED_AS", "Calibration", "FrequencyData",
           "PredictedCurrents", "TimeSeriesData", "calibrate", "calibrated_run",
           "check_record", "fit_keys", "frequency_model", "has_noise",
           "measured_timeseries", "predicted_currents", "scenario_with", "sensitivity",
           "time_signals", "twin_model", "twin_noise_model"]
