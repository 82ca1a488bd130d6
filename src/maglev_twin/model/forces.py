"""Force law of a differential electromagnet pair (eq. 10 and the law it linearises).

Sign convention, fixed here once: u is the displacement of the pair's point towards its
"upper" core (+z for pairs 1-4, +y for 5-6) from the nominal gap, i the control current that
adds to the upper coil and subtracts from the lower one, and F the force on the table along the
same axis. Then F = F_w + k_s u + k_i i, with k_s > 0 (the open-loop negative stiffness of an
attracting magnet) and k_i > 0. The paper writes F = -k_xx z - k_xi i with k_xx, k_xi < 0;
read literally together with its eq. 15 that loop has positive feedback, so this twin keeps
the physical signs above and a sensor that reads +A_s per metre of u.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .parameters import Parameters


class ForceLaw(StrEnum):
    """Which force law the twin applies."""

    LINEAR = "linear"
    NONLINEAR = "nonlinear"


@dataclass(frozen=True)
class PairForces:
    """The six pairs' force law with its constants evaluated once (arrays in CHANNELS order)."""

    law: ForceLaw
    gap: np.ndarray  # nominal gaps g0 (m)
    ks: np.ndarray  # position stiffness k_s (N/m)
    ki: np.ndarray  # current stiffness k_i (N/A)
    i_weight: np.ndarray  # weight-carrying current i0 (A), 0 for lateral pairs
    bias: float  # bias current I0 (A)
    k: float  # mu0 A N^2 / 4 (N m^2 / A^2)

    @classmethod
    def from_parameters(cls, p: Parameters, law: ForceLaw = ForceLaw.LINEAR) -> PairForces:
        c = p.channel_arrays()
        return cls(ForceLaw(law), c["gap"], c["ks"], c["ki"], c["i_weight"],
                   p.magnet.bias_current, 0.25 * p.force_constant)

    def coil_currents(self, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upper and lower coil currents (A): I0 + i_w + i and I0 - i_w - i, floored at 0."""
        offset = self.i_weight + i
        return np.maximum(self.bias + offset, 0.0), np.maximum(self.bias - offset, 0.0)

    def linear(self, u: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Eq. 10 about the operating point: F = k_i (i_w + i) + k_s u (N)."""
        return self.ki * (self.i_weight + i) + self.ks * u

    def nonlinear(self, u: np.ndarray, i: np.ndarray) -> np.ndarray:
        """F = k [I_up^2/(g0 - u)^2 - I_lo^2/(g0 + u)^2] (N).

        Gaps are floored at 1 % of nominal so that a closed gap gives a large finite force; the
        landing pads keep the table well away from that.
        """
        upper, lower = self.coil_currents(i)
        floor = 0.01 * self.gap
        up_gap = np.maximum(self.gap - u, floor)
        lo_gap = np.maximum(self.gap + u, floor)
        return self.k * (upper**2 / up_gap**2 - lower**2 / lo_gap**2)

    def __call__(self, u: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Force of each pair (N) under the chosen law."""
        if self.law is ForceLaw.LINEAR:
            return self.linear(u, i)
        return self.nonlinear(u, i)
