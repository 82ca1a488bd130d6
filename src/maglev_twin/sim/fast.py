"""Compiled step path: the controller, force law and motor as a numba control callback.

The numpy loop in :meth:`Twin.run <maglev_twin.twin.Twin.run>` is the reference. This module
does the same work per physics step in one compiled function that MuJoCo calls as its
``mjcb_control`` from inside ``mj_step(m, d, nstep=k)``; the call sits where the numpy loop
writes ``ctrl`` (after the position and velocity stages, before actuation), so both paths see
the same ``site_xpos``, ``qvel``, ``xipos`` and contacts. Per step it reads the sensor and
magnet sites, logs a row every `log_interval` steps, takes the currents applied over the step
(the exact step mean of each channel current, clipped to its limits), advances the six channels
(continuous or digital, clamp with conditional integration), applies the force law, the motor
law and any timed external load. Python only runs between blocks of ``CHECK_STEPS`` steps
(divergence checks), so a run costs little more than bare ``mj_step``.

Per-simulation state only. ``mjcb_control`` is process-global, so the one callback looks up
the calling ``mjData`` in a registry of (mjData address, context address) slots and does
nothing for unregistered data (other simulations, ``mj_forward``, ``mjd_transitionFD``). The
context (a per-twin int64 array of raw addresses and counters) points only at arrays the
:class:`CompiledStepper` owns or at the twin's own ``MjData``. The callback is installed while
at least one compiled run is stepping (reference counted under a lock) and removed after; if
some other callback is installed, a compiled run refuses to start rather than overwrite it.
Twins in several threads can therefore step at once (``mj_step`` releases the GIL and the
callback needs none), which is what :mod:`maglev_twin.batch` does.

Faults (faults.py): the run's :class:`~maglev_twin.faults.FaultPlan` is handed over as arrays:
a change table [step, op, channel, a, b] applied at the start of each step (sensor mode and
bias, dead pairs, power, current limits, a channel's amplifier-gain ZOH and mean blocks from the
gain table), a pre-drawn noise block added to the readings, and payload model patches (the changed
MjModel arrays of each load state, copied byte for byte into the live model by the callback).
Per channel ``mods`` (rows MOD_*) hold the sensor and pair modifiers: the reading is
``value`` (MOD_S_FLAG 1), the last reading (flag 2), else ``gain * u + bias (+ noise)``;
a dead pair (MOD_A_DEAD or MOD_OFF) has current and force 0 and its amplifier state held at 0.
They are identities by default (``1.0 * x + 0.0 == x`` exactly), so results are unchanged.
The numpy loop (faults.NumpyFaults) does the same operations in the same order.

The per-process callback is compiled once (about a second; the table address is a constant in
it, so it is not cached on disk); the kernel it calls is ``cache=True``.
"""

from __future__ import annotations

import ctypes
import threading
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from ..controllers.controller import N_CH, N_CS, ControllerRate
from ..model.forces import ForceLaw

if TYPE_CHECKING:
    from .faults import FaultPlan
    from .twin import Twin

MAX_SLOTS = 256
"""Most compiled twins stepping at once in one process."""

# context layout (int64 array): addresses first, then integers
(C_SITE, C_CTRL, C_QPOS, C_QVEL, C_XIPOS, C_XFRC, C_STATE, C_PAR, C_REF, C_EVSTEP, C_EVVAL,
 C_LOG, C_CONTACT, C_MODS, C_IDX, C_FCHG, C_GTAB, C_NOISE, C_PSTEP, C_PADDR, C_PVAL,
 C_NSITE, C_NU, C_NQ, C_NV, C_NBODY, C_STEPS, C_EVERY, C_ROWS, C_NEV, C_NCON_OFF, C_BODY,
 C_MA, C_RATE, C_SAMPLE, C_DELAY, C_LAW, C_NFCHG, C_NGTAB, C_NOISE0, C_NNOISE, C_NPAY,
 C_NPF, C_PTOT, C_NVAR,
 C_N, C_ROW, C_NEXTLOG, C_EVI, C_COUNT, C_FI, C_PI) = range(52)
N_CTX = 52

# state array (float64): channel states, then u_out, held, last sensor reading
S_X, S_UOUT, S_HELD = 0, N_CH * N_CS, N_CH * N_CS + N_CH
S_LAST = N_CH * N_CS + 2 * N_CH
S_SCRATCH = N_CH * N_CS + 3 * N_CH  # per-step work space (no allocation in the kernel)
N_STATE = S_SCRATCH + 5 * N_CH + N_CS

