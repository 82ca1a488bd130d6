"""The paper's stated numbers against the twin's, with a quantitative reason for each mismatch.

For every range bound that differs by more than 1 %, the explanation searches, one at a time,
for the value of a parameter the paper does not pin down (T_d), or an effective change of a
given one (all masses and inertias scaled together; the loop gain k_i A_s A_a scaled), that
would move the twin's bound onto the paper's. Defaults are never tuned: the search only says
what assumption the paper's number implies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from scipy.optimize import brentq

from ..model.parameters import ParameterError, Parameters
from .linear_model import build_linear_model
from .modes import mode_table
from .stability import (
    BOUND_NAMES,
    GRID_KD,
    GRID_KP,
    Bound,
    Direction,
    GainPlane,
    line_minimum,
    modal_loops,
)

PAPER_RANGES: dict[Direction, dict[str, float]] = {
    Direction.VERTICAL: {"kp_min": 0.3, "kp_max": 141.5, "kd_min": 0.0, "kd_max": 0.052},
    Direction.HORIZONTAL: {"kp_min": 0.3, "kp_max": 77.4, "kd_min": 0.001, "kd_max": 0.038},
}
"""The paper's abstract and §6: 0.3 < K_p < 141.5, 0 < K_d < 0.052 vertical, etc."""
PAPER_LIFTOFF: dict[str, tuple[float, float, float, bool]] = {
    "A": (150.0, 0.03, 10.0, False),
    "B": (20.0, 0.03, 10.0, True),
    "C": (20.0, 0.005, 10.0, False),
    "D": (20.0, 0.002, 10.0, False),
}
"""Fig. 6 gain sets (K_p, K_d, K_i) on the z1 channel and whether the paper says they levitate."""
PAPER_KI = 10.0
"""The K_i of fig. 6; figs. 4-5 are drawn at 0.1 and 10 and the paper says K_i barely matters."""


def _scaled_inertia(p: Parameters, factor: float) -> Parameters:
    t = p.table
    return dataclasses.replace(p, table=dataclasses.replace(
        t, mass=t.mass * factor, inertia_x=t.inertia_x * factor, inertia_y=t.inertia_y * factor,
        inertia_z=t.inertia_z * factor))


def _scaled_loop_gain(p: Parameters, direction: Direction, factor: float) -> Parameters:
    """Sensor gain x factor, the other direction's gains / factor (its loop unchanged)."""
    e = p.electronics
    q = dataclasses.replace(p, electronics=dataclasses.replace(
        e, sensor_gain=e.sensor_gain * factor))
    other = "lateral" if direction is Direction.VERTICAL else "vertical"
    g = getattr(p.control, other)
    return q.with_gains(other, kp=g.kp / factor, kd=g.kd / factor, ki=g.ki / factor)


def _with_td(p: Parameters, direction: Direction, td: float) -> Parameters:
    return p.with_gains(direction.gains_key, td=td)


CANDIDATES: dict[str, tuple[str, Callable[[Parameters, Direction, float], Parameters],
                            tuple[float, float]]] = {
    "td": ("derivative filter T_d = {x:.3g} s", _with_td, (1e-8, 1e-3)),
    "inertia": ("all masses and inertias x {x:.3g}", lambda p, d, x: _scaled_inertia(p, x),
                (0.05, 20.0)),
    "loop_gain": ("loop gain k_i A_s A_a x {x:.3g}", _scaled_loop_gain, (0.05, 20.0)),
}


CHANGE_RTOL = 1e-4
"""Relative tolerance of a change found by the search (printed to 3 digits)."""
SIDE_STEP = 1e-3
"""Relative step off the paper's value at which a found change is checked to put the stable
region inside the bound and not beyond it."""
LINE_POINTS = 60
"""Scan points of the free gain over its whole span (default_grid's) on a gain line."""
LINE_XATOL = 1e-6
"""Tolerance of the free gain's minimiser on a gain line (s for K_d, log K_p for K_p,
relative beyond 1): 1e-9 instead moves no change found by more than 3e-8 relative
(measured on Table 1)."""
SCAN_POINTS = 9
"""Log-spaced values of each candidate change scanned for a sign change."""


