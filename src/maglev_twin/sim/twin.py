"""The MuJoCo twin: one table, its controller and electronics, and the linear motor.

MuJoCo steps the rigid body (``mujoco.mj_step(m, d, nstep)``, GIL released); inside every step
the compiled kernel (:mod:`maglev_twin.sim.kernel`) reads the sensor and magnet sites, runs the
controller and electronics, and writes the six pair forces into site actuators (gear along the
pair axis, so MuJoCo applies each at its magnet point and the moments follow from geometry)
and the motor force into its own actuator. Python runs only between blocks of
:data:`CHECK_STEPS` steps (divergence checks, noise blocks).

Logged samples are taken at the start of a step (every `log_interval` steps) and belong to
that time t: pose and displacements (the midpoint of semi-implicit Euler's positions, which
run half a step ahead), electronics states, currents and the force law at them
(:func:`maglev_twin.sim.kernel.log_state`).
"""

from __future__ import annotations

import copy
import ctypes
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ..controllers.controller import Controller
from ..io.files import atomic_write_json, staged_dir
from ..io.scenario import Scenario, load_scenario
from ..model.forces import ForceLaw, PairForces
from ..model.geometry import POSE, build_geometry
from ..model.motor import MotorController
from ..model.parameters import CHANNELS, ParameterError, Parameters
from . import faults as fl
from . import kernel as kn
from . import mjcf
from .injection import Injection
from .realisation import Realisation, realise
from .summary import MAX_STRIKES, summarize

CHECK_STEPS = 10_000
"""Physics steps between divergence checks (20 ms at the default 2 us step): a diverging run
stops within one such block. At 2000 the Python between blocks (checks, noise, the call)
cost 2 % of a levitated twin step (measured: 1.157x against 1.135x bare mj_step)."""
ROW_BYTES = 8 * (kn.N_LOG + 70) + 8
"""Memory (bytes) one logged sample costs: the kernel's log row and the time-series arrays
derived from it (pose, position, gaps, fault rows)."""
_WARNINGS = np.array([int(w) for w in (
    mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADCTRL)])
"""Indices of the MuJoCo warnings that end a run (counts in mjData.warning)."""
_WARNING_TEXT = (
    "MuJoCo found a non-finite or huge acceleration (and reset the state)",
    "MuJoCo found a non-finite or huge position (and reset the state)",
    "MuJoCo found a non-finite or huge velocity (and reset the state)",
    f"a force beyond MuJoCo's limit of {mujoco.mjMAXVAL:g} N (MuJoCo zeroed every control)")
"""What each of _WARNINGS means for the run (a divergence reason)."""


@dataclass
class RunResult:
    """A finished run: summary (JSON-ready dict), time series (arrays), its inputs (and the
    test-voltage injection, if any)."""

    summary: dict[str, Any]
    timeseries: dict[str, np.ndarray]
    scenario: Scenario
    params: Parameters
    injection: Injection | None = None


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of rotation vector r (rad)."""
    angle = float(np.linalg.norm(r))
    if angle == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(r) / angle])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) (rad) of unit quaternions q (n, 4) (w, x, y, z). Component by
    component: numpy's norm along the rows of a (n, 4) column slice costs 2.5x as much."""
    sign = np.where(q[:, 0] < 0, -1.0, 1.0)
    x, y, z = q[:, 1] * sign, q[:, 2] * sign, q[:, 3] * sign
    s = np.sqrt(x * x + y * y + z * z)
    angle = 2.0 * np.arctan2(s, q[:, 0] * sign)
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return np.column_stack([x * scale, y * scale, z * scale])


def unit_quaternions(q: np.ndarray) -> np.ndarray:
    """q (n, 4) scaled to unit length, row by row."""
    w, x, y, z = q.T
    return q / np.sqrt(w * w + x * x + y * y + z * z)[:, None]


def quat_to_zaxis(q: np.ndarray) -> np.ndarray:
    """Third column of the rotation matrix (n, 3) of quaternions q (n, 4)."""
    w, x, y, z = q.T
    return np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def memory_estimate(scenario: Scenario) -> int:
    """Bytes a run of `scenario` keeps: its logged samples (the only per-step cost)."""
    sim = scenario.simulation
    rows = (sim.steps + sim.log_interval - 1) // sim.log_interval
    return rows * ROW_BYTES