# parameter array (float64) offsets
P_AD = 0  # (6, 4, 4) continuous ZOH state matrix
P_BU = P_AD + 96  # (6, 4)
P_BR = P_BU + 24  # (6, 4)
P_COUT = P_BR + 24  # (6, 4)
P_DOUT = P_COUT + 24  # (6,)
P_REFV = P_DOUT + 6  # (6,) reference U_r
P_LOW = P_REFV + 6  # (6,)
P_HIGH = P_LOW + 6  # (6,)
P_PIDAD = P_HIGH + 6  # (6, 2, 2) digital PID
P_PIDBD = P_PIDAD + 24  # (6, 2)
P_GAP = P_PIDBD + 12
P_KS = P_GAP + 6
P_KI = P_KS + 6
P_IW = P_KI + 6
P_MNOM = P_IW + 6  # magnet nominal site coordinate
P_SNOM = P_MNOM + 6  # sensor nominal site coordinate
P_AA = P_SNOM + 6  # (6,) amplifier gain A_a per channel (amplifier_gain faults)
P_M = P_AA + 6  # (6, 4) current row of the step mean Phi_bar (continuous)
P_MU = P_M + 24  # (6,) its Gamma_bar entry for u
P_MR = P_MU + 6  # (6,) its Gamma_bar entry for U_r
P_SCAL = P_MR + 6  # scalars below
(Q_AA, Q_AS, Q_SDEC, Q_ADEC, Q_BIAS, Q_K, Q_MASS, Q_MKP, Q_MKD, Q_MLIM, Q_AMEAN) = range(11)
N_PAR = P_SCAL + 11
N_GAIN_ROW = 31
"""Columns of a gain-table row (DiscreteController.channel_row)."""

# log columns
L_QPOS, L_UM, L_US, L_V, L_OUT, L_I, L_F, L_MOTOR, L_UR = 0, 7, 13, 19, 25, 31, 37, 43, 44
N_LOG = 50
LOG_FIELDS = (("qpos", L_QPOS, 7), ("u_magnet", L_UM, 6), ("u_sensor", L_US, 6),
              ("sensor_voltage", L_V, 6), ("controller_output", L_OUT, 6),
              ("current", L_I, 6), ("force", L_F, 6), ("u_read", L_UR, 6))

# modifier rows (faults)
MOD_S_GAIN, MOD_S_BIAS, MOD_S_FLAG, MOD_S_VALUE, MOD_A_DEAD, MOD_OFF = range(6)
N_MOD = 6
# fault ops (faults.OP_*), repeated here as compile-time constants
OP_S_MODE, OP_S_BIAS, OP_A_DEAD, OP_A_GAIN, OP_LIMIT, OP_POWER = range(6)


def identity_mods() -> np.ndarray:
    """Sensor/amplifier modifiers (N_MOD, 6) that change nothing."""
    mods = np.zeros((N_MOD, N_CH))
    mods[MOD_S_GAIN] = 1.0
    return mods


_callback = None
_callback_ptr: int | None = None
_table = np.zeros((MAX_SLOTS, 2), dtype=np.int64)  # (mjData address, context address)
_lock = threading.Lock()
_users = 0