def _line_abscissa(p: Parameters, direction: Direction, name: str, value: float) -> float:
    """Least largest real part (1/s) on the gain line where bound `name`'s gain is `value`,
    the other gain free over default_grid's span: negative where the line crosses the stable
    region, so it changes sign where a change of p puts the boundary on `value`."""
    along_kp = name.startswith("kp")
    lo, hi = GRID_KD if along_kp else tuple(np.log(GRID_KP))
    try:
        return line_minimum(GainPlane(p, direction), along_kp, value, lo, hi, LINE_XATOL,
                            points=LINE_POINTS)[0]
    except (ParameterError, ValueError):
        return float("nan")


def explain(p: Parameters, direction: Direction, name: str, target: float) -> list[str]:
    """Single-parameter changes that put the twin's bound `name` on `target`.

    The boundary passes through the paper's value exactly where the least largest real part
    on that value's gain line (`_line_abscissa`) is zero, so each candidate change is scanned
    for a sign change of that one-line minimum and root-found on it: one line search per
    trial instead of a whole bound. A root is kept only if the region lies on the bound's side
    of it (the line SIDE_STEP inside `target` crosses the stable region, the line SIDE_STEP
    outside does not): the region's other edge can cross the same line. The check is local,
    as are the bounds themselves; no stable islands beyond a bound were found on any plane
    tested (tests/test_stability.py).
    """
    upper = name.endswith("max")
    inside, outside = (1 - SIDE_STEP, 1 + SIDE_STEP) if upper else (1 + SIDE_STEP,
                                                                    1 - SIDE_STEP)
    found = []
    for text, change, (lo, hi) in CANDIDATES.values():
        def line(x: float, value: float = target,
                 change: Callable[..., Parameters] = change) -> float:
            return _line_abscissa(change(p, direction, x), direction, name, value)

        xs = np.geomspace(lo, hi, SCAN_POINTS)
        vals = np.array([line(x) for x in xs])
        for k in range(len(xs) - 1):
            if not (np.isfinite(vals[k]) and np.isfinite(vals[k + 1])
                    and vals[k] * vals[k + 1] < 0):
                continue
            x = brentq(line, xs[k], xs[k + 1], rtol=CHANGE_RTOL)
            if line(x, target * inside) < 0 < line(x, target * outside):
                found.append(text.format(x=x))
                break
    return found


def relative_difference(twin: float, paper: float) -> float | None:
    """(twin - paper) / |paper|, None where the paper states 0."""
    return None if paper == 0 else (twin - paper) / abs(paper)


def range_rows(p: Parameters, bounds_at_paper_ki: Mapping[Direction, Mapping[str, Bound]],
               with_explanations: bool = True, done: Callable[[], object] | None = None
               ) -> list[dict[str, Any]]:
    """One row per stated range bound (8 in all), from each direction's bounds at K_i = 10;
    `done` is called as each row is finished (the explanations take seconds)."""
    rows = []
    for direction, stated in PAPER_RANGES.items():
        bounds = bounds_at_paper_ki[direction]
        for name in BOUND_NAMES:
            b, paper = bounds[name], stated[name]
            rel = relative_difference(b.value, paper)
            row: dict[str, Any] = {
                "quantity": f"{direction.value} {name}", "paper": paper, "twin": b.value,
                "relative_difference": rel, "limiting_mode": b.limiting_mode,
                "at": {"kp": b.at_kp, "kd": b.at_kd}, "explanation": "",
            }
            if paper == 0.0:
                row["explanation"] = (
                    "The paper states 0 < K_d, a strict bound; K_d = 0 is PI control of an "
                    "open-loop unstable plant and the s^2 coefficient of P(s), "
                    "-k_s (T_a + T_s) + ..., is then negative, so the region never reaches "
                    f"K_d = 0. The twin's least K_d, {b.value:.3g} s, is consistent with it.")
            elif rel is not None and abs(rel) > 0.01 and with_explanations:
                changes = explain(p, direction, name, paper)
                row["explanation"] = (
                    "Any one of these would give the paper's value: " + "; ".join(changes) + "."
                    if changes else "No single change of T_d, inertia or loop gain within "
                    "x0.05-20 (T_d 1e-8-1e-3 s) gives the paper's value.")
            if name == "kp_min":
                row["explanation"] += " " + _kp_min_note(p, direction)
            rows.append(row)
            if done is not None:
                done()
    return rows


