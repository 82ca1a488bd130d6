"""Measured data for `maglev-twin identify`: time series or frequency responses, CSV or .npz.

Time series (SI units; t in s from the scenario's start, uniform or not):

* CSV with a header row: ``t`` then any of the signals of
  :data:`TIME_SIGNALS`: ``gap_<ch>`` (m), ``vs_<ch>`` (V),
  ``i_<ch>`` (A) for ch in z1..z4, y1, y2, and the pose ``x``, ``y``, ``z`` (m), ``alpha``,
  ``beta``, ``omega`` (rad, from the nominal pose).
* .npz: a ``timeseries.npz`` written by ``maglev-twin simulate`` (keys ``t``, ``gap_read``,
  ``sensor_voltage``, ``current``, ``pose``), or arrays named as the CSV columns.

Frequency responses (the loop-at-a-time sensitivity S of each channel, complex, 1):

* .npz from the sensitivity measurement: ``frequency_hz`` (n,), ``channels`` (m,) str,
  ``s_measured`` (m, n) complex.
* CSV: ``frequency_hz`` then ``<ch>_re``, ``<ch>_im`` pairs.

Every problem is a ParameterError of one line naming the file and, where it applies, the
column and row.
"""

from __future__ import annotations

import array
import csv
import difflib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.geometry import POSE
from ..model.parameters import CHANNELS, ParameterError, check_input_file
from .files import load_npz

SIGNAL_FAMILIES: dict[str, tuple[str, str, str]] = {
    "gap": ("gap_read", "m", "air gap to the upper core at the sensor point, as the sensor "
                             "head sees it (before its gain and lag; the twin's gap_read)"),
    "vs": ("sensor_voltage", "V", "sensor output voltage U_s"),
    "i": ("current", "A", "control current of the pair (added to the upper coil)"),
}
"""Per-channel signal families: name prefix -> (timeseries.npz key, unit, meaning)."""
POSE_UNITS = {"x": "m", "y": "m", "z": "m", "alpha": "rad", "beta": "rad", "omega": "rad"}
TIME_SIGNALS: tuple[str, ...] = tuple(
    f"{fam}_{ch}" for fam in SIGNAL_FAMILIES for ch in CHANNELS) + POSE
"""Every time-series signal a DATA file may hold (besides the time t, s)."""


def signal_unit(name: str) -> str:
    """SI unit of a signal name (time series: gap_z1 -> m; frequency: S_z1 -> 1)."""
    if name in POSE_UNITS:
        return POSE_UNITS[name]
    return SIGNAL_FAMILIES[name.split("_")[0]][1] if name.split("_")[0] in SIGNAL_FAMILIES \
        else "1"


