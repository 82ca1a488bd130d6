"""Stable regions in the (K_p, K_d) plane, their bounding ranges, and a Routh-Hurwitz check.

Three routes:

* Structured (delta = 0, equal gains within each direction): the loop splits exactly into
  SISO modal loops (heave, roll, pitch; lateral, yaw). Each has, per magnet, an effective mass
  m_e, the pair stiffness k_s and a sensor ratio r (a1/a for pitch and yaw, whose sensors sit
  inboard of their magnets), and the characteristic polynomial

      P(s) = (m_e s^2 - k_s) s (1 + T_d s)(1 + T_a s)(1 + T_s s)
             + r k_i A_s A_a [(K_d + K_p T_d) s^2 + (K_p + K_i T_d) s + K_i]

  tested by Routh-Hurwitz, vectorised over a whole grid.
* General: eigenvalues of the full 34 x 34 closed-loop matrix (any delta, any gains), less the
  structural zeros (see linear_model.structural_zero_count).
* Digital PID (a controller with a sample time): eigenvalues z of the discrete-time closed loop
  at the sample time (:mod:`.linear_model`), stable when every |z| < 1; the "largest real
  part" is that of the continuous equivalents, log(max |z|)/T. The polynomial route is
  continuous-time only and is not used.
* Blocks (any delta, any gains, mode planes; the maps' default where the structured route does
  not apply): the closed loop is rotated into modal coordinates (modes.modal_transform) and
  split into its strongly connected blocks, which the eigenvalues of A do not couple (A is block
  triangular in them). A block the gains do not reach has fixed eigenvalues, found once. A block
  the gains reach through r input directions (r = 1 for heave, pitch, or roll with lateral for
  delta != 0; r = 3 with one vertical channel held at its own gains) has a characteristic
  polynomial of total degree r in (K_p, K_d), fitted from exact evaluations at a few nodes
  (GainBlock.coefficients) and tested by Routh-Hurwitz at every cell; every cell next to a
  verdict change is then settled by the block's eigenvalues, until no unchecked cell borders a
  change. A block whose fit fails its check takes eigenvalues at every cell, on the block only.
  So every cell gets a verdict of its own (an island of any size is seen), and the verdicts
  that rounding could flip, next to the boundary, are eigenvalue verdicts.

Bounds are found by root-finding on the largest real part crossing zero, not read off a grid.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar
from scipy.sparse.csgraph import connected_components

from ..controllers.controller import Controller, pid_from_parameters
from ..controllers.modal import MODES, modal
from ..model.parameters import Direction, Gains, ParameterError, Parameters
from .linear_model import LinearModel, build_linear_model, structural_zero_count
from .modes import modal_transform, mode_table, spectral_abscissa

BOUND_NAMES = ("kp_min", "kp_max", "kd_min", "kd_max")


@dataclass(frozen=True)
class ModalLoop:
    """One decoupled SISO loop: per-magnet effective mass (kg), k_s (N/m), k_i (N/A), ratio r."""

    shape: str
    mass: float
    ks: float
    ki: float
    sensor_ratio: float


def modal_loops(p: Parameters, direction: Direction) -> list[ModalLoop]:
    """The SISO loops of one direction (exact only for delta = 0)."""
    t, g = p.table, p.geometry
    r = g.a1 / g.a
    if direction is Direction.VERTICAL:
        ks, ki = p.position_stiffness, p.current_stiffness
        return [ModalLoop("heave", t.mass / 4, ks, ki, 1.0),
                ModalLoop("roll", t.inertia_x / (4 * g.b**2), ks, ki, 1.0),
                ModalLoop("pitch", t.inertia_y / (4 * g.a**2), ks, ki, r)]
    ks, ki = p.lateral_position_stiffness, p.lateral_current_stiffness
    return [ModalLoop("lateral", t.mass / 2, ks, ki, 1.0),
            ModalLoop("yaw", t.inertia_z / (2 * g.a**2), ks, ki, r)]


def characteristic_coefficients(loop: ModalLoop, p: Parameters, kp: np.ndarray,
                                kd: np.ndarray, ki: float, td: float) -> np.ndarray:
    """Coefficients of P(s), highest power first, shape broadcast(kp, kd) + (7,) (+ (6,) for
    K_i = 0, where the PID has no integrator and P(s)/s is the loop's polynomial)."""
    e = p.electronics
    ts, ta = e.sensor_time_constant, e.amplifier_time_constant
    lags = np.convolve(np.convolve([td, 1.0], [ta, 1.0]), [ts, 1.0])  # polynomial products
    plant = np.convolve([loop.mass, 0.0, -loop.ks, 0.0], lags)  # (m s^2 - k_s) s * lags
    kp, kd = np.broadcast_arrays(np.asarray(kp, float), np.asarray(kd, float))
    coeffs = np.broadcast_to(plant, (*kp.shape, 7)).copy()
    c = loop.sensor_ratio * loop.ki * e.sensor_gain * e.amplifier_gain
    coeffs[..., 4] += c * (kd + kp * td)
    coeffs[..., 5] += c * (kp + ki * td)
    coeffs[..., 6] += c * ki
    if ki == 0.0:  # PD: no integrator state, so the factor s is not a root of the loop
        return coeffs[..., :6]
    return coeffs


def routh_stable(coeffs: np.ndarray) -> np.ndarray:
    """Routh-Hurwitz: True where every root of the polynomial has negative real part.

    `coeffs` (..., n+1), highest power first, leading coefficient > 0. A zero in the first
    column counts as not stable (a root on or across the imaginary axis). Polynomials with a
    coefficient <= 0 are not stable (a necessary condition, tested first); each row of the
    table is computed only for the polynomials still stable after the rows before it.
    """
    c = np.asarray(coeffs, float)
    shape, n = c.shape[:-1], c.shape[-1] - 1
    c = c.reshape(-1, n + 1)
    alive = np.flatnonzero((c > 0).all(axis=1))
    width = n // 2 + 1
    prev = np.zeros((len(alive), width))
    cur = np.zeros_like(prev)
    prev[:, : len(range(0, n + 1, 2))] = c[alive, 0::2]
    cur[:, : len(range(1, n + 1, 2))] = c[alive, 1::2]
    for _ in range(n - 1):
        nxt = np.empty_like(prev)
        np.multiply(cur[:, 1:], prev[:, :1] / cur[:, :1], out=nxt[:, :-1])
        np.subtract(prev[:, 1:], nxt[:, :-1], out=nxt[:, :-1])
        nxt[:, -1] = 0.0
        keep = nxt[:, 0] > 0
        if keep.all():
            prev, cur = cur, nxt
        else:
            alive, prev, cur = alive[keep], cur[keep], nxt[keep]
    stable = np.zeros(len(c), bool)
    stable[alive] = True
    return stable.reshape(shape)


def equal_gains(p: Parameters) -> bool:
    """True when the four vertical channels share their gains, and the two lateral ones."""
    g = p.control.arrays()
    return all(np.all(v[:4] == v[0]) and np.all(v[4:] == v[4]) for v in g.values())


def structured(p: Parameters) -> bool:
    """True when the modal decoupling is exact: delta = 0, equal gains within each direction
    (controller gains and sensor gains)."""
    e = p.electronics
    return (p.geometry.delta == 0.0 and bool(np.all(e.sensor_gains == e.sensor_gain))
            and equal_gains(p))


def _direction_gains(p: Parameters, direction: Direction, ki: float | None,
                     td: float | None) -> Parameters:
    """p with this direction's ki and td replaced where given."""
    gains = {k: v for k, v in (("ki", ki), ("td", td)) if v is not None}
    return p.with_gains(direction.gains_key, **gains) if gains else p


def pid_at(p: Parameters, like: Controller | None) -> Controller | None:
    """The decentralised PID of p's gains run as `like` runs (its sample time, delay, ...);
    None (the analog PID of p) when `like` is None."""
    return None if like is None else pid_from_parameters(p, **like.rate_options())


def _roots(coeffs: np.ndarray) -> np.ndarray:
    """Roots of a stack of polynomials (rows, highest power first, leading coefficient > 0),
    as the eigenvalues of their companion matrices in one call."""
    n = coeffs.shape[1] - 1
    comp = np.zeros((coeffs.shape[0], n, n))
    comp[:, 0, :] = -coeffs[:, 1:] / coeffs[:, :1]
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(comp)


class GainPlane:
    """Closed-loop A as an exact affine function of one (K_p, K_d) pair.

    A(K_p, K_d) = A0 + K_p A_p + K_d A_d: the controller matrices are affine in both gains for a
    fixed T_d, so three assemblies give every point of the plane. The pair is one direction's
    PID gains (decentralised PID; a `controller` of kind "pid" gives the rate it runs at, e.g.
    digital), or with `controller` and `mode`, one mode's PID of a modal controller (its other
    mode laws kept). A digital controller's plane is its discrete-time loop (still affine: the
    discretisation acts on the law's A and B, the gains sit in C and D), and `abscissa` the
    largest log|z|/T.
    """

    def __init__(self, p: Parameters, direction: Direction,
                 controller: Controller | None = None, mode: str | None = None) -> None:
        self.params = p
        self.direction = direction
        self.controller = controller
        self.mode = mode
        if mode is not None and (controller is None or controller.modal is None):
            raise ParameterError("stability: a mode plane needs a modal controller")
        if mode is None and controller is not None and controller.kind != "pid":
            raise ParameterError(f"stability: a direction plane varies the PID gains, not a "
                                 f"{controller.kind!r} controller's")
        self.dt = float(controller.sample_time) if controller is not None and \
            controller.digital else 0.0
        self.polynomial = mode is None and not self.dt and structured(p)
        if self.polynomial:  # exact: the loop splits into the modal SISO loops
            g = getattr(p.control, direction.gains_key)
            loops = modal_loops(p, direction)

            # P(s) is affine in (K_p, K_d): (0, 0), (1, 0) and (0, 1) give every point
            c = np.stack([characteristic_coefficients(loop, p, np.array([0.0, 1.0, 0.0]),
                                                      np.array([0.0, 0.0, 1.0]), g.ki, g.td)
                          for loop in loops], axis=1)
            self._c0, self._c_kp, self._c_kd = c[0], c[1] - c[0], c[2] - c[0]
            other = Direction.HORIZONTAL if direction is Direction.VERTICAL else \
                Direction.VERTICAL
            og = getattr(p.control, other.gains_key)
            self._other = max(float(_roots(characteristic_coefficients(
                loop, p, og.kp, og.kd, og.ki, og.td)[None]).real.max())
                for loop in modal_loops(p, other))

    # The closed-loop matrices are assembled on first use: the polynomial route needs none.
    @functools.cached_property
    def model(self) -> LinearModel:
        """The closed loop at the plane's own gains (a direction plane: the PID of the
        parameters at the controller's rate)."""
        base = self.controller if self.mode is not None else pid_at(self.params,
                                                                     self.controller)
        return build_linear_model(self.params, controller=base)

    @functools.cached_property
    def n_structural(self) -> int:
        """Exact zero eigenvalues of the loop by construction (not instabilities)."""
        return structural_zero_count(self.model)

    @functools.cached_property
    def a0(self) -> np.ndarray:
        """Closed-loop A at K_p = K_d = 0 (1/s)."""
        return self._a(0.0, 0.0)

    @functools.cached_property
    def a_kp(self) -> np.ndarray:
        """dA/dK_p (1/s)."""
        return self._a(1.0, 0.0) - self.a0

    @functools.cached_property
    def a_kd(self) -> np.ndarray:
        """dA/dK_d (1/s^2)."""
        return self._a(0.0, 1.0) - self.a0

    def controller_at(self, kp: float, kd: float) -> Controller | None:
        """The controller at (kp, kd): a mode plane's modal law, a direction plane's PID at the
        given controller's rate (None: the analog PID of the parameters at (kp, kd))."""
        if self.mode is None:
            return pid_at(self.at(kp, kd), self.controller)
        ctl = self.controller
        base = ctl.gains.get(self.mode, getattr(self.params.control,
                                                 "vertical" if self.direction is
                                                 Direction.VERTICAL else "lateral"))
        laws: dict[str, object] = {}
        for m, blk in zip(MODES, ctl.modal.laws, strict=True):
            laws[m] = ctl.gains.get(m, blk.system)
        laws[self.mode] = Gains(kp=kp, ki=base.ki, kd=kd, td=base.td)
        return modal(self.params, laws, **ctl.rate_options())

    def _a(self, kp: float, kd: float) -> np.ndarray:
        return build_linear_model(self.at(kp, kd), controller=self.controller_at(kp, kd)).a

    def matrix(self, kp: float, kd: float) -> np.ndarray:
        return self.a0 + kp * self.a_kp + kd * self.a_kd

    def abscissa(self, kp: float, kd: float) -> float:
        """Largest real part (1/s), structural zeros excluded: the roots of the modal loops'
        characteristic polynomials when the loop splits exactly (delta = 0, equal gains per
        direction, analog), else the eigenvalues of the closed-loop matrix (discrete loop:
        log(max |z|)/T)."""
        if self.polynomial:
            c = self._c0 + kp * self._c_kp + kd * self._c_kd
            return max(self._other, float(_roots(c).real.max()))
        return spectral_abscissa(self.matrix(kp, kd), self.n_structural, self.dt)

    def abscissae(self, kp: Sequence[float], kd: Sequence[float]) -> list[float]:
        """abscissa at each (kp[j], kd[j]); one batched root computation on the polynomial
        route."""
        if not self.polynomial:
            return [self.abscissa(a, b) for a, b in zip(kp, kd, strict=True)]
        kp_, kd_ = np.asarray(kp, float), np.asarray(kd, float)
        c = self._c0[None] + kp_[:, None, None] * self._c_kp + kd_[:, None, None] * self._c_kd
        roots = _roots(c.reshape(-1, c.shape[-1])).real.max(axis=1).reshape(len(kp_), -1)
        return list(np.maximum(roots.max(axis=1), self._other))

    def at(self, kp: float, kd: float) -> Parameters:
        """The parameters at (kp, kd) (a mode plane keeps p: its gains are the controller's)."""
        if self.mode is not None:
            return self.params
        return self.params.with_gains(self.direction.gains_key, kp=kp, kd=kd)


def stability_map(p: Parameters, direction: Direction, kp: np.ndarray, kd: np.ndarray,
                  ki: float | None = None, td: float | None = None,
                  method: str = "auto", controller: Controller | None = None,
                  mode: str | None = None, done: Callable[[], object] | None = None
                  ) -> tuple[np.ndarray, str]:
    """Stable mask (len(kd), len(kp)) over the grid; the other direction keeps p's gains.

    method: "routh" (structured only), "eig" (full eigenvalues at every cell, two threads),
    "blocks" (see the module docstring) or "auto" (routh where structured, else blocks).
    With a modal `controller` and `mode`, the plane is that mode's PID. With a digital PID
    `controller` (no mode), the discrete-time loop's eigenvalues at every cell (method
    "eig-discrete"; "routh" and "blocks" are continuous-time only).
    Returns the mask and the method used. `done` is called as each K_d row of an eigenvalue
    map is finished (the slow route: seconds), not by the others.
    """
    kp, kd = np.asarray(kp, float), np.asarray(kd, float)
    if method not in ("auto", "routh", "eig", "blocks"):
        raise ParameterError(f"stability: method: expected auto, routh, eig or blocks, "
                             f"got {method!r}")
    if mode is not None:
        if method == "routh":
            raise ParameterError("stability: the Routh route needs delta = 0 and equal gains")
        plane = GainPlane(p, direction, controller, mode)
        if plane.dt:
            return _eig_mask(plane, kp, kd, done), "eig-discrete"
        if method == "eig":
            return _eig_mask(plane, kp, kd, done), "eig"
        return block_mask(plane, kp, kd)
    q = _direction_gains(p, direction, ki, td)
    if controller is not None and controller.digital:
        if method == "routh":
            raise ParameterError("stability: the Routh route is continuous-time only; a "
                                 "digital controller's map uses the discrete-loop eigenvalues")
        return _eig_mask(GainPlane(q, direction, controller), kp, kd, done), "eig-discrete"
    if method == "routh" and not structured(q):
        raise ParameterError("stability: the Routh route needs delta = 0 and equal gains")
    if method == "routh" or (method == "auto" and structured(q)):
        g = getattr(q.control, direction.gains_key)
        kpg, kdg = np.meshgrid(kp, kd)
        mask = np.ones(kpg.shape, dtype=bool)
        for loop in modal_loops(q, direction):
            mask &= routh_stable(characteristic_coefficients(loop, q, kpg, kdg, g.ki, g.td))
        other = Direction.HORIZONTAL if direction is Direction.VERTICAL else Direction.VERTICAL
        og = getattr(q.control, other.gains_key)
        for loop in modal_loops(q, other):
            if not routh_stable(characteristic_coefficients(loop, q, og.kp, og.kd, og.ki, og.td)):
                mask[:] = False
        return mask, "routh"
    if method == "eig":
        return _eig_mask(GainPlane(q, direction), kp, kd, done), "eig"
    return block_mask(GainPlane(q, direction), kp, kd)


def _eig_mask(plane: GainPlane, kp: np.ndarray, kd: np.ndarray,
              done: Callable[[], object] | None = None) -> np.ndarray:
    """Stable mask over the grid by eigenvalues of the affine closed loop, two threads;
    `done` is called as each K_d row is finished."""
    def row(kd_value: float) -> np.ndarray:
        out = np.array([plane.abscissa(k, kd_value) < 0 for k in kp])
        if done is not None:
            done()
        return out

    if not plane.polynomial:  # assemble the lazily built matrices once, before the threads
        plane.matrix(0.0, 0.0)
        _ = plane.n_structural

    with ThreadPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(row, kd))
    return np.array(rows)


