"""`maglev-twin sensitivity SCENARIO`: measured sensitivity at each sensor output, as ISO 14839-3
commissioning does it (a test voltage injected at one channel's sensor output at a time, in the
MuJoCo twin from the levitated equilibrium), against the linear model's."""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any

from ..io.files import (
    RECORDING_MIN_FREE_BYTES,
    OutputFile,
    OutputFolder,
    check_outputs,
    json_text,
)
from ..model.parameters import CHANNELS, ParameterError
from .common import output_path, positive_float, seed

SUMMARY, ARRAYS = "summary.json", "sensitivity.npz"
DEFINITION = ("E added to one channel's sensor voltage v_s; that channel's controller reads "
              "E_c = v_s + E, the other channels closed; S = E_c/E = 1/(1 + L), L the loop cut "
              "at that sensor output")


def bode_name(channel: str) -> str:
    """File name of a channel's Bode-magnitude PNG in the --out folder."""
    return f"bode_{channel}.png"


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("sensitivity", help="measured sensitivity S(jw) at each sensor output "
                                             "(ISO 14839-3 commissioning) against the "
                                             "analytic one", description=__doc__)
    cmd.add_argument("scenario", type=Path, help="scenario TOML (parameters, controller, dt)")
    cmd.add_argument("--channels", default=",".join(CHANNELS),
                     help="comma-separated channels to measure (default: all six)")
    cmd.add_argument("--method", choices=("sine", "noise"), default="sine",
                     help="stepped sine (default) or broadband noise with an H1 estimate")
    cmd.add_argument("--amplitude", type=positive_float(), default=None,
                     metavar="V", help="injected amplitude (V; rms for noise); default 1e-4 "
                                       "V, which keeps gain set B's currents near 15 %% of "
                                       "their limit")
    cmd.add_argument("--f-low", type=positive_float(), default=None, metavar="HZ",
                     help="lowest frequency (default 10 Hz)")
    cmd.add_argument("--f-high", type=positive_float(), default=None, metavar="HZ",
                     help="highest frequency (default 20 kHz; a digital loop: below half its "
                          "sample rate)")
    cmd.add_argument("--per-decade", type=int, default=None, metavar="N",
                     help="stepped sine: log-spaced points a decade (default 8)")
    cmd.add_argument("--refine", type=int, default=None, metavar="N",
                     help="stepped sine: passes of 5 points around each measured maximum "
                          "(default 3)")
    cmd.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario key, e.g. controller.sample_time=1e-5")
    cmd.add_argument("--seed", type=seed, default=0, help="noise: random seed (default 0)")
    cmd.add_argument("--out", type=output_path, default=None, metavar="DIR",
                     help=f"write {SUMMARY}, {ARRAYS} and bode_<channel>.png into DIR "
                          f"(default runs/<scenario stem>_sensitivity)")
    cmd.add_argument("--rrd", type=output_path, default=None, metavar="FILE",
                     help="also write a Rerun recording of the run at the highest measured "
                          "peak (its channel and frequency)")
    cmd.add_argument("--json", action="store_true", help="print one JSON object")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar")
    cmd.set_defaults(run=run)


def _channels(text: str) -> list[int]:
    names = [c.strip() for c in text.split(",")]
    bad = [c for c in names if c not in CHANNELS]  # an empty name too ('z1,')
    if bad or not names or len(set(names)) != len(names):
        raise ParameterError(f"--channels: expected distinct names from {', '.join(CHANNELS)}, "
                             f"got {text!r}")
    return [CHANNELS.index(c) for c in names]


def run(args: argparse.Namespace) -> int:
    from ..io.scenario import load_scenario

    channels = _channels(args.channels)
    _check_point_counts(args)
    scenario = load_scenario(args.scenario, args.sets)
    out = args.out or Path("runs") / f"{args.scenario.stem}_sensitivity"
    names = [CHANNELS[k] for k in channels]
    outputs: list[OutputFile | OutputFolder] = [
        OutputFolder("--out", out, (SUMMARY, ARRAYS, *(bode_name(c) for c in names)))]
    if args.rrd is not None:
        outputs.append(OutputFile("--rrd", args.rrd, RECORDING_MIN_FREE_BYTES))
    check_outputs(*outputs)
    from ..sim import sensitivity as ss  # after the checks: seconds of imports
    from ..sim.injection import DEFAULT_AMPLITUDE

    amplitude = DEFAULT_AMPLITUDE if args.amplitude is None else args.amplitude
    pl = ss.plan(scenario)
    f_low, f_high = _band(args, pl)
    wall = time.perf_counter()
    m = ss.assemble(pl, args.method, amplitude, channels,
                    _measure(args, pl, channels, amplitude, f_low, f_high))
    report = _report(m, scenario, names, time.perf_counter() - wall)
    _write(args, out, pl, m, report, scenario.name, names, amplitude)
    if args.json:
        print(json_text(report))
        return 0
    _print(report, out, args.rrd)
    return 0