@dataclass(frozen=True)
class TimeSeriesData:
    """Measured time series: times t (s, from the scenario's start) and signals (SI)."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    source: str


@dataclass(frozen=True)
class FrequencyData:
    """Measured sensitivity S_<ch>(j 2 pi f) per channel, at frequencies f (Hz)."""

    frequency_hz: np.ndarray
    s: dict[str, np.ndarray]
    source: str


MIN_SAMPLES = 3
"""Fewest samples (rows) a measurement may have."""
MAX_SAMPLES = 200_000
"""Most samples of a time series (10 s at 20 kHz, 0.4 s at the twin's 2 us step): identify
holds every signal of the twin at every sample, a few kB a sample (README, Calibration)."""
MAX_FREQUENCIES = 20_000
"""Most frequencies of a frequency response: each model run evaluates the linear loop at every
one (about 9 us each; 200 000 took 34 s for 18 runs)."""
NPZ_BYTES_PER_SAMPLE = 2048
"""Bytes of arrays a measurement .npz may hold per sample of MAX_SAMPLES (400 MiB), checked in
the arrays' headers before any is read: a `simulate` timeseries.npz holds 616 a sample, so one
of up to 3 x MAX_SAMPLES rows is read and refused by its count, one line naming the cap."""


def _count(path: Path, name: str, n: int) -> None:
    """Refuse more than MAX_SAMPLES samples ('t') or MAX_FREQUENCIES ('frequency_hz')."""
    limit, what = ((MAX_FREQUENCIES, "frequencies") if name == "frequency_hz" else
                   (MAX_SAMPLES, "samples"))
    if n > limit:
        raise ParameterError(f"{path}: column '{name}': {n} {what}, more than the {limit} "
                             f"identify takes; decimate the record (or fit a part of it)")


def read_measurement(path: str | Path) -> TimeSeriesData | FrequencyData:
    """The measurement in `path` (.csv or .npz; module docstring for the formats)."""
    path = Path(path)
    check_input_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".csv":
        return _read_csv(path)
    raise ParameterError(f"{path}: expected a .csv or .npz file, got '{path.suffix}'")


def _read_npz(path: Path) -> TimeSeriesData | FrequencyData:
    arrays = load_npz(path, MAX_SAMPLES * NPZ_BYTES_PER_SAMPLE)
    axis = "frequency_hz" if "frequency_hz" in arrays else "t"
    if axis in arrays:  # before any work per sample
        _count(path, axis, arrays[axis].size)
    if "frequency_hz" in arrays:
        for key in ("channels", "s_measured"):
            if key not in arrays:
                raise ParameterError(f"{path}: frequency data need '{key}' next to "
                                     f"'frequency_hz'")
        names = [str(c) for c in arrays["channels"]]
        s = np.asarray(arrays["s_measured"])
        if s.shape != (len(names), arrays["frequency_hz"].size):
            raise ParameterError(f"{path}: s_measured has shape {s.shape}, expected "
                                 f"({len(names)}, {arrays['frequency_hz'].size})")
        return _frequency(path, arrays["frequency_hz"], dict(zip(names, s, strict=True)))
    if "t" not in arrays:
        raise ParameterError(f"{path}: needs 't' (time series) or 'frequency_hz' "
                             f"(frequency response)")
    signals: dict[str, np.ndarray] = {}
    for fam, (key, _, _) in SIGNAL_FAMILIES.items():
        if key in arrays:
            block = series_block(path, key, arrays[key], arrays["t"].size, len(CHANNELS))
            signals.update({f"{fam}_{ch}": block[:, k] for k, ch in enumerate(CHANNELS)})
    if "pose" in arrays:
        block = series_block(path, "pose", arrays["pose"], arrays["t"].size, len(POSE))
        signals.update({name: block[:, k] for k, name in enumerate(POSE)})
    for name in TIME_SIGNALS:
        if name in arrays:
            signals[name] = np.asarray(arrays[name], dtype=float)
    return _time_series(path, np.asarray(arrays["t"]), signals)


def series_block(path: Path, key: str, a: np.ndarray, n: int, width: int | None = None
                 ) -> np.ndarray:
    """Array `key` of the time-series file at `path` as floats, one row per sample: (n, width)
    numbers, or (n,) if width is None; else a ParameterError naming the file, key and shapes."""
    a = np.asarray(a)
    shape = (n,) if width is None else (n, width)
    wanted = f"({', '.join(map(str, shape))}{',' * (width is None)}) real numbers"
    if a.shape != shape:
        raise ParameterError(f"{path}: '{key}' has shape {a.shape}, expected {wanted}")
    if a.dtype.kind not in "iuf":  # complex, bool, text: not a measured signal
        raise ParameterError(f"{path}: '{key}' holds {a.dtype} values, expected {wanted}")
    return a.astype(float)


def _read_csv(path: Path) -> TimeSeriesData | FrequencyData:
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            # row by row into floats (8 B a cell; a row of text is kB), at most MAX_SAMPLES
            rows = (r for r in csv.reader(handle) if r and any(c.strip() for c in r))
            head = next(rows, None)
            if head is None:
                raise ParameterError(f"{path}: empty file, expected a header row")
            header = [c.strip() for c in head]
            frequency = _csv_header(path, header)
            values = _csv_values(path, header, rows)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ParameterError(f"{path}: cannot read as CSV text ({exc})") from None
    cols = {name: values[:, j] for j, name in enumerate(header)}
    if not frequency:
        return _time_series(path, cols.pop("t"), cols)
    s = {}
    for ch in CHANNELS:
        re, im = cols.get(f"{ch}_re"), cols.get(f"{ch}_im")
        if (re is None) != (im is None):
            raise ParameterError(f"{path}: column '{ch}_re' needs '{ch}_im' and the reverse")
        if re is not None and im is not None:
            s[ch] = re + 1j * im
    return _frequency(path, cols["frequency_hz"], s)


def _csv_header(path: Path, header: list[str]) -> bool:
    """Check the CSV header row; whether it is a frequency response's."""
    if len(set(header)) != len(header):
        dup = next(c for c in header if header.count(c) > 1)
        raise ParameterError(f"{path}: column '{dup}' appears twice")
    frequency = header[0] == "frequency_hz"
    if header[0] not in ("t", "frequency_hz"):
        raise ParameterError(f"{path}: the first column must be 't' (s) or 'frequency_hz' "
                             f"(Hz), got '{header[0]}'")
    allowed = ([f"{ch}_{part}" for ch in CHANNELS for part in ("re", "im")] if frequency
               else list(TIME_SIGNALS))
    for col in header[1:]:
        if col not in allowed:
            close = difflib.get_close_matches(col, allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ParameterError(f"{path}: unknown column '{col}'{hint}")
    return frequency


def _csv_values(path: Path, header: list[str], rows: Iterator[list[str]]) -> np.ndarray:
    """The CSV's data rows (row 2 on) as floats (rows, columns); more than MAX_SAMPLES rows are
    refused as soon as the next one is read."""
    flat = array.array("d")
    limit = MAX_FREQUENCIES if header[0] == "frequency_hz" else MAX_SAMPLES
    for i, row in enumerate(rows, start=2):
        if i - 1 > limit:
            _count(path, header[0], i - 1)
        if len(row) != len(header):
            raise ParameterError(f"{path}: row {i} has {len(row)} fields, the header "
                                 f"{len(header)}")
        for j, cell in enumerate(row):
            try:
                flat.append(float(cell))
            except ValueError:
                raise ParameterError(f"{path}: column '{header[j]}', row {i}: not a number: "
                                     f"{cell.strip()!r}") from None
    return np.array(flat, dtype=float).reshape(-1, len(header))


def _axis(path: Path, name: str, x: np.ndarray, positive: bool) -> np.ndarray:
    x = np.asarray(x, dtype=float).ravel()
    if x.size < MIN_SAMPLES:
        raise ParameterError(f"{path}: {x.size} samples, at least {MIN_SAMPLES} needed")
    _count(path, name, x.size)
    if not np.all(np.isfinite(x)):
        raise ParameterError(f"{path}: column '{name}': not finite at row "
                             f"{int(np.argmax(~np.isfinite(x))) + 2}")
    if np.any(np.diff(x) <= 0):
        raise ParameterError(f"{path}: column '{name}' must increase, it does not at row "
                             f"{int(np.argmax(np.diff(x) <= 0)) + 3}")
    if x[0] < 0 or (positive and x[0] <= 0):
        raise ParameterError(f"{path}: column '{name}' must be {'> 0' if positive else '>= 0'}, "
                             f"starts at {x[0]:g}")
    return x


MAX_SIGNAL = 1e6
"""Largest |value| of a measured signal (m, rad, V, A): a gap of 1000 km or a current of 1 MA
is no measurement of this table, and squares of 1e300 overflow the fit."""


def _check(path: Path, name: str, y: np.ndarray, n: int) -> np.ndarray:
    if y.shape != (n,):
        raise ParameterError(f"{path}: '{name}' has shape {y.shape}, expected ({n},)")
    bad = ~np.isfinite(y)
    if bad.any():
        raise ParameterError(f"{path}: column '{name}': not finite at row "
                             f"{int(np.argmax(bad)) + 2}")
    big = np.abs(y) > MAX_SIGNAL
    if big.any():
        raise ParameterError(f"{path}: column '{name}': {y[np.argmax(big)]:g} at row "
                             f"{int(np.argmax(big)) + 2} is beyond +-{MAX_SIGNAL:g} (SI units)")
    return y


def _time_series(path: Path, t: np.ndarray, signals: dict[str, np.ndarray]) -> TimeSeriesData:
    t = _axis(path, "t", t, positive=False)
    if not signals:
        raise ParameterError(f"{path}: no measured signal (columns gap_<ch>, vs_<ch>, i_<ch> or "
                             f"the pose names)")
    return TimeSeriesData(t, {k: _check(path, k, np.asarray(v, float), t.size)
                              for k, v in signals.items()}, str(path))


def _frequency(path: Path, f: np.ndarray, s: dict[str, np.ndarray]) -> FrequencyData:
    f = _axis(path, "frequency_hz", f, positive=True)
    for ch in s:
        if ch not in CHANNELS:
            raise ParameterError(f"{path}: unknown channel '{ch}' (valid: {', '.join(CHANNELS)})")
    if not s:
        raise ParameterError(f"{path}: no channel's response (columns <ch>_re, <ch>_im)")
    out = {}
    for ch, v in s.items():
        v = np.asarray(v, dtype=complex)
        if v.shape != f.shape or not np.all(np.isfinite(v)):
            raise ParameterError(f"{path}: channel '{ch}': expected {f.size} finite values")
        out[f"S_{ch}"] = v
    return FrequencyData(f, out, str(path))


__all__ = ["SIGNAL_FAMILIES", "TIME_SIGNALS", "FrequencyData", "TimeSeriesData",
           "read_measurement", "series_block", "signal_unit"]
