"""`maglev-twin identify DATA --scenario S --fit KEY ...`: calibrate the twin to a measurement.

DATA is a measured time series (CSV or .npz, e.g. a `simulate` timeseries.npz) or frequency
response (loop-at-a-time sensitivity per channel); see maglev_twin.io.measurements for the
columns. Time series are fitted with the MuJoCo twin, frequency responses with the linear
model. Writes DIR/calibrated.toml (the scenario with the estimates), DIR/identification.json
and DIR/comparison.png; with --rrd a Rerun recording of the calibrated twin with the measured
signals on the same panels. A time series holds at most 200 000 samples, samples x (keys + 1)
at most 500 000, and no more than one sample per twin timestep on average; a frequency
response at most 20 000 frequencies (README, Calibration: the memory they take).
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from typing import TYPE_CHECKING

from ..io.files import json_text
from ..model.parameters import ParameterError
from .common import output_path

if TYPE_CHECKING:
    from ..sim.calibration import Calibration

OUT_FILES = ("calibrated.toml", "identification.json", "comparison.png")
"""What identify writes into its --out folder."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `identify` subcommand."""
    sp = subparsers.add_parser("identify", help="calibrate the twin's parameters to measured "
                                                "data (least squares)", description=__doc__)
    sp.add_argument("data", type=Path, help="measured time series or frequency response "
                                            "(.csv or .npz)")
    sp.add_argument("--scenario", type=Path, required=True,
                    help="scenario TOML of the experiment (its loads, start, controller)")
    sp.add_argument("--fit", nargs="+", required=True, metavar="KEY",
                    help="parameter keys to fit, e.g. table.mass "
                         "electronics.amplifier_time_constant geometry.delta "
                         "electronics.sensor_scale.z1")
    sp.add_argument("--signals", nargs="+", default=None, metavar="NAME",
                    help="measured signals to fit (names or families such as gap_* vs_* i_*; "
                         "default: all in DATA)")
    sp.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key before fitting")
    sp.add_argument("--out", type=output_path, default=None,
                    help="output folder (default: runs/identify_<DATA stem>)")
    sp.add_argument("--rrd", type=output_path, default=None, metavar="FILE",
                    help="also write a Rerun recording: calibrated twin and measurement "
                         "(time series only)")
    sp.add_argument("--max-evaluations", type=int, default=200, metavar="N",
                    help="model evaluations allowed (default 200)")
    sp.add_argument("--noise-runs", type=int, default=None, metavar="M",
                    help="noisy twin runs for the weights and the covariance, at the start "
                         "and again at the estimate, when the scenario states sensor_noise "
                         "(default 32; at least 4)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Read, check outputs, fit, write; print the estimates (or the JSON object)."""
    import tomli_w

    from ..analysis.identification import MAX_NOISE_RUNS, MIN_NOISE_RUNS, NOISE_RUNS
    from ..io.files import (
        OutputFile,
        OutputFolder,
        atomic_write_json,
        atomic_write_text,
        check_outputs,
        staged_dir,
    )
    from ..io.measurements import TimeSeriesData, read_measurement
    from ..io.scenario import load_scenario

    if args.max_evaluations < 1:
        raise ParameterError(f"--max-evaluations: must be >= 1, got {args.max_evaluations}")
    noise_runs = NOISE_RUNS if args.noise_runs is None else args.noise_runs
    if not MIN_NOISE_RUNS <= noise_runs <= MAX_NOISE_RUNS:
        raise ParameterError(f"--noise-runs: must be in [{MIN_NOISE_RUNS}, {MAX_NOISE_RUNS}], "
                             f"got {noise_runs}")
    scenario = load_scenario(args.scenario, args.sets)
    data = read_measurement(args.data)
    if args.rrd is not None and not isinstance(data, TimeSeriesData):
        raise ParameterError(f"--rrd: {args.data} is a frequency response; a recording needs "
                             f"a time series")
    out = args.out or Path("runs") / f"identify_{args.data.stem}"
    outputs: list[OutputFile | OutputFolder] = [OutputFolder("--out", out, OUT_FILES)]
    if args.rrd is not None:
        outputs.append(OutputFile("--rrd", args.rrd))
    check_outputs(*outputs)
    from ..io.identification_plot import plot_identification  # after the checks: seconds
    from ..io.progress import progress
    from ..sim.calibration import calibrate, check_record, fit_keys, has_noise

    if isinstance(data, TimeSeriesData):  # its length and rate against the twin, before work
        check_record(scenario, data, len(fit_keys(scenario, args.fit)))
    noisy = isinstance(data, TimeSeriesData) and has_noise(scenario)
    total = args.max_evaluations + (2 * noise_runs if noisy else 0)
    with progress(total, "identify", not args.quiet, unit="run") as bar:
        cal = calibrate(scenario, data, args.fit, signals=args.signals,
                        max_evaluations=args.max_evaluations, noise_runs=noise_runs,
                        on_eval=bar.update)
    ident = cal.identification
    report = {**ident.as_dict(), "calibrated_scenario": str(out / OUT_FILES[0]),
              "data": str(args.data), "scenario": str(args.scenario),
              "signals": list(cal.measured)}
    with contextlib.ExitStack() as stack:
        if args.rrd is not None:
            _recording(cal, args.rrd, stack)
        tmp = stack.enter_context(staged_dir(out))
        atomic_write_text(tmp / OUT_FILES[0], tomli_w.dumps(cal.scenario_data()))
        atomic_write_json(tmp / OUT_FILES[1], report)
        plot_identification(cal, tmp / OUT_FILES[2])
    if args.json:
        print(json_text(report, indent=1))
        return 0
    for key, e in ident.estimates.items():
        span = (f" ± {e.ci95[1] - e.value:.3g} (95 %)" if e.ci95 is not None else "")
        print(f"{key} = {e.value:.6g}{span}{'' if e.identifiable else '  [' + e.note + ']'}")
    for text in ident.suggestions:
        print(f"not identifiable: {text}")
    worst = max(ident.residual_rms, key=lambda s: ident.residual_rms[s] / ident.noise_sigma[s])
    written = [str(out / f) for f in OUT_FILES] + ([str(args.rrd)] if args.rrd else [])
    print(f"{ident.evaluations} model runs ({ident.noise_runs} with simulated noise; covariance "
          f"by {ident.covariance}), condition {ident.condition:.3g}, largest residual "
          f"{worst} RMS {ident.residual_rms[worst]:.3g} -> {', '.join(written)}")
    return 0


def _recording(cal: Calibration, path: Path, stack: contextlib.ExitStack) -> None:
    """Stage the Rerun recording of the calibrated twin and the measurement at `path`."""
    from ..io.files import staged_file
    from ..io.recording import write_identification_recording
    from ..sim.calibration import calibrated_run, measured_timeseries

    run = calibrated_run(cal)
    tmp = stack.enter_context(staged_file(path))
    write_identification_recording(run, measured_timeseries(cal, run.timeseries["t"]), tmp)