def _build_kernel():
    """The compiled per-step kernel (njit, cached) and the callback factory."""
    from numba import carray, cfunc, njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic
    def as_ptr(typingctx, addr):
        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)
        return types.voidptr(types.int64), codegen

    @intrinsic
    def as_int(typingctx, ptr):
        def codegen(context, builder, signature, args):
            return builder.ptrtoint(args[0], cgutils.intp_t)
        return types.int64(types.voidptr), codegen

    @njit(cache=True, nogil=True, error_model="numpy")
    def step(ctx, site, ctrl, qpos, qvel, xipos, xfrc, st, par, ref, evstep, evval, log,
             contact, mods, idx, ncon, fchg, gtab, noise):
        n = ctx[C_N]
        # fault changes due at this step (faults.NumpyFaults.apply)
        fi = ctx[C_FI]
        while fi < ctx[C_NFCHG] and fchg[fi, 0] == n:
            op = int(fchg[fi, 1])
            k = int(fchg[fi, 2])
            a, b = fchg[fi, 3], fchg[fi, 4]
            if op == OP_S_MODE:
                mods[MOD_S_FLAG, k] = a
                mods[MOD_S_VALUE, k] = b
            elif op == OP_S_BIAS:
                mods[MOD_S_BIAS, k] = a
            elif op == OP_A_DEAD:
                mods[MOD_A_DEAD, k] = 1.0 if a != 0.0 else 0.0
            elif op == OP_A_GAIN:
                g = int(a)
                for j in range(N_CS * N_CS):
                    par[P_AD + k * N_CS * N_CS + j] = gtab[g, j]
                for j in range(N_CS):
                    par[P_BU + k * N_CS + j] = gtab[g, 16 + j]
                    par[P_BR + k * N_CS + j] = gtab[g, 20 + j]
                par[P_AA + k] = gtab[g, 24]
                for j in range(N_CS):
                    par[P_M + k * N_CS + j] = gtab[g, 25 + j]
                par[P_MU + k] = gtab[g, 29]
                par[P_MR + k] = gtab[g, 30]
            elif op == OP_LIMIT:
                par[P_LOW + k] = a
                par[P_HIGH + k] = b
            elif op == OP_POWER:
                for j in range(N_CH):
                    mods[MOD_OFF, j] = 1.0 if a != 0.0 else 0.0
            fi += 1
        ctx[C_FI] = fi
        # sensor and magnet displacements (numpy: flat[sidx] - snom)
        us = st[S_SCRATCH:S_SCRATCH + N_CH]
        um = st[S_SCRATCH + N_CH:S_SCRATCH + 2 * N_CH]
        for k in range(N_CH):
            us[k] = site[idx[N_CH + k]] - par[P_SNOM + k]
            um[k] = site[idx[k]] - par[P_MNOM + k]
        logging = n == ctx[C_NEXTLOG]
        row = ctx[C_ROW]
        if logging:
            for j in range(7):
                log[row, L_QPOS + j] = qpos[j]
            for k in range(N_CH):
                log[row, L_US + k] = us[k]
                log[row, L_UM + k] = um[k]
                log[row, L_V + k] = st[S_X + k * N_CS]
                log[row, L_OUT + k] = st[S_UOUT + k]
            contact[row] = ncon > 0
        # sensor modifiers (identity by default)
        seen = st[S_SCRATCH + 2 * N_CH:S_SCRATCH + 3 * N_CH]
        nz = n - ctx[C_NOISE0]
        noisy = nz >= 0 and nz < ctx[C_NNOISE]
        for k in range(N_CH):
            flag = mods[MOD_S_FLAG, k]
            if flag == 1.0:
                seen[k] = mods[MOD_S_VALUE, k]
            elif flag == 2.0:
                seen[k] = st[S_LAST + k]
            else:
                r = mods[MOD_S_GAIN, k] * us[k] + mods[MOD_S_BIAS, k]
                if noisy:
                    r = r + noise[nz, k]
                seen[k] = r
            st[S_LAST + k] = seen[k]
            if logging:
                log[row, L_UR + k] = seen[k]
        # controller (DiscreteController.step)
        applied = st[S_SCRATCH + 3 * N_CH:S_SCRATCH + 4 * N_CH]
        integral = st[S_SCRATCH + 4 * N_CH:S_SCRATCH + 5 * N_CH]
        for k in range(N_CH):
            integral[k] = st[S_X + k * N_CS + 1]
        scal = P_SCAL
        if ctx[C_RATE] == 0:
            x = st[S_SCRATCH + 5 * N_CH:S_SCRATCH + 5 * N_CH + N_CS]
            for k in range(N_CH):
                base = S_X + k * N_CS
                for j in range(N_CS):
                    x[j] = st[base + j]
                mean = 0.0  # step-mean current m x + m_u u + m_r U_r
                for j in range(N_CS):
                    mean += par[P_M + k * N_CS + j] * x[j]
                mean = mean + par[P_MU + k] * seen[k]
                applied[k] = mean + par[P_MR + k] * par[P_REFV + k]
                for i in range(N_CS):
                    acc = 0.0
                    for j in range(N_CS):
                        acc += par[P_AD + (k * N_CS + i) * N_CS + j] * x[j]
                    acc = acc + par[P_BU + k * N_CS + i] * seen[k]
                    st[base + i] = acc + par[P_BR + k * N_CS + i] * par[P_REFV + k]
                out = 0.0
                for j in range(N_CS):
                    out += par[P_COUT + k * N_CS + j] * st[base + j]
                st[S_UOUT + k] = out + par[P_DOUT + k] * par[P_REFV + k]
        else:
            sdec, adec, cm = par[scal + Q_SDEC], par[scal + Q_ADEC], par[scal + Q_AMEAN]
            if ctx[C_COUNT] % ctx[C_SAMPLE] == 0:
                for k in range(N_CH):
                    base = S_X + k * N_CS
                    error = par[P_REFV + k] - st[base]
                    s1, s2 = st[base + 1], st[base + 2]
                    u_now = (par[P_COUT + k * N_CS + 1] * s1 + par[P_COUT + k * N_CS + 2] * s2
                             + par[P_DOUT + k] * error)
                    a = P_PIDAD + k * 4
                    p1 = par[a] * s1 + par[a + 1] * s2
                    p2 = par[a + 2] * s1 + par[a + 3] * s2
                    st[base + 1] = p1 + par[P_PIDBD + k * 2] * error
                    st[base + 2] = p2 + par[P_PIDBD + k * 2 + 1] * error
                    st[S_UOUT + k] = st[S_HELD + k] if ctx[C_DELAY] else u_now
                    st[S_HELD + k] = u_now
            for k in range(N_CH):
                base = S_X + k * N_CS
                st[base] = sdec * st[base] + (1 - sdec) * par[scal + Q_AS] * seen[k]
                target = par[P_AA + k] * st[S_UOUT + k]
                applied[k] = cm * st[base + 3] + (1 - cm) * target
                st[base + 3] = adec * st[base + 3] + (1 - adec) * target
        for k in range(N_CH):  # clamp, conditional integration
            base = S_X + k * N_CS
            command = par[P_AA + k] * st[S_UOUT + k]
            error = par[P_REFV + k] - st[base]
            low, high = par[P_LOW + k], par[P_HIGH + k]
            c = applied[k]
            applied[k] = low if c < low else (high if c > high else c)
            if (command > high and error > 0) or (command < low and error < 0):
                st[base + 1] = integral[k]
            c = st[base + 3]
            st[base + 3] = low if c < low else (high if c > high else c)
            if mods[MOD_A_DEAD, k] != 0.0 or mods[MOD_OFF, k] != 0.0:
                st[base + 3] = 0.0  # a dead pair's amplifier holds 0 A
        ctx[C_COUNT] += 1
        # dead pairs, force law
        bias, kk = par[scal + Q_BIAS], par[scal + Q_K]
        for k in range(N_CH):
            dead = mods[MOD_A_DEAD, k] != 0.0 or mods[MOD_OFF, k] != 0.0
            i = 0.0 if dead else applied[k]
            applied[k] = i
            if dead:
                f = 0.0
            elif ctx[C_LAW] == 0:
                f = par[P_KI + k] * (par[P_IW + k] + i) + par[P_KS + k] * um[k]
            else:
                offset = par[P_IW + k] + i
                upper = max(bias + offset, 0.0)
                lower = max(bias - offset, 0.0)
                gap = par[P_GAP + k]
                floor = 0.01 * gap
                up_gap = max(gap - um[k], floor)
                lo_gap = max(gap + um[k], floor)
                f = kk * (upper * upper / (up_gap * up_gap) - lower * lower / (lo_gap * lo_gap))
            ctrl[k] = f
            if logging:
                log[row, L_I + k] = i
                log[row, L_F + k] = f
        # motor (MotorController.force)
        body = ctx[C_BODY]
        fm = (par[scal + Q_MASS] * ref[2, n] + par[scal + Q_MKP] * (ref[0, n] - xipos[body, 0])
              + par[scal + Q_MKD] * (ref[1, n] - qvel[0]))
        lim = par[scal + Q_MLIM]
        ctrl[ctx[C_MA]] = max(-lim, min(lim, fm))
        evi = ctx[C_EVI]
        if evi < ctx[C_NEV] and n == evstep[evi]:
            for j in range(6):
                xfrc[body, j] = evval[evi, j]
            ctx[C_EVI] = evi + 1
        if logging:
            log[row, L_MOTOR] = ctrl[ctx[C_MA]]
            ctx[C_ROW] = row + 1
            ctx[C_NEXTLOG] += ctx[C_EVERY]
        ctx[C_N] = n + 1

    table_addr = _table.ctypes.data

    @cfunc(types.void(types.voidptr, types.voidptr), nogil=True, error_model="numpy")
    def callback(m, d):
        daddr = as_int(d)
        table = carray(as_ptr(table_addr), (MAX_SLOTS, 2), dtype=np.int64)
        caddr = 0
        for s in range(MAX_SLOTS):
            if table[s, 0] == daddr:
                caddr = table[s, 1]
                break
        if caddr == 0:
            return
        ctx = carray(as_ptr(caddr), (N_CTX,), dtype=np.int64)
        if ctx[C_N] >= ctx[C_STEPS]:
            return
        f64 = np.float64
        site = carray(as_ptr(ctx[C_SITE]), (ctx[C_NSITE] * 3,), dtype=f64)
        ctrl = carray(as_ptr(ctx[C_CTRL]), (ctx[C_NU],), dtype=f64)
        qpos = carray(as_ptr(ctx[C_QPOS]), (ctx[C_NQ],), dtype=f64)
        qvel = carray(as_ptr(ctx[C_QVEL]), (ctx[C_NV],), dtype=f64)
        xipos = carray(as_ptr(ctx[C_XIPOS]), (ctx[C_NBODY], 3), dtype=f64)
        xfrc = carray(as_ptr(ctx[C_XFRC]), (ctx[C_NBODY], 6), dtype=f64)
        st = carray(as_ptr(ctx[C_STATE]), (N_STATE,), dtype=f64)
        par = carray(as_ptr(ctx[C_PAR]), (N_PAR,), dtype=f64)
        ref = carray(as_ptr(ctx[C_REF]), (3, ctx[C_STEPS]), dtype=f64)
        nev = max(ctx[C_NEV], 1)
        evstep = carray(as_ptr(ctx[C_EVSTEP]), (nev,), dtype=np.int64)
        evval = carray(as_ptr(ctx[C_EVVAL]), (nev, 6), dtype=f64)
        log = carray(as_ptr(ctx[C_LOG]), (ctx[C_ROWS], N_LOG), dtype=f64)
        contact = carray(as_ptr(ctx[C_CONTACT]), (ctx[C_ROWS],), dtype=np.uint8)
        mods = carray(as_ptr(ctx[C_MODS]), (N_MOD, N_CH), dtype=f64)
        idx = carray(as_ptr(ctx[C_IDX]), (2 * N_CH,), dtype=np.int64)
        ncon = carray(as_ptr(daddr + ctx[C_NCON_OFF]), (1,), dtype=np.int32)[0]
        fchg = carray(as_ptr(ctx[C_FCHG]), (max(ctx[C_NFCHG], 1), 5), dtype=f64)
        gtab = carray(as_ptr(ctx[C_GTAB]), (max(ctx[C_NGTAB], 1), N_GAIN_ROW), dtype=f64)
        noise = carray(as_ptr(ctx[C_NOISE]), (max(ctx[C_NNOISE], 1), N_CH), dtype=f64)
        # payload: copy the load state's model bytes into the live model (faults.copy_fields)
        pi = ctx[C_PI]
        if pi < ctx[C_NPAY]:
            pstep = carray(as_ptr(ctx[C_PSTEP]), (ctx[C_NPAY], 2), dtype=np.int64)
            npf = ctx[C_NPF]
            paddr = carray(as_ptr(ctx[C_PADDR]), (npf, 3), dtype=np.int64)
            pval = carray(as_ptr(ctx[C_PVAL]), (ctx[C_NVAR], ctx[C_PTOT]), dtype=np.uint8)
            while pi < ctx[C_NPAY] and pstep[pi, 0] == ctx[C_N]:
                var = pstep[pi, 1]
                for f in range(npf):
                    dst = carray(as_ptr(paddr[f, 0]), (paddr[f, 1],), dtype=np.uint8)
                    off = paddr[f, 2]
                    for j in range(paddr[f, 1]):
                        dst[j] = pval[var, off + j]
                pi += 1
            ctx[C_PI] = pi
        step(ctx, site, ctrl, qpos, qvel, xipos, xfrc, st, par, ref, evstep, evval, log,
             contact, mods, idx, ncon, fchg, gtab, noise)

    c_step = _libmujoco().mj_step
    c_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    c_step.restype = None

    @njit(nogil=True)
    def run_steps(maddr, daddr, nstep):
        m = as_ptr(maddr)
        d = as_ptr(daddr)
        for _ in range(nstep):
            c_step(m, d)

    return callback, run_steps


