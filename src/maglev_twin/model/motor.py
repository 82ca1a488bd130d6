"""The linear motor that drives x: a trapezoidal move and its tracking law (pure numpy).

The reference is a trapezoidal velocity profile (accelerate at amax, cruise at vmax, decelerate)
covering `distance` (m, signed) from `start` (s); a move too short to reach vmax becomes a
triangle. The motor force is feedforward m a_ref plus a PD on the x tracking error, with
gains from a bandwidth (Hz) and damping ratio, clipped to +-force_limit (N). A move whose
feedforward m amax needs more than FEEDFORWARD_SHARE of the force limit is refused by the
scenario validator: the rest of the limit is the tracking loop's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FEEDFORWARD_SHARE = 0.8
"""Share of the motor's force limit the move's feedforward m amax may use."""


@dataclass(frozen=True)
class Trapezoid:
    """Trapezoidal move: distance (m, signed), vmax (m/s), amax (m/s^2), start time (s)."""

    distance: float = 0.0
    vmax: float = 0.1
    amax: float = 1.0
    start: float = 0.0

    @property
    def accel_time(self) -> float:
        """Duration (s) of the acceleration phase (equal to the deceleration phase)."""
        d = abs(self.distance)
        return min(self.vmax / self.amax, math.sqrt(d / self.amax))

    @property
    def cruise_time(self) -> float:
        """Duration (s) at constant speed (0 for a triangular move)."""
        ta = self.accel_time
        return max(abs(self.distance) - self.amax * ta * ta, 0.0) / (self.amax * ta) if ta else 0.0

    @property
    def duration(self) -> float:
        """Total move time (s)."""
        return 2.0 * self.accel_time + self.cruise_time

    def feedforward_force(self, mass: float) -> float:
        """Peak feedforward force (N) of the move for a moving mass (kg): m amax, 0 if no move."""
        return mass * self.amax if self.distance else 0.0

    def reference(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, v, a) reference (m, m/s, m/s^2) at times t (s), elementwise over t."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.array([trapezoid_point(float(s), self.distance, self.accel_time,
                                        self.cruise_time, self.amax, self.start)
                        for s in times]).reshape(-1, 3)
        return out[:, 0], out[:, 1], out[:, 2]


def trapezoid_point(t: float, distance: float, accel_time: float, cruise_time: float,
                    amax: float, start: float) -> tuple[float, float, float]:
    """(x, v, a) of a trapezoidal move at time t (s); plain scalar math, so the compiled step
    kernel compiles this same function (one definition of the profile)."""
    sign = 1.0 if distance >= 0.0 else -1.0
    ta, tc, a = accel_time, cruise_time, amax
    tau = t - start
    vpeak = a * ta
    x1 = 0.5 * a * ta * ta
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau < ta:
        return sign * (0.5 * a * (tau * tau)), sign * a * tau, sign * a
    if tau < ta + tc:
        return sign * (x1 + vpeak * (tau - ta)), sign * vpeak, 0.0
    tail = min(tau - ta - tc, ta)
    acc = -a if tau < 2.0 * ta + tc else 0.0
    return (sign * (x1 + vpeak * tc + vpeak * tail - 0.5 * a * (tail * tail)),
            sign * (vpeak - a * tail), sign * acc)


@dataclass(frozen=True)
class MotorController:
    """Force (N) = mass a_ref + kp (x_ref - x) + kd (v_ref - v), clipped to +-force_limit."""

    mass: float
    bandwidth_hz: float = 20.0
    damping: float = 1.0
    force_limit: float = 200.0

    @property
    def kp(self) -> float:
        """Position gain (N/m): m w^2."""
        w = 2.0 * math.pi * self.bandwidth_hz
        return self.mass * w * w

    @property
    def kd(self) -> float:
        """Velocity gain (N s/m): 2 zeta m w."""
        return 2.0 * self.damping * self.mass * 2.0 * math.pi * self.bandwidth_hz

    def force(self, xr: float, vr: float, ar: float, x: float, v: float) -> float:
        """Motor force (N) for reference x_r (m), v_r (m/s), a_r (m/s^2), measured x, v."""
        f = self.mass * ar + self.kp * (xr - x) + self.kd * (vr - v)
        return max(-self.force_limit, min(self.force_limit, f))
