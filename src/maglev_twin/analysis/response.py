"""Frequency responses of state-space systems: C (pI - A)^-1 B + D at many points p.

The method is Laub's (as in SLICOT's TB05AD): balance the system, reduce A once to upper
Hessenberg form H = Q^T A Q, then at each point solve (pI - H) x = Q^T B by Gaussian
elimination with partial pivoting, which for a Hessenberg matrix touches one subdiagonal entry
per column: O(n^2) per point instead of the O(n^3) of a dense solve.

Measured on this 2-core machine, against a dense LU at every point (the route before) and a 30-
or 40-digit mpmath solve, for the 34-state loop of Table 1 (benchmarks/bench.py): 10 ms for
2,000 points against 67 ms, and 17 µs against 108 µs for one more point of a factored system.
Relative error: at most 1.4e-8 over every loop of the shipped scenarios (channel, sensor and
mode loops, compliances; 600 points each), 4.5e-9 for Table 1's channel loops, the largest at
100 kHz where |L| is about 1.5e-5; the dense solve: 2e-13. The balancing of the whole system
(:func:`balancing`) is what makes this work: without it the error is 4e-6 for Table 1 (the
states' scales, µm, A and V, span many decades), and of order 1 for the PID x notch loop with A
balanced alone. Where the Hessenberg route still loses accuracy (a long sample time, see
:class:`FrequencyResponse`), a check at the first call falls back to the dense solve.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numba import njit

from ..model.parameters import ParameterError


@njit(cache=True, nogil=True)
def _hessenberg_responses(h: np.ndarray, bt: np.ndarray, ct: np.ndarray, d: np.ndarray,
                          points: np.ndarray, out: np.ndarray, u: np.ndarray,
                          x: np.ndarray) -> None:
    """ct (pI - h)^-1 bt + d at each point p (h upper Hessenberg) into `out` (outputs,
    inputs, points): elimination with partial pivoting between each row and the next, then
    back substitution; u (n, n) and x (n, inputs) are complex work arrays. No array is made
    here: allocating in compiled code tripled the first compile in a process (measured)."""
    n, m = bt.shape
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


def balancing(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal scalings (powers of 2) of the states (n,) and of the inputs and outputs
    (max(m, p),) that balance the whole system matrix [[A, B], [C, 0]], not A alone: balancing
    A alone leaves B and C spanning 25 decades for a companion-form controller, and the
    Hessenberg transform then loses their small entries (order-1 errors, measured)."""
    n, m, p = a.shape[0], b.shape[1], c.shape[0]
    k = max(m, p)
    system = np.zeros((n + k, n + k))
    system[:n, :n], system[:n, n:n + m], system[n:n + p, :n] = a, b, c
    with np.errstate(invalid="ignore"):  # scipy casts the unused permutation to int, which
        # warns when the scales reach 2^±300 (gains near 1e-300): the scales are still right
        _, (scale, _) = scipy.linalg.matrix_balance(system, permute=False, separate=True)
    return scale[:n], scale[n:]


class SingularResponseError(ParameterError):
    """A frequency response that cannot be evaluated at a requested point (one CLI line)."""


CHECK_RTOL = 1e-7
"""Largest relative difference from a dense LU solve, at the first call's check points (its
first, middle and last), at which a system keeps the Hessenberg route."""
METHODS = (None, "hessenberg", "dense")
"""A FrequencyResponse's routes: None (checked at its first call, the default), or one fixed
(the dense one is the benchmark's baseline)."""
RESPONSE_CHUNK = 256
"""Most points solved at once on the dense route."""
RESPONSE_CHUNK_BYTES = 2**26
"""Bound (bytes) on the dense route's (chunk, n, n) complex work array: fewer points a chunk
for a large loop (256 points of a 1234-state loop took 6 GB)."""


