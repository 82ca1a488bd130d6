"""The MuJoCo twin against the linear model: eigenvalues, small and large signal, verdicts.

Four comparisons (`maglev-twin compare`):

1. **Eigenvalues.** MuJoCo's ``mjd_transitionFD`` at the levitated equilibrium gives the
   mechanical transition x+ = A x + B F (tangent space, ctrl = the six pair forces). The twin's
   controller runs in its step kernel, so the loop is closed here exactly as the kernel orders
   one step (the position rows of A, B are those of semi-implicit Euler, q+ = q + dt v+,
   since differencing loses them to round-off): the sensor and magnet displacements are read
   at x_n (site Jacobians), the force over the step uses the exact mean current over the step
   from the electronics state c_n and the reading held (the current rows M, M_u of the step
   mean of :func:`~maglev_twin.sim.realisation.zoh_mean`), and the electronics (with any
   analog controller) advance with the twin's own matrices
   (:meth:`~maglev_twin.sim.realisation.Realisation.stacked`)::

       x_{n+1} = (A + B K_u H_m + B K_i M_u H_s) x_n + B K_i M c_n,
       c_{n+1} = A_d c_n + B_u H_s x_n

   with K_u, K_i the force law's slopes at the operating point (finite differences of the twin's
   own law); the current clip is inactive at the equilibrium. Continuous-time eigenvalues are
   log(z)/dt. The travel DOF x has no magnet and is exactly decoupled (its columns are zero), so
   it is dropped. Each remaining eigenvalue is matched one-to-one (Hungarian assignment) to an
   eigenvalue of the analytic model (:mod:`maglev_twin.linear_model`) and named by its mode
   (mechanical modes by shape, every channel-dominated mode "electrical"); the structural warp-
   integrator zero is excluded. A digital controller: the one-step matrix with its output
   held is composed over the sample's physics steps after the sample itself (the kernel's
   order), and log(z)/T is matched to the analytic sampled loop (:mod:`..analysis.linear_model`).
2. **Small signal.** Twin runs from small offsets in each suspended DOF and under a small force
   impulse, against ``control.forced_response`` of the linear model from the same state (a
   digital controller: :func:`sampled_response`, the sampled loop at the physics step).
3. **Large signal.** The fig. 6 lift-offs A-D against the linear prediction, with time in
   current saturation, pad contacts and the force-law nonlinearity along the run.
4. **Verdict sweep.** A (K_p, K_d) grid per direction: a short twin run per point classified
   stable/unstable against the eigenvalue verdict, agreement counted outside a band around the
   boundary.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import control
import mujoco
import numpy as np
from scipy.optimize import linear_sum_assignment

from ..analysis.linear_model import (
    LinearModel,
    build_linear_model,
    continuous_equivalent,
    structural_zero_count,
    zoh,
)
from ..analysis.modes import mode_table
from ..analysis.reproduction import PAPER_LIFTOFF
from ..analysis.stability import Direction, GainPlane
from ..controllers.controller import Controller, pid_from_parameters
from ..io.scenario import FAULTS_NOT_ANALYSED, Scenario, scenario_from_dict
from ..model.geometry import POSE, build_geometry
from ..model.parameters import CHANNELS, ParameterError, Parameters
from ..model.plant import build_plant
from .batch import run_batch
from .realisation import realise
from .twin import RunResult, Twin

N_IN = len(CHANNELS)
MODE_GROUPS: tuple[str, ...] = ("heave", "roll", "pitch", "lateral", "yaw", "electrical")
DT_SWEEP: tuple[float, ...] = (4e-6, 2e-6, 1e-6, 5e-7)
"""Physics steps (s) at which the linearised twin is compared with the analytic model."""
FD_EPS = 1e-8
"""Finite-difference step of mjd_transitionFD (tangent-space units)."""
SMALL_OFFSETS: dict[str, float] = {"y": 2e-6, "z": 2e-6, "alpha": 2e-5, "beta": 2e-5,
                                   "omega": 2e-5}
"""Initial offsets (m, rad) of the small-signal runs: at most a few % of the 0.3 mm gap."""
SMALL_IMPULSE = (0.0, 2.0, 5.0)
"""World force (N) at the CoM of the small-signal impulse run, held for IMPULSE_DURATION."""
IMPULSE_DURATION = 5e-4
SMALL_DURATION = 0.01
"""Simulated time (s) of each small-signal run."""
SUSPENDED = ("y", "z", "alpha", "beta", "omega")
SWEEP_OFFSET = {Direction.VERTICAL: {"z": 1e-7, "alpha": 1.6e-6, "beta": 3e-6},
                Direction.HORIZONTAL: {"y": 1e-7, "omega": 3e-6}}
"""Initial offsets (m, rad) of the verdict-sweep runs: about 0.1 um at every magnet in each
mode of the direction, small enough that K_p = 1000 stays below the current limit."""
SWEEP_DURATION = 0.02
BAND_FACTOR = 1.25
"""Verdict band: a grid point is 'near the boundary' if the eigenvalue verdict changes
anywhere in the gain box [K_p / f, K_p f] x [K_d / f, K_d f], f = BAND_FACTOR."""
GROWTH_BAND = 2.0
"""Also in the band: eigenvalue-unstable points growing slower than GROWTH_BAND / run length
(less than e^2 over the run), which a short run cannot tell from a slow decay."""
LIFTOFF_DURATION = 0.2


# ---------------------------------------------------------------------------- scenarios

def scenario_variant(scenario: Scenario, *, name: str | None = None,
                     gains: Mapping[str, Mapping[str, float]] | None = None,
                     pose: Sequence[float] | None = None, on_pads: bool | None = None,
                     duration: float | None = None, timestep: float | None = None,
                     log_interval: int | None = None,
                     events: list[dict[str, Any]] | None = None,
                     keep_motor: bool = True) -> Scenario:
    """A validated copy of `scenario` with some settings replaced (gains per direction key)."""
    data = copy.deepcopy(dict(scenario.data))
    sim = data.setdefault("simulation", {})
    for key, value in (("duration", duration), ("timestep", timestep),
                       ("log_interval", log_interval)):
        if value is not None:
            sim[key] = value
    init = data.setdefault("initial", {})
    if pose is not None:
        init["pose"] = [float(v) for v in pose]
    if on_pads is not None:
        init["on_pads"] = on_pads
    for direction, values in (gains or {}).items():
        ctl = data.setdefault("parameters", {}).setdefault("control", {})
        ctl.setdefault(direction, {}).update({k: float(v) for k, v in values.items()})
    if events is not None:
        data["events"] = events
    if not keep_motor:
        data.pop("motor", None)
    head = data.setdefault("scenario", {})
    head["name"] = name or scenario.name
    return scenario_from_dict(data, source=scenario.source, name=head["name"])


def pose_vector(**offsets: float) -> np.ndarray:
    """[x, y, z, alpha, beta, omega] with the given entries set."""
    q = np.zeros(6)
    for k, v in offsets.items():
        q[POSE.index(k)] = v
    return q


# ---------------------------------------------------------------------------- 1. eigenvalues

@dataclass(frozen=True)
class TwinMechanics:
    """The twin's mechanical linearisation at the levitated equilibrium (x dropped)."""

    a: np.ndarray  # (10, 10) transition of [positions, velocities] (tangent space)
    b: np.ndarray  # (10, 6) per pair force (N)
    h_magnet: np.ndarray  # (6, 10) magnet displacements from the state
    h_sensor: np.ndarray  # (6, 10)
    du: np.ndarray  # (6,) dF/du (N/m)
    di: np.ndarray  # (6,) dF/di (N/A)
    dt: float


