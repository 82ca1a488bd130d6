"""The MuJoCo twin: one table, its six magnet channels and the linear motor, stepped together.

Each physics step: ``mj_step1`` (kinematics, contacts) -> read the sensor and magnet sites'
displacements along their pair axes -> the :class:`DiscreteController` gives the currents for
the coming step -> the force law gives each pair's force, written into the ctrl of the six site
actuators (gear along the pair axis, so MuJoCo applies it at the magnet point and the moments
follow from geometry) and the motor's force into its own actuator -> ``mj_step2``. No
``mjcb_control``: all state lives in the :class:`Twin`, so twins in one process are
independent.

Logged samples are taken at the start of a step (every `log_interval` steps): the state at t,
the currents and forces applied over [t, t + dt).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ..controllers.controller import ControllerRate, DiscreteController
from ..io.files import atomic_write_json, staged_dir
from ..io.scenario import Engine, Scenario
from ..model.forces import PairForces
from ..model.geometry import POSE, build_geometry
from ..model.motor import MotorController
from ..model.parameters import CHANNELS, VERTICAL, Parameters
from . import faults as fl
from . import mjcf
from .summary import MAX_STRIKES, summarize

CHECK_STEPS = 500
"""Physics steps between divergence checks."""
SEAT_DEPTH = 1e-7
"""Depth (m) a table starting on its pads is placed into them (about its static sink), so
that the contact exists from t = 0."""


@dataclass
class RunResult:
    """A finished run: summary (JSON-ready dict), time series (arrays), its inputs."""

    summary: dict[str, Any]
    timeseries: dict[str, np.ndarray]
    scenario: Scenario
    params: Parameters


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of rotation vector r (rad)."""
    angle = float(np.linalg.norm(r))
    if angle == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(r) / angle])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) (rad) of unit quaternions q (n, 4) (w, x, y, z)."""
    q = np.where(q[:, :1] < 0, -q, q)
    s = np.linalg.norm(q[:, 1:], axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 0])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return q[:, 1:] * scale[:, None]


def quat_to_zaxis(q: np.ndarray) -> np.ndarray:
    """Third column of the rotation matrix (n, 3) of quaternions q (n, 4)."""
    w, x, y, z = q.T
    return np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


class Twin:
    """One simulated table: MjModel/MjData, controller, force law and motor of a scenario."""

    def __init__(self, scenario: Scenario, model: mujoco.MjModel | None = None) -> None:
        """`model`: a prebuilt mjcf.build_model of the same parameters and timestep (shared
        read-only by batched runs); built here if None."""
        self.scenario = scenario
        sim = scenario.simulation
        p = self.params = scenario.params
        self.model = mjcf.build_model(p, sim.timestep) if model is None else model
        self._pristine: mujoco.MjModel | None = None
        if any(e.kind == "payload" for e in scenario.events):
            # payload events change the model mid-run: never share it, keep the original
            self._pristine = copy.deepcopy(self.model)
            self.model = copy.deepcopy(self.model)
        self.data = mujoco.MjData(self.model)
        self.geometry = build_geometry(p)
        self.forces = PairForces.from_parameters(p, sim.force_law)
        rate = sim.controller_rate
        self.controller = DiscreteController(p, sim.timestep, rate,
                                             sim.controller_sample_steps, sim.controller_delay)
        m = self.model
        self.body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mjcf.TABLE_BODY)
        site = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in mjcf.MAGNET_SITES]
        sens = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in mjcf.SENSOR_SITES]
        act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
               for n in mjcf.PAIR_ACTUATORS]
        self.motor_actuator = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR,
                                                mjcf.MOTOR_ACTUATOR)
        if act != list(range(len(CHANNELS))):
            raise RuntimeError("pair actuators must come first, in CHANNELS order")
        axis = np.argmax(np.abs(self.geometry.axes), axis=1)  # world axis index of each pair
        self._magnet_index = np.array(site) * 3 + axis
        self._sensor_index = np.array(sens) * 3 + axis
        self.com_nominal = np.array([0.0, 0.0, mjcf.STATOR_HEIGHT + p.geometry.delta])
        self.set_pose(np.zeros(6))
        mujoco.mj_kinematics(m, self.data)
        flat = self.data.site_xpos.reshape(-1)
        self._magnet_nominal = flat[self._magnet_index].copy()
        self._sensor_nominal = flat[self._sensor_index].copy()
        self.stop = mjcf.stop_distance(p)
        mc = scenario.motor
        self.trajectory = mc.move
        self.motor = MotorController(p.table.mass, mc.bandwidth_hz, mc.damping, mc.force_limit)
        self.reset()

    def set_pose(self, pose: np.ndarray) -> None:
        """Place the table at pose [x, y, z, alpha, beta, omega] from nominal, at rest."""
        q = rotvec_to_quat(np.asarray(pose[3:6], dtype=float))
        zaxis = quat_to_zaxis(q[None])[0]
        d = self.data
        d.qpos[:3] = self.com_nominal + np.asarray(pose[:3]) - self.params.geometry.delta * zaxis
        d.qpos[3:7] = q
        d.qvel[:] = 0.0

    def initial_pose(self) -> np.ndarray:
        """The scenario's initial pose: seated on the lower pads if on_pads, plus the offsets."""
        pose = np.array(self.scenario.initial.pose, dtype=float)
        if self.scenario.initial.on_pads:
            pose[2] -= self.stop[VERTICAL].min() + SEAT_DEPTH
        return pose

    def reset(self) -> None:
        """Initial state, controllers on with sensors settled to the initial gaps."""
        self.controller.restore_nominal()
        if self._pristine is not None:
            fl.copy_fields(self.model, self._pristine, self._payload_fields())
        mujoco.mj_resetData(self.model, self.data)
        self.set_pose(self.initial_pose())
        mujoco.mj_kinematics(self.model, self.data)
        self.controller.set_state(self.sensor_displacement())
        if self.controller.rate is ControllerRate.CONTINUOUS:
            self.controller.u_out = self.controller.output_voltage()

    def _payload_fields(self) -> list[str]:
        if not hasattr(self, "_pfields"):
            self._pfields = self.fault_plan(1).fields
        return self._pfields

    def fault_plan(self, steps: int) -> fl.FaultPlan:
        """The scenario's fault schedule over `steps` physics steps."""
        return fl.build_plan(self, steps)

    def magnet_displacement(self) -> np.ndarray:
        """u (m) of each magnet point along its pair axis, from site positions."""
        return self.data.site_xpos.reshape(-1)[self._magnet_index] - self._magnet_nominal

    def sensor_displacement(self) -> np.ndarray:
        """u (m) of each sensor point along its pair axis, from site positions."""
        return self.data.site_xpos.reshape(-1)[self._sensor_index] - self._sensor_nominal

    def run(self) -> RunResult:
        """Step the scenario to its end (or to divergence) and summarise it."""
        if self.scenario.simulation.engine is Engine.COMPILED:
            return self._run_compiled()
        return self._run_numpy()

    def _run_compiled(self) -> RunResult:
        """The same run as _run_numpy, stepped by mj_step(nstep) with the fast.py callback."""
        from .fast import CompiledStepper, compile_callback, mj_step_nogil

        sim = self.scenario.simulation
        m, d = self.model, self.data
        steps, dt, every = sim.steps, sim.timestep, sim.log_interval
        rows = (steps + every - 1) // every
        t_log = np.arange(rows) * every * dt
        ref = np.stack(self.trajectory.reference(np.arange(steps) * dt))
        plan = self.fault_plan(steps)
        stepper = CompiledStepper(self, steps, every, rows, ref, self._event_changes(dt), plan)
        log = stepper.views()
        contact_log = stepper.contact.view(bool)
        fault_rows = plan.rows(np.arange(rows) * every, self.params.current_limits())
        monitor = _Monitor(self.stop + mjcf.CONTACT_ALLOWANCE, fault_rows["power_on"])
        divergence: tuple[float, str] | None = None
        checked, done = 0, 0
        compile_callback()  # once per process (~1 s); wall_time_s times the stepping alone
        wall = time.perf_counter()
        with stepper:
            block = CHECK_STEPS + 1  # the numpy loop checks after steps 500, 1000, ...
            while done < steps:
                k = min(block, steps - done)
                mj_step_nogil(m, d, k)
                done = stepper.steps_done
                block = CHECK_STEPS
                checkpoint = done - 1 >= CHECK_STEPS and (done - 1) % CHECK_STEPS == 0
                if not checkpoint:  # only the last block can end off a checkpoint
                    break
                row = stepper.rows
                divergence = monitor.check(d, t_log, log["u_magnet"], contact_log, checked, row)
                checked = row
                if divergence is not None:
                    break
            if divergence is None:
                divergence = monitor.check(d, t_log, log["u_magnet"], contact_log, checked,
                                           stepper.rows)
        wall = time.perf_counter() - wall
        stepper.sync_controller()
        row = stepper.rows
        if divergence is not None:
            row = min(row, monitor.first_bad_row)
        from .fast import L_MOTOR

        return self._result(log, stepper.log[:, L_MOTOR], contact_log, ref[0], row, every,
                            divergence, done, wall, plan, fault_rows)

    def _run_numpy(self) -> RunResult:
        """The reference loop: mj_step1, numpy controller and force law, mj_step2."""
        sc = self.scenario
        sim = sc.simulation
        m, d = self.model, self.data
        steps, dt, every = sim.steps, sim.timestep, sim.log_interval
        rows = (steps + every - 1) // every
        t_log = np.arange(rows) * every * dt
        xr_all, vr_all, ar_all = self.trajectory.reference(np.arange(steps) * dt)
        log = {k: np.zeros((rows, w)) for k, w in
               (("qpos", 7), ("u_magnet", 6), ("u_sensor", 6), ("sensor_voltage", 6),
                ("controller_output", 6), ("current", 6), ("force", 6), ("u_read", 6))}
        motor_log = np.zeros(rows)
        contact_log = np.zeros(rows, dtype=bool)
        changes = self._event_changes(dt)
        next_change = changes[0][0] if changes else -1
        ci = 0
        plan = self.fault_plan(steps)
        faults = fl.NumpyFaults(plan, self)
        fault_rows = plan.rows(np.arange(rows) * every, self.params.current_limits())
        lur = log["u_read"]

        ctl, law = self.controller, self.forces
        state = ctl.state
        flat = d.site_xpos.reshape(-1)
        ctrl, qpos, qvel, xfrc = d.ctrl, d.qpos, d.qvel, d.xfrc_applied
        com = d.xipos[self.body]
        midx, mnom = self._magnet_index, self._magnet_nominal
        sidx, snom = self._sensor_index, self._sensor_nominal
        motor, ma = self.motor, self.motor_actuator
        lq, lum, lus, lv, lo, li, lf = (log[k] for k in (
            "qpos", "u_magnet", "u_sensor", "sensor_voltage", "controller_output", "current",
            "force"))
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        divergence: tuple[float, str] | None = None
        monitor = _Monitor(self.stop + mjcf.CONTACT_ALLOWANCE, fault_rows["power_on"])
        row, next_log, next_check, checked = 0, 0, CHECK_STEPS, 0
        n = 0
        wall = time.perf_counter()
        for n in range(steps):
            step1(m, d)
            faults.apply(n)
            us = flat[sidx] - snom
            um = flat[midx] - mnom
            logging = n == next_log
            if logging:
                lq[row] = qpos
                lus[row] = us
                lum[row] = um
                lv[row] = state[:, 0]
                lo[row] = ctl.u_out
                contact_log[row] = d.ncon > 0
            seen = faults.read(us, n)
            if logging:
                lur[row] = seen
            i = ctl.step(seen)
            dead = faults.dead_mask()
            state[dead, 3] = 0.0  # a dead pair's amplifier holds 0 A
            i = np.where(dead, 0.0, i)
            force = np.where(dead, 0.0, law(um, i))
            ctrl[:6] = force
            ctrl[ma] = motor.force(xr_all[n], vr_all[n], ar_all[n], com[0], qvel[0])
            if n == next_change:
                xfrc[self.body] = changes[ci][1]
                ci += 1
                next_change = changes[ci][0] if ci < len(changes) else -1
            if logging:
                li[row] = i
                lf[row] = force
                motor_log[row] = ctrl[ma]
                row += 1
                next_log += every
            step2(m, d)
            if n == next_check:
                divergence = monitor.check(d, t_log, lum, contact_log, checked, row)
                checked, next_check = row, next_check + CHECK_STEPS
                if divergence is not None:
                    break
        else:
            divergence = monitor.check(d, t_log, lum, contact_log, checked, row)
        wall = time.perf_counter() - wall
        if divergence is not None:
            row = min(row, monitor.first_bad_row)
        done = n + 1
        return self._result(log, motor_log, contact_log, xr_all, row, every, divergence,
                            done, wall, plan, fault_rows)

    def _event_changes(self, dt: float) -> list[tuple[int, np.ndarray]]:
        """(step, xfrc row) at each start and end of a force/torque event, summed if overlapping."""
        edges: dict[int, np.ndarray] = {}
        for e in self.scenario.events:
            if e.kind not in ("force", "torque"):
                continue
            w = np.zeros(6)
            part = slice(0, 3) if e.kind == "force" else slice(3, 6)
            w[part] = e.value
            on, off = round(e.time / dt), round((e.time + e.duration) / dt)
            edges[on] = edges.get(on, np.zeros(6)) + w
            edges[off] = edges.get(off, np.zeros(6)) - w
        total = np.zeros(6)
        out = []
        for step in sorted(edges):
            total = total + edges[step]
            out.append((step, total.copy()))
        return out

    def _result(self, log: dict[str, np.ndarray], motor_log: np.ndarray,
                contact_log: np.ndarray, x_ref: np.ndarray, rows: int, every: int,
                divergence: tuple[float, str] | None, steps_done: int,
                wall: float, plan: fl.FaultPlan, fault_rows: dict[str, np.ndarray]
                ) -> RunResult:
        sc, p = self.scenario, self.params
        dt = sc.simulation.timestep
        t = np.arange(rows) * every * dt
        qpos = log["qpos"][:rows]
        quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
        position = qpos[:, :3] + p.geometry.delta * quat_to_zaxis(quat)
        pose = np.hstack([position - self.com_nominal, quat_to_rotvec(quat)])
        gap = p.channel_arrays()["gap"]
        u_m, u_s = log["u_magnet"][:rows], log["u_sensor"][:rows]
        ts = {
            "t": t, "pose": pose, "position": position, "quaternion": quat,
            "u_magnet": u_m, "u_sensor": u_s, "gap_magnet": gap - u_m, "gap_sensor": gap - u_s,
            "sensor_voltage": log["sensor_voltage"][:rows],
            "controller_output": log["controller_output"][:rows],
            "current": log["current"][:rows], "force": log["force"][:rows],
            "motor_force": motor_log[:rows], "x_reference": x_ref[::every][:rows],
            "contact": contact_log[:rows],
            "u_read": log["u_read"][:rows], "gap_read": gap - log["u_read"][:rows],
            "fault_active": fault_rows["fault_active"][:rows],
            "power_on": fault_rows["power_on"][:rows],
            "channels": np.array(CHANNELS), "pose_names": np.array(POSE),
        }
        limits = (fault_rows["low"][:rows], fault_rows["high"][:rows])
        summary = summarize(t, u_m, ts["current"], ts["contact"], limits, gap, divergence)
        end = steps_done * dt
        summary["events"] += [
            {"time_s": e.time, "kind": e.kind, "detail": e.detail or _detail(e)}
            for e in sc.events if e.time <= end
        ]
        summary["events"] += [
            {"time_s": e.time + e.duration,
             "kind": "power_restore" if e.kind == "power_loss" else "fault_cleared",
             "detail": f"{e.kind} ends" + (f" ({e.detail})" if e.detail else "")}
            for e in sc.events if e.kind in fl.FAULT_KINDS and e.duration is not None
            and e.time + e.duration <= end
        ]
        if plan.records:
            summary["faults"] = fl.summarize_faults(plan, t, u_m, ts["contact"],
                                                    ts["power_on"], dt, gap)
        summary["events"].sort(key=lambda e: e["time_s"])
        summary.update({
            "scenario": sc.name, "source": sc.source,
            "force_law": str(sc.simulation.force_law),
            "controller_rate": str(sc.simulation.controller_rate),
            "steps": steps_done, "sim_time_s": steps_done * dt, "wall_time_s": wall,
            "us_per_step": 1e6 * wall / max(steps_done, 1), "dt_s": dt,
            "log_interval_steps": every, "weight_current_A": p.weight_current,
        })
        return RunResult(summary, ts, sc, p)