def _check_point_counts(args: argparse.Namespace) -> None:
    """ParameterError unless --per-decade is in [1, 200] and --refine in [0, 50], both for
    the stepped sine only."""
    for opt, value, least, most in (("--per-decade", args.per_decade, 1, 200),
                                    ("--refine", args.refine, 0, 50)):
        if value is not None and value > most:
            raise ParameterError(f"{opt}: at most {most} (each point is a twin run), got {value}")
        if value is not None and value < least:
            raise ParameterError(f"{opt}: must be >= {least}, got {value}")
    if args.method == "noise" and (args.per_decade is not None or args.refine is not None):
        raise ParameterError("--per-decade/--refine: stepped sine only (--method sine)")


def _band(args: argparse.Namespace, pl: Any) -> tuple[float, float]:
    """The measured band (Hz): --f-low/--f-high or the defaults, the top at most 0.9 of the
    loop's Nyquist frequency (ParameterError if asked for more, or if low >= high)."""
    from ..sim import sensitivity as ss

    f_low = ss.F_LOW if args.f_low is None else args.f_low
    usable = 0.9 * pl.nyquist_hz()
    if args.f_high is not None and args.f_high > usable:
        raise ParameterError(f"--f-high: {args.f_high:g} Hz is above the highest measurable "
                             f"frequency, {usable:g} Hz (0.9 of the loop's Nyquist frequency)")
    f_high = min(ss.F_HIGH if args.f_high is None else args.f_high, usable)
    if not f_low < f_high:
        raise ParameterError(f"--f-low/--f-high: need low < high (the highest usable is "
                             f"{f_high:g} Hz), got {f_low:g} Hz")
    if args.method == "sine":  # its lowest point is the longest run
        try:
            ss.sine_run(pl, 0, f_low, 0.0)
        except ParameterError as exc:
            reason = str(exc).removeprefix(f"{pl.scenario.source}: ")
            raise ParameterError(f"--f-low: {f_low:g} Hz is too low to measure: a point there "
                                 f"is a run the twin refuses ({reason})") from None
    return f_low, f_high


def _measure(args: argparse.Namespace, pl: Any, channels: list[int], amplitude: float,
             f_low: float, f_high: float) -> Any:
    """The twin runs of the measurement (stepped sine or noise), with a progress bar."""
    from ..analysis import sensitivity as sen
    from ..io.progress import progress
    from ..sim import sensitivity as ss

    if args.method == "noise":
        with progress(len(channels), "sensitivity", not args.quiet, unit="run") as bar:
            return ss.measure_noise(pl, channels, amplitude, f_low, f_high, args.seed,
                                    tick=bar.update)
    grid = sen.log_grid(f_low, f_high, ss.PER_DECADE if args.per_decade is None
                        else args.per_decade)
    passes = ss.REFINE_PASSES if args.refine is None else args.refine
    bound = len(channels) * (grid.size + passes * 2 * ss.REFINE_POINTS)  # refinement
    with progress(bound, "sensitivity", not args.quiet, unit="point") as bar:
        points = ss.measure_sine(pl, channels, grid, amplitude, passes, tick=bar.update)
        bar.total = bar.n  # the refinement passes may have added fewer points
        bar.refresh()
    return points


def _write(args: argparse.Namespace, out: Path, pl: Any, m: Any, report: dict[str, Any],
           name: str, names: list[str], amplitude: float) -> None:
    """summary.json, the arrays, one Bode figure per channel and the --rrd recording, all
    staged first and renamed into place together."""
    import numpy as np

    from ..io.files import atomic_write_json, recording_free_bytes, staged_dir, staged_file
    from ..io.recording import write_recording
    from ..io.sensitivity_plot import plot_sensitivity
    from ..sim import sensitivity as ss

    dense = np.geomspace(m.frequency_hz.min(), m.frequency_hz.max(), 250)
    s_dense = ss.analytic(pl, [CHANNELS.index(c) for c in names], dense)
    with contextlib.ExitStack() as stack:
        if args.rrd is not None:
            worst = max(names, key=lambda c: report["channels"][c]["ms_measured"])
            entry = report["channels"][worst]
            run = ss.injection_run(pl, CHANNELS.index(worst), entry["peak_hz_measured"],
                                   amplitude)
            series = sum(a.nbytes for a in run.timeseries.values())
            staged = staged_file(args.rrd, recording_free_bytes(series, args.rrd))
            write_recording(run, stack.enter_context(staged), rate_hz=float("inf"))
            report["recording"] = {"path": str(args.rrd), "channel": worst,
                                   "frequency_hz": entry["peak_hz_measured"]}
        tmp = stack.enter_context(staged_dir(out, (SUMMARY, ARRAYS, *(
            bode_name(c) for c in CHANNELS))))  # an earlier channel's figure goes
        atomic_write_json(tmp / SUMMARY, report)
        with open(tmp / ARRAYS, "wb") as handle:
            np.savez(handle, frequency_hz=m.frequency_hz, channels=np.array(names),
                     s_measured=m.s_measured, s_analytic=m.s_analytic,
                     coherence=m.coherence if m.method == "noise" else np.ones_like(m.coherence),
                     fundamental_fraction=m.coherence if m.method == "sine" else
                     np.ones_like(m.coherence),
                     limit_fraction=m.limit_fraction, peak_current_A=m.peak_current,
                     clamped_channel_steps=m.clamped,
                     method=np.array(m.method), amplitude_V=np.array(amplitude))
        for i, c in enumerate(names):
            e = report["channels"][c]
            plot_sensitivity(
                tmp / bode_name(c), c, m.frequency_hz, m.s_measured[i], dense, s_dense[i],
                m.clamped[i] > 0,
                title=(f"{name}: sensitivity at the {c} sensor output ({m.method}, "
                       f"{amplitude:g} V)\nmeasured M_s {e['ms_measured']:.3f} at "
                       f"{e['peak_hz_measured']:.4g} Hz (zone {e['zone_measured']}), analytic "
                       f"{e['ms_analytic']:.3f} at {e['peak_hz_analytic']:.4g} Hz "
                       f"(zone {e['zone_analytic']})"),
                note=f"analytic: {pl.analytic_kind}")


