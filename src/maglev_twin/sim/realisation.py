"""The controller and channel electronics as the twin steps them: exact per-step matrices.

Analog parts advance every physics step dt by exact zero-order hold of their inputs (the sensor
reading, and a digital controller's held output), and the current applied over the step is the
exact *mean* of the channel current over that step (:func:`zoh_mean`), not its start value,
which would add about half a step of delay. With an analog controller the whole chain (sensor
lag, controller, amplifier lag) of each controller block is one such system, so the twin's loop
converges to the continuous one with no delay error. With a digital controller the analog
blocks are each channel's sensor and amplifier lags, and the controller runs as a discrete
system every `sample_steps` physics steps, reading the sensor voltages.

Blocks are padded to common sizes; the kernel steps them by tiles of the rows of
:meth:`Realisation.step_rows` (kernel.step_tiles). Variants: one set of analog matrices per
amplifier-gain configuration the run needs (0 = nominal; ``amplifier_gain`` faults switch
between them).

State of an analog block, for a controller block over channels K (analog controller):
[v_s (K), controller states, i (K)]; inputs w = [u_seen (K)], and with `inject` also the
voltages E (K) added at the sensor outputs (the controller reads v_s + E; ISO 14839-3
sensitivity measurement). Digital: one block per channel, [v_s, i], inputs [u_seen, U_out]
(an injected voltage is added where the controller samples v_s).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from ..controllers.controller import Block, Controller
from ..model.parameters import CHANNELS, ParameterError, Parameters

N_CH = len(CHANNELS)
TAYLOR_ORDER = 18
"""Terms of the Taylor series of :func:`expm` after scaling to a 1-norm of at most 1/4: the
truncation error is below 0.25^19 / 19! ~ 1e-23, far under double precision."""
TAYLOR_NORM_LIMIT = 1e4
"""Largest 1-norm :func:`expm` takes by Taylor series (at most 16 squarings); above it,
scipy's Pade approximant, whose squarings follow the norms of powers of the matrix (an
ill-scaled realisation of a high-order law has entries near 1e27 yet a modest spectrum)."""


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small square matrix: scaling and squaring of a Taylor series,
    with matrix products only, for 1-norms up to TAYLOR_NORM_LIMIT; scipy.linalg.expm above.

    scipy.linalg.expm alone would do, but its LAPACK solve costs 5-30 ms on a 9 x 9 matrix on
    this 2-core machine under load (OpenBLAS threads contending; 0.1 ms with one BLAS thread),
    and a batch realises every run's chain: the Taylor route takes about 0.1 ms and agrees with
    scipy to 1e-13 relative on the PID chain (1-norm 645 at dt = 2 us; a test checks).
    """
    norm = float(np.abs(a).sum(axis=0).max())
    if norm > TAYLOR_NORM_LIMIT:
        return scipy.linalg.expm(a)
    squarings = max(0, int(np.ceil(np.log2(norm / 0.25)))) if norm > 0.25 else 0
    x = a / 2.0**squarings
    eye = np.eye(a.shape[0])
    out = eye
    for k in range(TAYLOR_ORDER, 0, -1):  # Horner: I + x (I + x/2 (I + x/3 (...)))
        out = eye + (x @ out) / k
    for _ in range(squarings):
        out = out @ out
    return out


