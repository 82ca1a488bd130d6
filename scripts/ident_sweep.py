"""Offline seed sweep of the full estimator (not part of the test suite).

For noise seeds 1..N: the issue's perturbed machine (mass +10 %, T_a +20 %, T_s -15 %,
delta = 5 mm, z1 sensor gain -5 %) with sensor_noise 0.1 um RMS, fitted by `calibrate` from a
start at the nominal values of the fitted keys; prints each key's empirical coverage of its
95 % interval, the spread of the estimates over their mean reported standard error, and the
mean half-width.

    PYTHONPATH=src python3 scripts/ident_sweep.py liftoff 24
    PYTHONPATH=src python3 scripts/ident_sweep.py disturbance 24
"""

import sys
import time

import numpy as np
from ident_common import LOADS, TRUE, nested

from maglev_twin.io.measurements import TimeSeriesData
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.sim.calibration import calibrate, time_signals
from maglev_twin.sim.twin import run_scenario

LAGS4 = ["table.mass", "electronics.amplifier_time_constant",
         "electronics.sensor_time_constant", "electronics.sensor_scale.z1"]
CASES = {
    "liftoff": dict(duration=0.008, loads=[], initial={"on_pads": True}, keys=LAGS4,
                    known=["geometry.delta"], pose=False),
    "disturbance": dict(duration=0.012, loads=LOADS, initial={}, keys=["geometry.delta"],
                        known=[k for k in TRUE if k != "geometry.delta"], pose=True),
    "disturbance4": dict(duration=0.012, loads=LOADS, initial={}, keys=LAGS4,
                         known=["geometry.delta"], pose=True),
}


def scenario(params, events, c):
    return scenario_from_dict({"simulation": {"duration": c["duration"], "log_interval": 5},
                               "parameters": nested(params), "events": events,
                               "initial": c["initial"]})


def one(c, seed):
    noise = {"time": 0.0, "kind": "sensor_noise", "channel": "all", "value": 1e-7,
             "seed": seed}
    ts = run_scenario(scenario(TRUE, [*c["loads"], noise], c)).timeseries
    sig = time_signals(ts, ts["t"])
    keep = {s: y for s, y in sig.items()
            if s.split("_")[0] in ("gap", "vs", "i") or (c["pose"] and "_" not in s)}
    start = scenario({k: TRUE[k] for k in c["known"]}, [*c["loads"], noise], c)
    return calibrate(start, TimeSeriesData(ts["t"], keep, f"seed {seed}"), c["keys"])


def main(name, n, first=1):
    c = CASES[name]
    rows = []
    t0 = time.time()
    for seed in range(first, first + n):
        cal = one(c, seed)
        e = cal.estimates
        rows.append([(e[k].value, e[k].stderr, e[k].ci95) for k in c["keys"]])
        flags = " ".join(f"{k.split('.')[-1]}={e[k].value:.6g}"
                         + ("" if e[k].ci95 and e[k].ci95[0] <= TRUE[k] <= e[k].ci95[1]
                            else "(out)" if e[k].ci95 else "(held)") for k in c["keys"])
        print(f"seed {seed}: {flags}  runs {cal.identification.evaluations}"
              f" weights {cal.identification.weights} not_id "
              f"{cal.identification.not_identifiable}", flush=True)
    print(f"{n} seeds in {time.time() - t0:.0f} s")
    for i, k in enumerate(c["keys"]):
        vals = np.array([r[i][0] for r in rows])
        ses = np.array([r[i][1] if r[i][1] is not None else np.nan for r in rows])
        inside = [r[i][2] is not None and r[i][2][0] <= TRUE[k] <= r[i][2][1] for r in rows]
        half = np.array([(r[i][2][1] - r[i][0]) if r[i][2] else np.nan for r in rows])
        rel = half / (1.0 if k == "geometry.delta" else abs(TRUE[k]))
        print(f"{k:38s} coverage {np.mean(inside):.2f} ({sum(inside)}/{n})  "
              f"mean error {np.mean(vals) - TRUE[k]:+.3g}  spread {np.std(vals, ddof=1):.3g}"
              f"  spread/stderr {np.std(vals, ddof=1) / np.nanmean(ses):.2f}  half-width "
              f"{np.nanmean(half):.3g}" + ("" if k == "geometry.delta" else
                                          f" ({100 * np.nanmean(rel):.2f} %)"))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 1)