def _report(m: Any, scenario: Any, names: list[str], wall: float) -> dict[str, Any]:
    """The summary.json object (and --json output)."""
    from ..analysis.margins import ISO_ZONE_LIMITS, worst_zone
    from ..sim import sensitivity as ss

    channels = {c: ss.channel_report(m, i) for i, c in enumerate(names)}
    pl = m.plan
    return {
        "scenario": scenario.name, "source": scenario.source, "standard": "ISO 14839-3:2006",
        "definition": DEFINITION, "method": m.method, "amplitude_V": m.amplitude,
        "amplitude_kind": "peak" if m.method == "sine" else "rms",
        "controller": scenario.controller.kind,
        "controller_rate": "digital" if pl.sample_steps else "continuous",
        "sample_time_s": pl.sample_steps * pl.dt if pl.sample_steps else None,
        "analytic_model": pl.analytic_kind, "settle_s": pl.settle_s, "dt_s": pl.dt,
        "frequencies": int(m.frequency_hz.size),
        "f_range_hz": [float(m.frequency_hz.min()), float(m.frequency_hz.max())],
        "twin_steps": m.steps, "wall_time_s": wall,
        "zone": worst_zone([e["zone_measured"] for e in channels.values()]),
        "peaks_in_band": all(e["peak_in_band"] for e in channels.values()),
        "zone_analytic": worst_zone([e["zone_analytic"] for e in channels.values()]),
        "zone_limits": {zone: limit for limit, zone in ISO_ZONE_LIMITS},
        "saturated": any(e["saturated_points"] for e in channels.values()),
        "channels": channels,
    }


def _print(r: dict[str, Any], out: Path, rrd: Path | None) -> None:
    print(f"{r['scenario']}: sensitivity at each sensor output ({r['method']}, "
          f"{r['amplitude_V']:g} V {r['amplitude_kind']}, {r['frequencies']} frequencies "
          f"{r['f_range_hz'][0]:g}-{r['f_range_hz'][1]:g} Hz, {r['twin_steps']} twin steps in "
          f"{r['wall_time_s']:.1f} s)")
    print(f"analytic: {r['analytic_model']}")
    print(f"{'ch':4s} {'Ms meas':>8s} {'at (Hz)':>9s} {'Ms lin':>8s} {'at (Hz)':>9s} "
          f"{'dMs':>8s} {'df':>8s} zone  {'I/limit':>7s}  coh loss")
    for c, e in r["channels"].items():
        lin = (f"{e['ms_analytic']:8.3f} {e['peak_hz_analytic']:9.4g} "
               f"{100 * e['ms_error_rel']:7.2f}% {100 * e['peak_hz_error_rel']:7.2f}%")
        print(f"{c:4s} {e['ms_measured']:8.3f} {e['peak_hz_measured']:9.4g} {lin} "
              f"{e['zone_measured']}/{e['zone_analytic']}  "
              f"{e['max_limit_fraction']:7.3f}  {e['max_coherence_loss']:.2g}")
        for pt in e["saturated_points"]:
            dev = f", |S| {100 * pt['abs_s_deviation_rel']:+.1f} % off the analytic"
            print(f"     current at its limit at {pt['frequency_hz']:.4g} Hz "
                  f"({pt['clamped_channel_steps']} clipped channel-steps){dev}")
        if not e["peak_in_band"]:
            print(f"     the peak lies outside {r['f_range_hz'][0]:g}-{r['f_range_hz'][1]:g} "
                  f"Hz (largest |S| at the band's edge, or the analytic peak beyond it): the "
                  f"measured M_s and zone are lower bounds")
        if "continuous_approximation" in e:
            ca = e["continuous_approximation"]
            print(f"     (the continuous loop of the same law: M_s {ca['ms']:.3f} at "
                  f"{ca['peak_hz']:.4g} Hz, zone {ca['zone']})")
    print(f"worst zone {r['zone']}{'' if r['peaks_in_band'] else ' or worse'} measured "
          f"(ISO 14839-3:2006: Ms < 3 A, < 4 B, < 5 C, else D)"
          + ("" if not r["saturated"] else "; some points saturated (see above)"))
    written = [str(out)] + ([str(rrd)] if rrd is not None else [])
    print("wrote " + ", ".join(written))