def zoh_mean(a: np.ndarray, b: np.ndarray, dt: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ZOH transition (A_d, B_d) and the exact step mean (Phi_bar, Gamma_bar) of dx/dt = a x + b w.

    With w held over [0, dt], x(tau) = e^{a tau} x_0 + int_0^tau e^{a s} ds b w, and its mean
    over the step is x_bar = Phi_bar x_0 + Gamma_bar w. All four come from one expm of the
    augmented system z = [x; w; xi], dx/dt = a x + b w, dw/dt = 0, dxi/dt = x.
    """
    n, m = a.shape[0], b.shape[1]
    block = np.zeros((2 * n + m, 2 * n + m))
    block[:n, :n] = a * dt
    block[:n, n:n + m] = b * dt
    block[n + m:, :n] = np.eye(n) * dt
    phi = expm(block)
    return (phi[:n, :n], phi[:n, n:n + m], phi[n + m:, :n] / dt, phi[n + m:, n:n + m] / dt)


@dataclass(frozen=True)
class ChannelSystem:
    """One analog block in continuous time: dz/dt = a z + b w; U_out = cu z (V, analog
    controller; a digital one holds its own output).

    channels: the channels whose sensor and amplifier it holds; vs, cur: state index of each
    one's sensor voltage and current; ctrl: slice of the controller states (analog controller);
    inputs: index of each input in the kernel's input vector [u_seen (6), U_held (6),
    E (6)].
    """

    a: np.ndarray
    b: np.ndarray
    cu: np.ndarray
    channels: tuple[int, ...]
    vs: tuple[int, ...]
    cur: tuple[int, ...]
    ctrl: slice
    inputs: tuple[int, ...]


def channel_system(p: Parameters, block: Block | None, channels: Sequence[int],
                   amp_gain: np.ndarray, inject: bool = False) -> ChannelSystem:
    """The analog chain of `channels`: sensor lags, the analog controller `block` (None: the
    controller is digital and U_out is an input), amplifier lags with gains amp_gain (A/V).

    inject (analog controller): the voltages E (V) added at the sensor outputs are inputs too;
    they enter wherever the controller reads v_s (every column of a on v_s but the sensor
    lag's own), so the controller sees v_s + E.
    """
    e = p.electronics
    ts, ta = e.sensor_time_constant, e.amplifier_time_constant
    nk = len(channels)
    gain = np.asarray(amp_gain, dtype=float)[list(channels)]
    if block is None:
        nc = 0
        ac = np.zeros((0, 0))
        bc = np.zeros((0, nk))
        cc = np.zeros((nk, 0))
        dc = np.zeros((nk, nk))
    else:
        ac, bc, cc, dc = block.matrices()
        nc = ac.shape[0]
    n = 2 * nk + nc
    vs = slice(0, nk)
    xc = slice(nk, nk + nc)
    cur = slice(nk + nc, n)
    a = np.zeros((n, n))
    a[vs, vs] = -np.eye(nk) / ts
    # U_out = Cc x - Dc v (analog controller: e = -v, U_r = 0)
    cu = np.zeros((nk, n))
    cu[:, xc] = cc
    cu[:, vs] = -dc
    a[xc, vs] = -bc
    a[xc, xc] = ac
    a[cur, :] = (gain / ta)[:, None] * cu
    a[cur, cur] -= np.eye(nk) / ta
    if block is None:  # inputs [u_seen, U_held]
        b = np.zeros((n, 2 * nk))
        b[vs, :nk] = np.diag(e.sensor_gains[list(channels)] / ts)
        b[cur, nk:] = np.diag(gain / ta)
        inputs = (*channels, *(N_CH + k for k in channels))
    else:
        b = np.zeros((n, nk))
        b[vs, :] = np.diag(e.sensor_gains[list(channels)] / ts)
        inputs = tuple(channels)
        if inject:
            b_e = a[:, vs].copy()
            b_e[vs] = 0.0
            b = np.hstack([b, b_e])
            inputs = (*inputs, *(2 * N_CH + k for k in channels))
    return ChannelSystem(a, b, cu, tuple(channels), tuple(range(nk)),
                         tuple(range(nk + nc, n)), xc, inputs)


@dataclass(frozen=True)
class Realisation:
    """Everything the kernel needs of the controller and electronics, as padded arrays.

    Analog blocks (nb): ad (V, nb, nx, nx), bd (V, nb, nx, nw), mean current rows mx (V, nb, no,
    nx) and mw (V, nb, no, nw), U_out rows ux (nb, no, nx) (analog
    controller), sizes nx/nw/no (nb,), input indices w_index (nb, nw), output channels
    out_channel (nb, no). Per channel (6): vs_at and cur_at = (block, state) of its sensor
    voltage and current. Integrating states (ni): int_at (ni, 2) = (block, state), in the analog
    blocks (analog controller) or the digital ones, int_weight (ni, 6): their weight in each
    channel's U_out (the sign that anti-windup tests). Digital controller blocks (nd): cad, cbd,
    ccd, cdd, sizes dx/dn (nd,), channel lists d_channel (nd, dn); sample_steps (0: analog).
    """

    ad: np.ndarray
    bd: np.ndarray
    mx: np.ndarray
    mw: np.ndarray
    ux: np.ndarray
    nx: np.ndarray
    nw: np.ndarray
    no: np.ndarray
    w_index: np.ndarray
    out_channel: np.ndarray
    vs_at: np.ndarray
    cur_at: np.ndarray
    int_at: np.ndarray
    int_weight: np.ndarray
    int_digital: bool
    cad: np.ndarray
    cbd: np.ndarray
    ccd: np.ndarray
    cdd: np.ndarray
    dx: np.ndarray
    dn: np.ndarray
    d_channel: np.ndarray
    sample_steps: int
    systems: tuple[ChannelSystem, ...]

    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The nominal analog step as stacked matrices over all blocks: z+ = A_d z + B_w w and
        the mean current over the step M z + M_w w, with z the blocks' states in block order
        and w the kernel's inputs [u_s (6 sensor readings), U_held (6 digital outputs; zero
        columns with an analog controller)]; and the index in z of each channel's sensor
        voltage."""
        if int(self.w_index.max()) >= 2 * N_CH:
            raise ValueError("stacked(): realisations without injection inputs only")
        sizes = [int(n) for n in self.nx]
        off = np.concatenate([[0], np.cumsum(sizes)])
        nz = int(off[-1])
        ad, bw = np.zeros((nz, nz)), np.zeros((nz, 2 * N_CH))
        m, mw = np.zeros((N_CH, nz)), np.zeros((N_CH, 2 * N_CH))
        for b, n in enumerate(sizes):
            rows = slice(off[b], off[b] + n)
            ad[rows, rows] = self.ad[0, b, :n, :n]
            for j in range(int(self.nw[b])):
                k = int(self.w_index[b, j])
                bw[rows, k] += self.bd[0, b, :n, j]
            for i in range(int(self.no[b])):
                k = int(self.out_channel[b, i])
                m[k, rows] = self.mx[0, b, i, :n]
                for j in range(int(self.nw[b])):
                    mw[k, int(self.w_index[b, j])] += self.mw[0, b, i, j]
        vs = np.array([off[b] + s for b, s in self.vs_at], dtype=np.int64)
        return ad, bw, m, mw, vs

    def step_rows(self) -> np.ndarray:
        """The analog step of each variant and block as rows over the block's vector [z; w]
        (its n states, then its nw inputs): rows 0..n-1 give z+, rows n..n+no-1 the mean
        currents over the step; shape (V, nb, nx + no, nx + nw), zero-padded."""
        nv, nb, nx = self.ad.shape[:3]
        nw, no = self.bd.shape[3], self.mx.shape[2]
        rows = np.zeros((nv, nb, nx + no, nx + nw))
        for b in range(nb):
            n, m, k = int(self.nx[b]), int(self.nw[b]), int(self.no[b])
            rows[:, b, :n, :n] = self.ad[:, b, :n, :n]
            rows[:, b, :n, n:n + m] = self.bd[:, b, :n, :m]
            rows[:, b, n:n + k, :n] = self.mx[:, b, :k, :n]
            rows[:, b, n:n + k, n:n + m] = self.mw[:, b, :k, :m]
        return rows


def sample_steps_of(ctl: Controller, dt: float, key: str = "controller.sample_time") -> int:
    """Physics steps (of dt, s) per controller sample (0 for an analog controller); errors
    name `key`, the setting that gave the sample time."""
    if not ctl.digital:
        return 0
    ratio = ctl.sample_time / dt
    if not 1.0 - 1e-9 <= ratio <= 1e8:
        raise ParameterError(f"{key}: {ctl.sample_time:g} s must lie between the physics step "
                             f"({dt:g} s) and 1e8 steps")
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-6 * ratio:
        raise ParameterError(f"{key}: {ctl.sample_time:g} s is not a whole number of physics "
                             f"steps ({dt:g} s)")
    return steps


def _pad(arrays: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    out = np.zeros((len(arrays), *shape))
    for k, a in enumerate(arrays):
        out[(k, *(slice(0, s) for s in a.shape))] = a
    return out


def _zoh_means(systems: Sequence[ChannelSystem], dt: float,
               memo: dict[tuple[Any, ...], tuple[np.ndarray, ...]]) -> list[tuple[np.ndarray, ...]]:
    """zoh_mean of each system; equal systems (z1-z4 under one law) share one expm via `memo`."""
    out = []
    for s in systems:
        key = (s.a.shape, s.b.shape, s.a.tobytes(), s.b.tobytes())
        if key not in memo:
            memo[key] = zoh_mean(s.a, s.b, dt)
        out.append(memo[key])
    return out


def realise(p: Parameters, ctl: Controller, dt: float,
            amp_variants: Sequence[np.ndarray] | None = None, inject: bool = False
            ) -> Realisation:
    """The per-step realisation of controller `ctl` with the electronics of `p` at step dt.

    amp_variants: the amplifier-gain vectors (A/V per channel) the run switches between; the
    first is the nominal one (default: A_a on every channel). inject: the analog blocks also
    take the voltages injected at the sensor outputs (see channel_system).
    """
    nominal = np.full(N_CH, p.electronics.amplifier_gain)
    variants = [nominal] if amp_variants is None else [np.asarray(g, float) for g in amp_variants]
    steps = sample_steps_of(ctl, dt)
    if steps:
        groups: list[tuple[Block | None, tuple[int, ...]]] = [(None, (k,)) for k in range(N_CH)]
    else:
        groups = [(b, b.channels) for b in ctl.blocks]
    per_variant = [[channel_system(p, blk, chans, g, inject) for blk, chans in groups]
                   for g in variants]
    systems = per_variant[0]
    nx = np.array([s.a.shape[0] for s in systems])
    nw = np.array([s.b.shape[1] for s in systems])
    no = np.array([len(s.channels) for s in systems])
    analog = _analog_steps(per_variant, dt, int(nx.max()), int(nw.max()), int(no.max()))
    vs_at = np.zeros((N_CH, 2), np.int64)
    cur_at = np.zeros((N_CH, 2), np.int64)
    for b, s in enumerate(systems):
        for j, k in enumerate(s.channels):
            vs_at[k] = (b, s.vs[j])
            cur_at[k] = (b, s.cur[j])
    digital, int_at, int_weight = (_digital_law(ctl.discretised()) if steps else
                                   _analog_law(ctl, systems))
    if ctl.anti_windup == "none":
        int_at, int_weight = [], []
    if not all(np.all(np.isfinite(arr)) for arr in (*analog.values(), *digital.values())):
        raise ParameterError(f"controller: its exact step at dt = {dt:g} s is not finite "
                             f"(the law's entries are too large for double precision)")
    return Realisation(
        **analog, ux=_pad([s.cu for s in systems], (int(no.max()), int(nx.max()))),
        nx=nx.astype(np.int64), nw=nw.astype(np.int64), no=no.astype(np.int64),
        w_index=_pad([np.array(s.inputs, float) for s in systems],
                     (int(nw.max()),)).astype(np.int64),
        out_channel=_pad([np.array(s.channels, float) for s in systems],
                         (int(no.max()),)).astype(np.int64),
        vs_at=vs_at, cur_at=cur_at,
        int_at=np.array(int_at, np.int64).reshape(-1, 2),
        int_weight=np.array(int_weight, float).reshape(-1, N_CH), int_digital=bool(steps),
        **digital, sample_steps=steps, systems=tuple(systems))


def _analog_steps(per_variant: Sequence[Sequence[ChannelSystem]], dt: float, nx: int, nw: int,
                  no: int) -> dict[str, np.ndarray]:
    """The analog blocks' exact step over dt for each amplifier variant, padded to nx states,
    nw inputs and no outputs: ad, bd (variant, block, ...) and the step-mean currents' rows
    mx, mw."""
    ad, bd, mx, mw = [], [], [], []
    memo: dict[tuple[Any, ...], tuple[np.ndarray, ...]] = {}
    for sys_list in per_variant:
        mats = _zoh_means(sys_list, dt, memo)
        ad.append(_pad([m[0] for m in mats], (nx, nx)))
        bd.append(_pad([m[1] for m in mats], (nx, nw)))
        mx.append(_pad([m[2][list(s.cur)] for m, s in zip(mats, sys_list, strict=True)],
                       (no, nx)))
        mw.append(_pad([m[3][list(s.cur)] for m, s in zip(mats, sys_list, strict=True)],
                       (no, nw)))
    return {"ad": np.stack(ad), "bd": np.stack(bd), "mx": np.stack(mx), "mw": np.stack(mw)}


def _digital_law(dctl: Controller) -> tuple[dict[str, np.ndarray], list[tuple[int, int]],
                                            list[np.ndarray]]:
    """A discrete controller's padded blocks (cad, cbd, ccd, cdd, their sizes dx, dn and
    channels d_channel) and its integrating states: (block, state) and each one's weight
    in the six channel outputs."""
    dblocks = dctl.blocks
    dm = [b.matrices() for b in dblocks]
    dx = np.array([m[0].shape[0] for m in dm], np.int64)
    dn = np.array([len(b.channels) for b in dblocks], np.int64)
    sx, sn = max(1, int(dx.max())), int(dn.max())
    law = {"cad": _pad([m[0] for m in dm], (sx, sx)), "cbd": _pad([m[1] for m in dm], (sx, sn)),
           "ccd": _pad([m[2] for m in dm], (sn, sx)), "cdd": _pad([m[3] for m in dm], (sn, sn)),
           "dx": dx, "dn": dn,
           "d_channel": _pad([np.array(b.channels, float) for b in dblocks],
                             (sn,)).astype(np.int64)}
    return law, *_integrators(dblocks, [0] * len(dblocks))


def _analog_law(ctl: Controller, systems: Sequence[ChannelSystem]
                ) -> tuple[dict[str, np.ndarray], list[tuple[int, int]], list[np.ndarray]]:
    """An analog controller (stepped inside its channels' systems): empty discrete blocks and
    its integrating states as (block, row of the block's state vector) and weights."""
    law = {"cad": np.zeros((1, 1, 1)), "cbd": np.zeros((1, 1, 1)), "ccd": np.zeros((1, 1, 1)),
           "cdd": np.zeros((1, 1, 1)), "dx": np.zeros(1, np.int64), "dn": np.zeros(1, np.int64),
           "d_channel": np.zeros((1, 1), np.int64)}
    return law, *_integrators(ctl.blocks, [s.ctrl.start for s in systems])


def _integrators(blocks: Sequence[Block], first_state: Sequence[int]
                 ) -> tuple[list[tuple[int, int]], list[np.ndarray]]:
    """Each block's integrating states as (block, first_state[block] + state) and each one's
    weight in the six channel outputs (its column of the block's C)."""
    int_at, int_weight = [], []
    for b, (blk, first) in enumerate(zip(blocks, first_state, strict=True)):
        cc = blk.matrices()[2]
        for j in np.flatnonzero(blk.integrating):
            w = np.zeros(N_CH)
            w[list(blk.channels)] = cc[:, j]
            int_at.append((b, first + int(j)))
            int_weight.append(w)
    return int_at, int_weight


__all__ = ["ChannelSystem", "Realisation", "channel_system", "expm", "realise", "sample_steps_of",
           "zoh_mean"]