def _kp_min_note(p: Parameters, direction: Direction) -> str:
    """Per-mode K_p,min ~ k_s / (r k_i A_s A_a), the static-stiffness condition."""
    e = p.electronics
    gain = e.sensor_gain * e.amplifier_gain
    parts = [f"{loop.shape} {loop.ks / (loop.sensor_ratio * loop.ki * gain):.4g}"
             for loop in modal_loops(p, direction)]
    return ("Per mode, K_p,min is about k_s / (r k_i A_s A_a): " + ", ".join(parts) +
            "; r = a1/a for the modes whose sensors sit inboard of their magnets.")


def liftoff_linear_rows(p: Parameters) -> list[dict[str, Any]]:
    """Fig. 6 gain sets: the linear verdict (eigenvalues) and the least stable mode."""
    rows = []
    for name, (kp, kd, ki, paper_levitates) in PAPER_LIFTOFF.items():
        q = p.with_gains("vertical", kp=kp, kd=kd, ki=ki)
        modes = [m for m in mode_table(build_linear_model(q), q) if not m.structural]
        worst = modes[0]
        swinging = [m for m in modes if m.eigenvalue.imag > 0]
        least_damped = min(swinging, key=lambda m: m.damping)
        rows.append({
            "least_damped_mode": {"label": least_damped.label,
                                  "frequency_hz": least_damped.frequency_hz,
                                  "damping": least_damped.damping},
            "gain_set": name, "kp": kp, "kd": kd, "ki": ki,
            "paper_levitates": paper_levitates,
            "linear_stable": worst.eigenvalue.real < 0,
            "least_stable_mode": worst.label,
            "least_stable_eigenvalue": [worst.eigenvalue.real, worst.eigenvalue.imag],
        })
    return rows


def liftoff_twin_verdicts(p: Parameters, duration: float = 0.2,
                          done: Callable[[], object] | None = None
                          ) -> dict[str, dict[str, Any]]:
    """Run the MuJoCo twin's lift-off (`duration` s) for each fig. 6 gain set, two at a time:
    verdict and key metrics. `done` is called as each run ends."""
    from ..io.scenario import scenario_from_dict
    from ..sim.batch import run_summaries

    scenarios = [scenario_from_dict({
        "scenario": {"name": f"liftoff_{name}"},
        "simulation": {"duration": duration},
        "parameters": p.with_gains("vertical", kp=kp, kd=kd, ki=ki).to_dict(),
        "initial": {"on_pads": True},
    }, source=f"reproduce lift-off {name}") for name, (kp, kd, ki, _) in PAPER_LIFTOFF.items()]
    summaries = run_summaries(scenarios, nthread=2, done=done)  # twins step in 2 threads
    return {name: {k: summary[k] for k in ("verdict", "settling_time_s", "event_time_s",
                                           "saturation_fraction_final")}
            for name, summary in zip(PAPER_LIFTOFF, summaries, strict=True)}


def weight_current_row(p: Parameters) -> dict[str, Any]:
    """i0: the paper's printed value against m g / (4 k_i), with the g it implies."""
    return {
        "quantity": "i0 (A)", "paper": p.magnet.paper_weight_current, "twin": p.weight_current,
        "relative_difference": relative_difference(p.weight_current,
                                                   p.magnet.paper_weight_current),
        "limiting_mode": "",
        "explanation": (f"m g / (4 k_i) with g = {p.table.gravity} m/s^2; the paper's i0 "
                        f"implies g = {p.gravity_implied_by_paper_i0:.4f} m/s^2."),
    }