def twin_mechanics(twin: Twin) -> TwinMechanics:
    """mjd_transitionFD of the twin's model at pose 0, forces at their equilibrium values."""
    m, d = twin.model, twin.data
    mujoco.mj_resetData(m, d)
    twin.set_pose(np.zeros(6))
    zero = np.zeros(6)
    d.ctrl[:] = 0.0
    d.ctrl[:6] = twin.forces(zero, zero)
    mujoco.mj_forward(m, d)
    nv = m.nv
    a = np.zeros((2 * nv, 2 * nv))
    b = np.zeros((2 * nv, m.nu))
    mujoco.mjd_transitionFD(m, d, FD_EPS, True, a, b, None, None)
    # Position rows from the integrator's exact structure, not from the differences: semi-
    # implicit Euler sets q+ = q (+) dt v+ (tangent space, at rest), so d q+ = d q + dt d v+.
    # Differenced, they drown in round-off where qpos is large: the table's z is 0.25 m (ulp
    # 5.6e-17 m) and a 1e-8 N ctrl step moves it dt^2/m 1e-8 = 3.5e-21 m; that lost the
    # dt^2/m force term and biased the vertical eigenvalues by about 1.8 % per 2 us of dt.
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        raise RuntimeError("compare: the linearisation assumes MuJoCo's Euler integrator")
    dt = float(m.opt.timestep)
    a[:nv] = np.eye(nv, 2 * nv) + dt * a[nv:]
    b[:nv] = dt * b[nv:]

    def jac(flat_index: np.ndarray) -> np.ndarray:
        out = np.zeros((6, 2 * nv))
        jp = np.zeros((3, nv))
        for k, fi in enumerate(flat_index):
            site, axis = divmod(int(fi), 3)
            mujoco.mj_jacSite(m, d, jp, None, site)
            out[k, :nv] = jp[axis]
        return out

    h_m, h_s = jac(twin.magnet_index), jac(twin.sensor_index)
    eps_u, eps_i = 1e-9, 1e-6
    du = (twin.forces(zero + eps_u, zero) - twin.forces(zero - eps_u, zero)) / (2 * eps_u)
    di = (twin.forces(zero, zero + eps_i) - twin.forces(zero, zero - eps_i)) / (2 * eps_i)
    x_dof = [0, nv]  # travel position and velocity: no magnet acts on them
    coupled = np.abs(np.delete(a, x_dof, axis=0)[:, x_dof]).max()
    if coupled > 1e-9:
        raise RuntimeError(f"travel DOF x is coupled to the suspension ({coupled:g})")
    keep = [k for k in range(2 * nv) if k not in x_dof]
    return TwinMechanics(a[np.ix_(keep, keep)], b[keep, :6], h_m[:, keep], h_s[:, keep], du, di,
                         float(m.opt.timestep))


