"""Gain tuning: PID gains that minimise the worst peak sensitivity under a compliance bound.

The search space keeps the paper's structure: one PID (K_p, K_i, K_d) per direction (vertical,
lateral), or per channel, or for a modal controller per mode (the modes whose law is a PID;
other laws stay as they are). T_d is kept. The variables are log10 of the gains inside
GAIN_BOUNDS.

Objective (``worst``, the default): the largest peak sensitivity M_s over the loop-at-a-time
channel loops and, for a modal controller, the mode loops (``channels`` or ``modes`` take one
set only), plus SECONDARY_WEIGHT times their mean. Constraints: the closed loop is stable, and
the compliance peak of every rigid-body DOF is at most (1 - COMPLIANCE_MARGIN) times the
scenario's own, so the accurate check afterwards (responses solved per point, refined peaks;
the gains written to 6 significant digits) cannot find it above. A candidate over a bound scores its
objective plus PENALTY_SLOPE times its relative violation; an unstable one UNSTABLE_SCORE.

The search is scipy's differential evolution (seeded; ``tol`` on the population's spread of
scores relative to their mean, ``atol`` absolute; at most ``maxiter`` generations of
``popsize`` x variables candidates, the scenario's gains among the first), without its own
polish; then Nelder-Mead (xatol 1e-4 in log10 gain, fatol 1e-5, at most POLISH_EVALUATIONS
each) polishes from the best candidate and from the scenario's own gains. Each candidate is
scored on the fast path (one eigendecomposition of the closed loop, every transfer as a sum
over its modes on the adaptive grid); the result is re-assessed on the accurate path
(:func:`assess`: loop_margins and compliance solved per point). A digital controller keeps
its rate options and is scored on its sampled loop (:class:`FastLoop`), the loop `margins` and
`frequency` analyse. The lift-off check (the twin) is the caller's, see ``maglev_twin.cli.tune``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import control
import numpy as np
from scipy.optimize import differential_evolution, minimize

from ..controllers.controller import Controller, pid_from_gains
from ..controllers.modal import MODES, modal
from ..model.parameters import CHANNELS, Gains, ParameterError, Parameters
from ..model.plant import Plant, build_plant
from .frequency import (
    COMPLIANCE_DOFS,
    compliances,
    frequency_grid,
    grid_top_hz,
    hold_gain,
    named_cuts,
    named_loops,
    view_grid,
)
from .linear_model import LinearModel, close_loop, continuous_equivalent, structural_zero_count
from .margins import closed_loop_stable, iso_zone, loop_margins
from .modes import mode_table

GAIN_BOUNDS = {"kp": (1.0, 300.0), "ki": (1.0, 1000.0), "kd": (1e-4, 0.1)}
"""Search range of each gain (V/V, 1/s, s): K_p and K_d span the paper's stable region;
K_i's lower bound is the scenario's own (GainSpace)."""
GAIN_KEYS = ("kp", "ki", "kd")
OBJECTIVES = ("worst", "channels", "modes")
COMPLIANCE_MARGIN = 2e-5
"""Relative margin the search keeps below each compliance bound."""
PENALTY_SLOPE = 100.0
"""Exact (L1) penalty: a candidate scores its objective plus this times its largest relative
compliance violation (far above the M_s gained per unit of compliance, so the penalised
minimum is the constrained one, and the search still sees how far out a candidate is)."""
UNSTABLE_SCORE = 1e3
"""Score of a candidate whose closed loop is unstable."""
FALLBACKS = 8
"""Best members of the final population re-checked as lift-off fallbacks."""
REFINE_POINTS = 21
"""Points of each of the fast path's two zooms on a peak."""
POLISH_EVALUATIONS = 300
SECONDARY_WEIGHT = 0.01
"""Weight of the mean M_s in the score: the worst loop decides, and among gains with (almost)
the same worst M_s the other loops' M_s are made small too, so gains that do not set the
worst loop are still well defined."""


