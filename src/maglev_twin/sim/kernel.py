"""The compiled step kernel: what happens to the table's electronics in one physics step.

MuJoCo calls :func:`_callback` (compiled as a cfunc) as its ``mjcb_control`` inside
``mujoco.mj_step(m, d, nstep)``, after the position and velocity stages and before actuation,
so the kernel (:func:`step`) sees the step's ``site_xpos``, ``qvel`` and ``xipos``. Per step,
in this order, each stage a small compiled function with one job (all of them read named record
fields, no offsets):

1. :func:`apply_faults`: the fault state scheduled for this step (sim/faults.py);
2. :func:`read_points`: sensor and magnet displacements along the pair axes, pad contact;
3. :func:`log_state`: every `every` steps, a row of the state at the step's start time (an
   analog controller's output U_out formed for it by :func:`analog_outputs`);
4. :func:`read_sensors`: what the sensors report (fault modes, bias, noise), and
   :func:`inject`: a test voltage added at one channel's sensor output (ISO 14839-3);
5. :func:`sample_controller`: a digital controller's update every `sample_steps` steps;
6. :func:`advance_analog`: the analog blocks (sensor and amplifier lags, an analog controller)
   by one exact step, and the mean current over the step (the states alternate between two
   buffers, so that no step copies them back);
7. :func:`clamp_currents`: the current limits, and conditional anti-windup;
8. :func:`pair_forces`: the force law of each pair into its actuator;
9. :func:`motor_force`: the linear motor's tracking law on the trapezoid reference;
10. :func:`external_loads`: timed forces and torques;
11. :func:`gate_collisions`: MuJoCo's collision (and constraint) stage on for the next step
    only if some skid could reach a pad during it.

Per-simulation state only. ``mjcb_control`` is process-global, so the callback looks up the
calling ``mjData`` address in a registry (:data:`_table`) and does nothing for any other data
(``mj_forward``, ``mjd_transitionFD``, other simulations). It is installed while at least one
twin is stepping, and a run refuses to start if a foreign callback is installed. While twins
step, MuJoCo's stage timers read a clock that stands still (:func:`_stop_clock`): the bindings'
clock_gettime per stage cost 13 % of a levitated step here. The bindings'
``mujoco.mj_step(m, d, nstep)`` releases the GIL and the callback needs none, so twins step in
parallel threads (measured: see the README's Performance section).

Pad contact is read from the pad distances, not from ``mjData.ncon`` (the bindings give no
address for it): each skid sphere is centred on its magnet point and each pad face lies
``stop`` (= nominal gap - landing clearance) along the pair axis from it, so a skid touches a pad
exactly when its magnet point's displacement reaches +-stop, the test MuJoCo's collision makes
(a test checks this against ``d.ncon`` over many poses). The same distances let the twin
skip MuJoCo's collision stage, and with it the constraint stage, while the table is clear of
its pads (:func:`gate_collisions`): a levitated step then costs MuJoCo about 30 % less, with
the same result.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import inspect
import os
import tempfile
import threading
from collections import namedtuple
from collections.abc import Iterator
from dataclasses import dataclass

import llvmlite.binding as llvm
import mujoco
import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ..model.motor import trapezoid_point

MAX_SLOTS = 256
"""Most twins stepping at once in one process."""
LANE = 4
"""Rows of one tile of the analog step: doubles in one vector register (AVX2)."""
SHORT_TILE = 8
"""Tiles over at most this many columns are swept over exactly this many (zero coefficients
past their own, at entry 0), a trip count the compiler unrolls (a PID channel's tiles have 5).
0 x entry 0 is 0 unless that state is not finite, when the run has diverged anyway."""

N_CH = 6
S_NORMAL, S_VALUE, S_HOLD = 0, 1, 2
"""Sensor modes: read the displacement, report a fixed value, hold the last reading."""

CHANNEL = np.dtype([
    ("sen_index", "i8"), ("mag_index", "i8"), ("sen_nominal", "f8"), ("mag_nominal", "f8"),
    ("stop", "f8"), ("gap", "f8"), ("ks", "f8"), ("ki", "f8"), ("i_weight", "f8"),
    ("low", "f8"), ("high", "f8"), ("s_mode", "i8"), ("s_value", "f8"), ("s_bias", "f8"),
    ("dead", "i8"), ("hold_event", "i8"), ("last", "f8"), ("us", "f8"), ("um", "f8"),
    ("us_prev", "f8"), ("um_prev", "f8"), ("seen", "f8"),
    ("vs", "f8"), ("u_out", "f8"), ("held", "f8"), ("applied", "f8"), ("over", "i8"),
    ("under", "i8"), ("inj", "f8"),
], align=True)
"""One channel (pair): site indices, nominal coordinates, force-law constants, limits and
fault modifiers in force, and the step's working values (`inj`: the voltage injected at its
sensor output this step, V)."""

FAULT_STATE = np.dtype([("step", "i8"), ("power_on", "i8"), ("amp_variant", "i8")], align=True)
FAULT_CHANNEL = np.dtype([("s_mode", "i8"), ("s_value", "f8"), ("s_bias", "f8"),
                          ("hold_event", "i8"), ("dead", "i8"), ("low", "f8"), ("high", "f8")],
                         align=True)
"""A scheduled fault state from `step` on: global fields, and per channel (sim/faults.py)."""

_ADDRESSES = ("site", "ctrl", "qpos", "qprev", "qvel", "xipos", "xfrc", "flags", "channels",
              "coef",
              "col_index", "col_count", "ux", "nx", "nw", "no", "w_index", "out_channel", "z",
              "z_alt",
              "cad", "cbd", "ccd", "cdd", "dx", "dn", "d_channel", "xd", "xd_new", "de", "int_at",
              "int_weight", "int_prev", "fault_state", "fault_channel", "ev_step", "ev_value",
              "held", "log", "contact", "noise", "vs_at", "cur_at", "p_step", "p_addr",
              "p_value", "inj_noise")
RUN = np.dtype(
    [(f"a_{name}", "i8") for name in _ADDRESSES]
    + [(name, "i8") for name in (
        "n", "steps", "row", "rows", "every", "next_log", "count", "sample_steps", "delay",
        "law", "body", "motor_actuator", "nsite", "nu", "nq", "nv", "nbody", "nb", "width",
        "tiles", "ncols", "nxmax", "nwmax", "nomax", "nvariant", "nd", "dxmax", "dnmax", "ni",
        "int_digital",
        "fault_i", "n_faults", "event_i", "n_events", "noise_start",
        "noise_rows", "n_held", "power_on", "amp_variant", "payload_i", "n_payload", "n_pfields",
        "p_total", "n_pvariants", "inj_channel", "inj_start", "inj_hold", "inj_rows",
        "clamped", "gate", "base_flags")]
    + [(name, "f8") for name in (
        "dt", "bias", "k", "motor_mass", "motor_kp", "motor_kd", "motor_limit",
        "move_distance", "move_accel_time", "move_cruise_time", "move_amax", "move_start",
        "output_limit", "inj_amplitude", "inj_omega", "inj_offset", "inv_mass", "gravity",
        "inv_inertia", "inertia_max", "arm", "com_arm", "torque_arm")],
    align=True)
"""Everything scalar of one run (counters, sizes, constants) and the addresses of its arrays.