@dataclass(frozen=True)
class GainBlock:
    """One diagonal block of the closed loop in modal coordinates: A_b = a0 + K_p a_kp +
    K_d a_kd (1/s), and `rank`, the number of input directions the gains enter it by."""

    a0: np.ndarray
    a_kp: np.ndarray
    a_kd: np.ndarray
    rank: int

    def abscissae(self, kp: np.ndarray, kd: np.ndarray) -> np.ndarray:
        """Largest real part (1/s) of the block's eigenvalues at each (kp[j], kd[j])."""
        out = np.empty(len(kp))
        for start in range(0, len(kp), _CHUNK):  # bounded memory: _CHUNK matrices at a time
            sl = slice(start, start + _CHUNK)
            a = (self.a0 + kp[sl, None, None] * self.a_kp + kd[sl, None, None] * self.a_kd)
            out[sl] = np.linalg.eigvals(a).real.max(axis=1)
        return out

    def coefficients(self, kp_max: float, kd_max: float) -> np.ndarray | None:
        """C (r+1, r+1, m+1): the characteristic polynomial of the block (highest power of s
        first) is sum over a + b <= r of C[a, b] (K_p/kp_max)^a (K_d/kd_max)^b.

        With the gains entering by r directions, A_b = a0 + B (K_p C_p + K_d C_d) with B of r
        columns, so det(sI - A_b) = det(sI - a0) det(I - (K_p C_p + K_d C_d)(sI - a0)^-1 B)
        has total degree r in the gains. Fitted by least squares to the exact polynomial
        (np.poly of the eigenvalues) at (r+2)^2 Chebyshev-Lobatto nodes over [0, kp_max] x
        [0, kd_max]; None if the fit misses a node by more than FIT_TOL of its coefficient's
        size (then the block is not such a polynomial to working precision).
        """
        r = self.rank
        nodes = (1.0 - np.cos(np.pi * np.arange(r + 2) / (r + 1))) / 2.0
        x, y = (g.ravel() for g in np.meshgrid(nodes, nodes))
        a = (self.a0 + (kp_max * x)[:, None, None] * self.a_kp
             + (kd_max * y)[:, None, None] * self.a_kd)
        exact = np.array([np.poly(lam).real for lam in np.linalg.eigvals(a)])
        scale = np.abs(exact).max(axis=0)
        powers = [(i, j) for i in range(r + 1) for j in range(r + 1 - i)]
        design = np.column_stack([x**i * y**j for i, j in powers])
        fit, *_ = np.linalg.lstsq(design, exact / scale, rcond=None)
        if np.abs(design @ fit - exact / scale).max() > FIT_TOL:
            return None
        out = np.zeros((r + 1, r + 1, exact.shape[1]))
        for (i, j), row in zip(powers, fit * scale, strict=True):
            out[i, j] = row
        return out