def twin_transition(mech: TwinMechanics, p: Parameters, controller: Controller
                    ) -> tuple[np.ndarray, float]:
    """The twin's closed loop over one period, and that period (s).

    Analog controller: the one-step matrix of [mechanical state (10), electronics states],
    period dt. Digital: the one-sample matrix of [mechanical state, channel sensor and
    amplifier states, controller states, U_out (6), (the held output, 6, with the delay)]
    over sample_steps physics steps, the controller sampling at the first (the kernel's
    order), period T = sample_steps dt.
    """
    real = realise(p, controller, mech.dt)
    ad, bw, mean, mean_w, vs = real.stacked()
    n = mech.a.shape[0]
    nc = ad.shape[0]
    mech_rows = mech.a + mech.b @ (mech.du[:, None] * mech.h_magnet
                                   + (mech.di[:, None] * mean_w[:, :N_IN]) @ mech.h_sensor)
    if not real.sample_steps:
        z = np.zeros((n + nc, n + nc))
        z[:n, :n] = mech_rows
        z[:n, n:] = mech.b @ (mech.di[:, None] * mean)
        z[n:, :n] = bw[:, :N_IN] @ mech.h_sensor
        z[n:, n:] = ad
        return z, mech.dt
    k = controller.as_statespace()
    ak, bk, ck, dk = (np.atleast_2d(np.asarray(m, float)) for m in (k.A, k.B, k.C, k.D))
    nk = k.nstates
    size = n + nc + nk + N_IN * (2 if controller.delay else 1)
    zs, xc = slice(n, n + nc), slice(n + nc, n + nc + nk)
    uo = slice(n + nc + nk, n + nc + nk + N_IN)
    step = np.eye(size)  # one physics step, U_out held
    step[:n, :n] = mech_rows
    step[:n, zs] = mech.b @ (mech.di[:, None] * mean)
    step[:n, uo] = mech.b @ (mech.di[:, None] * mean_w[:, N_IN:])
    step[zs, :n] = bw[:, :N_IN] @ mech.h_sensor
    step[zs, zs] = ad
    step[zs, uo] = bw[:, N_IN:]
    y = np.zeros((N_IN, size))  # the sample's output, from the sensor voltages at its start
    y[:, n + vs] = -dk
    y[:, xc] = ck.reshape(N_IN, nk)
    sample = np.eye(size)
    sample[xc] = 0.0
    sample[xc, n + vs] = -bk.reshape(nk, N_IN)
    sample[xc, xc] = ak.reshape(nk, nk)
    if controller.delay:
        held = slice(uo.stop, size)
        sample[uo] = 0.0
        sample[uo, held] = np.eye(N_IN)
        sample[held] = y
    else:
        sample[uo] = y
    period = np.linalg.matrix_power(step, real.sample_steps) @ sample
    return period, mech.dt * real.sample_steps


def discrete_to_continuous(z: np.ndarray, dt: float) -> np.ndarray:
    """Continuous-time eigenvalues log(z)/dt of a one-step matrix (z ~ 0 dropped)."""
    return continuous_equivalent(np.linalg.eigvals(z), dt)[0]


def twin_eigenvalues(scenario: Scenario, controller: Controller | None = None,
                     mech: TwinMechanics | None = None) -> np.ndarray:
    """Continuous-time closed-loop eigenvalues (1/s) of the twin at its physics step (a
    digital controller: of its one-sample matrix, log(z)/T)."""
    sim = scenario.simulation
    ctl = scenario.controller if controller is None else controller
    if mech is None:
        twin = Twin(scenario_variant(scenario, pose=[0.0] * 6, on_pads=False, events=[],
                                     duration=max(sim.timestep * 10, 1e-4,
                                                  2 * (ctl.sample_time or 0.0))))
        mech = twin_mechanics(twin)
    return discrete_to_continuous(*twin_transition(mech, scenario.params, ctl))


def mode_group(shape: str, kind: str) -> str:
    """heave/roll/pitch/lateral/yaw for rigid-body modes, 'electrical' otherwise."""
    return shape if kind == "mechanical" and shape in MODE_GROUPS else "electrical"


def match_eigenvalues(p: Parameters, controller: Controller, lam_twin: np.ndarray
                      ) -> list[dict[str, Any]]:
    """One-to-one match of twin eigenvalues to the analytic model's modes.

    Cost |lambda_twin - lambda_analytic| / max(|lambda_analytic|, 1 /s); the structural zeros
    of the analytic model (and their partners) are flagged and carry no error.
    """
    modes = mode_table(build_linear_model(p, controller=controller), p)
    lam = np.array([md.eigenvalue for md in modes])
    cost = np.abs(lam[:, None] - lam_twin[None, :]) / np.maximum(np.abs(lam), 1.0)[:, None]
    rows, cols = linear_sum_assignment(cost)
    out = []
    for r, c in zip(rows, cols, strict=True):
        md = modes[r]
        ev_t = complex(lam_twin[c])
        rel = float(np.abs(ev_t - md.eigenvalue) / max(abs(md.eigenvalue), 1.0))
        zt = -ev_t.real / abs(ev_t) if abs(ev_t) > 0 else 0.0
        out.append({
            "label": md.label, "group": "structural" if md.structural else
            mode_group(md.shape, md.kind), "structural": md.structural,
            "analytic": [md.eigenvalue.real, md.eigenvalue.imag],
            "twin": [ev_t.real, ev_t.imag],
            "frequency_hz": md.frequency_hz, "damping_analytic": md.damping,
            "damping_twin": float(zt), "rel_err": None if md.structural else rel,
        })
    out.sort(key=lambda e: -abs(complex(*e["analytic"])))
    return out