def physical_memory() -> int | None:
    """This machine's physical memory (bytes), or None where the system does not say."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def check_memory(scenario: Scenario, where: str | None = None) -> None:
    """Refuse (one ParameterError line, naming `where` or the scenario's file) a run that
    would keep more samples than simulation.memory_limit_mb."""
    sim = scenario.simulation
    need = memory_estimate(scenario)
    ram = physical_memory()
    if ram is not None and need > ram / 2:
        raise ParameterError(
            f"{where or scenario.source}: simulation.memory_limit_mb: this run would keep "
            f"{need / 2**20:.0f} MB of samples, more than half of this machine's memory "
            f"({ram / 2**20:.0f} MB; its summary and files need room beside them): raise "
            f"simulation.log_interval or shorten simulation.duration")
    if need > sim.memory_limit_mb * 2**20:
        raise ParameterError(
            f"{where or scenario.source}: simulation.memory_limit_mb: this run would keep "
            f"{need / 2**20:.0f} MB of samples, over the memory limit of "
            f"{sim.memory_limit_mb:g} MB (raise simulation.log_interval, shorten "
            f"simulation.duration, or raise simulation.memory_limit_mb)")


class Twin:
    """One simulated table: MjModel/MjData, controller, electronics and motor of a scenario."""

    def __init__(self, scenario: Scenario, model: mujoco.MjModel | None = None,
                 injection: Injection | None = None) -> None:
        """`model`: a prebuilt mjcf.build_model of the same parameters and timestep (runs
        one after another may share it; twins stepping at once only with `contact_gate` off
        in all, as a run switches the model's collision stage: `run` refuses otherwise);
        built here if None. `injection`: a test voltage at one sensor output (sensitivity
        measurement), none if None."""
        self.scenario = scenario
        self.injection = injection
        self.contact_gate = True
        """Skip MuJoCo's collision stage on steps no skid can reach a pad in (the same
        result; False: collide every step, as bare MuJoCo does). Either way a run steps with
        the model's disableflags less the gate's bits (contacts on: the pads are part of the
        twin) and leaves the model so."""
        sim = scenario.simulation
        p = self.params = scenario.params
        self.controller: Controller = scenario.controller
        self.model = mjcf.build_model(p, sim.timestep) if model is None else model
        self._pristine: mujoco.MjModel | None = None
        if any(e.kind == "payload" for e in scenario.events):
            # payload events change the model mid-run: never share it, keep the original
            self._pristine = copy.deepcopy(self.model)
            self.model = copy.deepcopy(self.model)
        self.data = mujoco.MjData(self.model)
        self.geometry = build_geometry(p)
        self.forces = PairForces.from_parameters(p, sim.force_law)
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
        self.magnet_index = np.array(site) * 3 + axis
        self.sensor_index = np.array(sens) * 3 + axis
        self.com_nominal = np.array([0.0, 0.0, mjcf.STATOR_HEIGHT + p.geometry.delta])
        self.set_pose(np.zeros(6))
        mujoco.mj_kinematics(m, self.data)
        flat = self.data.site_xpos.reshape(-1)
        self.magnet_nominal = flat[self.magnet_index].copy()
        self.sensor_nominal = flat[self.sensor_index].copy()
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
        initial = self.scenario.initial
        return mjcf.start_pose(self.params, initial.pose, initial.on_pads)

    def reset(self) -> None:
        """The initial state: table at its initial pose, at rest."""
        if self._pristine is not None:
            fl.copy_fields(self.model, self._pristine, self._payload_fields())
        mujoco.mj_resetData(self.model, self.data)
        self.set_pose(self.initial_pose())
        mujoco.mj_kinematics(self.model, self.data)

    def _payload_fields(self) -> list[str]:
        if not hasattr(self, "_pfields"):
            self._pfields = self.schedule(1).fields
        return self._pfields

    def schedule(self, steps: int) -> fl.FaultSchedule:
        """The scenario's fault schedule over `steps` physics steps."""
        base = self._pristine if self._pristine is not None else self.model
        return fl.build_schedule(self.scenario.events, self.params,
                                 self.scenario.simulation.timestep, steps, base, self.body)

    def sensor_displacement(self) -> np.ndarray:
        """u (m) of each sensor point along its pair axis, from site positions."""
        return self.data.site_xpos.reshape(-1)[self.sensor_index] - self.sensor_nominal

    def magnet_displacement(self) -> np.ndarray:
        """u (m) of each magnet point along its pair axis, from site positions."""
        return self.data.site_xpos.reshape(-1)[self.magnet_index] - self.magnet_nominal

    def realisation(self, amp_variants: list[np.ndarray] | None = None) -> Realisation:
        """The controller and electronics as this twin steps them (its timestep)."""
        return realise(self.params, self.controller, self.scenario.simulation.timestep,
                       amp_variants, inject=self.injection is not None)

    def run(self, on_steps: Callable[[int], None] | None = None) -> RunResult:
        """Step the scenario to its end (or to divergence) and summarise it. on_steps(k): called
        after each block of (at most CHECK_STEPS + 1) physics steps with the block's k, the
        last one included (progress). The run starts from the twin's MjData as it is: the
        initial state after construction or reset(), else where the last run ended.
        RuntimeError if another twin is stepping this twin's model and either has
        `contact_gate` on."""
        check_memory(self.scenario)
        with kn.claimed(self.model, self.data, self.contact_gate):
            return self._run(on_steps)

    def _run(self, on_steps: Callable[[int], None] | None) -> RunResult:
        sim = self.scenario.simulation
        steps, every = sim.steps, sim.log_interval
        rows = (steps + every - 1) // every
        sched = self.schedule(steps)
        arrays = self._arrays = StepArrays(self, sched, rows)
        fault_rows = sched.rows(np.arange(rows) * every)  # the fault state at each log row
        monitor = _Monitor(self.stop + mjcf.CONTACT_ALLOWANCE, fault_rows["power_on"])
        t_log = np.arange(rows) * every * sim.timestep
        u_log = arrays.log[:, kn.L_UM:kn.L_UM + 6]
        contact = arrays.contact.view(bool)
        divergence: tuple[float, str] | None = None
        checked, done = 0, 0
        m, d = self.model, self.data
        kn.compile_callback()  # once per process; wall_time_s times the stepping alone
        wall = time.perf_counter()
        m.opt.disableflags = int(arrays.run[0]["base_flags"])  # contacts on, as in the MJCF
        try:
            with kn.Installed(d, arrays.run):
                block = CHECK_STEPS + 1  # checks after steps CHECK_STEPS, 2 CHECK_STEPS, ...
                while done < steps:
                    k = min(block, steps - done)
                    arrays.fill_noise(done, k)
                    mujoco.mj_step(m, d, nstep=k)
                    n = int(arrays.run[0]["n"])
                    k, done = n - done, n
                    block = CHECK_STEPS
                    row = int(arrays.run[0]["row"])
                    divergence = monitor.check(d, t_log, arrays.log, u_log, contact, checked,
                                               row)
                    checked = row
                    if on_steps is not None:
                        on_steps(k)
                    if divergence is not None:
                        break
        finally:
            m.opt.disableflags = int(arrays.run[0]["base_flags"])  # the gate's switch undone
        wall = time.perf_counter() - wall
        row = int(arrays.run[0]["row"])
        if divergence is not None:
            row = min(row, monitor.first_bad_row)
        return self._result(arrays, row, divergence, done, wall, sched,
                            {k: v[:row] for k, v in fault_rows.items()})

    def electronics_state(self) -> dict[str, float]:
        """The electronics and controller states (V, A, V s) after the last run, by name
        (``<ch>.sensor_v``, ``<ch>.current``, the controller's state labels)."""
        arrays = self._arrays
        z = arrays.analog_states()
        out: dict[str, float] = {}
        ctl = self.controller
        for b, s in enumerate(arrays.real.systems):
            for j, k in enumerate(s.channels):
                out[f"{CHANNELS[k]}.sensor_v"] = float(z[b, s.vs[j]])
                out[f"{CHANNELS[k]}.current"] = float(z[b, s.cur[j]])
            if not arrays.real.sample_steps:
                labels = ctl.blocks[b].state_labels
                out.update(zip(labels, map(float, z[b, s.ctrl]), strict=True))
        if arrays.real.sample_steps:
            for b, blk in enumerate(ctl.blocks):
                labels = blk.state_labels
                out.update(zip(labels, map(float, arrays.xd[b, :len(labels)]), strict=True))
        return out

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

    def _result(self, arrays: StepArrays, rows: int, divergence: tuple[float, str] | None,
                steps_done: int, wall: float, sched: fl.FaultSchedule,
                fault_rows: dict[str, np.ndarray]) -> RunResult:
        sc, p = self.scenario, self.params
        dt, every = sc.simulation.timestep, sc.simulation.log_interval
        t = np.arange(rows) * every * dt
        log = {name: arrays.log[:rows, c:c + w] for name, c, w in kn.LOG_FIELDS}
        qpos = log["qpos"]
        quat = unit_quaternions(qpos[:, 3:7])
        position = qpos[:, :3] + p.geometry.delta * quat_to_zaxis(quat)
        pose = np.hstack([position - self.com_nominal, quat_to_rotvec(quat)])
        gap = p.channel_arrays()["gap"]
        u_m, u_s = log["u_magnet"], log["u_sensor"]
        ts = {
            "t": t, "pose": pose, "position": position, "quaternion": quat,
            "u_magnet": u_m, "u_sensor": u_s, "gap_magnet": gap - u_m, "gap_sensor": gap - u_s,
            "sensor_voltage": log["sensor_voltage"],
            "controller_output": log["controller_output"],
            "current": log["current"], "force": log["force"],
            "motor_force": log["motor_force"][:, 0], "x_reference": log["x_reference"][:, 0],
            "contact": arrays.contact[:rows].astype(bool),
            "u_read": log["u_read"], "gap_read": gap - log["u_read"],
            "fault_active": fault_rows["fault_active"], "power_on": fault_rows["power_on"],
            "channels": np.array(CHANNELS), "pose_names": np.array(POSE),
        }
        summary = summarize(t, u_m, ts["current"], ts["contact"],
                            (fault_rows["low"], fault_rows["high"]), gap, divergence)

        def reached(time_s: float) -> bool:  # acted at a step this run took
            return round(time_s / dt) < steps_done

        summary["events"] += [
            {"time_s": e.time, "kind": e.kind, "detail": e.detail or _detail(e)}
            for e in sc.events if reached(e.time)
        ]
        restores = {round(e.time / dt) for e in sc.events if e.kind == "power_restore"}
        own_events = [e for e in sc.events if e.kind in fl.FAULT_KINDS]  # the records' order
        summary["events"] += [  # a loss a power_restore ends has that event's entry already
            _end_entry(rec, _still_in_force(rec, own, sched, sc.events, dt))
            for rec, own in zip(sched.records, own_events, strict=True)
            if rec["kind"] != "power_restore"
            and reached(rec["time_s"]) and rec["end_s"] is not None and reached(rec["end_s"])
            and not (rec["kind"] == "power_loss" and round(rec["end_s"] / dt) in restores)]
        if sched.records:
            records = fl.summarize_faults(sched, t, u_m, ts["contact"], ts["power_on"], dt, gap)
            summary["faults"] = [rec for rec in records if reached(rec["time_s"])]
            later = [{"kind": rec["kind"], "time_s": rec["time_s"], "channels": rec["channels"]}
                     for rec in records if not reached(rec["time_s"])]
            if later:  # scheduled at or after the run's end: they never acted
                summary["faults_not_reached"] = later
        summary["events"].sort(key=lambda e: e["time_s"])
        ctl = self.controller
        summary.update({
            "scenario": sc.name, "source": sc.source,
            "force_law": str(sc.simulation.force_law),
            "controller": ctl.kind,
            "controller_rate": "digital" if ctl.digital else "continuous",
            "steps": steps_done, "sim_time_s": steps_done * dt, "wall_time_s": wall,
            "us_per_step": 1e6 * wall / max(steps_done, 1), "dt_s": dt,
            "log_interval_steps": every, "weight_current_A": p.weight_current,
            "clamped_channel_steps": int(arrays.run[0]["clamped"]),
        })
        if self.injection is not None:
            ts["injection"] = self.injection.values(np.arange(rows) * every, dt)
        return RunResult(summary, ts, sc, p, self.injection)


class StepArrays:
    """The arrays of one run that the kernel reads and writes, and its RUN record."""

    def __init__(self, twin: Twin, sched: fl.FaultSchedule, rows: int) -> None:
        m, d = twin.model, twin.data
        real = self.real = twin.realisation(sched.amp_variants)
        self.sched = sched
        self.channels = self._channel_record(twin)
        self.tiles = kn.step_tiles(real.step_rows())
        self.z = np.zeros((real.ad.shape[1], self.tiles.width))
        self.z_alt = np.zeros_like(self.z)
        self.xd = np.zeros(real.cad.shape[:2])
        self.xd_new = np.zeros_like(self.xd)
        self.de = np.zeros(real.cdd.shape[2])
        self._settle(twin, real)
        self.int_prev = np.zeros(max(len(real.int_at), 1))
        self._fault_records(sched)
        changes = twin._event_changes(twin.scenario.simulation.timestep)
        self.ev_step = np.array([c[0] for c in changes] or [-1], dtype=np.int64)
        self.ev_value = np.array([c[1] for c in changes] or [np.zeros(6)], dtype=float)
        self.log = np.zeros((max(rows, 1), kn.N_LOG))
        self.contact = np.zeros(max(rows, 1), dtype=np.uint8)
        self.noise = np.zeros((CHECK_STEPS + 1, len(CHANNELS)))
        inj = twin.injection
        self.inj_noise = np.ascontiguousarray(
            inj.noise if inj is not None and inj.noise is not None else np.zeros(1), float)
        self._payload(m, sched)
        flags_at = kn.disableflags_address(m) if twin.contact_gate else None
        self.flags = (np.zeros(1, np.int32) if flags_at is None else
                      np.ctypeslib.as_array((ctypes.c_int32 * 1).from_address(flags_at)))
        self.qprev = d.qpos.copy()
        self.run = np.zeros(1, kn.RUN)
        self._bind(d)
        self._size(twin, rows, len(changes), gate=flags_at is not None)

    def _channel_record(self, twin: Twin) -> np.ndarray:
        """The kernel's CHANNEL record: each channel's site indices, nominal points, pad stop,
        force-law constants and its sensor and magnet points' displacements now."""
        ch = np.zeros(len(CHANNELS), kn.CHANNEL)
        consts = twin.params.channel_arrays()
        ch["sen_index"], ch["mag_index"] = twin.sensor_index, twin.magnet_index
        ch["sen_nominal"], ch["mag_nominal"] = twin.sensor_nominal, twin.magnet_nominal
        ch["stop"], ch["gap"] = twin.stop, consts["gap"]
        ch["ks"], ch["ki"], ch["i_weight"] = consts["ks"], consts["ki"], consts["i_weight"]
        ch["hold_event"] = -1
        ch["us_prev"], ch["um_prev"] = twin.sensor_displacement(), twin.magnet_displacement()
        return ch

    def _fault_records(self, sched: fl.FaultSchedule) -> None:
        """The kernel's FAULT_STATE (per schedule segment) and FAULT_CHANNEL (per segment and
        channel) records, and the held sensor readings' slots."""
        nf = len(sched.steps)
        self.fault_state = np.zeros(nf, kn.FAULT_STATE)
        self.fault_state["step"] = sched.steps
        self.fault_state["power_on"] = sched.power_on
        self.fault_state["amp_variant"] = sched.amp_variant
        fc = self.fault_channel = np.zeros((nf, len(CHANNELS)), kn.FAULT_CHANNEL)
        fc["s_mode"], fc["s_value"] = sched.sensor_mode, sched.sensor_value
        fc["s_bias"], fc["hold_event"] = sched.sensor_bias, sched.hold_event
        fc["dead"], fc["low"], fc["high"] = sched.dead, sched.low, sched.high
        self.held = np.full(max(sched.n_hold_events, 1), np.nan)

    def _bind(self, d: mujoco.MjData) -> None:
        """Store every array's address in the RUN record (the kernel's `a_<name>` fields)."""
        real, tiles = self.real, self.tiles
        arrays = {
            "site": d.site_xpos, "ctrl": d.ctrl, "qpos": d.qpos, "qprev": self.qprev,
            "qvel": d.qvel, "xipos": d.xipos, "xfrc": d.xfrc_applied, "flags": self.flags,
            "channels": self.channels, "coef": tiles.coef, "col_index": tiles.index,
            "col_count": tiles.count, "ux": real.ux, "nx": real.nx, "nw": real.nw,
            "no": real.no, "w_index": real.w_index, "out_channel": real.out_channel,
            "z": self.z, "z_alt": self.z_alt, "cad": real.cad, "cbd": real.cbd,
            "ccd": real.ccd, "cdd": real.cdd, "dx": real.dx, "dn": real.dn,
            "d_channel": real.d_channel, "xd": self.xd, "xd_new": self.xd_new, "de": self.de,
            "int_at": real.int_at if len(real.int_at) else np.zeros((1, 2), np.int64),
            "int_weight": real.int_weight if len(real.int_at) else np.zeros((1, 6)),
            "int_prev": self.int_prev, "fault_state": self.fault_state,
            "fault_channel": self.fault_channel, "ev_step": self.ev_step,
            "ev_value": self.ev_value, "held": self.held, "log": self.log,
            "contact": self.contact, "noise": self.noise,
            "vs_at": real.vs_at, "cur_at": real.cur_at, "p_step": self.p_step,
            "p_addr": self.p_addr, "p_value": self.p_value, "inj_noise": self.inj_noise,
        }
        self._keep = arrays  # the kernel holds raw addresses: keep every array alive
        r = self.run[0]
        for name, arr in arrays.items():
            if not arr.flags.c_contiguous:
                raise RuntimeError(f"kernel array {name} is not contiguous")
            r[f"a_{name}"] = arr.ctypes.data

    def _size(self, twin: Twin, rows: int, n_events: int, gate: bool) -> None:
        """The RUN record's sizes and constants: steps and logging, the blocks' shapes, the
        force law, motor and move, the injection and the collision gate's bits and bounds."""
        m, real, tiles, sched = twin.model, self.real, self.tiles, self.sched
        sim = twin.scenario.simulation
        law, mot, mv = twin.forces, twin.motor, twin.trajectory
        sizes = {
            "steps": sim.steps, "rows": max(rows, 1), "every": sim.log_interval,
            "sample_steps": real.sample_steps, "delay": int(twin.controller.delay),
            "law": 0 if law.law is ForceLaw.LINEAR else 1, "body": twin.body,
            "motor_actuator": twin.motor_actuator, "nsite": m.nsite, "nu": m.nu, "nq": m.nq,
            "nv": m.nv, "nbody": m.nbody, "nb": real.ad.shape[1], "width": tiles.width,
            "tiles": tiles.coef.shape[2], "ncols": tiles.coef.shape[3],
            "nxmax": real.ad.shape[2], "nwmax": real.bd.shape[3], "nomax": real.mx.shape[2],
            "nvariant": real.ad.shape[0], "nd": real.cad.shape[0], "dxmax": real.cad.shape[1],
            "dnmax": real.cbd.shape[2], "ni": len(real.int_at),
            "int_digital": int(real.int_digital),
            "n_faults": len(sched.steps), "n_events": n_events, "n_held": len(self.held),
            "power_on": 1, "n_payload": len(sched.payload_steps),
            "n_pfields": len(sched.fields), "p_total": self.p_value.shape[1],
            "n_pvariants": self.p_value.shape[0],
            "dt": sim.timestep, "bias": law.bias, "k": law.k, "motor_mass": mot.mass,
            "motor_kp": mot.kp, "motor_kd": mot.kd, "motor_limit": mot.force_limit,
            "move_distance": mv.distance, "move_accel_time": mv.accel_time,
            "move_cruise_time": mv.cruise_time, "move_amax": mv.amax, "move_start": mv.start,
            "output_limit": twin.controller.output_limit,  # inf: none (an overflow shows)
            **self._injection(twin.injection),
            "gate": kn.gate_bits(m) if gate else 0, "base_flags": kn.base_flags(m),
            **self._gate_bounds(twin, [m, *sched.variants]),
        }
        r = self.run[0]
        for key, value in sizes.items():
            r[key] = value

    def analog_states(self) -> np.ndarray:
        """The analog blocks' current vectors [states; inputs; padding] (nb, step width): the
        kernel steps from z into z_alt on even steps and back on odd ones."""
        return self.z if int(self.run[0]["n"]) % 2 == 0 else self.z_alt

    @staticmethod
    def _gate_bounds(twin: Twin, models: Sequence[mujoco.MjModel]) -> dict[str, float]:
        """The collision gate's mass and lever bounds over the run's model variants (the
        payloads change the table's mass, inertia and CoM; the sites and skids stay)."""
        m, b = twin.model, twin.body
        skids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in mjcf.SKIDS]
        sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
                 for n in (*mjcf.MAGNET_SITES, mjcf.MOTOR_SITE)]
        com = np.array([v.body_ipos[b] for v in models])
        inertia = np.array([v.body_inertia[b] for v in models])
        lever = np.linalg.norm(m.site_pos[sites][None, :, :] - com[:, None, :], axis=2)
        return {"inv_mass": 1.0 / min(float(v.body_mass[b]) for v in models),
                "gravity": float(np.linalg.norm(m.opt.gravity)),
                "inv_inertia": 1.0 / float(inertia.min()), "inertia_max": float(inertia.max()),
                "arm": float(np.linalg.norm(m.geom_pos[skids], axis=1).max()),
                "com_arm": float(np.linalg.norm(com, axis=1).max()),
                "torque_arm": float(lever.max())}

    @staticmethod
    def _injection(inj: Injection | None) -> dict[str, float]:
        """The RUN fields of an injection (channel -1: none)."""
        if inj is None:
            return {"inj_channel": -1}
        return {"inj_channel": inj.channel, "inj_start": inj.start,
                "inj_hold": inj.hold_steps,
                "inj_rows": 0 if inj.noise is None else inj.noise.size,
                "inj_amplitude": inj.amplitude, "inj_omega": 2 * np.pi * inj.frequency_hz,
                "inj_offset": inj.offset}

    def _settle(self, twin: Twin, real: Realisation) -> None:
        """Sensors settled to their initial readings (the gaps, plus each sensor's own offset:
        a machine property present before the start), controller states at rest, currents
        0 A."""
        e = twin.params.electronics
        vs = e.sensor_gains * (twin.sensor_displacement() + e.sensor_offsets)
        for b, s in enumerate(real.systems):
            for j, k in enumerate(s.channels):
                self.z[b, s.vs[j]] = vs[k]
        ctl = twin.controller
        if real.sample_steps:
            for b, blk in enumerate(ctl.discretised().blocks):
                x = blk.settled_state(-vs[list(blk.channels)])
                self.xd[b, :x.size] = x
            return
        for b, (blk, s) in enumerate(zip(ctl.blocks, real.systems, strict=True)):
            self.z[b, s.ctrl] = blk.settled_state(-vs[list(blk.channels)])

    def _payload(self, m: mujoco.MjModel, sched: fl.FaultSchedule) -> None:
        """Payload model patches: (step, variant), field addresses and the variants' bytes."""
        self.p_step = np.array(sched.payload_steps or [(-1, 0)], dtype=np.int64).reshape(-1, 2)
        addr, blocks, off = [], [], 0
        for name in sched.fields:
            live = getattr(m, name)
            if not live.flags.c_contiguous:
                raise RuntimeError(f"model field {name} is not contiguous")
            addr.append((live.ctypes.data, live.nbytes, off))
            off += live.nbytes
        for v in sched.variants:
            blocks.append(np.concatenate([np.frombuffer(np.ascontiguousarray(getattr(v, name))
                                                        .tobytes(), dtype=np.uint8)
                                          for name in sched.fields] or [np.zeros(0, np.uint8)]))
        self.p_addr = np.array(addr or [(0, 0, 0)], dtype=np.int64).reshape(-1, 3)
        self.p_value = np.ascontiguousarray(np.stack(blocks) if blocks else
                                            np.zeros((1, 1), np.uint8))

    def fill_noise(self, start: int, count: int) -> None:
        """Put the sensor noise of steps start..start+count-1 into the kernel's buffer."""
        r = self.run[0]
        if not self.sched.noise_events:
            r["noise_rows"] = 0
            return
        self.noise[:count] = self.sched.noise_block(start, start + count)
        r["noise_start"], r["noise_rows"] = start, count