def _evaluate(coeffs: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(len(x), m+1): sum of coeffs[a, b] x^a y^b at each point (see GainBlock.coefficients)."""
    powers = [(i, j) for i in range(coeffs.shape[0]) for j in range(coeffs.shape[1] - i)]
    monomials = np.column_stack([x**i * y**j for i, j in powers])
    return monomials @ np.stack([coeffs[i, j] for i, j in powers])


_CHUNK = 2048
"""Matrices per batched eigenvalue call (bounded memory)."""
MAX_POLY_RANK = 4
"""Blocks the gains enter by more directions take eigenvalues at every cell."""
FIT_TOL = 1e-8
"""Largest miss of the polynomial fit at a node, relative to its coefficient's largest value
at the nodes (the nodes' own polynomials, from eigenvalues, carry about 1e-10)."""
_TINY = 1e-15
"""Entries below this fraction of the largest entry of |A0| + |A_p| + |A_d| in modal
coordinates are rounding of the rotation, not coupling: rounding is at most 2e-18 of it, the
smallest true coupling of Table 1 is 1.9e-10 of it (1.5e-12 at delta = 1 um). A coupling
dropped below this would move the eigenvalues by its square, not at all if only one way."""


def gain_blocks(plane: GainPlane) -> tuple[list[GainBlock], np.ndarray]:
    """The blocks the gains reach, and the eigenvalues (1/s) of those they do not.

    Strongly connected components of the modal-coordinate pattern of A0, A_p and A_d: A is
    block triangular in them, so its eigenvalues are those of the diagonal blocks.
    """
    t, _, _ = modal_transform(plane.model)
    mats = [t @ m @ t.T for m in (plane.a0, plane.a_kp, plane.a_kd)]
    size = sum(np.abs(m) for m in mats)
    n, label = connected_components(size > _TINY * size.max(), directed=True,
                                    connection="strong")
    gains = np.abs(mats[1]) + np.abs(mats[2])
    blocks, fixed = [], []
    for k in range(n):
        idx = np.flatnonzero(label == k)
        sub = [m[np.ix_(idx, idx)] for m in mats]
        if not (gains[np.ix_(idx, idx)] > _TINY * size.max()).any():
            fixed.append(np.linalg.eigvals(sub[0]))
            continue
        rank = min(np.linalg.matrix_rank(np.hstack(sub[1:])),
                   np.linalg.matrix_rank(np.vstack(sub[1:])))
        blocks.append(GainBlock(*sub, rank=int(rank)))
    blocks.sort(key=lambda b: b.a0.shape[0])  # small first: each narrows the next one's cells
    return blocks, np.concatenate(fixed) if fixed else np.zeros(0, complex)


def block_mask(plane: GainPlane, kp: np.ndarray, kd: np.ndarray) -> tuple[np.ndarray, str]:
    """Stable mask (len(kd), len(kp)) by the block route (module docstring); the verdict of
    each cell is that of the full eigenvalue map, structural zeros excluded."""
    blocks, fixed = gain_blocks(plane)
    n_s = plane.n_structural
    order = np.argsort(np.abs(fixed))
    scale = max(1.0, float(np.abs(fixed).max(initial=0.0))) ** 0.5
    if n_s > len(fixed) or (n_s and np.abs(fixed[order[n_s - 1]]) >= 1e-6 * scale):
        return _eig_mask(plane, kp, kd), "eig"  # a structural zero moves with the gains
    fixed = fixed[order[n_s:]]
    mask = np.full((len(kd), len(kp)), not (fixed.real >= 0).any())
    if not mask.any():
        return mask, "blocks"
    kpg, kdg = np.meshgrid(kp, kd)
    kp_max, kd_max = max(kp.max(), 1e-12), max(kd.max(), 1e-12)
    for blk in blocks:  # each block is decided only where the blocks before left it stable
        live = mask.copy()
        coeffs = blk.coefficients(kp_max, kd_max) if blk.rank <= MAX_POLY_RANK else None
        if coeffs is None:
            mask[live] = blk.abscissae(kpg[live], kdg[live]) < 0
            continue
        mask[live] = routh_stable(_evaluate(coeffs, kpg[live] / kp_max, kdg[live] / kd_max))
        _settle_edges(mask, live, blk, kpg, kdg)
    return mask, "blocks"


def _neighbours(cells: np.ndarray) -> np.ndarray:
    """Cells with a 4-neighbour in `cells` (bool grid)."""
    out = np.zeros_like(cells)
    out[1:] |= cells[:-1]
    out[:-1] |= cells[1:]
    out[:, 1:] |= cells[:, :-1]
    out[:, :-1] |= cells[:, 1:]
    return out


def _settle_edges(stable: np.ndarray, live: np.ndarray, blk: GainBlock, kpg: np.ndarray,
                  kdg: np.ndarray) -> None:
    """Re-decide by the block's eigenvalues, in place, every live cell of `stable` next to a
    verdict change or to a cell outside `live` (where the block was not tested, so a change
    of its verdict there is unseen); repeated until each live cell bordering a change has been
    decided so."""
    checked = ~live
    edge = live & _neighbours(~live)
    while True:
        edge |= live & np.where(stable, _neighbours(~stable), _neighbours(stable))
        edge &= ~checked
        if not edge.any():
            return
        stable[edge] = blk.abscissae(kpg[edge], kdg[edge]) < 0
        checked |= edge
        edge[:] = False


@dataclass(frozen=True)
class Bound:
    """One bounding value, where on the boundary it sits, and the mode that limits it."""

    name: str
    value: float
    at_kp: float
    at_kd: float
    limiting_mode: str


GRID_KP = (0.05, 1000.0)
"""K_p span (V/V) of default_grid, log-spaced."""
GRID_KD = (0.0, 0.15)
"""K_d span (s) of default_grid: 0, then log-spaced from GRID_KD_LOW."""
GRID_KD_LOW = 1e-5
"""Least nonzero K_d (s) of default_grid, below every K_d,min met (2e-4 s for Table 1); a
log spacing puts as many lines in a narrow region (a 20 kHz loop's K_d < 4 ms) as in a wide
one, where a linear spacing left a coarse grid no stable cell there."""


def default_grid(n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A (K_p, K_d) grid wide enough for Table 1: K_p log-spaced 0.05-1000, K_d 0 and
    log-spaced 1e-5-0.15 s."""
    return np.geomspace(*GRID_KP, n), np.concatenate([[GRID_KD[0]], np.geomspace(
        GRID_KD_LOW, GRID_KD[1], n - 1)])


def line_point(along_kp: bool, x: float, y: float) -> tuple[float, float]:
    """(K_p, K_d) of a point on a gain line: the line's gain x and the other gain y, which is
    K_d (s) on a line of fixed K_p and log K_p on a line of fixed K_d."""
    return (x, y) if along_kp else (float(np.exp(y)), x)


def line_minimum(plane: GainPlane, along_kp: bool, x: float, lo: float, hi: float,
                 xatol: float, points: int = 25) -> tuple[float, float]:
    """(least largest real part (1/s), the y reaching it) on the line where one gain is x and
    the other, y (see line_point), spans [lo, hi]: a batched scan of `points` values, then a
    bounded Brent search between the best one's neighbours to `xatol` (relative beyond 1)."""
    ys = np.linspace(lo, hi, points)
    vals = plane.abscissae(*zip(*(line_point(along_kp, x, y) for y in ys), strict=True))
    k = int(np.argmin(vals))
    a, b = ys[max(k - 1, 0)], ys[min(k + 1, len(ys) - 1)]
    res = minimize_scalar(lambda y: plane.abscissa(*line_point(along_kp, x, y)), bounds=(a, b),
                          method="bounded", options={"xatol": xatol * max(1.0, abs(b))})
    return (float(res.fun), float(res.x)) if res.fun < vals[k] else (vals[k], float(ys[k]))


MAX_BRACKET_GRID = 320
"""Finest bracketing grid (a side) stability_bounds refines to before it finds no stable
gains."""


def stability_bounds(p: Parameters, direction: Direction, ki: float | None = None,
                     td: float | None = None, rtol: float = 1e-5,
                     names: tuple[str, ...] = BOUND_NAMES, grid: int = 120,
                     label: bool = True, controller: Controller | None = None,
                     mode: str | None = None) -> dict[str, Bound]:
    """K_p and K_d extremes of the stable region, each found by root-finding to `rtol`.

    The plane is one direction's PID gains, or with a modal `controller` and `mode` that
    mode's PID (its K_i and T_d are the mode law's; `ki`, `td` then do not apply).

    For a bound along one gain x (the other gain y free), h(x) = min_y alpha(x, y) is the best
    largest real part reachable at x; the bound is the root of h between the last stable and
    the first unstable grid line, found by brentq. The inner minimum is a scan of the bracketed
    y range followed by a bounded Brent search.
    """
    q = p if mode is not None else _direction_gains(p, direction, ki, td)
    while True:  # a coarse grid can fall between the lines of a narrow region: refine it
        kp_grid, kd_grid = default_grid(grid)
        mask, _ = stability_map(q, direction, kp_grid, kd_grid, controller=controller,
                                mode=mode)
        if mask.any() or grid >= MAX_BRACKET_GRID:
            break
        grid = min(2 * grid, MAX_BRACKET_GRID)
    if not mask.any():
        raise ParameterError(f"stability: no stable gains found for the "
                             f"{mode or direction} {'mode' if mode else 'direction'}")
    plane = GainPlane(q, direction, controller, mode)
    rows, cols = np.nonzero(mask)
    log_kp = np.log(kp_grid)
    xatol = 1e-9 * max(1.0, rtol / 1e-5)  # of the inner minimum's y, as loose as rtol allows
    bounds: dict[str, Bound] = {}
    for name in names:
        along_kp = name.startswith("kp")
        upper = name.endswith("max")
        index = (cols if along_kp else rows)
        edge = index.max() if upper else index.min()
        line = kp_grid if along_kp else kd_grid
        outside = edge + 1 if upper else edge - 1
        inside_x = line[edge]
        if outside < 0:
            outside_x = 0.0
        elif outside >= len(line):
            raise ParameterError(f"stability: {name} lies beyond the searched grid")
        else:
            outside_x = line[outside]
        # y range: the stable cells on the edge line, widened by two grid cells
        others = (rows[cols == edge] if along_kp else cols[rows == edge])
        y_line = log_kp if not along_kp else kd_grid
        lo = y_line[max(others.min() - 2, 0)]
        hi = y_line[min(others.max() + 2, len(y_line) - 1)]

        def best(x: float, lo: float = lo, hi: float = hi, along_kp: bool = along_kp
                 ) -> tuple[float, float]:
            return line_minimum(plane, along_kp, x, lo, hi, xatol)

        outside_x = max(outside_x, 1e-12)
        for _ in range(60):  # the coarse grid can misjudge a cell: walk out until unstable
            if best(outside_x)[0] >= 0 or outside_x <= 1e-12:
                break
            inside_x = outside_x
            outside_x = outside_x * 1.1 if upper else outside_x / 1.1
        if best(inside_x)[0] >= 0:
            raise ParameterError(f"stability: could not bracket {name} (region too thin)")
        if best(outside_x)[0] < 0:
            value, y_at = 0.0, best(outside_x)[1]
        else:
            value = brentq(lambda x: best(x)[0], inside_x, outside_x,
                           xtol=1e-15, rtol=rtol / 10)
            y_at = best(value * (1 - rtol / 10) if upper else value * (1 + rtol / 10))[1]
        kp_at, kd_at = line_point(along_kp, value, y_at)
        step = 1.0 + 1e-3 if upper else 1.0 - 1e-3
        probe = line_point(along_kp, value * step, y_at)
        if not label:
            mode = ""
        elif value > 0:
            mode = _limiting(plane.at(*probe), plane.controller_at(*probe))
        else:
            mode = "none (stable at zero)"
        bounds[name] = Bound(name, float(value), kp_at, kd_at, mode)
    return bounds


def _limiting(p: Parameters, controller: Controller | None = None) -> str:
    """Label of the least stable non-structural mode of the closed loop."""
    modes = [m for m in mode_table(build_linear_model(p, controller=controller), p)
             if not m.structural]
    return modes[0].label
