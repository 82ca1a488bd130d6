"""The compiled step kernel and its callback plumbing, on real MuJoCo."""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import itertools
from pathlib import Path

import mujoco
import numpy as np
import pytest

from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import ParameterError
from maglev_twin.sim import kernel as kn
from maglev_twin.sim import mjcf
from maglev_twin.sim.twin import ROW_BYTES, StepArrays, Twin, memory_estimate, run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_contact_from_pad_distances_is_mujocos_contact() -> None:
    """The kernel's contact test (a magnet point at +-stop along its axis) against MuJoCo's
    own collision (d.ncon) over random poses across every pad, both sides of contact."""
    tw = Twin(load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.001))
    m, d = tw.model, tw.data
    stop = tw.stop
    rng = np.random.default_rng(3)
    agree = both = 0
    for _ in range(400):
        pose = np.zeros(6)
        pose[1:3] = rng.uniform(-1.05, 1.05, 2) * stop[[4, 0]]
        pose[3:] = rng.uniform(-1, 1, 3) * 3e-3
        tw.set_pose(pose)
        mujoco.mj_forward(m, d)
        u = tw.magnet_displacement()
        touching = bool(np.any((u >= stop) | (u <= -stop)))
        agree += touching == (d.ncon > 0)
        both += touching
    assert agree == 400
    assert 50 < both < 350  # the sample covers both sides of contact


def test_callback_is_removed_after_a_run_and_ignores_other_data() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.002)
    run_scenario(sc)
    assert mujoco.get_mjcb_control() is None
    kn.compile_callback()
    tw = Twin(sc)
    mujoco.set_mjcb_control(kn._compiled.ctypes)  # installed, but tw.data is not registered
    try:
        ctrl = tw.data.ctrl.copy()
        mujoco.mj_step(tw.model, tw.data, nstep=10)
        np.testing.assert_array_equal(tw.data.ctrl, ctrl)
    finally:
        mujoco.set_mjcb_control(None)


def test_run_refuses_to_overwrite_a_foreign_callback() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.002)
    kn.compile_callback()
    mujoco.set_mjcb_control(kn._compiled.ctypes)
    try:
        with pytest.raises(RuntimeError, match="another mjcb_control"):
            run_scenario(sc)
    finally:
        mujoco.set_mjcb_control(None)


def test_memory_scales_with_logged_samples_and_is_refused_over_the_limit() -> None:
    sc = load_scenario(SCENARIOS / "liftoff.toml", ["simulation.log_interval=1000000"],
                       duration=400.0)
    assert memory_estimate(sc) < 2**20  # 200 samples of a 2e8-step run
    big = load_scenario(SCENARIOS / "liftoff.toml", ["simulation.log_interval=1"],
                        duration=20.0)
    assert memory_estimate(big) > 1e9
    with pytest.raises(ParameterError, match=r"memory limit of 2048 MB"):
        Twin(big).run()
    small = load_scenario(SCENARIOS / "liftoff.toml", ["simulation.memory_limit_mb=1"],
                          duration=0.02)
    with pytest.raises(ParameterError, match=r"simulation\.memory_limit_mb"):
        Twin(small).run()


def test_a_memory_limit_past_half_the_machine_is_refused_before_the_run() -> None:
    """memory_limit_mb may be set up to 1e7 MB; a run that would keep more than half of the
    machine's physical memory is refused anyway (it was a MemoryError or the OOM killer)."""
    from maglev_twin.sim.twin import check_memory, physical_memory

    ram = physical_memory()
    assert ram is not None and ram > 2**30
    duration = min(1e4, 1.5 * ram / 2 / ROW_BYTES * 2e-6)  # 1.5x half the RAM, logged each step
    sc = load_scenario(SCENARIOS / "liftoff.toml", ["simulation.log_interval=1",
                                                    "simulation.memory_limit_mb=1e7"],
                       duration=duration)
    assert ram / 2 < memory_estimate(sc) < 1e7 * 2**20
    with pytest.raises(ParameterError, match=r"more than half of this machine's memory"):
        check_memory(sc)