class FrequencyResponse:
    """C (pI - A)^-1 B + D of one system (A n x n, B n x m, C p x n, D p x m), factored once
    (balanced, Hessenberg form) and then evaluated at any points: p = jω (ω in rad/s), or
    p = e^{jω dt} for a discrete system (dt > 0, s).

    The first call compares the Hessenberg route with a dense LU solve at its first, middle
    and last points; if they differ by more than CHECK_RTOL, the system keeps the dense route
    (`method` says which). A sampled loop with a long sample time is such a system: e^{pT} of
    the unstable plant puts entries near 1e10 in A (T = 0.025 s), balancing cannot shrink them,
    and the orthogonal reduction then loses the small part (relative error 2e-5, measured; the
    dense solve's there: 7e-9)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                 dt: float = 0.0, method: str | None = None) -> None:
        if method not in METHODS:
            raise ValueError(f"method: one of {METHODS}, got {method!r}")
        a, b, c, d = _shaped(a, b, c, d)
        n, m, p = a.shape[0], d.shape[1], d.shape[0]
        scale, io = balancing(a, b, c)
        balanced = a * scale[None, :] / scale[:, None]
        b_in = b * io[None, :m] / scale[:, None]
        c_out = c * scale[None, :] / io[:p, None]
        self._d = np.ascontiguousarray(d / io[:p, None] * io[None, :m])
        h, q = scipy.linalg.hessenberg(balanced, calc_q=True)
        self._h = np.ascontiguousarray(h)
        self._b = np.ascontiguousarray(q.T @ b_in, complex)
        self._c = np.ascontiguousarray(c_out @ q, complex)
        self._undo = io[:p, None, None] / io[None, :m, None]
        self._original = (a, b, c, d)
        self.dt = dt
        self.method = method  # "hessenberg" or "dense"; None: chosen at the first call
        self._n = n

    def __call__(self, omega: np.ndarray) -> np.ndarray:
        """The response at frequencies `omega` (rad/s, real, a scalar or 1-D): shape (outputs,
        inputs, len(omega)). A pole at a requested point (or a loop too ill-conditioned to
        solve there) raises SingularResponseError."""
        omega = np.asarray(omega)
        if np.iscomplexobj(omega) or omega.ndim > 1:
            raise ValueError(f"omega: real frequencies (rad/s), a scalar or 1-D, got "
                             f"{omega.dtype} of shape {omega.shape}")
        omega = np.atleast_1d(omega.astype(float))
        points = np.ascontiguousarray(np.exp(1j * omega * self.dt) if self.dt else 1j * omega)
        try:
            if self.method is None and points.size:
                check = points[np.unique([0, points.size // 2, points.size - 1])]
                fast, dense = self._hessenberg(check), self._dense(check)
                floor = 1e-12 * float(np.abs(dense).max(initial=0.0))
                agree = np.abs(fast - dense) <= CHECK_RTOL * np.maximum(np.abs(dense), floor)
                self.method = "hessenberg" if bool(np.all(agree)) else "dense"
            route = self._dense if self.method == "dense" else self._hessenberg
            return route(points)
        except (ZeroDivisionError, np.linalg.LinAlgError):
            where = "unit circle" if self.dt else "imaginary axis"
            raise SingularResponseError(
                f"controller: the loop's frequency response is singular between "
                f"{omega.min() / (2 * np.pi):g} and {omega.max() / (2 * np.pi):g} Hz: a pole "
                f"on the {where} at a requested frequency, or a loop too ill-conditioned to "
                f"solve there") from None

    def _hessenberg(self, points: np.ndarray) -> np.ndarray:
        n, m = self._b.shape
        out = np.empty((self._c.shape[0], m, points.size), complex)
        _hessenberg_responses(self._h, self._b, self._c, self._d, points, out,
                              np.empty((n, n), complex), np.empty((n, m), complex))
        return self._undo * out

    def _dense(self, points: np.ndarray) -> np.ndarray:
        """The response by a dense LU solve of (pI - A) x = B at each point, on the system as
        given (balancing it made a long sample time's loop 5x less accurate, measured)."""
        a, b, c, d = self._original
        out = np.empty((c.shape[0], b.shape[1], points.size), complex)
        eye = np.eye(self._n)
        chunk = max(1, min(RESPONSE_CHUNK, RESPONSE_CHUNK_BYTES // (16 * max(1, self._n) ** 2)))
        for start in range(0, points.size, chunk):
            w = points[start:start + chunk]
            x = np.linalg.solve(w[:, None, None] * eye - a, np.broadcast_to(b, (w.size, *b.shape)))
            out[:, :, start:start + w.size] = np.einsum("ij,wjk->ikw", c, x) + d[:, :, None]
        return out


def _shaped(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A, B, C, D as float arrays of consistent shapes (n x n, n x m, p x n, p x m; n may be
    0), or a ValueError naming the one that does not fit."""
    d = np.atleast_2d(np.asarray(d, float))
    if d.ndim != 2:
        raise ValueError(f"D: expected a p x m matrix, got shape {d.shape}")
    p, m = d.shape
    a = np.asarray(a, float)
    n = 0 if a.size == 0 else (a.shape[0] if a.ndim == 2 else -1)
    if a.size and (a.ndim != 2 or a.shape != (n, n)):
        raise ValueError(f"A: expected a square matrix, got shape {a.shape}")
    a = a.reshape(n, n)
    b, c = np.asarray(b, float), np.asarray(c, float)
    if b.size == 0 and n == 0:
        b = b.reshape(0, m)
    if c.size == 0 and n == 0:
        c = c.reshape(p, 0)
    for name, value, shape in (("B", b, (n, m)), ("C", c, (p, n))):
        if value.shape != shape:
            raise ValueError(f"{name}: expected shape {shape} for A {a.shape} and D {d.shape}, "
                             f"got {value.shape}")
    return a, b, c, d


def responses(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
              omega: np.ndarray, dt: float = 0.0) -> np.ndarray:
    """C (pI - A)^-1 B + D at p = jω (ω in rad/s), or p = e^{jω dt} for a discrete system
    (dt > 0), shape (outputs, inputs, len(ω))."""
    return FrequencyResponse(a, b, c, d, dt)(omega)


def compile_responses() -> None:
    """Compile (or load from numba's cache) the solver, e.g. ahead of parallel workers."""
    FrequencyResponse(-np.eye(1), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))(
        np.ones(1))


__all__ = ["CHECK_RTOL", "RESPONSE_CHUNK", "RESPONSE_CHUNK_BYTES", "FrequencyResponse",
           "SingularResponseError", "compile_responses", "responses"]
