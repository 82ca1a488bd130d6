"""Offline diagnosis of identification intervals (not part of the test suite).

Linearised study over noise seeds: the Jacobian J of the noise-free twin at the true
parameters, and N noisy "machine" runs (sensor_noise 0.1 um RMS, seeds 1..N). The estimate of
a seed is, to first order, dtheta = (J'WJ)^-1 J'W e with e = y_seed - f(theta_true), so the
spread of dtheta over the seeds is the estimator's true spread; it is set against the
standard error the HAC sandwich reports from each seed's own residual.

    PYTHONPATH=src python3 scripts/ident_coverage.py liftoff 24
    PYTHONPATH=src python3 scripts/ident_coverage.py disturbance 24
"""

import sys
import time

import numpy as np
from ident_common import LOADS, TRUE, nested

from maglev_twin.analysis import identification as ident
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.sim.batch import run_batch
from maglev_twin.sim.calibration import fit_keys, time_signals, twin_model


def case(name):
    if name == "liftoff":
        keys = ["table.mass", "electronics.amplifier_time_constant",
                "electronics.sensor_time_constant", "electronics.sensor_scale.z1"]
        return dict(duration=0.008, events=[], initial={"on_pads": True}, keys=keys,
                    families=("gap", "vs", "i"), pose=False)
    if name == "disturbance":
        return dict(duration=0.012, events=LOADS, initial={}, keys=["geometry.delta"],
                    families=("gap", "vs", "i"), pose=True)
    if name == "disturbance4":
        keys = ["table.mass", "electronics.amplifier_time_constant",
                "electronics.sensor_time_constant", "electronics.sensor_scale.z1"]
        return dict(duration=0.012, events=LOADS, initial={}, keys=keys,
                    families=("gap", "vs", "i"), pose=True)
    raise SystemExit(name)


def main(name, n, duration=None, families=None):
    c = case(name)
    if duration:
        c["duration"] = duration
    if families:
        c["families"] = tuple(families.split(","))
    sc = scenario_from_dict({"simulation": {"duration": c["duration"], "log_interval": 5},
                             "parameters": nested(TRUE), "events": c["events"],
                             "initial": c["initial"]})
    keys = c["keys"]
    noisy = [scenario_from_dict({**sc.data, "events": [*c["events"], {
        "time": 0.0, "kind": "sensor_noise", "channel": "all", "value": 1e-7, "seed": s}]})
        for s in range(1, n + 1)]
    t0 = time.time()
    runs = run_batch(noisy, nthread=2)
    t = runs[0].timeseries["t"]
    ys = []
    for r in runs:
        sig = time_signals(r.timeseries, t)
        ys.append({k: v for k, v in sig.items()
                   if k.split("_")[0] in c["families"] or (c["pose"] and "_" not in k)})
    fk = fit_keys(sc, keys)
    model = twin_model(sc, keys, t)
    theta = np.array([k.start for k in fk])
    scales = np.array([k.unit_scale for k in fk])
    h = 1e-3
    pts = [theta] + [theta + h * scales[i] * np.eye(len(keys))[i] for i in range(len(keys))]
    preds = model(pts)
    f0 = {k: preds[0][k] for k in ys[0]}
    print(f"{n} seeds + {len(pts)} runs in {time.time() - t0:.1f} s")
    est, sds, hacs = [], [], {}
    for y in ys:
        sigma = ident.signal_sigmas(f0, y)
        names = list(y)
        e = np.concatenate([(y[s] - f0[s]) / sigma[s] for s in names])
        jac = np.column_stack([np.concatenate([(p[s] - f0[s]) / sigma[s] / h for s in names])
                               for p in preds[1:]])
        bread = np.linalg.pinv(jac.T @ jac)
        dz = bread @ jac.T @ e
        r = e - jac @ dz
        cov = ident._covariance(jac, r, y)
        g = sum(jac[k * t.size:(k + 1) * t.size] * r[k * t.size:(k + 1) * t.size, None]
                for k in range(len(names)))
        ge = sum(jac[k * t.size:(k + 1) * t.size] * e[k * t.size:(k + 1) * t.size, None]
                 for k in range(len(names)))
        for lag in (0, 10, 50, 100, 200):
            hacs.setdefault(lag, []).append(np.sqrt(np.diag(
                bread @ ident.hac_meat(g, np.ones(t.size), lag) @ bread)))
            hacs.setdefault(f"{lag} on the true noise e", []).append(np.sqrt(np.diag(
                bread @ ident.hac_meat(ge, np.ones(t.size), lag) @ bread)))
        hacs.setdefault("lagused", []).append(max(
            2 * ident.decorrelation_lag(g[:, k]) for k in range(g.shape[1])))
        est.append(dz)
        sds.append(np.sqrt(np.diag(cov)))
    est, sds = np.array(est), np.array(sds)
    spread = est.std(axis=0, ddof=1)
    tq = 1.96
    for i, k in enumerate(keys):
        cover = np.mean(np.abs(est[:, i]) <= tq * sds[:, i])
        print(f"{k:40s} bias/scale {est[:, i].mean():+.2e} (se {spread[i] / np.sqrt(n):.1e})"
              f"  spread/scale {spread[i]:.2e}  HAC stderr/scale {sds[:, i].mean():.2e}"
              f"  ratio {spread[i] / sds[:, i].mean():.2f}  coverage {cover:.2f}"
              f"  honest 95% half {1.96 * spread[i] * scales[i]:.3g}"
              f" ({100 * 1.96 * spread[i]:.2f} % of scale)")
    print("HAC lag used (samples):", np.mean(hacs.pop("lagused")), "of", t.size)
    for lag, v in hacs.items():
        print(f"  spread / HAC stderr at lag {lag}:", np.round(spread / np.mean(v, axis=0), 2))
    # the noise-free twin against the mean of the noisy runs (noise-driven bias of the mean)
    for s in ("gap_z1", "vs_z1", "i_z1"):
        if s in ys[0]:
            m = np.mean([y[s] for y in ys], axis=0)
            sd = np.std([y[s] for y in ys], axis=0)
            print(f"{s}: |mean noisy - noise-free| RMS {ident._rms(m - f0[s]):.3g}, "
                  f"noise RMS {ident._rms(sd):.3g}, its se {ident._rms(sd) / np.sqrt(n):.3g}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]) if len(sys.argv) > 3 else None,
         sys.argv[4] if len(sys.argv) > 4 else None)