def test_largest_allowed_loads_and_gains_end_with_a_verdict_and_finite_logs() -> None:
    """The top of every range at once (1e4 N for the whole run, K_p 1e4, K_d 10 s): the run
    ends with a verdict, and nothing logged is NaN or inf."""
    sc = load_scenario(SCENARIOS / "liftoff_B.toml",
                       ['events=[{time=0.001,kind="force",value=[1e4,-1e4,1e4],duration=1.0}]',
                        "parameters.control.vertical.kp=1e4",
                        "parameters.control.vertical.kd=10"], duration=0.01)
    r = run_scenario(sc)
    assert r.summary["verdict"] in ("unstable", "touchdown", "saturated")
    assert all(np.isfinite(v).all() for v in r.timeseries.values() if v.dtype.kind == "f")


def test_record_layouts_are_the_kernels() -> None:
    """The Python side fills the same record fields the kernel reads (a renamed field fails)."""
    for name in kn._ADDRESSES:
        assert f"a_{name}" in kn.RUN.names
    assert set(kn.FAULT_CHANNEL.names) <= set(kn.CHANNEL.names)
    assert max(c + w for _, c, w in kn.LOG_FIELDS) == kn.N_LOG
    assert mjcf.CONTACT_ALLOWANCE > 0


def test_processes_take_turns_to_compile_the_kernel():
    """The kernel's file lock: while one process holds its compile turn, another waits for it
    (so that on a fresh install one compiles and the others load the cache)."""
    import os
    import time

    from maglev_twin.sim.kernel import _compile_turn

    ready_r, ready_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child holds the turn for 0.5 s
        try:
            with _compile_turn():
                os.write(ready_w, b"1")
                time.sleep(0.5)
        finally:
            os._exit(0)
    os.read(ready_r, 1)
    start = time.perf_counter()
    with _compile_turn():
        waited = time.perf_counter() - start
    os.waitpid(pid, 0)
    os.close(ready_r)
    os.close(ready_w)
    assert 0.4 < waited < 5.0


def test_mujoco_timers_stand_still_while_twins_step_and_come_back_after() -> None:
    """The bindings time every stage of mj_step with clock_gettime (13 % of a levitated step
    here): while twins step, that clock stands still; after the run the bindings' clock is
    back; a user's own mjcb_time is never replaced."""
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", duration=0.002)
    stepped = Twin(sc)
    steps = stepped.run().summary["steps"]
    timer = stepped.data.timer[mujoco.mjtTimer.mjTIMER_STEP]
    assert timer.number == steps and timer.duration == 0.0
    assert mujoco.get_mjcb_time() is None
    bare = Twin(sc)
    mujoco.mj_step(bare.model, bare.data, nstep=100)
    assert bare.data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration > 0.0
    ticks = itertools.count()
    own = ctypes.CFUNCTYPE(ctypes.c_double)(lambda: float(next(ticks)))
    mujoco.set_mjcb_time(own)
    try:
        theirs = Twin(load_scenario(SCENARIOS / "liftoff_B.toml", duration=2e-5))
        theirs.run()
        assert mujoco.get_mjcb_time() is own
        assert theirs.data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration > 0.0
    finally:
        mujoco.set_mjcb_time(None)
    with kn.mujoco_timers_off():  # a clock installed while ours stands in is kept after
        mujoco.set_mjcb_time(own)
    try:
        assert mujoco.get_mjcb_time() is own
    finally:
        mujoco.set_mjcb_time(None)


@pytest.mark.parametrize("name", ["liftoff.toml", "modal.toml", "pid_notch.toml",
                                  "digital_20khz.toml", "faults/amplifier_gain.toml"])