def eigen_summary(matches: list[dict[str, Any]]) -> dict[str, Any]:
    """Largest relative error per mode group, and overall, of a match list."""
    per: dict[str, dict[str, Any]] = {}
    for g in MODE_GROUPS:
        sel = [m for m in matches if m["group"] == g]
        if not sel:
            continue
        worst = max(sel, key=lambda m: m["rel_err"])
        osc = [m for m in sel if m["analytic"][1] > 0]
        entry: dict[str, Any] = {"max_rel_err": worst["rel_err"], "count": len(sel),
                                 "worst": worst["label"], "worst_analytic": worst["analytic"],
                                 "worst_twin": worst["twin"]}
        if osc:
            slow = min(osc, key=lambda m: m["frequency_hz"])
            entry.update({"frequency_hz": slow["frequency_hz"],
                          "damping_analytic": slow["damping_analytic"],
                          "damping_twin": slow["damping_twin"]})
        per[g] = entry
    errs = [m["rel_err"] for m in matches if m["rel_err"] is not None]
    return {"max_rel_err": float(max(errs)), "per_mode": per}


def eigen_comparison(scenario: Scenario, dts: Sequence[float] = DT_SWEEP
                     ) -> dict[str, Any]:
    """Linearised twin against the analytic model at the scenario's dt and over `dts`."""
    p = scenario.params
    at_dt = {}
    period = scenario.controller.sample_time
    if period:  # a digital controller's sample time must stay a whole number of steps
        dts = [dt for dt in dts if abs(period / dt - round(period / dt)) < 1e-6 * period / dt]
    for dt in sorted({*dts, scenario.simulation.timestep}, reverse=True):
        lam = twin_eigenvalues(scenario_variant(scenario, timestep=dt, keep_motor=False))
        matches = match_eigenvalues(p, scenario.controller, lam)
        at_dt[dt] = (eigen_summary(matches), matches)
    own, matches = at_dt[scenario.simulation.timestep]
    return {
        "dt_s": scenario.simulation.timestep,
        "eig_max_rel_err": own["max_rel_err"],
        "eig_per_mode": {g: v["max_rel_err"] for g, v in own["per_mode"].items()},
        "per_mode_detail": own["per_mode"],
        "eigenvalues": matches,
        "dt_sweep": [{"dt_s": dt, "max_rel_err": s["max_rel_err"],
                      "per_mode": {g: v["max_rel_err"] for g, v in s["per_mode"].items()}}
                     for dt, (s, _) in at_dt.items()],
        "structural_excluded": structural_zero_count(
            build_linear_model(p, controller=scenario.controller)),
    }


# ---------------------------------------------------------------------------- linear runs

def linear_initial_state(model: LinearModel, p: Parameters, pose: np.ndarray) -> np.ndarray:
    """Linear-model state for a table at rest at `pose`, the electronics settled as the twin
    starts them (sensors at their readings, controller states at rest, currents 0; a digital
    law's discretised states at rest, its delayed output 0)."""
    geo = build_geometry(p)
    q = np.asarray(pose, float)
    x0 = np.zeros(model.a.shape[0])
    for name in model.dofs:
        x0[model.state_index(name)] = q[POSE.index(name)]
    vs = p.electronics.sensor_gains * (geo.sensor_map @ q)
    for k, ch in enumerate(CHANNELS):
        x0[model.state_index(f"{ch}.sensor_v")] = vs[k]
    ctl = model.controller
    for blk in (ctl.discretised() if model.discrete else ctl).blocks:
        x = blk.settled_state(-vs[list(blk.channels)])
        for label, value in zip(blk.system.state_labels, x, strict=True):
            x0[model.state_index(label)] = value
    return x0