def _detail(e: Any) -> str:
    if e.kind in fl.FAULT_KINDS:
        return fl.fault_event_details(e)
    from ..io.scenario import EVENT_KINDS

    return f"{e.value} {EVENT_KINDS[e.kind]} for {e.duration} s"


class _Monitor:
    """Divergence detection over the logged rows (see summary.py for the rules)."""

    def __init__(self, bound: np.ndarray, power_on: np.ndarray | None = None) -> None:
        self.bound = bound
        self.power_on = power_on  # per logged row; strikes while the power is off do not count
        self.lifted = False
        self.strikes = 0
        self.prev_contact = True
        self.first_bad_row = 1 << 62

    def check(self, d: mujoco.MjData, t: np.ndarray, u: np.ndarray, contact: np.ndarray,
              start: int, stop: int) -> tuple[float, str] | None:
        """(time s, reason) if rows start..stop (or the live state) show divergence."""
        block = u[start:stop]
        bad = ~np.isfinite(block).all(axis=1)
        if bad.any() or not np.isfinite(d.qpos).all() or \
                d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            k = start + int(np.argmax(bad)) if bad.any() else start
            self.first_bad_row = k
            return float(t[k]) if k < t.size else float(d.time), "non-finite state"
        deep = np.flatnonzero((np.abs(block) > self.bound).any(axis=1))
        if deep.size:
            return float(t[start + deep[0]]), "a magnet point passed its pad (contact failed)"
        for k in range(start, stop):
            c = bool(contact[k])
            if not c:
                self.lifted = True
            elif self.lifted and not self.prev_contact and (
                    self.power_on is None or self.power_on[k]):
                self.strikes += 1
                if self.strikes >= MAX_STRIKES:
                    return float(t[k]), f"{self.strikes} pad strikes after lift-off"
            self.prev_contact = c
        return None


def run_scenario(scenario: Scenario) -> RunResult:
    """Build a twin for `scenario`, run it, return the result."""
    return Twin(scenario).run()


def write_run(result: RunResult, out_dir: str | Path) -> Path:
    """Write summary.json and timeseries.npz into out_dir atomically (staged, then moved)."""
    out_dir = Path(out_dir)
    with staged_dir(out_dir) as tmp:
        atomic_write_json(tmp / "summary.json", result.summary)
        with open(tmp / "timeseries.npz", "wb") as handle:
            np.savez(handle, **result.timeseries)
    return out_dir


__all__ = ["RunResult", "Twin", "run_scenario", "write_run"]