def objective_value(ms: Mapping[str, float], loops: list[str]) -> float:
    """The score of loop peak sensitivities `ms`: max + SECONDARY_WEIGHT x mean over `loops`."""
    values = [ms[n] for n in loops]
    return max(values) + SECONDARY_WEIGHT * float(np.mean(values))


@dataclass(frozen=True)
class GainSpace:
    """What is tuned: `groups` (directions, channels or modes), each with its starting PID
    gains in `start`; the scenario's controller `base` gives the structure and options.

    Each group has the variables log10 kp, log10 ki, log10 kd inside GAIN_BOUNDS, except that
    K_i is never lowered below the group's starting K_i (the low-frequency compliance of a loop
    with integral action is jω/(Σ k_i A_s A_a K_i), so this keeps it no worse), and a group
    without integral action (K_i = 0) stays without it (no ki variable).
    """

    kind: str
    groups: tuple[str, ...]
    start: Mapping[str, Gains]
    base: Controller

    def keys(self, group: str) -> tuple[str, ...]:
        """The tuned gains of `group`."""
        return GAIN_KEYS if self.start[group].ki > 0 else ("kp", "kd")

    def written(self, controller: Controller) -> dict[str, Gains]:
        """The gains by group of a controller of this space's kind (e.g. as read back)."""
        rep = {"vertical": "z1", "lateral": "y1"} if self.kind == "pid" else {}
        return {g: controller.gains[rep.get(g, g)] for g in self.groups}

    @property
    def bounds(self) -> list[tuple[float, float]]:
        """log10 bounds of the variables, group by group."""
        out = []
        for g in self.groups:
            for k in self.keys(g):
                lo, hi = GAIN_BOUNDS[k]
                if k == "ki":
                    lo, hi = self.start[g].ki, max(hi, self.start[g].ki)
                out.append((float(np.log10(lo)), float(np.log10(hi))))
        return out

    def vector(self, gains: Mapping[str, Gains]) -> np.ndarray:
        """The variables of `gains` (by group), clipped into the bounds."""
        x = np.log10([getattr(gains[g], k) for g in self.groups for k in self.keys(g)])
        lo, hi = np.array(self.bounds).T
        return np.clip(x, lo, hi)

    def gains(self, x: np.ndarray) -> dict[str, Gains]:
        """The gains by group of the variables x."""
        vals = iter(10.0 ** np.asarray(x, float))
        return {g: replace(self.start[g], **{k: float(next(vals)) for k in self.keys(g)})
                for g in self.groups}

    def controller(self, p: Parameters, gains: Mapping[str, Gains]) -> Controller:
        """The controller with `gains` (by group) in the base controller's structure."""
        options = self.base.rate_options()  # a digital law stays digital, alike
        if self.kind == "modal":
            laws: dict[str, Gains | control.LTI] = {}
            for k, m in enumerate(MODES):
                laws[m] = gains.get(m) or self.base.modal.laws[k].system
            return modal(p, laws, **options)
        per = {ch: gains[ch] if ch in gains else replace(
            gains["vertical" if n < 4 else "lateral"], td=self.base.gains[ch].td)
            for n, ch in enumerate(CHANNELS)}  # per direction: each channel keeps its T_d
        return pid_from_gains(per, **options)


def gain_space(p: Parameters, controller: Controller, per_channel: bool = False) -> GainSpace:
    """The tunable gains of a scenario's controller (ParameterError for a kind without PID
    gains)."""
    if controller.kind == "pid":
        gains = dict(controller.gains)
        if per_channel:
            return GainSpace("pid", CHANNELS, gains, controller)
        start = {"vertical": gains["z1"], "lateral": gains["y1"]}
        return GainSpace("pid", ("vertical", "lateral"), start, controller)
    if controller.kind == "modal":
        if per_channel:
            raise ParameterError("--per-channel: only for a PID controller (this scenario's "
                                 "is modal: its gains are per mode)")
        groups = tuple(m for m in MODES if m in controller.gains)
        if not groups:
            raise ParameterError("tune: no mode of this modal controller has a PID law")
        return GainSpace("modal", groups, dict(controller.gains), controller)
    raise ParameterError(f"tune: a {controller.kind} controller has no PID gains to tune "
                         f"(kinds pid and modal)")