def _libmujoco() -> ctypes.CDLL:
    """The libmujoco the bindings loaded (same file, so the same mjcb_control global)."""
    import glob
    import os

    found = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    found += sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco*.dylib")))
    if not found:
        raise RuntimeError("libmujoco not found next to the mujoco package")
    return ctypes.CDLL(found[0])


_run_steps = None


def compile_callback() -> int:
    """Compile (once per process) and return the address of the control callback."""
    global _callback, _callback_ptr, _run_steps
    with _lock:
        if _callback_ptr is None:
            _callback, _run_steps = _build_kernel()
            _run_steps(0, 0, 0)  # compile the stepping loop now, not inside a run
            _callback_ptr = ctypes.cast(_callback.ctypes, ctypes.c_void_p).value
        return _callback_ptr


def mj_step_nogil(m: mujoco.MjModel, d: mujoco.MjData, nstep: int) -> None:
    """mj_step(m, d) nstep times from compiled code with the GIL released.

    The bindings' ``mujoco.mj_step(m, d, nstep)`` holds the GIL (measured on 4.0.1: two
    threads step no faster than one), so threads would not use a second core. This calls the
    same C function of the same libmujoco. MuJoCo *errors* (not warnings) raised inside it
    are not turned into Python exceptions on this route; the twin meets none in normal runs.
    """
    compile_callback()
    _run_steps(m._address, d._address, nstep)


