"""`maglev-twin reproduce`: every number the paper states, against the twin's, with reasons."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..io.files import (
    OutputFolder,
    atomic_write_json,
    atomic_write_text,
    check_outputs,
    staged_dir,
)
from ..model.parameters import Direction, Parameters
from .common import add_parameter_options, output_path, parameters_from_args

if TYPE_CHECKING:
    from ..analysis.stability import Bound


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("reproduce", help="the paper's numbers against the twin's: report")
    cmd.add_argument("--out", type=output_path, default=Path("runs/reproduce"),
                     help="output folder")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    add_parameter_options(cmd)
    cmd.set_defaults(run=run)


FIGURE_KI = (0.1, 10.0)
"""The K_i of the paper's figs. 4 and 5 (1/s); the second is fig. 6's, reproduction.PAPER_KI."""

REPORT_FILES = ("report.md", "reproduction.json")
"""What reproduce writes into --out besides the region figures."""


def region_figure_name(direction: Direction, ki: float) -> str:
    """File name of the region figure of `direction` at integral gain `ki` (1/s)."""
    return f"region_{direction.value}_ki{ki:g}.png"


def _region_figures(p: Parameters, folder: Path,
                    bounds: Mapping[tuple[Direction, float], Mapping[str, Bound]],
                    done: Callable[[], object]) -> list[str]:
    """Figs. 4-5 analogues at K_i = 0.1 and 10, both directions, fig. 6 points on vertical."""
    from ..analysis.reproduction import PAPER_LIFTOFF, PAPER_RANGES
    from ..analysis.stability import stability_map
    from ..io.region_plot import plot_region, region_grid

    names = []
    kp, kd = region_grid(p)
    for direction in Direction:
        stated = PAPER_RANGES[direction]
        box = (stated["kp_min"], stated["kp_max"], stated["kd_min"], stated["kd_max"])
        for ki in FIGURE_KI:
            mask, method = stability_map(p, direction, kp, kd, ki=ki)
            points = ({k: (v[0], v[1]) for k, v in PAPER_LIFTOFF.items()}
                      if direction is Direction.VERTICAL else None)
            td = getattr(p.control, direction.gains_key).td
            name = region_figure_name(direction, ki)
            plot_region(mask, kp, kd, folder / name, bounds=bounds[direction, ki], points=points,
                        paper_box=box, method=method,
                        title=f"{direction.value} stable region (shaded), K_i = {ki:g} 1/s, "
                              f"T_d = {td:g} s, delta = {p.geometry.delta:g} m")
            names.append(name)
            done()
    return names


def _fmt(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def render_report(data: dict[str, Any]) -> str:
    """Markdown report: one row per stated number."""
    lines = ["# maglev_twin: reproduction of Li et al. (2007)", "",
             f"T_d = {data['td_vertical']:g} s (vertical), {data['td_lateral']:g} s (lateral), "
             f"delta = {data['delta']:g} m, g = {data['gravity']:g} m/s^2, K_i = 10 1/s "
             "for the ranges. The paper gives neither T_d nor delta.", "",
             "## Stated ranges and i0", "",
             "| quantity | paper | twin | rel. diff. | limiting mode | explanation |",
             "|---|---|---|---|---|---|"]
    for row in [*data["ranges"], data["weight_current"]]:
        rel = row["relative_difference"]
        rel_text = "n/a" if rel is None else f"{100 * rel:+.1f} %"
        lines.append(f"| {row['quantity']} | {_fmt(row['paper'])} | {_fmt(row['twin'])} | "
                     f"{rel_text} | {row['limiting_mode']} | {row['explanation']} |")
    lines += ["", "## Fig. 6 lift-off gain sets (vertical channels)", "",
              "| set | K_p | K_d (s) | paper | linear model | least stable mode "
              "| least damped oscillation | twin lift-off |",
              "|---|---|---|---|---|---|---|---|"]
    for row in data["liftoff"]:
        paper = "levitates" if row["paper_levitates"] else "fails"
        linear = "stable" if row["linear_stable"] else "unstable"
        re, im = row["least_stable_eigenvalue"]
        osc = row["least_damped_mode"]
        lines.append(f"| {row['gain_set']} | {row['kp']:g} | {row['kd']:g} | {paper} | {linear} "
                     f"| {row['least_stable_mode']} ({re:.4g} {im:+.4g}j 1/s) "
                     f"| {osc['label']}, {osc['frequency_hz']:.4g} Hz, zeta {osc['damping']:.3g} "
                     f"| {row.get('twin_verdict', 'not run')} |")
    lines += ["", "Verdicts of the twin are defined in the README. The paper says C and D fail; "
              "here both the eigenvalues and the nonlinear twin say they levitate: C is well "
              "inside the region, D sits just above its lower K_d edge at K_p = 20, so its "
              "least damped mode has almost no damping and rings for a long time. Neither "
              "saturation nor touchdown ends their lift-off. A is linearly unstable (heave); "
              "in the twin the current clamp bounds the growing oscillation to a small limit "
              "cycle with the current at its limits, reported as saturated."]
    lines += ["", "## Figures", ""] + [f"![{n}]({n})" for n in data["figures"]]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    p = parameters_from_args(args)
    out = args.out
    check_outputs(OutputFolder("--out", out, REPORT_FILES + tuple(
        region_figure_name(d, ki) for d in Direction for ki in FIGURE_KI)))
    from ..analysis.reproduction import (  # after the checks: seconds of imports
        PAPER_KI,
        liftoff_linear_rows,
        liftoff_twin_verdicts,
        range_rows,
        weight_current_row,
    )
    from ..analysis.stability import stability_bounds
    from ..io.progress import progress

    start = time.perf_counter()
    # progress in parts: 4 bound sets, 8 range rows, 4 lift-offs, 4 figures
    with progress(20, "reproduce", not args.quiet, unit="part") as bar, \
            ThreadPoolExecutor(1) as pool:
        # the twins step without the GIL: they run while the analysis below holds it
        lift_offs = pool.submit(liftoff_twin_verdicts, p, done=bar.update)
        bounds = {}
        for d in Direction:
            for ki in FIGURE_KI:
                bounds[d, ki] = stability_bounds(p, d, ki=ki)
                bar.update()
        data: dict[str, Any] = {
            "td_vertical": p.control.vertical.td, "td_lateral": p.control.lateral.td,
            "delta": p.geometry.delta, "gravity": p.table.gravity,
            "ranges": range_rows(p, {d: bounds[d, PAPER_KI] for d in Direction},
                                 done=bar.update),
            "weight_current": weight_current_row(p),
            "liftoff": liftoff_linear_rows(p),
        }
        twin = lift_offs.result()
        for row in data["liftoff"]:
            row["twin"] = twin[row["gain_set"]]
            row["twin_verdict"] = twin[row["gain_set"]]["verdict"]
        with staged_dir(out) as tmp:
            data["figures"] = _region_figures(p, tmp, bounds, bar.update)
            data["seconds"] = round(time.perf_counter() - start, 2)
            atomic_write_json(tmp / "reproduction.json", data)
            atomic_write_text(tmp / "report.md", render_report(data))
    print(f"reproduction written to {out}/report.md, {out}/reproduction.json and "
          f"{len(data['figures'])} region figures ({data['seconds']} s)")
    return 0