Injection (ISO 14839-3 sensitivity measurement, :func:`inject`): channel `inj_channel` (-1:
none) from step `inj_start` on gets inj_amplitude sin(inj_omega (j + inj_offset) dt) V at step
j of the injection, or (inj_rows > 0) the sequence inj_noise, each value held `inj_hold` steps
and 0 V after its end. `clamped` counts the channel-steps whose current state was clipped.

Collision gate (:func:`gate_collisions`): `gate` the disable bits it sets on a step no skid
can reach a pad in (0: off; see :func:`gate_bits`), `flags` the address of the model's
opt.disableflags (int32), `base_flags` what the run steps with off the gate (the model's
flags without the gate's bits, :func:`base_flags`); bounds over every model
variant of the run (payloads): 1/smallest mass (1/kg), gravity (m/s^2), 1/smallest and largest
principal inertia (1/(kg m^2), kg m^2), `arm` the largest distance of a skid centre from the
body origin, `com_arm` of the CoM from it, `torque_arm` of an actuator site from the CoM (m)."""

# log columns
L_QPOS, L_UM, L_US, L_V, L_OUT, L_I, L_F, L_MOTOR, L_UR, L_XREF = (0, 7, 13, 19, 25, 31, 37,
                                                                   43, 44, 50)
N_LOG = 51
LOG_FIELDS = (("qpos", L_QPOS, 7), ("u_magnet", L_UM, 6), ("u_sensor", L_US, 6),
              ("sensor_voltage", L_V, 6), ("controller_output", L_OUT, 6),
              ("current", L_I, 6), ("force", L_F, 6), ("motor_force", L_MOTOR, 1),
              ("u_read", L_UR, 6), ("x_reference", L_XREF, 1))

Mj = namedtuple("Mj", "site ctrl qpos qprev qvel xipos xfrc flags")
Analog = namedtuple("Analog", "coef col_index col_count ux nx nw no w_index out_channel z z_new "
                    "vs_at cur_at")
Digital = namedtuple("Digital", "cad cbd ccd cdd dx dn d_channel xd xd_new de")
Windup = namedtuple("Windup", "int_at int_weight int_prev")
Schedule = namedtuple("Schedule", "fault_state fault_channel ev_step ev_value noise held "
                      "inj_noise")
Log = namedtuple("Log", "log contact")

_FAST = {"reassoc", "contract"}
"""Floating-point licence: reassociated sums vectorise the dense rows (no nnan/ninf: NaN
checks must still work)."""
_jit = njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
_stage = njit(cache=True, nogil=True, error_model="numpy", inline="always", fastmath=_FAST)
"""Stages and the view builder are inlined into :func:`step` (numba IR inlining): no call
passes the array tuples, and LLVM keeps only the views a run's step reads."""
_trapezoid = _stage(trapezoid_point)
INLINED = (trapezoid_point,)
"""Functions of other modules compiled into the kernel: numba keys its disk cache on this
file alone, so :func:`_drop_stale_cache` watches their modules' files."""


@_stage
def apply_faults(c, ch, sched):
    """Switch to the fault state scheduled for this step, if any (faults.py builds them)."""
    while c.fault_i < c.n_faults and sched.fault_state[c.fault_i].step == c.n:
        f = sched.fault_state[c.fault_i]
        c.power_on = f.power_on
        c.amp_variant = f.amp_variant
        for k in range(N_CH):
            fc = sched.fault_channel[c.fault_i, k]
            ch[k].s_mode = fc.s_mode
            ch[k].s_value = fc.s_value
            ch[k].s_bias = fc.s_bias
            ch[k].hold_event = fc.hold_event
            ch[k].dead = fc.dead
            ch[k].low = fc.low
            ch[k].high = fc.high
        c.fault_i += 1


@_stage
def read_points(ch, site):
    """Sensor and magnet displacements (m) along their pair axes; True if a skid is on a pad."""
    touching = False
    for k in range(N_CH):
        ch[k].us = site[ch[k].sen_index] - ch[k].sen_nominal
        um = site[ch[k].mag_index] - ch[k].mag_nominal
        ch[k].um = um
        if um >= ch[k].stop or um <= -ch[k].stop:
            touching = True
    return touching


@_stage
def sensor_voltages(ch, an):
    """Each channel's sensor voltage (V), from its state in the analog blocks."""
    for k in range(N_CH):
        ch[k].vs = an.z[an.vs_at[k, 0], an.vs_at[k, 1]]


@_stage
def log_state(c, ch, mj, an, lg, touching):
    """A log row of the state at the step's start time t_n: the pose and displacements, the
    electronics states (sensor voltages, controller output, currents) and the force law at
    them, and pad contact.

    Semi-implicit Euler's positions q_n lie half a step ahead of t_n (q_n = q(t_n + dt/2) to
    second order, and the electronics read them as the midpoint of their exact step), so the
    pose and displacements are logged as the midpoint (q_{n-1} + q_n)/2, which is q(t_n).
    """
    r = c.row
    for j in range(mj.qpos.shape[0]):
        lg.log[r, L_QPOS + j] = 0.5 * (mj.qprev[j] + mj.qpos[j])
    for k in range(N_CH):
        um = 0.5 * (ch[k].um_prev + ch[k].um)
        i = an.z[an.cur_at[k, 0], an.cur_at[k, 1]]
        lg.log[r, L_US + k] = 0.5 * (ch[k].us_prev + ch[k].us)
        lg.log[r, L_UM + k] = um
        lg.log[r, L_V + k] = ch[k].vs
        lg.log[r, L_OUT + k] = ch[k].u_out
        lg.log[r, L_I + k] = i
        lg.log[r, L_F + k] = pair_force(c, ch, k, um, i)
    lg.contact[r] = 1 if touching else 0


@_stage
def keep_previous(ch, mj):
    """This step's positions, for the next step's log midpoint."""
    for j in range(mj.qpos.shape[0]):
        mj.qprev[j] = mj.qpos[j]
    for k in range(N_CH):
        ch[k].us_prev = ch[k].us
        ch[k].um_prev = ch[k].um


@_stage
def read_sensors(c, ch, sched):
    """What each sensor reports (m of displacement): a fixed value, the reading held since its
    hold event began, or the displacement plus bias and noise."""
    nz = c.n - c.noise_start
    noisy = nz >= 0 and nz < c.noise_rows
    for k in range(N_CH):
        mode = ch[k].s_mode
        if mode == S_VALUE:
            r = ch[k].s_value
        elif mode == S_HOLD:
            e = ch[k].hold_event
            if np.isnan(sched.held[e]):
                sched.held[e] = ch[k].last  # the reading when this hold began
            r = sched.held[e]
        else:
            r = ch[k].us + ch[k].s_bias
            if noisy:
                r = r + sched.noise[nz, k]
        ch[k].seen = r
        ch[k].last = r


@_stage
def inject(c, ch, sched):
    """The voltage (V) added at channel inj_channel's sensor output over this step."""
    j = c.n - c.inj_start
    if j < 0:
        return
    k = c.inj_channel
    if c.inj_rows > 0:
        r = j // c.inj_hold
        ch[k].inj = sched.inj_noise[r] if r < c.inj_rows else 0.0
    else:
        ch[k].inj = c.inj_amplitude * np.sin(c.inj_omega * (j + c.inj_offset) * c.dt)


@_stage
def _dot(row, x, n):
    """row[:n] . x[:n] (contiguous: vectorised under the fastmath licence)."""
    acc = 0.0
    for j in range(n):
        acc += row[j] * x[j]
    return acc


@_stage
def sample_controller(c, ch, dg):
    """A digital controller's sample: its input e = -(v_s + injected voltage) read once per
    block, y = C x + D e, x <- A x + B e, the output clipped to +-output_limit and held (or
    delayed by one sample)."""
    e = dg.de
    for b in range(dg.dx.shape[0]):
        n, m = dg.dx[b], dg.dn[b]
        for j in range(m):
            kj = dg.d_channel[b, j]
            e[j] = -(ch[kj].vs + ch[kj].inj)
        for i in range(m):
            k = dg.d_channel[b, i]
            y = _dot(dg.ccd[b, i], dg.xd[b], n) + _dot(dg.cdd[b, i], e, m)
            lim = c.output_limit
            ch[k].over = 1 if y > lim else 0
            ch[k].under = 1 if y < -lim else 0
            y = lim if y > lim else (-lim if y < -lim else y)
            ch[k].u_out = ch[k].held if c.delay else y
            ch[k].held = y
        for i in range(n):
            dg.xd_new[b, i] = _dot(dg.cad[b, i], dg.xd[b], n) + _dot(dg.cbd[b, i], e, m)
        for i in range(n):
            dg.xd[b, i] = dg.xd_new[b, i]


@_stage
def _input(ch, idx):
    """Kernel input idx: the sensor reading of channel idx (< 6), its held output (< 12) or
    the voltage injected at its sensor output."""
    if idx < N_CH:
        return ch[idx].seen
    return ch[idx - N_CH].u_out if idx < 2 * N_CH else ch[idx - 2 * N_CH].inj


@dataclass(frozen=True)
class StepTiles:
    """The analog step as :func:`advance_analog` sweeps it: tile t of block b holds rows
    t LANE .. t LANE + LANE - 1 of the block's step rows over count[b, t] columns, coef[v, b,
    t, q] the LANE coefficients of entry index[b, t, q] of [z; w] (columns in increasing
    order, so the inputs come last; zero coefficients at entry 0 past count[b, t], at least up
    to SHORT_TILE). `width`: entries of a block's state vector in the kernel (room for
    [z; w] and for whole tiles of output rows)."""

    coef: np.ndarray
    index: np.ndarray
    count: np.ndarray
    width: int


def step_tiles(rows: np.ndarray) -> StepTiles:
    """The analog step rows (V, nb, nx + no, nx + nw) of realisation.Realisation.step_rows,
    cut into tiles of LANE rows, each over only the columns that are nonzero in some
    variant."""
    nv, nb, nr, nc = rows.shape
    tiles = -(-nr // LANE)
    ncols = max(nc, SHORT_TILE)
    padded = np.zeros((nv, nb, tiles * LANE, ncols))
    padded[:, :, :nr, :nc] = rows
    cut = padded.reshape(nv, nb, tiles, LANE, ncols)
    used = np.any(cut != 0.0, axis=(0, 3))  # (nb, tiles, ncols): some row, some variant
    order = np.argsort(~used, axis=-1, kind="stable")  # used columns first, in order
    kept = np.take_along_axis(used, order, axis=-1)
    coef = np.take_along_axis(cut, order[None, :, :, None, :], axis=-1) * kept[None, :, :, None]
    return StepTiles(coef=np.ascontiguousarray(np.swapaxes(coef, 3, 4)),
                     index=np.where(kept, order, 0).astype(np.int64),
                     count=used.sum(axis=-1).astype(np.int64), width=max(nc, tiles * LANE))


SWEEP_SUMS = 4
"""Partial sums of a sweep (column q into sum q mod 4): four independent multiply-add chains,
so that a long tile (an order-30 MIMO law: up to 48 columns) is not bound by one chain's
latency."""


def _sweep_codegen(context, builder, signature, args):
    """LLVM IR of out[0:4] = sum over q < n of coef[4 q : 4 q + 4] * z[index[q]] (float64
    and int64 addresses): SWEEP_SUMS 4-lane partial sums, one fused multiply-add per column
    with z[index[q]] in every lane, one vector store. Written as IR because numba's loops over
    raw addresses vectorise the sum over q instead (LLVM cannot rule out aliasing)."""
    out_addr, coef_addr, z_addr, index_addr, n = args
    f64, i64 = ir.DoubleType(), ir.IntType(64)
    vec = ir.VectorType(f64, LANE)
    name = f"llvm.fma.v{LANE}f64"
    try:
        fma = builder.module.get_global(name)
    except KeyError:
        fma = ir.Function(builder.module, ir.FunctionType(vec, [vec, vec, vec]), name=name)
    coef = builder.inttoptr(coef_addr, vec.as_pointer())
    z0 = builder.inttoptr(z_addr, f64.as_pointer())
    index = builder.inttoptr(index_addr, i64.as_pointer())
    lanes = ir.Constant(ir.VectorType(ir.IntType(32), LANE), [0] * LANE)
    zero = ir.Constant(vec, [0.0] * LANE)
    sums = [cgutils.alloca_once_value(builder, zero) for _ in range(SWEEP_SUMS)]

    def add_column(q, total):
        column = builder.load(builder.gep(coef, [q]), align=8)
        entry = builder.load(builder.gep(z0, [builder.load(builder.gep(index, [q]))]))
        one = builder.insert_element(ir.Constant(vec, ir.Undefined), entry,
                                     ir.Constant(ir.IntType(32), 0))
        zq = builder.shuffle_vector(one, ir.Constant(vec, ir.Undefined), lanes)
        builder.store(builder.call(fma, [column, zq, builder.load(total)]), total)

    groups = builder.sdiv(n, ir.Constant(i64, SWEEP_SUMS))
    with cgutils.for_range(builder, groups) as loop:
        first = builder.mul(loop.index, ir.Constant(i64, SWEEP_SUMS))
        for k, total in enumerate(sums):
            add_column(builder.add(first, ir.Constant(i64, k)), total)
    done = builder.mul(groups, ir.Constant(i64, SWEEP_SUMS))
    with cgutils.for_range(builder, builder.sub(n, done)) as loop:
        add_column(builder.add(done, loop.index), sums[0])
    partial = [builder.load(total) for total in sums]
    while len(partial) > 1:
        partial = [builder.fadd(partial[i], partial[i + 1]) for i in range(0, len(partial), 2)]
    builder.store(partial[0], builder.inttoptr(out_addr, vec.as_pointer()), align=8)
    return context.get_dummy_value()


@intrinsic
def _sweep(typingctx, out_addr, coef_addr, z_addr, index_addr, n):
    """out[0:4] = sum over q < n of coef[q, 0:4] * z[index[q]] (see :func:`_sweep_codegen`)."""
    return types.void(*[types.int64] * 5), _sweep_codegen


@_stage
def advance_analog(c, ch, an):
    """Each analog block by one exact step over its vector z = [states; inputs], a tile of
    LANE rows at a time over the tile's nonzero columns (:class:`StepTiles`): the states z+
    = A_d z + B_d w into z_new (the next step's z, see :func:`views`), the mean currents over
    the step into `applied` (z_new's rows after the states; the rows past them are zero or
    this step's outputs, and the next step writes its inputs there first)."""
    v = c.amp_variant
    for b in range(an.nx.shape[0]):
        n, nw, no = an.nx[b], an.nw[b], an.no[b]
        z = an.z[b]
        for j in range(nw):
            z[n + j] = _input(ch, an.w_index[b, j])
        z_at, out_at = z.ctypes.data, an.z_new[b].ctypes.data
        for t in range((n + no + LANE - 1) // LANE):
            out, coef = out_at + 8 * LANE * t, an.coef[v, b, t].ctypes.data
            index, count = an.col_index[b, t].ctypes.data, an.col_count[b, t]
            if count <= SHORT_TILE:  # a constant trip count: unrolled
                _sweep(out, coef, z_at, index, SHORT_TILE)
            else:
                _sweep(out, coef, z_at, index, count)
        for i in range(no):
            ch[an.out_channel[b, i]].applied = an.z_new[b, n + i]


@_stage
def analog_outputs(c, ch, an):
    """An analog controller's output U_out (V) of each channel at the states z: only the log
    reads it (the loop runs on the states), so it is formed on logged steps only."""
    for b in range(an.nx.shape[0]):
        n = an.nx[b]
        for i in range(an.no[b]):
            out = _dot(an.ux[b, i], an.z[b], n)
            if c.inj_channel >= 0:  # the voltage injected over the last step feeds through
                k = c.inj_channel
                if an.vs_at[k, 0] == b:
                    out += an.ux[b, i, an.vs_at[k, 1]] * ch[k].inj
            ch[an.out_channel[b, i]].u_out = out


@_stage
def save_integrators(c, an, dg, aw):
    """Keep the integrating states' values at the step's start (for anti-windup)."""
    for j in range(c.ni):
        b, s = aw.int_at[j, 0], aw.int_at[j, 1]
        aw.int_prev[j] = dg.xd[b, s] if c.int_digital else an.z[b, s]


@_stage
def clamp_currents(c, ch, an, dg, aw):
    """Clip each applied and new state current (z_new) to its limits (0 A for a dead or
    unpowered pair), then freeze every integrating state whose change over the step pushes a
    limited channel (its current state clipped, its digital output clipped, or its pair dead
    or unpowered) further into its limit."""
    limited = 0
    clamped = 0
    unpowered = c.power_on == 0
    for k in range(N_CH):  # no branches (they mispredict after MuJoCo's step): selects
        b, s = an.cur_at[k, 0], an.cur_at[k, 1]
        low, high = ch[k].low, ch[k].high
        i = an.z_new[b, s]
        above = 1 if i > high else 0
        below = 1 if i < low else 0
        off = 1 if unpowered or ch[k].dead != 0 else 0  # no current can follow: both ways
        clipped = high if i > high else (low if i < low else i)
        an.z_new[b, s] = 0.0 if off != 0 else clipped
        a = ch[k].applied
        ch[k].applied = low if a < low else (high if a > high else a)
        over = ch[k].over | above | off  # or a digital output clipped at its sample
        under = ch[k].under | below | off
        ch[k].over = over
        ch[k].under = under
        clamped += above + below
        limited |= over | under
    c.clamped += clamped
    if limited == 0:  # no channel limited (the levitated case): no integrator can freeze
        return
    for j in range(c.ni):
        b, s = aw.int_at[j, 0], aw.int_at[j, 1]
        now = dg.xd[b, s] if c.int_digital else an.z_new[b, s]
        freeze = False
        for k in range(N_CH):
            w = aw.int_weight[j, k]
            if w == 0.0:
                continue
            push = w * (now - aw.int_prev[j])
            if (ch[k].over != 0 and push > 0.0) or (ch[k].under != 0 and push < 0.0):
                freeze = True
        if freeze:
            if c.int_digital:
                dg.xd[b, s] = aw.int_prev[j]
            else:
                an.z_new[b, s] = aw.int_prev[j]
    for k in range(N_CH):
        ch[k].over = 0
        ch[k].under = 0


@_stage
def pair_force(c, ch, k, um, i):
    """Force (N) of pair k at displacement um (m) and control current i (A): the linear law
    (eq. 10) or the differential 1/gap^2 law; 0 for a dead or unpowered pair."""
    if ch[k].dead != 0 or c.power_on == 0:
        return 0.0
    if c.law == 0:
        return ch[k].ki * (ch[k].i_weight + i) + ch[k].ks * um
    offset = ch[k].i_weight + i
    upper = max(c.bias + offset, 0.0)
    lower = max(c.bias - offset, 0.0)
    gap = ch[k].gap
    floor = 0.01 * gap
    up_gap = max(gap - um, floor)
    lo_gap = max(gap + um, floor)
    return c.k * (upper * upper / (up_gap * up_gap) - lower * lower / (lo_gap * lo_gap))


@_stage
def pair_forces(c, ch, ctrl):
    """Each pair's force over the step into its actuator, at the mean current of the step."""
    for k in range(N_CH):
        if ch[k].dead != 0 or c.power_on == 0:
            ch[k].applied = 0.0
        ctrl[k] = pair_force(c, ch, k, ch[k].um, ch[k].applied)


@_stage
def motor_force(c, mj):
    """The linear motor: feedforward m a_ref + PD on the x tracking error, clipped (N)."""
    x, v, a = _trapezoid(c.n * c.dt, c.move_distance, c.move_accel_time, c.move_cruise_time,
                         c.move_amax, c.move_start)
    f = (c.motor_mass * a + c.motor_kp * (x - mj.xipos[c.body, 0])
         + c.motor_kd * (v - mj.qvel[0]))
    lim = c.motor_limit
    f = max(-lim, min(lim, f))
    mj.ctrl[c.motor_actuator] = f
    return x


@_stage
def external_loads(c, mj, sched):
    """Timed external wrenches (world frame, at the CoM) switched at their edges."""
    if c.event_i < c.n_events and c.n == sched.ev_step[c.event_i]:
        for j in range(6):
            mj.xfrc[c.body, j] = sched.ev_value[c.event_i, j]
        c.event_i += 1


# ---------------------------------------------------------------------------- the callback

DSBL_CONTACT = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
DSBL_CONSTRAINT = int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
GATE_SAFETY = 2.0
"""Factor on the bound of a skid's travel over one step before the collision stage is skipped."""
GATE_FLOOR = 1e-9
"""Distance (m) to a pad within which the collision stage always runs (round-off of the
positions is below 1e-15 m)."""


@_stage
def gate_collisions(c, ch, mj):
    """MuJoCo's collision stage for the next step if some skid could touch a pad during it,
    else skipped with the `c.gate` bits (no contact can arise: MuJoCo's result is the same).

    A skid touches exactly when its magnet point's displacement reaches +-stop (module
    docstring); over one semi-implicit Euler step a body point moves dt |v+| with v+ the
    point's velocity after the step. Bounded with L1 norms (>= the Euclidean ones): origin
    speed + dt |a_origin|, spin + dt |alpha|, where this step's actuator forces (ctrl, along
    unit gears), external wrench, gravity and gyroscopic torque bound the accelerations, and
    contact forces are absent (the gate only opens when no skid touches). NaN keeps it on."""
    if c.gate == 0:
        return
    v = mj.qvel
    speed = abs(v[0]) + abs(v[1]) + abs(v[2])
    spin = abs(v[3]) + abs(v[4]) + abs(v[5])
    push = 0.0
    for j in range(c.nu):
        push += abs(mj.ctrl[j])
    load = abs(mj.xfrc[c.body, 0]) + abs(mj.xfrc[c.body, 1]) + abs(mj.xfrc[c.body, 2])
    twist = abs(mj.xfrc[c.body, 3]) + abs(mj.xfrc[c.body, 4]) + abs(mj.xfrc[c.body, 5])
    accel = (push + load) * c.inv_mass + c.gravity  # of the CoM
    turn = (push * c.torque_arm + twist + c.inertia_max * spin * spin) * c.inv_inertia
    dt = c.dt
    spin_after = spin + dt * turn
    speed_after = speed + dt * (accel + c.com_arm * (turn + spin * spin))  # of the origin
    reach = GATE_SAFETY * dt * (speed_after + c.arm * spin_after) + GATE_FLOOR
    clear = True
    for k in range(N_CH):
        clear &= ch[k].stop - abs(ch[k].um) > reach
    mj.flags[0] = c.base_flags | c.gate if clear else c.base_flags


@intrinsic
def _as_ptr(typingctx, addr):
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)
    return types.voidptr(types.int64), codegen


@intrinsic
def _as_int(typingctx, ptr):
    def codegen(context, builder, signature, args):
        return builder.ptrtoint(args[0], cgutils.intp_t)
    return types.int64(types.voidptr), codegen


_table = np.zeros((MAX_SLOTS, 2), dtype=np.int64)
"""Registry: (mjData address, RUN record address) of each stepping twin; 0 = free."""
_lock = threading.Lock()
_users = 0
_models: dict[int, tuple[int, int]] = {}
"""mjModel address -> (runs stepping it, how many of them with the collision gate on)."""
_datas: set[int] = set()
"""mjData addresses a run is stepping."""
_compiled = None
_clock = None
_clock_users = 0
_clock_ours = False
REGISTRY_SYMBOL = "maglev_twin_kernel_registry"


@_jit
def _f64(addr, shape):
    return carray(_as_ptr(addr), shape, dtype=np.float64)


@_jit
def _i64(addr, shape):
    return carray(_as_ptr(addr), shape, dtype=np.int64)


@_stage
def patch_payload(c):
    """Copy a payload state's model bytes into the live MjModel at its step (faults.py)."""
    if c.payload_i >= c.n_payload:
        return
    p_step = _i64(c.a_p_step, (c.n_payload, 2))
    p_addr = _i64(c.a_p_addr, (c.n_pfields, 3))
    p_value = carray(_as_ptr(c.a_p_value), (c.n_pvariants, c.p_total), dtype=np.uint8)
    while c.payload_i < c.n_payload and p_step[c.payload_i, 0] == c.n:
        var = p_step[c.payload_i, 1]
        for f in range(c.n_pfields):
            dst = carray(_as_ptr(p_addr[f, 0]), (p_addr[f, 1],), dtype=np.uint8)
            off = p_addr[f, 2]
            for j in range(p_addr[f, 1]):
                dst[j] = p_value[var, off + j]
        c.payload_i += 1


@_stage
def views(addr):
    """The record and array views of the run whose RUN record is at `addr`."""
    c = carray(_as_ptr(addr), (1,), dtype=RUN)[0]
    ch = carray(_as_ptr(c.a_channels), (N_CH,), dtype=CHANNEL)
    mj = Mj(_f64(c.a_site, (c.nsite * 3,)), _f64(c.a_ctrl, (c.nu,)), _f64(c.a_qpos, (c.nq,)),
            _f64(c.a_qprev, (c.nq,)), _f64(c.a_qvel, (c.nv,)), _f64(c.a_xipos, (c.nbody, 3)),
            _f64(c.a_xfrc, (c.nbody, 6)), carray(_as_ptr(c.a_flags), (1,), dtype=np.int32))
    nb, nx, nw, no, nv = c.nb, c.nxmax, c.nwmax, c.nomax, c.nvariant
    z, z_new = _f64(c.a_z, (nb, c.width)), _f64(c.a_z_alt, (nb, c.width))
    if c.n % 2 == 1:  # the analog states alternate between two buffers: no copy per step
        z, z_new = z_new, z
    tiles, ncols = c.tiles, c.ncols
    an = Analog(_f64(c.a_coef, (nv, nb, tiles, ncols, LANE)),
                _i64(c.a_col_index, (nb, tiles, ncols)), _i64(c.a_col_count, (nb, tiles)),
                _f64(c.a_ux, (nb, no, nx)),
                _i64(c.a_nx, (nb,)), _i64(c.a_nw, (nb,)), _i64(c.a_no, (nb,)),
                _i64(c.a_w_index, (nb, nw)), _i64(c.a_out_channel, (nb, no)), z, z_new,
                _i64(c.a_vs_at, (N_CH, 2)), _i64(c.a_cur_at, (N_CH, 2)))
    nd, dx, dn = c.nd, c.dxmax, c.dnmax
    dg = Digital(_f64(c.a_cad, (nd, dx, dx)), _f64(c.a_cbd, (nd, dx, dn)),
                 _f64(c.a_ccd, (nd, dn, dx)), _f64(c.a_cdd, (nd, dn, dn)),
                 _i64(c.a_dx, (nd,)), _i64(c.a_dn, (nd,)), _i64(c.a_d_channel, (nd, dn)),
                 _f64(c.a_xd, (nd, dx)), _f64(c.a_xd_new, (nd, dx)), _f64(c.a_de, (dn,)))
    ni = max(c.ni, 1)
    aw = Windup(_i64(c.a_int_at, (ni, 2)), _f64(c.a_int_weight, (ni, N_CH)),
                _f64(c.a_int_prev, (ni,)))
    nf = max(c.n_faults, 1)
    ne = max(c.n_events, 1)
    sched = Schedule(carray(_as_ptr(c.a_fault_state), (nf,), dtype=FAULT_STATE),
                     carray(_as_ptr(c.a_fault_channel), (nf, N_CH), dtype=FAULT_CHANNEL),
                     _i64(c.a_ev_step, (ne,)), _f64(c.a_ev_value, (ne, 6)),
                     _f64(c.a_noise, (max(c.noise_rows, 1), N_CH)),
                     _f64(c.a_held, (max(c.n_held, 1),)),
                     _f64(c.a_inj_noise, (max(c.inj_rows, 1),)))
    lg = Log(_f64(c.a_log, (c.rows, N_LOG)),
             carray(_as_ptr(c.a_contact), (c.rows,), dtype=np.uint8))
    return c, ch, mj, an, dg, aw, sched, lg


@_jit
def step(addr):
    """One physics step of the electronics of the run whose RUN record is at `addr`, in the
    order of the module docstring (nothing once the run has all its steps). The stages are
    inlined here (not into a separate function taking the views): numba's IR inlining copies
    a callee's whole scope per block, so inlining one large function costs minutes to compile."""
    c, ch, mj, an, dg, aw, sched, lg = views(addr)
    if c.n >= c.steps:
        return
    patch_payload(c)
    apply_faults(c, ch, sched)
    touching = read_points(ch, mj.site)
    sensor_voltages(ch, an)
    logging = c.n == c.next_log
    if logging:
        if c.sample_steps == 0:
            analog_outputs(c, ch, an)
        log_state(c, ch, mj, an, lg, touching)
    if c.n + 1 == (c.next_log + c.every if logging else c.next_log):
        keep_previous(ch, mj)  # the next step logs the midpoint of its positions and these
    read_sensors(c, ch, sched)
    if c.inj_channel >= 0:
        inject(c, ch, sched)
    save_integrators(c, an, dg, aw)
    if c.sample_steps > 0 and c.count % c.sample_steps == 0:
        sample_controller(c, ch, dg)
    advance_analog(c, ch, an)
    clamp_currents(c, ch, an, dg, aw)
    c.count += 1
    pair_forces(c, ch, mj.ctrl)
    x_ref = motor_force(c, mj)
    external_loads(c, mj, sched)
    gate_collisions(c, ch, mj)
    if logging:
        r = c.row
        for k in range(N_CH):
            lg.log[r, L_UR + k] = ch[k].seen
        lg.log[r, L_MOTOR] = mj.ctrl[c.motor_actuator]
        lg.log[r, L_XREF] = x_ref
        c.row = r + 1
        c.next_log += c.every
    c.n += 1


@intrinsic
def _registry(typingctx):
    """The address of :data:`_table`, read from the external symbol REGISTRY_SYMBOL that
    :func:`compile_callback` registers with LLVM: not baked into the code, so the compiled
    callback can be cached on disk and reused by the next process."""
    def codegen(context, builder, signature, args):
        module = builder.module
        try:
            symbol = module.get_global(REGISTRY_SYMBOL)
        except KeyError:
            symbol = ir.GlobalVariable(module, ir.IntType(8), name=REGISTRY_SYMBOL)
            symbol.linkage = "external"
        return builder.ptrtoint(symbol, cgutils.intp_t)
    return types.int64(), codegen


def _callback(m, d):
    """mjcb_control: step the run registered for this mjData, if any (the others: nothing)."""
    daddr = _as_int(d)
    table = carray(_as_ptr(_registry()), (MAX_SLOTS, 2), dtype=np.int64)
    for s in range(MAX_SLOTS):
        if table[s, 0] == daddr:
            step(table[s, 1])
            return


def _no_time() -> float:
    """mjcb_time while twins step: a clock that stands still (MuJoCo's stage timers read 0)."""
    return 0.0


def compile_callback() -> None:
    """Make the callback (and the still clock) once per process: compiled on the first run
    ever, then loaded from numba's on-disk cache (the registry address is resolved when the
    code is loaded). Processes take turns (a file lock), so that several started at once on a
    fresh install (pytest workers, Dask workers) compile it once: the others wait, then load
    the cache."""
    global _compiled, _clock
    with _lock:
        if _compiled is None:
            llvm.add_symbol(REGISTRY_SYMBOL, _table.ctypes.data)
            with _compile_turn():
                folder = getattr(getattr(step, "_cache", None), "_cache_path", None)
                if folder is not None:  # numba's cache folder for this module (private API)
                    _drop_stale_cache(folder)
                _clock = cfunc(types.float64(), nogil=True, cache=True)(_no_time)
                _compiled = cfunc(types.void(types.voidptr, types.voidptr), nogil=True,
                                  error_model="numpy", cache=True)(_callback)


STAMP_NAME = "kernel.inlined.sha1"


def inlined_digest() -> str:
    """SHA-1 of the source files of the INLINED functions (the whole file: a module constant
    such a function reads counts too)."""
    digest = hashlib.sha1()
    for path in sorted({inspect.getsourcefile(f) for f in INLINED}):
        with open(path, "rb") as handle:
            digest.update(handle.read())
    return digest.hexdigest()


def _drop_stale_cache(folder: str) -> None:
    """(In the compile turn.) If the INLINED functions' files changed since numba cached this
    module in `folder`, remove the module's cache index files there (numba then compiles
    again) and record the new digest. Without write access nothing changes (numba's own rule
    holds)."""
    stamp = os.path.join(folder, STAMP_NAME)
    digest = inlined_digest()
    with contextlib.suppress(OSError), open(stamp) as handle:
        if handle.read() == digest:
            return
    with contextlib.suppress(OSError):
        for name in os.listdir(folder):
            if name.startswith("kernel.") and name.endswith(".nbi"):
                os.remove(os.path.join(folder, name))
        with open(stamp, "w") as handle:
            handle.write(digest)


def _stop_clock() -> None:
    """(Under _lock.) MuJoCo's stage timers off while anyone needs them off: the bindings
    time every stage of mj_step with clock_gettime, about 13 % of a levitated step here, and
    the twin reads no mjData.timer. A user's own mjcb_time is left in place."""
    global _clock_users, _clock_ours
    if _clock_users == 0:
        _clock_ours = mujoco.get_mjcb_time() is None
        if _clock_ours:
            mujoco.set_mjcb_time(_clock.ctypes)
    _clock_users += 1


def _restart_clock() -> None:
    """(Under _lock.) The bindings' own timer back once nobody needs the clock stopped,
    unless a user installed a clock of their own meanwhile (theirs stays)."""
    global _clock_users
    _clock_users -= 1
    if _clock_users == 0 and _clock_ours and mujoco.get_mjcb_time() is _clock.ctypes:
        mujoco.set_mjcb_time(None)  # the bindings' default clock, as before


@contextlib.contextmanager
def mujoco_timers_off() -> Iterator[None]:
    """MuJoCo's stage timers off inside, as while twins step (benchmarks time bare MuJoCo
    under the same clock)."""
    compile_callback()
    with _lock:
        _stop_clock()
    try:
        yield
    finally:
        with _lock:
            _restart_clock()


@contextlib.contextmanager
def _compile_turn() -> Iterator[None]:
    """Hold an exclusive lock on a file named after this module's path (in the temporary
    folder) while compiling or loading; without a usable lock file, go on unlocked (a second
    compile then costs time, not correctness: numba's cache writes are atomic)."""
    name = hashlib.sha1(os.path.abspath(__file__).encode()).hexdigest()[:16]
    path = os.path.join(tempfile.gettempdir(), f"maglev_twin-kernel-{name}.lock")
    try:
        handle = open(path, "a")  # noqa: SIM115 (held for the block below)
    except OSError:
        yield
        return
    with handle:
        with contextlib.suppress(OSError):  # a file system without locks: go on unlocked
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield


_GRAVITY_AT, _DISABLEFLAGS_AT = 56, 280
"""Byte offsets of gravity and disableflags in mjOption (mjmodel.h: 7 mjtNum before gravity;
31 mjtNum and 8 int before disableflags)."""


def gate_bits(model: mujoco.MjModel) -> int:
    """The disable bits the collision gate sets on a step no contact can arise in:
    mjDSBL_CONSTRAINT where contacts are the model's only constraints (no equality, no
    joint or tendon limits, no friction loss: the whole constraint stage then has nothing to
    do, 0.1 µs a step less than skipping the collision alone), else mjDSBL_CONTACT."""
    others = (model.neq or model.jnt_limited.any() or model.tendon_limited.any()
              or model.dof_frictionloss.any() or model.tendon_frictionloss.any()
              or model.nflex)
    return DSBL_CONTACT if others else DSBL_CONSTRAINT


GATE_MASK = DSBL_CONTACT | DSBL_CONSTRAINT
"""Every bit the gate may set."""


def base_flags(model: mujoco.MjModel) -> int:
    """The disableflags a run steps `model` with off the gate: the model's own without the
    gate's bits. A twin needs its contacts, and a copy of a model taken while a gated run
    stepped it carries that run's bits (a model from mjcf.build_model has none of them)."""
    return int(model.opt.disableflags) & ~GATE_MASK


def disableflags_address(model: mujoco.MjModel) -> int | None:
    """Address of model.opt.disableflags (int32), for the kernel's collision gate; None if it
    cannot be confirmed. The bindings give an address only for mjOption's array fields, so
    it is found from opt.gravity's and the header's layout, then checked by writing two
    values through the bindings and reading them back there (the flags are restored)."""
    address = model.opt.gravity.ctypes.data - _GRAVITY_AT + _DISABLEFLAGS_AT
    word = ctypes.c_int32.from_address(address)
    before = model.opt.disableflags
    try:
        for probe in (before ^ DSBL_CONTACT, before):
            model.opt.disableflags = probe
            if word.value != probe:
                return None
    finally:
        model.opt.disableflags = before
    return address


@contextlib.contextmanager
def claimed(model: mujoco.MjModel, data: mujoco.MjData, gate: bool) -> Iterator[None]:
    """`model` counted as stepped by one more run (collision gate on or off), and `data` as
    stepped by this run alone, while inside.

    RuntimeError if another run is stepping `data` (one twin run from two threads), or is
    stepping `model` and either run has the gate on: the gate writes the model's
    disableflags, which every MjData stepping that model reads."""
    at = model._address
    with _lock:
        if data._address in _datas:
            raise RuntimeError("this twin (its MjData) is in another run (another thread's, "
                               "or the one whose callback this is): a twin runs one run at a "
                               "time; make a Twin each for runs at once")
        runs, gated = _models.get(at, (0, 0))
        if runs and (gated or gate):
            raise RuntimeError(
                "this MjModel is being stepped by another twin: a run switches its model's "
                "collision stage (Twin.contact_gate), so twins that step at once need a "
                "model each (copy.copy(model)), or the gate off in all of them")
        _models[at] = (runs + 1, gated + int(gate))
        _datas.add(data._address)
    try:
        yield
    finally:
        with _lock:
            _datas.discard(data._address)
            runs, gated = _models.pop(at)
            if runs > 1:
                _models[at] = (runs - 1, gated - int(gate))


class Installed:
    """Context manager: `run` (a RUN record array) is registered for `data` while stepping."""

    def __init__(self, data: mujoco.MjData, run: np.ndarray) -> None:
        self.data, self.run = data, run
        self.slot: int | None = None

    def __enter__(self) -> Installed:
        global _users
        compile_callback()
        with _lock:
            free = np.flatnonzero(_table[:, 0] == 0)
            if free.size == 0:
                raise RuntimeError(f"more than {MAX_SLOTS} twins stepping at once")
            if _users == 0:
                if mujoco.get_mjcb_control() is not None:
                    raise RuntimeError("another mjcb_control callback is installed; the twin "
                                       "will not overwrite it")
                mujoco.set_mjcb_control(_compiled.ctypes)
                _stop_clock()
            _users += 1
            self.slot = int(free[0])
            _table[self.slot, 1] = self.run.ctypes.data
            _table[self.slot, 0] = self.data._address
        return self

    def __exit__(self, *exc: object) -> None:
        global _users
        with _lock:
            if self.slot is not None:
                _table[self.slot] = 0
                self.slot = None
            _users -= 1
            if _users == 0:
                mujoco.set_mjcb_control(None)
                _restart_clock()


__all__ = ["CHANNEL", "FAULT_CHANNEL", "FAULT_STATE", "GATE_MASK", "LOG_FIELDS", "N_LOG", "RUN",
           "Installed", "base_flags", "claimed", "compile_callback", "disableflags_address",
           "gate_bits", "mujoco_timers_off", "step"]