def linear_response(scenario: Scenario, t: np.ndarray, pose0: np.ndarray
                    ) -> dict[str, np.ndarray]:
    """The linear model's response at the twin's logged times t (s), as time series.

    Inputs are the scenario's force/torque events, held piecewise constant over whole physics
    steps as the twin holds them, so the model is discretised exactly (zero-order hold) at the
    physics step and stepped through them (python-control ``c2d`` and ``forced_response``);
    the initial state is that of :func:`linear_initial_state`. Keys follow the twin's time
    series (pose with x = NaN: the linear model has no travel DOF).
    """
    p = scenario.params
    model = build_linear_model(p, controller=scenario.controller)
    dt = scenario.simulation.timestep
    every = max(round((t[1] - t[0]) / dt), 1) if t.size > 1 else 1
    n_steps = round(t[-1] / dt) + 1 if t.size else 1
    u = np.zeros((len(model.inputs), n_steps))
    for e in scenario.events:
        if e.kind not in ("force", "torque"):
            raise ParameterError(f"{scenario.source}: events: {FAULTS_NOT_ANALYSED}, so "
                                 f"compare, which sets the twin against it, takes force and "
                                 f"torque events only (this scenario has {e.kind!r})")
        names = ("f_x", "f_y", "f_z") if e.kind == "force" else ("tau_alpha", "tau_beta",
                                                                 "tau_omega")
        on, off = round(e.time / dt), round((e.time + e.duration) / dt)
        for name, value in zip(names, e.value, strict=True):
            if name in model.inputs:
                u[model.inputs.index(name), on:off] += value
    x0 = linear_initial_state(model, p, pose0)
    rows = np.arange(t.size) * every
    if model.discrete:
        states, y = sampled_response(model, p, dt, u, x0, rows)
    else:
        sysd = control.c2d(model.ss(), dt, method="zoh")
        ad, bd, cd, dd = (np.asarray(m, dtype=float) for m in (sysd.A, sysd.B, sysd.C, sysd.D))
        states = zoh_states(ad, bd, x0, u, every, t.size).T
        y = cd @ states + dd @ u[:, rows]
    col = {name: y[k] for k, name in enumerate(model.outputs)}
    pose = np.full((t.size, 6), np.nan)
    for q in model.dofs:
        pose[:, POSE.index(q)] = col[q]
    u_m = np.column_stack([col[f"u_{c}"] for c in CHANNELS])
    u_s = np.column_stack([col[f"us_{c}"] for c in CHANNELS])
    cur = np.column_stack([col[f"i_{c}"] for c in CHANNELS])
    consts = p.channel_arrays()
    gap = consts["gap"]
    return {
        "t": t, "pose": pose, "u_magnet": u_m, "u_sensor": u_s,
        "gap_magnet": gap - u_m, "gap_sensor": gap - u_s,
        "sensor_voltage": np.column_stack([states[model.state_index(f"{c}.sensor_v")]
                                           for c in CHANNELS]),
        "controller_output": np.column_stack([col[f"uout_{c}"] for c in CHANNELS]),
        "current": cur, "force": consts["ki"] * (consts["i_weight"] + cur) + consts["ks"] * u_m,
        "pose_names": np.array(POSE), "channels": np.array(CHANNELS),
    }


