"""Frequency responses of state-space systems: C (pI - A)^-1 B + D at many points p.

The method is Laub's (as in SLICOT's TB05AD): balance the system, reduce A once to upper
Hessenberg form H = Q^T A Q, then at each point solve (pI - H) x = Q^T B by Gaussian
elimination with partial pivoting, which for a Hessenberg matrix touches one subdiagonal entry
per column: O(n^2) per point instead of the O(n^3) of a dense solve.

Measured on this 2-core machine, against a dense LU at every point (the route before) and a
40-digit mpmath solve, for the 34-state loop of Table 1: 13 ms for 2,000 points against 73 ms,
and 9 µs against 70 µs for one point. Relative error at most 3e-10 (Table 1) and 1.5e-9 (the
42-state PID x notch x low-pass loop, whose companion form holds entries near 5e17), the
largest at 100 kHz where the loop gain is 1e-5; the dense solve: 2e-13. The balancing of the
whole system (:func:`balancing`) is what makes this work: without it the error is 4e-6 for
Table 1 (the states' scales, µm, A and V, span many decades), and of order 1 for the notch
loop with A balanced alone.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numba import njit


@njit(cache=True, nogil=True)
def _hessenberg_responses(h: np.ndarray, bt: np.ndarray, ct: np.ndarray, d: np.ndarray,
                          points: np.ndarray) -> np.ndarray:
    """ct (pI - h)^-1 bt + d at each point p (h upper Hessenberg), shape (outputs, inputs,
    points): elimination with partial pivoting between each row and the next, then back
    substitution."""
    n, m = bt.shape
    out = np.empty((ct.shape[0], m, points.size), np.complex128)
    u = np.empty((n, n), np.complex128)
    x = np.empty((n, m), np.complex128)
    for w in range(points.size):
        p = points[w]
        for i in range(n):
            for j in range(n):
                u[i, j] = -h[i, j]
            u[i, i] += p
            for k in range(m):
                x[i, k] = bt[i, k]
        for k in range(n - 1):
            if abs(u[k + 1, k]) > abs(u[k, k]):
                for j in range(k, n):
                    u[k, j], u[k + 1, j] = u[k + 1, j], u[k, j]
                for j in range(m):
                    x[k, j], x[k + 1, j] = x[k + 1, j], x[k, j]
            if u[k + 1, k] != 0:
                f = u[k + 1, k] / u[k, k]
                for j in range(k + 1, n):
                    u[k + 1, j] -= f * u[k, j]
                for j in range(m):
                    x[k + 1, j] -= f * x[k, j]
        for k in range(n - 1, -1, -1):
            for j in range(m):
                s = x[k, j]
                for i in range(k + 1, n):
                    s -= u[k, i] * x[i, j]
                x[k, j] = s / u[k, k]
        for i in range(ct.shape[0]):
            for j in range(m):
                s = d[i, j] + 0j
                for k in range(n):
                    s += ct[i, k] * x[k, j]
                out[i, j, w] = s
    return out


def balancing(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal scalings (powers of 2) of the states (n,) and of the inputs and outputs
    (max(m, p),) that balance the whole system matrix [[A, B], [C, 0]], not A alone: balancing
    A alone leaves B and C spanning 25 decades for a companion-form controller, and the
    Hessenberg transform then loses their small entries (order-1 errors, measured)."""
    n, m, p = a.shape[0], b.shape[1], c.shape[0]
    k = max(m, p)
    system = np.zeros((n + k, n + k))
    system[:n, :n], system[:n, n:n + m], system[n:n + p, :n] = a, b, c
    _, (scale, _) = scipy.linalg.matrix_balance(system, permute=False, separate=True)
    return scale[:n], scale[n:]


class FrequencyResponse:
    """C (pI - A)^-1 B + D of one system, factored once (balance, Hessenberg form) and then
    evaluated at any points: p = jω (ω in rad/s), or p = e^{jω dt} for a discrete system
    (dt > 0, s)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                 dt: float = 0.0) -> None:
        a, b, c, d = (np.atleast_2d(np.asarray(v, float)) for v in (a, b, c, d))
        n, m, p = a.shape[0] if a.size else 0, d.shape[1], d.shape[0]
        scale, io = balancing(a.reshape(n, n), b.reshape(n, m), c.reshape(p, n))
        h, q = scipy.linalg.hessenberg(a.reshape(n, n) * scale[None, :] / scale[:, None],
                                       calc_q=True)
        self._h = np.ascontiguousarray(h)
        self._b = np.ascontiguousarray(q.T @ (b.reshape(n, m) * io[None, :m]
                                              / scale[:, None]), complex)
        self._c = np.ascontiguousarray((c.reshape(p, n) * scale[None, :] / io[:p, None]) @ q,
                                       complex)
        self._d = np.ascontiguousarray(d / io[:p, None] * io[None, :m])
        self._undo = io[:p, None, None] / io[None, :m, None]
        self.dt = dt

    def __call__(self, omega: np.ndarray) -> np.ndarray:
        """The response at frequencies `omega` (rad/s): shape (outputs, inputs, len(omega))."""
        omega = np.atleast_1d(np.asarray(omega, float))
        points = np.exp(1j * omega * self.dt) if self.dt else 1j * omega
        return self._undo * _hessenberg_responses(self._h, self._b, self._c, self._d,
                                                  np.ascontiguousarray(points))


def responses(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
              omega: np.ndarray, dt: float = 0.0) -> np.ndarray:
    """C (pI - A)^-1 B + D at p = jω (ω in rad/s), or p = e^{jω dt} for a discrete system
    (dt > 0), shape (outputs, inputs, len(ω))."""
    return FrequencyResponse(a, b, c, d, dt)(omega)


def compile_responses() -> None:
    """Compile (or load from numba's cache) the solver, e.g. ahead of parallel workers."""
    FrequencyResponse(np.eye(1), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))(
        np.ones(1))


__all__ = ["FrequencyResponse", "compile_responses", "responses"]