_ncon_offset: int | None = None


def ncon_offset() -> int:
    """Byte offset of mjData.ncon in the C struct (found once, checked on two states).

    The bindings give ``d.ncon`` but no field offsets. The scalars ncon, ne, nf, nl, nefc are
    consecutive int32 fields ahead of the array pointers, so the offset is where that
    five-int pattern matches in two states with different contact counts.
    """
    global _ncon_offset
    if _ncon_offset is not None:
        return _ncon_offset
    spec = mujoco.MjSpec.from_string(
        "<mujoco><worldbody><geom type='plane' size='1 1 .1'/>"
        "<body pos='0 0 0.05'><freejoint/><geom type='box' size='.1 .1 .1'/></body>"
        "<body pos='0 0 1'><freejoint/><geom type='sphere' size='.1'/></body>"
        "</worldbody></mujoco>")
    m = spec.compile()
    datas = [mujoco.MjData(m), mujoco.MjData(m)]
    mujoco.mj_forward(m, datas[0])
    datas[1].qpos[2] = 1.0  # lifted: no contacts
    mujoco.mj_forward(m, datas[1])
    if datas[0].ncon == datas[1].ncon:
        raise RuntimeError("ncon probe: contact counts do not differ")
    found = None
    for d in datas:
        end = _pointer_offset(d, d.qpos.ctypes.data)
        raw = np.frombuffer(ctypes.string_at(d._address, end), dtype=np.int32)
        want = np.array([d.ncon, d.ne, d.nf, d.nl, d.nefc], dtype=np.int32)
        windows = np.lib.stride_tricks.sliding_window_view(raw, 5)
        hits = {4 * int(k) for k in np.flatnonzero((windows == want).all(axis=1))}
        found = hits if found is None else found & hits
    if not found or len(found) != 1:
        raise RuntimeError("could not locate mjData.ncon in this mujoco build")
    _ncon_offset = found.pop()
    return _ncon_offset