def test_step_tiles_are_the_step_rows(name: str) -> None:
    """The kernel's tiles (columns of LANE rows over their nonzero entries, inputs last, zero
    coefficients past their count) rebuild the exact analog step of every variant and block,
    and a block's sweep over them gives rows @ [z; w] for a random vector."""
    tw = Twin(load_scenario(SCENARIOS / name, duration=0.001))
    real = tw.realisation(tw.schedule(500).amp_variants)
    rows = real.step_rows()
    tiles = kn.step_tiles(rows)
    nv, nb, nr, nc = rows.shape
    rebuilt = np.zeros((nv, nb, tiles.coef.shape[2] * kn.LANE, nc))
    for b, t in itertools.product(range(nb), range(tiles.coef.shape[2])):
        count = tiles.count[b, t]
        used = tiles.index[b, t, :count]
        assert np.all(np.diff(used) > 0) and tiles.coef.shape[3] >= kn.SHORT_TILE
        assert not tiles.coef[:, b, t, count:].any()
        rebuilt[:, b, t * kn.LANE:(t + 1) * kn.LANE][:, :, used] = np.swapaxes(
            tiles.coef[:, b, t, :count], 1, 2)
    assert np.array_equal(rebuilt[:, :, :nr], rows) and not rebuilt[:, :, nr:].any()
    z = np.random.default_rng(1).normal(size=(nb, tiles.width))
    for v, b in itertools.product(range(nv), range(nb)):
        swept = np.concatenate([tiles.coef[v, b, t].T @ z[b, tiles.index[b, t]]
                                for t in range(tiles.coef.shape[2])])
        assert np.allclose(swept[:nr], rows[v, b] @ z[b, :nc], rtol=1e-13, atol=1e-13)
    assert tiles.width >= max(nc, tiles.coef.shape[2] * kn.LANE)


def test_a_changed_inlined_function_drops_the_kernels_cache_index(tmp_path: Path) -> None:
    """numba keys the kernel's disk cache on kernel.py alone: when the source of a function
    it compiles in from another module (the motor's trapezoid) no longer matches the recorded
    digest, the module's index files go (numba compiles again) and the new digest is kept;
    with the digest matching, the cache stays."""
    index = tmp_path / "kernel.step-1.py311.nbi"
    data = tmp_path / "kernel.step-1.py311.1.nbc"
    other = tmp_path / "twin.other-1.py311.nbi"
    for path in (index, data, other):
        path.write_text("x")
    (tmp_path / kn.STAMP_NAME).write_text("an older trapezoid")
    kn._drop_stale_cache(str(tmp_path))
    assert not index.exists() and data.exists() and other.exists()
    assert (tmp_path / kn.STAMP_NAME).read_text() == kn.inlined_digest()
    index.write_text("x")
    kn._drop_stale_cache(str(tmp_path))
    assert index.exists()


def test_the_collision_gate_skips_only_steps_mujoco_finds_no_contact_in() -> None:
    """Single steps through a lift-off, a power loss (the table falls onto its pads) and the
    lift-off after it: whenever the kernel turns MuJoCo's collision stage off for the next
    step, MuJoCo's own collision at that state (on a copy, the stage on) finds no contact;
    the stage is off on most levitated steps, and the model's flags are restored after."""
    sc = load_scenario(SCENARIOS / "faults" / "power_loss.toml", duration=0.026)
    lost, restored = sc.events
    sc = dataclasses.replace(sc, events=[dataclasses.replace(lost, time=0.004),
                                         dataclasses.replace(restored, time=0.02)])
    tw = Twin(sc)
    m, d = tw.model, tw.data
    steps = sc.simulation.steps
    arrays = StepArrays(tw, tw.schedule(steps), steps)
    probe = mujoco.MjData(m)
    skipped = touching = 0
    bits = int(arrays.run[0]["gate"])
    assert bits == kn.DSBL_CONSTRAINT  # contacts are the table's only constraints
    with kn.Installed(d, arrays.run):
        for _ in range(steps):
            mujoco.mj_step(m, d)
            flags = m.opt.disableflags
            if flags & bits:
                skipped += 1
                mujoco.mj_copyData(probe, m, d)
                m.opt.disableflags = flags & ~bits
                mujoco.mj_fwdPosition(m, probe)  # what step n + 1 does first
                m.opt.disableflags = flags
                assert probe.ncon == 0, f"step {int(arrays.run[0]['n'])}: contact skipped"
            else:
                touching += d.ncon > 0
    m.opt.disableflags = int(arrays.run[0]["base_flags"])
    assert touching > 0.3 * steps  # on the pads at the start and after the power loss
    assert skipped > 0.3 * steps  # levitated in between
    tw.run()
    assert m.opt.disableflags == 0


