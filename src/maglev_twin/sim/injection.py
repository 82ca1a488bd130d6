"""A test voltage added at one channel's sensor output (ISO 14839-3 sensitivity measurement).

The controller of that channel reads v_s + E instead of v_s. The kernel generates E itself
(:func:`maglev_twin.sim.kernel.inject`): a sine from (amplitude, frequency, start step), or a
given sequence (broadband noise) of which each value is held `hold_steps` physics steps. This
module holds the description and the same formula in numpy, so that an estimator knows
exactly what was injected without a per-step record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.parameters import CHANNELS, ParameterError

DEFAULT_AMPLITUDE = 1e-4
"""Default injected amplitude (V; 10 nm of gap at the sensor's 10 V/mm). Gain set B's z
currents answer E with up to 1.49e3 A/V (measured, at its 2.97 kHz sensitivity peak), so they
stay at 15 % of their limit; the modal scenario's at 4 % or less."""


@dataclass(frozen=True)
class Injection:
    """E (V) at the sensor output of channel `channel` (CHANNELS index) from step `start` on.

    Sine: amplitude (V) sin(2 pi frequency_hz (j + offset) dt) at step j of the injection
    (offset 0.5: the value at the step's midpoint, held over the step; 0: at its start).
    Noise: `noise` (V) given, each value held `hold_steps` steps, 0 V after its end.
    """

    channel: int
    start: int
    amplitude: float = 0.0
    frequency_hz: float = 0.0
    offset: float = 0.5
    noise: np.ndarray | None = field(default=None, compare=False)
    hold_steps: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.channel < len(CHANNELS):
            raise ParameterError(f"injection: channel index {self.channel} is not 0..5")
        if self.start < 0 or self.hold_steps < 1:
            raise ParameterError("injection: start must be >= 0 and hold_steps >= 1")
        if not (math.isfinite(self.amplitude) and math.isfinite(self.frequency_hz)):
            raise ParameterError("injection: amplitude and frequency must be finite")
        if self.noise is not None and (self.noise.ndim != 1 or self.noise.size == 0
                                       or not np.all(np.isfinite(self.noise))):
            raise ParameterError("injection: noise must be a non-empty finite 1-D array")

    def values(self, steps: np.ndarray, dt: float) -> np.ndarray:
        """E (V) over physics steps `steps` (step indices of the run), as the kernel makes it."""
        j = np.asarray(steps, dtype=np.int64) - self.start
        out = np.zeros(j.shape)
        on = j >= 0
        if self.noise is not None:
            r = j[on] // self.hold_steps
            vals = np.zeros(r.shape)
            inside = r < self.noise.size
            vals[inside] = self.noise[r[inside]]
            out[on] = vals
        else:
            out[on] = self.amplitude * np.sin(2 * np.pi * self.frequency_hz
                                              * (j[on] + self.offset) * dt)
        return out


__all__ = ["DEFAULT_AMPLITUDE", "Injection"]