PRODUCT_BLOCK = 64
"""Columns per BLAS call in _blocked_product."""


def _blocked_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for a wide b, as a stack of products of PRODUCT_BLOCK columns each: OpenBLAS runs
    those single-threaded. On this shared 2-core machine a complex 40 x 22 by 22 x 6500
    product took 6 ms so, 16 ms as one threaded product and 25 ms by einsum's loop."""
    n, k = b.shape
    pad = (-k) % PRODUCT_BLOCK
    blocks = np.pad(b, ((0, 0), (0, pad))).reshape(n, -1, PRODUCT_BLOCK).transpose(1, 0, 2)
    return np.matmul(a, blocks).transpose(1, 0, 2).reshape(a.shape[0], -1)[:, :k]


@dataclass(frozen=True)
class FastLoop:
    """Scores candidate controllers quickly: one eigendecomposition of the closed loop, every
    transfer as a sum over its modes, maxima on the adaptive grid of the loop's own poles.

    A digital controller's loop is the sampled one (:mod:`.linear_model`): S on z = e^{jωT}
    up to the Nyquist frequency, stability |z| < 1, and the compliance of the frequency views
    (:func:`~.frequency.sampled_compliance`, the fundamental harmonic) as a sum over the modes
    of the sampled loop and of the continuous plant (whose eigendecomposition is made once)."""

    p: Parameters
    plant: Plant = field(init=False, repr=False)
    per_decade: int = 100
    _plant_modes: tuple[np.ndarray, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        plant = build_plant(self.p)
        object.__setattr__(self, "plant", plant)
        lam, w = np.linalg.eig(plant.a)
        winv = np.linalg.inv(w)
        b_f = plant.b[:, plant.columns([inp for _, _, inp in COMPLIANCE_DOFS])]
        b_u = plant.b[:, plant.columns([f"uamp_{ch}" for ch in CHANNELS])]
        c_y = plant.c[plant.rows([out for _, out, _ in COMPLIANCE_DOFS])]
        # eigenvalues, W, c_y W, W^-1 B_F, W^-1 B_u
        object.__setattr__(self, "_plant_modes", (lam, w, c_y @ w, winv @ b_f, winv @ b_u))

    def model(self, controller: Controller) -> LinearModel:
        return close_loop(self.plant, controller)

    def _sampled_compliance(self, model: LinearModel, lam: np.ndarray, v: np.ndarray,
                            vinv: np.ndarray) -> Callable[[np.ndarray, list[int]], np.ndarray]:
        """|compliance| of a sampled loop as a function of (ω (rad/s), rows): the rows' DOFs
        (COMPLIANCE_DOFS indices) at ω, shape (rows, len(ω)); sampled_compliance's formula
        with each resolvent a modal sum, the loop's (eigenvalues lam, vectors v, inverse
        vinv) and the plant's, all rows and frequencies at once (_blocked_product)."""
        mu, w, cyw, qbf, qbu = self._plant_modes
        t, n_pl = model.dt, w.shape[0]
        mix = vinv[:, :n_pl] @ w  # loop modes from plant modes
        uxv = model.c[[model.outputs.index(f"uout_{ch}") for ch in CHANNELS]] @ v
        growth = np.exp(mu * t)

        def magnitude(omega: np.ndarray, rows: list[int]) -> np.ndarray:
            z = np.exp(1j * omega * t)
            res = 1.0 / (1j * omega[None, :] - mu[:, None])  # plant resolvent, by mode
            force = qbf[:, rows, None]  # (plant modes, rows, 1)
            gamma = ((z[None, :] - growth[:, None]) * res)[:, None, :] * force  # Γ_F(ω)
            shape = (len(rows), omega.size)
            samples = (_blocked_product(mix, gamma.reshape(n_pl, -1)).reshape(-1, *shape)
                       / (z[None, None, :] - lam[:, None, None]))
            u = _blocked_product(uxv, samples.reshape(lam.size, -1))  # the commands
            drive = force + hold_gain(omega, t)[None, None, :] * _blocked_product(
                qbu, u).reshape(n_pl, *shape)
            return np.abs((cyw[rows].T[:, :, None] * res[:, None, :] * drive).sum(axis=0))

        return magnitude

    def peaks(self, controller: Controller, n_structural: int | None = None
              ) -> tuple[bool, dict[str, float], dict[str, float]]:
        """(stable, M_s by loop name, compliance peak by DOF) of `controller`; n_structural:
        its count of structural zero eigenvalues, if known (else counted)."""
        model = self.model(controller)
        dt = model.dt
        lam, v = np.linalg.eig(model.a)
        n_struct = structural_zero_count(model) if n_structural is None else n_structural
        keep = np.ones(lam.size, bool)
        if n_struct:  # at s = 0, or z = 1 for a sampled loop
            keep[np.argsort(np.abs(lam - (1.0 if dt else 0.0)))[:n_struct]] = False
        if (np.abs(lam[keep]).max() >= 1.0) if dt else (lam[keep].real.max() >= 0):
            return False, {}, {}
        vinv = np.linalg.inv(v)
        loops = named_cuts(model)
        # S = 1 + command (pI - A)^-1 inject (margins.broken_at), p = jω or e^{jωT}
        rows = [command for _, command in loops.values()]
        cols = [inject for inject, _ in loops.values()]
        if not dt:
            for _, out, inp in COMPLIANCE_DOFS:
                rows.append(model.output_row(out))
                cols.append(model.b[:, model.inputs.index(inp)])
        left = np.array(rows) @ v[:, keep]
        right = (vinv[keep] @ np.array(cols).T).T
        poles = continuous_equivalent(lam[keep], dt)[0] if dt else lam[keep]
        omega = frequency_grid([poles], f_max=grid_top_hz(dt), per_decade=self.per_decade)
        residues = left * right
        offset = np.r_[np.ones(len(loops)), np.zeros(len(rows) - len(loops))]
        sampled = (self._sampled_compliance(model, lam[keep], v[:, keep], vinv[keep])
                   if dt else None)
        dofs = list(range(len(COMPLIANCE_DOFS)))

        def point(w: np.ndarray) -> np.ndarray:
            return np.exp(1j * w * dt) if dt else 1j * w

        def magnitude(w: np.ndarray) -> np.ndarray:
            """|transfer| of each row (the loops' S, then the compliances) at the frequencies
            w (rows, len(w)), or at w[row] (rows, points) when w is 2-D. einsum, not a BLAS
            product: threaded BLAS on these small shapes is slower on a loaded machine than
            the product itself."""
            if w.ndim == 1:
                res = 1.0 / (point(w)[None, :] - lam[keep, None])
                h = np.abs(np.einsum("ij,jk->ik", residues, res) + offset[:, None])
                return h if sampled is None else np.vstack([h, sampled(w, dofs)])
            res = 1.0 / (point(w[:len(rows)])[:, None, :] - lam[keep][None, :, None])
            h = np.abs(np.einsum("ij,ijk->ik", residues, res) + offset[:, None])
            if sampled is None:
                return h
            comp = [sampled(w[len(rows) + d], [d])[0] for d in dofs]
            return np.vstack([h, comp])

        h = magnitude(omega)
        # zoom twice on each row's maximum (REFINE_POINTS between the grid neighbours): the
        # grid's own error, up to 3e-4, would otherwise decide between nearly equal gains
        k = h.argmax(axis=1)
        lo, hi = omega[np.maximum(k - 1, 0)], omega[np.minimum(k + 1, omega.size - 1)]
        peaks = h.max(axis=1)
        for _ in range(2):
            w = np.geomspace(lo, hi, REFINE_POINTS, axis=1)
            hw = magnitude(w)
            j = hw.argmax(axis=1)
            at = np.arange(w.shape[0])
            peaks = np.maximum(peaks, hw[at, j])
            lo = w[at, np.maximum(j - 1, 0)]
            hi = w[at, np.minimum(j + 1, REFINE_POINTS - 1)]
        ms = dict(zip(loops, peaks[:len(loops)], strict=True))
        comp = {d[0]: float(x) for d, x in zip(COMPLIANCE_DOFS, peaks[len(loops):],
                                               strict=True)}
        return True, {k: float(x) for k, x in ms.items()}, comp


def objective_loops(objective: str, names: list[str]) -> list[str]:
    """The loop names the objective takes its worst M_s over."""
    if objective not in OBJECTIVES:
        raise ParameterError(f"--objective: expected one of {', '.join(OBJECTIVES)}, got "
                             f"{objective!r}")
    modes = [n for n in names if n in MODES]
    if objective == "modes":
        if not modes:
            raise ParameterError("--objective modes: only for a modal controller")
        return modes
    if objective == "channels":
        return [n for n in names if n in CHANNELS]
    return names


@dataclass(frozen=True)
class Assessment:
    """A controller's numbers, accurate path: M_s and zone of each loop, compliance peaks
    (m/N or rad/(N m)) and their frequencies (Hz), least damping of each rigid-body shape."""

    stable: bool
    ms: dict[str, float]
    zones: dict[str, str]
    compliance_peaks: dict[str, float]
    compliance_peak_hz: dict[str, float]
    damping: dict[str, dict[str, float]]

    def worst_ms(self, loops: list[str] | None = None) -> float:
        names = list(self.ms) if loops is None else loops
        return max(self.ms[n] for n in names)

    def as_dict(self) -> dict[str, Any]:
        return {"stable": self.stable, "ms": self.ms, "zones": self.zones,
                "worst_ms": self.worst_ms(), "worst_zone": max(self.zones.values()),
                "compliance_peaks": self.compliance_peaks,
                "compliance_peak_hz": self.compliance_peak_hz, "damping": self.damping}


def assess(p: Parameters, controller: Controller) -> Assessment:
    """The accurate numbers of `controller`: loop_margins of each loop, compliance peaks by
    responses solved per point on the adaptive grid (refined), the mode table's damping."""
    model = close_loop(build_plant(p), controller)
    loops = named_loops(model)
    stable = closed_loop_stable(model)
    margins = {k: loop_margins(s, k, closed_loop_stable=stable) for k, s in loops.items()}
    ms = {k: m.ms for k, m in margins.items()}
    zones = {k: m.zone for k, m in margins.items()}
    _, peaks = compliances(model, view_grid(model, loops))
    modes = mode_table(model, p)
    damping: dict[str, dict[str, float]] = {}
    for m in modes:
        if m.eigenvalue.imag <= 0 or m.structural or m.shape not in MODES:
            continue
        best = damping.get(m.shape)
        if best is None or m.damping < best["damping"]:
            damping[m.shape] = {"damping": m.damping, "frequency_hz": m.frequency_hz,
                                "label": m.label}
    return Assessment(stable, ms, zones, {k: v.value for k, v in peaks.items()},
                      {k: v.frequency_hz for k, v in peaks.items()},
                      {m: damping[m] for m in MODES if m in damping})


@dataclass(frozen=True)
class TuneResult:
    """The tuned gains (by group), their controller, and the search's record; `bounds`: the
    compliance bounds (the scenario's own peaks, fast path)."""

    space: GainSpace
    gains: dict[str, Gains]
    controller: Controller
    score: float
    """max + SECONDARY_WEIGHT x mean M_s over the objective's loops (fast path)."""
    improved: bool
    """False when no candidate beat the scenario's own gains (then `gains` are those)."""
    bounds: dict[str, float]
    evaluations: int
    generations: int
    candidates: list[dict[str, Gains]]
    """The final population's feasible candidates, best first (the lift-off fallbacks)."""


def tune(p: Parameters, controller: Controller, *, per_channel: bool = False,
         objective: str = "worst", seed: int = 0, popsize: int = 8, maxiter: int = 60,
         tol: float = 1e-3, atol: float = 1e-4, polish: int = POLISH_EVALUATIONS,
         on_generation: Callable[[int], None] | None = None) -> TuneResult:
    """Tune the PID gains of `controller` (module docstring): `polish` is the Nelder-Mead
    budget (evaluations); on_generation(k) is called after each generation (progress)."""
    space = gain_space(p, controller, per_channel)
    fast = FastLoop(p)
    # the same for every candidate: K_i never reaches 0 where it starts above (GainSpace)
    n_struct = structural_zero_count(fast.model(controller))
    stable0, ms0, comp0 = fast.peaks(controller, n_struct)
    if not stable0:
        raise ParameterError("tune: the scenario's own closed loop is unstable, so it gives no "
                             "compliance bound")
    loops = objective_loops(objective, list(ms0))
    bound = {k: v * (1 - COMPLIANCE_MARGIN) for k, v in comp0.items()}
    count = [0]

    def judge(x: np.ndarray) -> tuple[float, float]:
        """(objective, compliance violation) of variables x; (inf, inf) if unstable."""
        count[0] += 1
        stable, ms, comp = fast.peaks(space.controller(p, space.gains(x)), n_struct)
        if not stable:
            return np.inf, np.inf
        violation = max(0.0, max(comp[k] / bound[k] - 1.0 for k in bound))
        return objective_value(ms, loops), violation

    def score(x: np.ndarray) -> float:
        value, violation = judge(x)
        return UNSTABLE_SCORE if not np.isfinite(value) else value + PENALTY_SLOPE * violation

    generation = [0]

    def callback(*_: Any) -> None:
        generation[0] += 1
        if on_generation is not None:
            on_generation(generation[0])

    x0 = space.vector(space.start)
    res = differential_evolution(score, space.bounds, seed=seed, popsize=popsize,
                                 maxiter=maxiter, tol=tol, atol=atol, polish=False, x0=x0,
                                 init="latinhypercube", callback=callback)
    lo, hi = np.array(space.bounds).T
    x_best, best = res.x, float(res.fun)
    for start in (res.x, x0) if polish > 0 else ():  # the start: improve the other loops
        polished = minimize(lambda x: score(np.clip(x, lo, hi)), start, method="Nelder-Mead",
                            options={"xatol": 1e-4, "fatol": 1e-5, "maxfev": polish})
        if polished.fun < best:
            x_best, best = np.clip(polished.x, lo, hi), float(polished.fun)
    start_value = objective_value(ms0, loops)
    value, violation = judge(x_best)
    improved = bool(violation == 0 and value < start_value)
    order = np.argsort(res.population_energies)
    candidates = []  # feasible and better than the start, best first (lift-off fallbacks)
    for k in order[:FALLBACKS]:
        v, viol = judge(res.population[k])
        if viol == 0 and v < start_value:
            candidates.append(space.gains(res.population[k]))
    gains = space.gains(x_best) if improved else dict(space.start)
    return TuneResult(space, gains, space.controller(p, gains),
                      float(value if improved else start_value), improved, comp0, count[0],
                      generation[0], [gains, *candidates] if improved else [gains])


def zone_of(assessment: Assessment, loops: list[str]) -> str:
    """Worst ISO zone over `loops` (D if unstable)."""
    return max(iso_zone(assessment.ms[n]) if assessment.stable else "D" for n in loops)


__all__ = ["GAIN_BOUNDS", "OBJECTIVES", "Assessment", "FastLoop", "GainSpace", "TuneResult",
           "assess", "gain_space", "objective_loops", "tune", "zone_of"]