def sampled_response(model: LinearModel, p: Parameters, dt: float, u: np.ndarray,
                     x0: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States and outputs at physics steps `rows` of a digital controller's sampled loop
    driven by inputs `u` (model inputs x physics steps) that switch at physics steps.

    The controller and delay states update at each sample (every T/dt steps, from the state
    there: the model's own rows), the command they give is held, and the analog plant advances
    by its exact ZOH step dt under the held command and the step's loads (the twin's order).
    A row holds the state and the held command at the start of its step, before that step's
    sample, as the twin logs them.
    """
    plant = build_plant(p)
    npl = plant.a.shape[0]
    phi, gam = zoh(plant.a, plant.b, dt)
    gu = gam[:, plant.columns([f"uamp_{c}" for c in CHANNELS])]
    gw = gam[:, plant.columns([name for name in model.inputs if name in plant.inputs])]
    w_rows = [j for j, name in enumerate(model.inputs) if name in plant.inputs]
    uout = model.c[[model.outputs.index(f"uout_{c}") for c in CHANNELS]]
    every = round(model.dt / dt)
    x = np.array(x0, float)
    held = np.zeros(N_IN)
    states = np.empty((x.size, rows.size))
    applied = np.empty((N_IN, rows.size))
    want = {int(r): k for k, r in enumerate(rows)}
    with np.errstate(over="ignore", invalid="ignore"):  # an unstable loop's run overflows
        for n in range(int(rows[-1]) + 1 if rows.size else 0):
            if n in want:  # logged at the step's start, before its sample (as the twin logs)
                states[:, want[n]] = x
                applied[:, want[n]] = held
            if n % every == 0:  # the sample: command from the state, then the law's update
                held = uout @ x
                x[npl:] = model.a[npl:] @ x
            x[:npl] = phi @ x[:npl] + gu @ held + gw @ u[w_rows, n]
        y = model.c @ states
    y[[model.outputs.index(f"uout_{c}") for c in CHANNELS]] = applied
    return states, y


def zoh_states(ad: np.ndarray, bd: np.ndarray, x0: np.ndarray, u: np.ndarray, every: int,
               n_rows: int) -> np.ndarray:
    """States x_k at k = 0, every, 2 every, ... (n_rows of them) of x_{k+1} = ad x_k + bd u_k
    (u: inputs x steps). Over a stretch of `every` steps with constant input the state jumps
    by ad^every and the summed input matrix at once (exact, as scipy's dlsim step by step,
    which loops in Python over every step)."""
    ae = np.linalg.matrix_power(ad, every)
    ge = sum((np.linalg.matrix_power(ad, j) for j in range(every)),
             np.zeros_like(ad)) @ bd
    n_steps = u.shape[1]
    changes = np.zeros(n_steps + 1, dtype=np.int64)
    changes[1:n_steps] = np.cumsum(np.any(u[:, 1:] != u[:, :-1], axis=0))
    changes[n_steps] = changes[n_steps - 1]
    out = np.empty((n_rows, ad.shape[0]))
    x = np.asarray(x0, dtype=float)
    for r in range(n_rows):
        out[r] = x
        k = r * every
        if r == n_rows - 1:
            break
        end = min(k + every, n_steps)
        if end - k == every and changes[end - 1] == changes[k]:  # one input all stretch long
            x = ae @ x + ge @ u[:, k]
        else:
            for j in range(k, end):
                x = ad @ x + bd @ u[:, j]
    return out


def nrmse(twin: np.ndarray, linear: np.ndarray) -> float:
    """rms(twin - linear) / rms(linear) over all samples (NaN if the linear signal is zero)."""
    den = float(np.sqrt(np.mean(np.square(linear))))
    if den == 0.0:
        return float("nan")
    return float(np.sqrt(np.mean(np.square(twin - linear))) / den)


# ---------------------------------------------------------------------------- 2. small signal

def small_signal(scenario: Scenario, duration: float = SMALL_DURATION,
                 done: Callable[[], object] | None = None) -> dict[str, Any]:
    """Twin runs from an offset in each suspended DOF, and one impulse run, against the linear
    model; NRMSE per pose channel over all runs together, and per run its excited channel.
    The runs step two at a time; `done` is called as each ends."""
    runs: list[tuple[str, Scenario, np.ndarray]] = []
    for q, v in SMALL_OFFSETS.items():
        pose = pose_vector(**{q: v})
        runs.append((f"offset_{q}", scenario_variant(
            scenario, name=f"small_{q}", pose=pose, on_pads=False, events=[],
            duration=duration, log_interval=1, keep_motor=False), pose))
    impulse = [{"time": duration / 10, "kind": "force", "value": list(SMALL_IMPULSE),
                "duration": IMPULSE_DURATION, "detail": "small force impulse"}]
    runs.append(("impulse", scenario_variant(
        scenario, name="small_impulse", pose=[0.0] * 6, on_pads=False, events=impulse,
        duration=duration, log_interval=1, keep_motor=False), np.zeros(6)))
    twin_all: dict[str, list[np.ndarray]] = {q: [] for q in SUSPENDED}
    lin_all: dict[str, list[np.ndarray]] = {q: [] for q in SUSPENDED}
    per_run = {}
    results = run_batch([sc for _, sc, _ in runs], nthread=2, done=done)
    for (label, sc, pose0), res in zip(runs, results, strict=True):
        ts = res.timeseries
        lin = linear_response(sc, ts["t"], pose0)
        entry: dict[str, Any] = {"verdict": res.summary["verdict"]}
        for q in SUSPENDED:
            j = POSE.index(q)
            twin_all[q].append(ts["pose"][:, j])
            lin_all[q].append(lin["pose"][:, j])
        key = label.removeprefix("offset_") if label.startswith("offset_") else "z"
        j = POSE.index(key)
        entry["channel"] = key
        entry["nrmse"] = nrmse(ts["pose"][:, j], lin["pose"][:, j])
        entry["gap_nrmse"] = nrmse(ts["u_magnet"], lin["u_magnet"])
        per_run[label] = entry
    per_channel = {q: nrmse(np.concatenate(twin_all[q]), np.concatenate(lin_all[q]))
                   for q in SUSPENDED}
    return {"duration_s": duration, "dt_s": scenario.simulation.timestep,
            "offsets": SMALL_OFFSETS, "impulse_N": list(SMALL_IMPULSE),
            "impulse_duration_s": IMPULSE_DURATION,
            "nrmse": per_channel, "max_nrmse": float(max(per_channel.values())),
            "runs": per_run}


# ---------------------------------------------------------------------------- 3. large signal

def spectral_abscissa_of(p: Parameters, controller: Controller) -> float:
    """Largest real part (1/s) of the analytic closed loop, structural zeros excluded."""
    modes = [m for m in mode_table(build_linear_model(p, controller=controller), p)
             if not m.structural]
    return float(modes[0].eigenvalue.real)


def run_against_linear(result: RunResult) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A finished twin run against the linear prediction from the same initial state (a
    diverging prediction gives NaN error measures, without warnings)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _run_against_linear(result)


def _run_against_linear(result: RunResult) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    sc, ts, p = result.scenario, result.timeseries, result.params
    pose0 = Twin(sc).initial_pose() if len(ts["t"]) else np.zeros(6)
    lin = linear_response(sc, ts["t"], pose0)
    t = ts["t"]
    low, high = p.current_limits()
    cur = ts["current"]
    at_limit = (cur >= high - 1e-12) | (cur <= low + 1e-12)
    dt_log = float(t[1] - t[0]) if t.size > 1 else 0.0
    contact = np.asarray(ts["contact"], bool)
    free = np.flatnonzero(~contact)
    touchdowns = 0
    if free.size:
        after = contact[free[0]:]
        touchdowns = int(np.sum(after[1:] & ~after[:-1]))
    from ..model.forces import ForceLaw, PairForces

    lin_law = PairForces.from_parameters(p, ForceLaw.LINEAR)
    nl_law = PairForces.from_parameters(p, ForceLaw.NONLINEAR)
    u, i = ts["u_magnet"], cur
    f_lin, f_nl = lin_law.linear(u, i), nl_law.nonlinear(u, i)
    swing = float(np.abs(f_lin - lin_law.linear(np.zeros(6), np.zeros(6))).max())
    diff = float(np.abs(f_nl - f_lin).max())
    lin_cur = lin["current"]
    lin_sat = bool(((lin_cur > high) | (lin_cur < low)).any())
    stop = p.channel_arrays()["gap"] - p.geometry.landing_clearance
    return {
        "verdict": result.summary["verdict"],
        "settling_time_s": result.summary["settling_time_s"],
        "force_law": str(sc.simulation.force_law),
        "saturation_fraction_final_window": float(max(
            result.summary["saturation_fraction_final"].values())),
        "linear_abscissa_per_s": spectral_abscissa_of(p, sc.controller),
        "linear_stable": spectral_abscissa_of(p, sc.controller) < 0,
        "z1_gap_nrmse": nrmse(ts["u_magnet"][:, 0], lin["u_magnet"][:, 0]),
        "gap_nrmse": nrmse(ts["u_magnet"], lin["u_magnet"]),
        "saturation_time_s": float(at_limit.any(axis=1).sum() * dt_log),
        "saturation_fraction": float(at_limit.any(axis=1).mean()) if t.size else 0.0,
        "contact_time_s": float(contact.sum() * dt_log),
        "touchdowns_after_liftoff": touchdowns,
        "lifted_at_s": float(t[free[0]]) if free.size else None,
        "force_nonlinearity_N": diff,
        "force_nonlinearity_rel": diff / swing if swing > 0 else 0.0,
        "linear_predicts_saturation": lin_sat,
        "linear_predicts_pad_strike": bool((np.abs(lin["u_magnet"][1:]) > stop).any()),
        "linear_peak_current_A": float(np.abs(lin_cur).max()),
        "twin_peak_current_A": float(np.abs(cur).max()),
    }, lin


def cause_statement(name: str, entry: Mapping[str, Any], paper_levitates: bool) -> str:
    """Plain statement: does the twin levitate, and if not, why (instability/saturation/pads)."""
    verdict = entry["verdict"]
    fails = verdict != "levitated"
    paper = "levitates" if paper_levitates else "fails"
    if not fails:
        causes = []
        if not entry["linear_stable"]:
            causes.append("linear model unstable yet the twin settles (check)")
        return (f"{name}: the twin levitates (verdict levitated, settling "
                f"{entry['settling_time_s']} s); linear model "
                f"{'stable' if entry['linear_stable'] else 'UNSTABLE'}, abscissa "
                f"{entry['linear_abscissa_per_s']:.3g} /s; current at its limit "
                f"{entry['saturation_time_s'] * 1e3:.3g} ms; {entry['touchdowns_after_liftoff']} "
                f"touchdowns after lift-off. Paper: {paper}. "
                + ("Not confirmed: no linear instability, saturation or touchdown ends the "
                   "lift-off." if not paper_levitates else "Confirmed.")
                + (" " + "; ".join(causes) if causes else ""))
    cause = []
    if not entry["linear_stable"]:
        cause.append("linear instability")
    if verdict == "saturated" or entry["saturation_fraction"] > 0.2:
        cause.append("current saturation")
    if verdict == "touchdown" or entry["touchdowns_after_liftoff"]:
        cause.append("touchdown")
    return (f"{name}: the twin fails to levitate (verdict {verdict}); cause: "
            f"{', '.join(cause) or 'unresolved'}. Paper: {paper}. "
            + ("Confirmed." if not paper_levitates else "Not confirmed."))


def large_signal(scenario: Scenario, duration: float = LIFTOFF_DURATION,
                 sets: Sequence[str] = tuple(PAPER_LIFTOFF),
                 done: Callable[[], object] | None = None) -> dict[str, Any]:
    """Fig. 6 lift-offs (vertical gains A-D, the scenario's other settings) against linear,
    two at a time; `done` is called as each run ends."""
    out: dict[str, Any] = {}
    variants = []
    for name in sets:
        kp, kd, ki, _ = PAPER_LIFTOFF[name]
        variants.append(scenario_variant(
            scenario, name=f"liftoff_{name}", on_pads=True, pose=[0.0] * 6, events=[],
            duration=duration, keep_motor=False,
            gains={"vertical": {"kp": kp, "kd": kd, "ki": ki}}))
    for name, res in zip(sets, run_batch(variants, nthread=2, done=done), strict=True):
        kp, kd, ki, paper_ok = PAPER_LIFTOFF[name]
        entry, _ = run_against_linear(res)
        entry.update({"kp": kp, "kd": kd, "ki": ki, "paper_levitates": paper_ok})
        entry["statement"] = cause_statement(name, entry, paper_ok)
        if duration < LIFTOFF_DURATION:  # a short run cannot confirm or refute the paper
            entry["statement"] = (f"{name}: verdict {entry['verdict']} after a {duration:g} s "
                                  f"run, too short to judge the lift-off (the paper's claims "
                                  f"are checked over {LIFTOFF_DURATION:g} s; run without "
                                  f"--quick)")
            entry["judged"] = False
        else:
            entry["judged"] = True
        out[name] = entry
    return out


# ---------------------------------------------------------------------------- 4. verdict sweep

def sweep_grid(direction: Direction, n_kp: int = 8, n_kd: int = 7
               ) -> tuple[np.ndarray, np.ndarray]:
    """A coarse (K_p, K_d) grid covering the stable region and well beyond it."""
    kd_hi = 0.1 if direction is Direction.VERTICAL else 0.2
    return np.geomspace(0.1, 1000.0, n_kp), np.geomspace(5e-5, kd_hi, n_kd)


def twin_stable(result: RunResult) -> bool:
    """A short run from a small offset is stable if it ended levitated, never touched a pad,
    had no current at its limit over the last 20 %, and its largest |u| over the last 20 % is
    below that over the first 20 % (the offset decays rather than grows)."""
    s, ts = result.summary, result.timeseries
    if s["verdict"] != "levitated" or np.asarray(ts["contact"]).any():
        return False
    u = np.abs(ts["u_magnet"])
    n = len(u)
    if n < 10:
        return False
    k = max(n // 5, 1)
    low, high = result.params.current_limits()
    cur = ts["current"][-k:]
    if ((cur >= high - 1e-12) | (cur <= low + 1e-12)).any():
        return False
    return bool(u[-k:].max() < u[:k].max())


def verdict_sweep(scenario: Scenario, direction: Direction, kp: np.ndarray, kd: np.ndarray,
                  duration: float = SWEEP_DURATION, done: Callable[[], object] | None = None
                  ) -> dict[str, Any]:
    """Twin runs over the grid against the eigenvalue verdict (analytic and linearised twin;
    for a digital PID both of the sampled loop at its rate); `done` is called as each run
    ends."""
    p = scenario.params
    key = direction.gains_key
    like = scenario.controller if scenario.controller.digital else None
    plane = GainPlane(p, direction, like)
    offset = pose_vector(**SWEEP_OFFSET[direction])
    mech = twin_mechanics(Twin(scenario_variant(scenario, pose=[0.0] * 6, on_pads=False,
                                                events=[], duration=1e-4, keep_motor=False)))
    points, scenarios = [], []
    for b in kd:
        for a in kp:
            scenarios.append(scenario_variant(
                scenario, name=f"sweep_{direction}_{a:.4g}_{b:.4g}", pose=offset,
                on_pads=False, events=[], duration=duration, log_interval=5, keep_motor=False,
                gains={key: {"kp": a, "kd": b}}))
            points.append((float(a), float(b)))
    results = run_batch(scenarios, nthread=2, done=done)
    rows = []
    for (a, b), res in zip(points, results, strict=True):
        alpha = plane.abscissa(a, b)
        eig = alpha < 0
        slow = (not eig) and alpha < GROWTH_BAND / duration
        near = slow or any((plane.abscissa(a * fa, b * fb) < 0) != eig
                   for fa in (1 / BAND_FACTOR, 1.0, BAND_FACTOR)
                   for fb in (1 / BAND_FACTOR, 1.0, BAND_FACTOR))
        lam = twin_eigenvalues(scenario, plane.controller_at(a, b)
                               or pid_from_parameters(plane.at(a, b)), mech)
        n_struct = plane.n_structural
        order = np.argsort(np.abs(lam))
        lam_ns = np.delete(lam, order[:n_struct])
        rows.append({"kp": a, "kd": b, "eig_stable": bool(eig), "twin_stable": twin_stable(res),
                     "twin_linearised_stable": bool(lam_ns.real.max() < 0),
                     "verdict": res.summary["verdict"], "near_boundary": bool(near),
                     "abscissa_per_s": float(alpha), "slow_growth": bool(slow)})
    outside = [r for r in rows if not r["near_boundary"]]
    agree = [r for r in outside if r["eig_stable"] == r["twin_stable"]]
    return {
        "direction": str(direction), "kp": [float(v) for v in kp], "kd": [float(v) for v in kd],
        "duration_s": duration, "points": rows, "band": band_text(duration),
        "outside_band": len(outside),
        "agreement_pct": 100.0 * len(agree) / len(outside) if outside else float("nan"),
        "agreement_all_pct": 100.0 * sum(r["eig_stable"] == r["twin_stable"] for r in rows)
        / len(rows),
        "disagreeing": [r for r in rows if r["eig_stable"] != r["twin_stable"]],
    }


def band_text(duration: float = SWEEP_DURATION) -> str:
    """The verdict band, stated."""
    return (f"excluded from the agreement: grid points whose eigenvalue verdict changes within "
            f"a factor {BAND_FACTOR:g} in K_p or K_d (the gain box [K/{BAND_FACTOR:g}, "
            f"K*{BAND_FACTOR:g}]), and unstable points growing slower than "
            f"{GROWTH_BAND:g}/{duration:g} s = {GROWTH_BAND / duration:g} /s (less than "
            f"e^{GROWTH_BAND:g} over the {duration * 1e3:g} ms twin run)")