def test_twins_sharing_a_model_step_at_once_only_with_the_gate_off_in_all() -> None:
    """The gate writes its model's disableflags, which every MjData stepping that model
    reads: a run refuses (before touching the model) to start on a model another run is
    stepping when either has the gate on; with the gate off in both it runs, and gives what
    a run on its own model gives. One after another, runs share a model freely."""
    sc = load_scenario(SCENARIOS / "liftoff.toml", duration=0.004)
    alone = Twin(sc).run()
    shared = Twin(sc).model
    for other_gate, gate in ((True, True), (True, False), (False, True)):
        twin = Twin(sc, shared)
        twin.contact_gate = gate
        with kn.claimed(shared, mujoco.MjData(shared), other_gate):  # another run on it
            shared.opt.disableflags = kn.DSBL_CONTACT  # as that run's gate may leave it
            with pytest.raises(RuntimeError, match="being stepped by another twin"):
                twin.run()
            assert shared.opt.disableflags == kn.DSBL_CONTACT  # untouched
            shared.opt.disableflags = 0
    twin = Twin(sc, shared)
    twin.contact_gate = False
    with kn.claimed(shared, mujoco.MjData(shared), False):
        both_off = twin.run()
    for result in (both_off, Twin(sc, shared).run(), Twin(sc, shared).run()):
        for name, values in alone.timeseries.items():
            assert np.array_equal(result.timeseries[name], values), name


@pytest.mark.parametrize("gate", [True, False])
def test_one_twin_runs_one_run_at_a_time(gate: bool) -> None:
    """Two threads running the same Twin would step one MjData at once (a crash, gate on or
    off): the second run refuses before touching the twin, which then runs as before."""
    sc = load_scenario(SCENARIOS / "liftoff.toml", duration=0.004)
    twin = Twin(sc)
    twin.contact_gate = gate
    with (kn.claimed(twin.model, twin.data, gate=False),  # the first thread's run
          pytest.raises(RuntimeError, match="its MjData")):
        twin.run()
    assert np.array_equal(twin.run().timeseries["pose"], Twin(sc).run().timeseries["pose"])


def test_a_copy_of_a_model_in_a_gated_run_steps_with_its_contacts() -> None:
    """A copy of a model taken while a gated run has its collision (or constraint) stage
    switched off carries that bit: a twin on the copy still collides (it steps with the
    model's flags less the gate's bits), so a power loss still lands the table on its pads,
    and the copy's flags are clean after the run."""
    sc = load_scenario(SCENARIOS / "faults" / "power_loss.toml")
    reference = Twin(sc).run()
    stepping = Twin(sc).model
    stepping.opt.disableflags = kn.gate_bits(stepping)  # mid-run, the gate's bit set
    for gate in (True, False):
        copied = copy.copy(stepping)
        twin = Twin(sc, copied)
        twin.contact_gate = gate
        result = twin.run()
        assert result.summary["verdict"] == reference.summary["verdict"] == "levitated"
        for name, values in reference.timeseries.items():
            assert np.array_equal(result.timeseries[name], values), name
        assert copied.opt.disableflags == 0
