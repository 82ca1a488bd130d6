"""`maglev-twin stability`: the stable (K_p, K_d) region of one direction and its bounds."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..io.files import OutputFile, check_outputs, json_text
from ..model.parameters import (
    GAIN_SPECS,
    MODE_DIRECTION,
    MODES,
    Direction,
    ParameterError,
    Parameters,
)
from .common import add_parameter_options, check_png_path, output_path, parameters_from_args

if TYPE_CHECKING:
    from ..controllers.controller import Controller

GRID_RANGE = (10, 1000)
"""Allowed --grid (points per gain): 1000 x 1000 cells keep the map near 100 MB."""


def grid_points(text: str) -> int:
    """argparse type of --grid: an integer in GRID_RANGE, error naming the option."""
    lo, hi = GRID_RANGE
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}] points, got {text}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("stability", help="stable (Kp, Kd) region and its bounding ranges")
    cmd.add_argument("--direction", choices=[d.value for d in Direction], required=True)
    cmd.add_argument("--ki", type=float, default=None,
                     help="integral gain K_i (1/s, in the range of control.*.ki); default: "
                          "the parameter set's")
    cmd.add_argument("--td", type=float, default=None,
                     help="derivative filter time constant T_d (s, in the range of "
                          "control.*.td); default: the parameter set's")
    cmd.add_argument("--delta", type=float, default=None,
                     help="CoM height above the magnet plane (m)")
    cmd.add_argument("--scenario", type=Path, default=None,
                     help="take the parameters and controller of this scenario (a PID, or a "
                          "modal controller with --mode)")
    cmd.add_argument("--mode", choices=list(MODES), default=None,
                     help="modal controller: map this mode's (K_p, K_d) plane")
    cmd.add_argument("--json", action="store_true", help="print one JSON object")
    cmd.add_argument("--quiet", action="store_true",
                     help="no progress bar on stderr (an eigenvalue map for --plot)")
    cmd.add_argument("--plot", type=output_path, default=None,
                     help="write the region figure to this PNG")
    cmd.add_argument("--grid", type=grid_points, default=None,
                     help="points per gain of the (K_p, K_d) map: the grid the bounds are "
                          "bracketed on and the --plot figure's (default 120 for the bounds; "
                          "320 for the figure, 140 with unequal gains)")
    add_parameter_options(cmd)
    cmd.set_defaults(run=run)


def system(args: argparse.Namespace) -> tuple[Parameters, Controller | None]:
    """The parameters (and, for a mode plane, the modal controller; for a digital PID, that
    PID) the map is drawn for."""
    if args.scenario is None:
        if args.mode is not None:
            raise ParameterError("--mode: needs --scenario with a modal controller")
        return parameters_from_args(args, delta=args.delta), None
    if args.params is not None or args.delta is not None:
        raise ParameterError("--scenario: give the parameters in the scenario, not with "
                             "--params/--delta")
    from ..io.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    note = scenario.linear_note()
    if note is not None:
        print(f"note: {note}", file=sys.stderr)
    ctl = scenario.controller
    if ctl.kind == "modal":
        if args.mode is None:
            raise ParameterError(f"{args.scenario}: a modal controller: choose the plane "
                                 f"with --mode ({', '.join(MODES)})")
        if (MODE_DIRECTION[args.mode] == "vertical") != (args.direction == "vertical"):
            raise ParameterError(f"--mode: {args.mode} is not a {args.direction} mode")
        if ctl.modal is not None and args.mode not in ctl.gains:
            raise ParameterError(f"--mode: the {args.mode} law is not a PID (no gain plane)")
        return scenario.params, ctl
    if ctl.kind != "pid":
        raise ParameterError(f"{args.scenario}: controller.kind: (K_p, K_d) maps are for the "
                             f"PID or one mode of a modal controller, not {ctl.kind!r}")
    if args.mode is not None:
        raise ParameterError("--mode: only for a modal controller")
    return scenario.params, ctl if ctl.digital else None


def run(args: argparse.Namespace) -> int:
    p, controller = system(args)
    if args.plot is not None:
        check_png_path("--plot", args.plot)
        check_outputs(OutputFile("--plot", args.plot))
    # after the input checks
    from ..analysis.linear_model import loop_description
    from ..analysis.stability import stability_bounds, stability_map
    direction = Direction(args.direction)
    gains = (controller.gains[args.mode] if args.mode is not None
             else getattr(p.control, direction.gains_key))
    if args.mode is not None and (args.ki is not None or args.td is not None):
        raise ParameterError("--ki/--td: a mode plane keeps its law's K_i and T_d")
    ki = gains.ki if args.ki is None else GAIN_SPECS["ki"].check("--ki", args.ki)
    td = gains.td if args.td is None else GAIN_SPECS["td"].check("--td", args.td)
    start = time.perf_counter()
    bounds = stability_bounds(p, direction, ki=ki, td=td, controller=controller,
                              mode=args.mode, **({} if args.grid is None else
                                                 {"grid": args.grid}))
    elapsed = time.perf_counter() - start
    result = {
        "direction": direction.value, "mode": args.mode, "ki": ki, "td": td,
        "delta": p.geometry.delta,
        **{name: b.value for name, b in bounds.items()},
        "limiting_mode": {name: b.limiting_mode for name, b in bounds.items()},
        "at": {name: {"kp": b.at_kp, "kd": b.at_kd} for name, b in bounds.items()},
        "loop": loop_description(controller),
        "grid": args.grid,
        "seconds": round(elapsed, 3),
    }
    if args.plot is not None:
        from ..io.progress import progress
        from ..io.region_plot import plot_region, region_grid

        kp, kd = region_grid(p, args.grid, controller is not None and controller.digital)
        with progress(len(kd), "stability map", not args.quiet, unit="row") as bar:
            mask, method = stability_map(p, direction, kp, kd, ki=ki, td=td,
                                         controller=controller, mode=args.mode,
                                         done=bar.update)
            bar.update(len(kd) - bar.n)  # the Routh and block routes finish at once
        plot_region(mask, kp, kd, args.plot, bounds=bounds, method=method,
                    title=f"{args.mode or direction.value}: stable region, K_i = {ki:g} 1/s, "
                          f"T_d = {td:g} s, delta = {p.geometry.delta:g} m, "
                          f"{result['loop']}")
        result["plot"] = str(args.plot)
    if args.json:
        print(json_text(result))
    else:
        print(f"{args.mode + ' mode' if args.mode else direction.value + ' direction'}, "
              f"K_i = {ki:g} 1/s, T_d = {td:g} s, "
              f"delta = {p.geometry.delta:g} m, {result['loop']}"
              + (" (eigenvalues of the sampled loop, |z| < 1; the Routh route is "
                 "continuous-time only)" if controller is not None and controller.digital
                 else ""))
        for name, b in bounds.items():
            print(f"  {name:7s} = {b.value:10.5g}   at K_p = {b.at_kp:.5g}, K_d = {b.at_kd:.5g} s"
                  f"   limited by {b.limiting_mode}")
        if args.plot is not None:
            print(f"  figure: {args.plot}")
    return 0