def _end_entry(rec: dict[str, Any], still_in_force: bool) -> dict[str, Any]:
    """The events-list entry at the end of fault record `rec`: a power_restore or a
    fault_cleared, or, when overlapping events of its kind keep its effect (the power still
    off, the channel still faulted, though a gain or a limit may change there), a
    fault_ends that says so."""
    if not still_in_force:
        kind = "power_restore" if rec["kind"] == "power_loss" else "fault_cleared"
        return {"time_s": rec["end_s"], "kind": kind, "detail": f"{rec['kind']} ends"}
    keeps = ("the power stays off (another loss)" if rec["kind"] == "power_loss"
             else f"another {rec['kind']} still in force")
    return {"time_s": rec["end_s"], "kind": "fault_ends",
            "detail": f"{rec['kind']} ends; {keeps}"}


def _still_in_force(rec: dict[str, Any], own: Any, sched: fl.FaultSchedule,
                    events: Sequence[Any], dt: float) -> bool:
    """True if, at the end of fault record `rec` (of event `own`), overlapping events keep its
    effect: the power still off (a power_loss), or another event of its kind active on its
    channels (on the table, for a payload)."""
    step = round(rec["end_s"] / dt)
    if rec["kind"] == "power_loss":
        return not sched.power_on[sched.index_at(np.array([step]))[0]]
    chans = set(own.channels)
    for e in events:
        if e is own or e.kind != rec["kind"]:
            continue
        on = round(e.time / dt)
        off = None if e.duration is None else round((e.time + e.duration) / dt)
        overlaps = chans & set(e.channels) or not chans  # a payload: no channels, one table
        if on <= step and (off is None or step < off) and overlaps:
            return True
    return False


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
        self.strikes = 0
        self.prev_contact = True
        self.first_bad_row = 1 << 62

    def check(self, d: mujoco.MjData, t: np.ndarray, log: np.ndarray, u: np.ndarray,
              contact: np.ndarray, start: int, stop: int) -> tuple[float, str] | None:
        """(time s, reason) if logged rows start..stop (any column) or the live state show
        divergence; u are the magnet displacement columns of the log. A non-finite row, or a
        MuJoCo warning (dated by the first row with a force MuJoCo rejects, or past the pads),
        also ends the kept rows there (`first_bad_row`); a warning no logged row dates ends
        them at the block's first row, and is reported at its time, with the time now."""
        block = u[start:stop]
        rows = log[start:stop]
        # the quick tests first: a finite sum of contiguous rows has no non-finite entry, and
        # numpy tests a column slice one column at a time faster than across its rows (the
        # exact test only where some entry is not within its bound: past it, or NaN)
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite rows may overflow
            total = rows.sum()
        bad = np.zeros(0, bool) if np.isfinite(total) else ~np.isfinite(rows).all(axis=1)
        bound = np.broadcast_to(self.bound, block.shape[1:])
        past = (np.zeros(0, bool) if all((np.abs(block[:, k]) <= bound[k]).all()
                                         for k in range(bound.size))
                else (np.abs(block) > bound).any(axis=1))
        found = []
        if bad.any():
            found.append((start + int(np.argmax(bad)), "non-finite state"))
        warned = d.warning.number[_WARNINGS] > 0
        if warned.any() or not np.isfinite(d.qpos).all():
            ctrl = np.abs(rows[:, kn.L_F:kn.L_MOTOR + 1]) > mujoco.mjMAXVAL  # pairs and motor
            first = np.flatnonzero(ctrl.any(axis=1) | (past if past.size else False))
            reason = "; ".join(text for text, w in zip(_WARNING_TEXT, warned, strict=True)
                               if w) or "non-finite state"
            if first.size:
                found.append((start + int(first[0]), reason))
            else:  # somewhere in this block: keep none of its rows (a reset state's, maybe)
                found.append((start, f"{reason}, between {1e3 * t[min(start, t.size - 1)]:.4g}"
                                     f" and {1e3 * d.time:.4g} ms (no logged row dates it)"))
        if found:
            k, reason = min(found)
            self.first_bad_row = max(k, 1)  # row 0 is the initial state, always finite
            return float(t[min(k, t.size - 1)]), reason
        if past.any():
            return (float(t[start + int(np.argmax(past))]),
                    "a magnet point passed its pad (contact failed)")
        if stop <= start:
            return None
        # a strike: contact after a row without it (so the table had lifted), power on
        c = contact[start:stop]
        strike = c & ~np.concatenate([[self.prev_contact], c[:-1]])
        if self.power_on is not None:
            strike &= self.power_on[start:stop].astype(bool)
        self.prev_contact = bool(c[-1])
        hits = np.flatnonzero(strike)
        if self.strikes + hits.size >= MAX_STRIKES:
            k = start + int(hits[MAX_STRIKES - self.strikes - 1])
            return float(t[k]), f"{MAX_STRIKES} pad strikes after lift-off"
        self.strikes += hits.size
        return None


def run_scenario(scenario: Scenario | str | Path,
                 on_steps: Callable[[int], None] | None = None) -> RunResult:
    """Build a twin for `scenario` (a Scenario, or a scenario TOML's path), run it, return the
    result. on_steps: as for Twin.run."""
    if isinstance(scenario, str | Path):
        scenario = load_scenario(scenario)
    return Twin(scenario).run(on_steps)


def write_run(result: RunResult, out_dir: str | Path) -> Path:
    """Write summary.json and timeseries.npz into out_dir atomically (staged, then moved)."""
    out_dir = Path(out_dir)
    with staged_dir(out_dir) as tmp:
        atomic_write_json(tmp / "summary.json", result.summary)
        with open(tmp / "timeseries.npz", "wb") as handle:
            np.savez(handle, **result.timeseries)
    return out_dir


__all__ = ["RunResult", "Twin", "check_memory", "memory_estimate", "run_scenario", "write_run"]