def _pointer_offset(d: mujoco.MjData, value: int, limit: int = 1 << 24) -> int:
    """Byte offset in the mjData struct of the pointer field holding `value`."""
    chunk = 1 << 16
    for start in range(0, limit, chunk):
        raw = np.frombuffer(ctypes.string_at(d._address + start, chunk), dtype=np.uint64)
        hit = np.flatnonzero(raw == np.uint64(value))
        if hit.size:
            return start + 8 * int(hit[0])
    raise RuntimeError("pointer field not found in mjData")


class CompiledStepper:
    """The per-twin context and arrays of one compiled run (built from a reset Twin)."""

    def __init__(self, twin: Twin, steps: int, every: int, rows: int,
                 ref: np.ndarray, changes: list[tuple[int, np.ndarray]],
                 plan: FaultPlan | None = None) -> None:
        from .faults import build_plan

        m, d = twin.model, twin.data
        plan = build_plan(twin, steps) if plan is None else plan
        ctl, law = twin.controller, twin.forces
        self.twin = twin
        self.mods = identity_mods()
        self.log = np.zeros((rows, N_LOG))
        self.contact = np.zeros(rows, dtype=np.uint8)
        self.ref = np.ascontiguousarray(ref, dtype=float)
        nev = len(changes)
        self.evstep = np.array([c[0] for c in changes] or [-1], dtype=np.int64)
        self.evval = np.array([c[1] for c in changes] or [np.zeros(6)], dtype=float)
        self.idx = np.concatenate([twin._magnet_index, twin._sensor_index]).astype(np.int64)
        self.state = np.zeros(N_STATE)
        self.state[S_X:S_UOUT] = ctl.state.reshape(-1)
        self.state[S_UOUT:S_HELD] = ctl.u_out
        self.par = _parameters(twin)
        # faults: change table, gain table, noise block, payload model patches
        self.fchg = np.ascontiguousarray(plan.changes if len(plan.changes) else np.zeros((1, 5)))
        self.gtab = np.ascontiguousarray(plan.gains if len(plan.gains)
                                         else np.zeros((1, N_GAIN_ROW)))
        self.noise = np.ascontiguousarray(plan.noise if len(plan.noise) else np.zeros((1, N_CH)))
        self.pstep = np.array(plan.payload_steps or [(-1, 0)], dtype=np.int64).reshape(-1, 2)
        addr, blocks, off = [], [], 0
        for name in plan.fields:
            live = getattr(m, name)
            if not live.flags.c_contiguous:
                raise RuntimeError(f"model field {name} is not contiguous")
            addr.append((live.ctypes.data, live.nbytes, off))
            off += live.nbytes
        for v in plan.variants:
            blocks.append(np.concatenate([np.frombuffer(np.ascontiguousarray(getattr(v, name))
                                                        .tobytes(), dtype=np.uint8)
                                          for name in plan.fields] or [np.zeros(0, np.uint8)]))
        self.paddr = np.array(addr or [(0, 0, 0)], dtype=np.int64).reshape(-1, 3)
        self.pval = np.ascontiguousarray(np.stack(blocks) if blocks else
                                         np.zeros((1, 1), np.uint8))
        ctx = self.ctx = np.zeros(N_CTX, dtype=np.int64)
        arrays = {C_SITE: d.site_xpos, C_CTRL: d.ctrl, C_QPOS: d.qpos, C_QVEL: d.qvel,
                  C_XIPOS: d.xipos, C_XFRC: d.xfrc_applied, C_STATE: self.state,
                  C_PAR: self.par, C_REF: self.ref, C_EVSTEP: self.evstep, C_EVVAL: self.evval,
                  C_LOG: self.log, C_CONTACT: self.contact, C_MODS: self.mods, C_IDX: self.idx,
                  C_FCHG: self.fchg, C_GTAB: self.gtab, C_NOISE: self.noise,
                  C_PSTEP: self.pstep, C_PADDR: self.paddr, C_PVAL: self.pval}
        for slot, arr in arrays.items():
            if not arr.flags.c_contiguous:
                raise RuntimeError("compiled path needs contiguous arrays")
            ctx[slot] = arr.ctypes.data
        ctx[C_NSITE], ctx[C_NU], ctx[C_NQ], ctx[C_NV], ctx[C_NBODY] = \
            m.nsite, m.nu, m.nq, m.nv, m.nbody
        ctx[C_STEPS], ctx[C_EVERY], ctx[C_ROWS], ctx[C_NEV] = steps, every, rows, nev
        ctx[C_NCON_OFF] = ncon_offset()
        ctx[C_BODY], ctx[C_MA] = twin.body, twin.motor_actuator
        ctx[C_RATE] = 0 if ctl.rate is ControllerRate.CONTINUOUS else 1
        ctx[C_SAMPLE], ctx[C_DELAY] = ctl.sample_steps, int(ctl.delay)
        ctx[C_LAW] = 0 if law.law is ForceLaw.LINEAR else 1
        ctx[C_COUNT] = ctl._step_count
        ctx[C_NFCHG], ctx[C_NGTAB] = len(plan.changes), len(plan.gains)
        ctx[C_NOISE0], ctx[C_NNOISE] = plan.noise_start, len(plan.noise)
        ctx[C_NPAY], ctx[C_NPF] = len(plan.payload_steps), len(plan.fields)
        ctx[C_PTOT], ctx[C_NVAR] = self.pval.shape[1], self.pval.shape[0]
        self._slot: int | None = None

    @property
    def steps_done(self) -> int:
        return int(self.ctx[C_N])

    @property
    def rows(self) -> int:
        return int(self.ctx[C_ROW])

    def views(self) -> dict[str, np.ndarray]:
        """Log columns in the numpy path's layout (views of the compiled log)."""
        return {name: self.log[:, c:c + w] for name, c, w in LOG_FIELDS}

    def __enter__(self) -> CompiledStepper:
        global _users
        compile_callback()
        with _lock:
            free = np.flatnonzero(_table[:, 0] == 0)
            if free.size == 0:
                raise RuntimeError(f"more than {MAX_SLOTS} compiled twins stepping at once")
            if _users == 0:
                current = mujoco.get_mjcb_control()
                if current is not None:
                    raise RuntimeError("another mjcb_control callback is installed; the "
                                       "compiled twin will not overwrite it (use engine = "
                                       "\"numpy\")")
                mujoco.set_mjcb_control(_callback.ctypes)
            _users += 1
            self._slot = int(free[0])
            _table[self._slot, 1] = self.ctx.ctypes.data
            _table[self._slot, 0] = self.twin.data._address
        return self

    def __exit__(self, *exc: object) -> None:
        global _users
        with _lock:
            if self._slot is not None:
                _table[self._slot] = 0
                self._slot = None
            _users -= 1
            if _users == 0:
                mujoco.set_mjcb_control(None)

    def sync_controller(self) -> None:
        """Copy the compiled channel state back into the twin's DiscreteController."""
        ctl = self.twin.controller
        ctl.state.reshape(-1)[:] = self.state[S_X:S_UOUT]
        ctl.u_out = self.state[S_UOUT:S_HELD].copy()
        ctl._step_count = int(self.ctx[C_COUNT])
        if ctl.rate is not ControllerRate.CONTINUOUS:
            ctl._held = self.state[S_HELD:S_HELD + N_CH].copy()


