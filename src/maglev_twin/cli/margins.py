"""`maglev-twin margins SCENARIO`: per-channel gain/phase margins, peak sensitivity, ISO zone."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from ..io.files import OutputFolder, check_outputs, json_text, staged_dir
from ..model.parameters import Direction, ParameterError
from .common import output_path


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("margins", help="gain and phase margins, peak sensitivity and "
                                         "ISO 14839-3 zone of each channel",
                         description=__doc__)
    cmd.add_argument("scenario", type=Path, help="scenario TOML (its parameters and gains)")
    cmd.add_argument("--json", action="store_true", help="print one JSON object")
    cmd.add_argument("--maps", type=output_path, default=None, metavar="DIR",
                     help="write (K_p, K_d) stability maps with the zone contours into DIR")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar on stderr (--maps)")
    cmd.set_defaults(run=run)


def zone_map_name(direction: Direction) -> str:
    """File name of the zone map of `direction` in the --maps folder."""
    return f"zones_{direction}.png"


def run(args: argparse.Namespace) -> int:
    from ..io.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.maps is not None:  # before the heavy imports and the work
        check_outputs(OutputFolder("--maps", args.maps, tuple(zone_map_name(d)
                                                              for d in Direction)))
    from ..analysis.linear_model import loop_description
    from ..analysis.margins import (
        ISO_ZONE_LIMITS,
        channel_margins,
        mode_margins,
        sensitivity_map,
        worst_zone,
    )
    from ..analysis.stability import stability_map
    from ..io.progress import progress
    from ..io.region_plot import plot_region, region_grid
    p = scenario.params
    controller = scenario.controller
    note = scenario.linear_note()
    if note is not None:
        print(f"note: {note}", file=sys.stderr)
    loop = loop_description(controller)
    margins = channel_margins(p, controller)
    modal_margins = mode_margins(p, controller) if controller.modal is not None else []
    zone = worst_zone([m.zone for m in margins + modal_margins])
    limits = {zone: limit for limit, zone in ISO_ZONE_LIMITS}
    if args.maps is not None and controller.kind != "pid":
        raise ParameterError(f"--maps: (K_p, K_d) zone maps are drawn for the PID controller "
                             f"only; {args.scenario} has a {controller.kind} controller")
    if args.maps is not None:
        with staged_dir(args.maps) as tmp, progress(len(Direction), "zone maps",
                                                    not args.quiet, unit="map") as bar:
            for d in Direction:
                top = 0.06 if d is Direction.VERTICAL else 0.12
                kp, kd = region_grid(p, digital=controller.digital)
                like = controller if controller.digital else None
                mask, method = stability_map(p, d, kp, kd, controller=like)
                zkp, zkd = np.geomspace(0.3, 300.0, 32), np.geomspace(5e-5, top, 30)
                ms = sensitivity_map(p, d, zkp, zkd, controller=like)
                g = getattr(p.control, d.gains_key)
                plot_region(mask, kp, kd, tmp / zone_map_name(d), zones=(zkp, zkd, ms),
                            method=method, points={scenario.name: (g.kp, g.kd)},
                            title=f"{scenario.name}: {d} stable region with ISO 14839-3 zone "
                                  f"contours (peak sensitivity 3, 4, 5), {loop}")
                bar.update()
    if args.json:
        print(json_text({"scenario": scenario.name, "zone": zone, "loop": loop,
                          "sample_time_s": controller.sample_time,
                          "faults_analysed": note is None, "note": note,
                          "zone_limits": limits, "standard": "ISO 14839-3:2006",
                          "channels": [m.as_dict() for m in margins],
                          "modes": [m.as_dict() for m in modal_margins]}))
        return 0
    print(f"{scenario.name}: loop at a time, broken at each amplifier input, others closed; "
          f"{loop}" + (" (L(z) on the unit circle up to Nyquist)" if controller.digital
                       else ""))
    print(f"{'ch':4s} {'GM up':>9s} {'GM down':>9s} {'PM (deg)':>9s} {'at (Hz)':>9s} "
          f"{'Ms':>7s} {'Ms dB':>7s} {'at (Hz)':>9s}  zone")
    for m in margins + modal_margins:
        crossing = ("none" if math.isnan(m.pm_frequency_hz)  # |L| never crosses 1
                    else f"{m.pm_frequency_hz:.4g}")
        print(f"{m.channel:4s} {m.gm_high:9.3g} {m.gm_low:9.3g} {m.pm_deg:9.2f} "
              f"{crossing:>9s} {m.ms:7.3f} {m.ms_db:7.2f} {m.ms_frequency_hz:9.4g}  "
              f"{m.zone}")
    print(f"worst zone {zone} (ISO 14839-3:2006: Ms < 3 A, < 4 B, < 5 C, else D)"
          + (f"; maps in {args.maps}" if args.maps is not None else ""))
    return 0