def _parameters(twin: Twin) -> np.ndarray:
    """The flat float64 parameter array the kernel reads (layout P_*, Q_*)."""
    ctl, law, mot = twin.controller, twin.forces, twin.motor
    e = twin.params.electronics
    from ..controllers.controller import channel_matrices

    mats = channel_matrices(twin.params)
    par = np.zeros(N_PAR)
    if ctl.rate is ControllerRate.CONTINUOUS:
        par[P_AD:P_BU] = ctl._ad.reshape(-1)
        par[P_BU:P_BR] = ctl._bu.reshape(-1)
        par[P_BR:P_COUT] = ctl._br.reshape(-1)
        par[P_M:P_MU] = ctl._m.reshape(-1)
        par[P_MU:P_MR], par[P_MR:P_SCAL] = ctl._mu, ctl._mr
        sdec = adec = amean = 0.0
    else:
        par[P_PIDAD:P_PIDBD] = ctl._pid_ad.reshape(-1)
        par[P_PIDBD:P_GAP] = ctl._pid_bd[:, :, 0].reshape(-1)
        sdec, adec, amean = ctl._sensor_decay, ctl._amp_decay, ctl._amp_mean
    par[P_COUT:P_DOUT] = mats.c_out.reshape(-1)
    par[P_DOUT:P_REFV] = mats.d_out[:, 1]
    par[P_REFV:P_LOW] = ctl.reference
    par[P_LOW:P_HIGH] = np.broadcast_to(ctl.low, N_CH)
    par[P_HIGH:P_PIDAD] = np.broadcast_to(ctl.high, N_CH)
    par[P_GAP:P_KS], par[P_KS:P_KI] = law.gap, law.ks
    par[P_KI:P_IW], par[P_IW:P_MNOM] = law.ki, law.i_weight
    par[P_MNOM:P_SNOM], par[P_SNOM:P_AA] = twin._magnet_nominal, twin._sensor_nominal
    par[P_AA:P_M] = ctl.amp_gain
    s = P_SCAL
    par[s + Q_AA], par[s + Q_AS] = e.amplifier_gain, e.sensor_gain
    par[s + Q_SDEC], par[s + Q_ADEC], par[s + Q_AMEAN] = sdec, adec, amean
    par[s + Q_BIAS], par[s + Q_K] = law.bias, law.k
    par[s + Q_MASS], par[s + Q_MKP], par[s + Q_MKD] = mot.mass, mot.kp, mot.kd
    par[s + Q_MLIM] = mot.force_limit
    return par


__all__ = ["MAX_SLOTS", "CompiledStepper", "compile_callback", "identity_mods",
           "mj_step_nogil", "ncon_offset"]
