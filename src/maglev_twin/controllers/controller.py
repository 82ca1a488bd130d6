"""Controllers as data: a linear law from the six error voltages to the six amplifier commands.

A :class:`Controller` maps e = U_r - U_s (V, the six channels' error voltages, CHANNELS order)
to U_out (V, the six amplifier commands). It is made of :class:`Block` s, each a python-control
``StateSpace`` reading some channels' errors and driving the same channels' commands: six SISO
blocks for a decentralised law (the paper's PID, or any transfer function per channel), one
6x6 block for a MIMO law (modal control, an LQG from python-control). A block is continuous
(``dt = 0``) or discrete (its own sample time). The twin and every analysis take the same
object, so a controller is written once and can be printed, plotted, discretised and reused
with python-control.

How it is run: an analog (continuous) controller runs inside the channel electronics, exactly
(see :mod:`maglev_twin.sim.realisation`); a digital one (``sample_time`` set) samples the
sensor voltages every ``sample_time``, is discretised there (``"zoh"`` or ``"tustin"``; a
discrete block is used as given), holds its output, and optionally delays it by one sample
(computation delay). ``output_limit`` (V) clips a digital controller's output at each sample.

Anti-windup (``"conditional"``): each block marks its *integrating* states (poles at s = 0,
or z = 1, separated from the rest by :func:`separate_integrators`). Over a step in which a
channel's current sits at its limit (the amplifier clamp) or its digital output is clipped,
every integrating state whose change pushes that channel further into the limit (its weight in
that channel's output times its change has the sign of the limit) keeps its previous value.
For the PID this is conditional integration of the integrator alone. ``"none"`` never freezes.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg

from ..model.parameters import CHANNELS, Gains, ParameterError, Parameters

if TYPE_CHECKING:
    import control

N_CH = len(CHANNELS)
KINDS = ("pid", "modal", "transfer_function", "state_space")
DISCRETISATIONS = ("zoh", "tustin")
ANTI_WINDUP = ("conditional", "none")
MAX_STATES = 256
"""Most states a controller may have: its loop's frequency responses (margins, frequency,
tuning) cost O(n^3) a point, 30-75 s for `margins` and 40-180 s for `frequency` near 256
states (2026-12-24, 2-core AMD EPYC), and a twin step grows as the states' square. An LQG
over the 34-state plant needs 34."""


@dataclass(frozen=True, eq=False)
class StateMatrices:
    """A continuous state-space law as plain arrays, with its signal names: what a PID Block
    holds until a python-control StateSpace is asked for (importing python-control takes
    about a second, and a twin run does not need it)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    state_labels: tuple[str, ...]
    input_labels: tuple[str, ...]
    output_labels: tuple[str, ...]
    name: str
    dt: float = 0.0

    @property
    def nstates(self) -> int:
        return self.a.shape[0]

    def statespace(self) -> control.StateSpace:
        """The same law as a python-control StateSpace."""
        import control

        return control.ss(self.a, self.b, self.c, self.d, self.dt,
                          states=list(self.state_labels), inputs=list(self.input_labels),
                          outputs=list(self.output_labels), name=self.name)


@dataclass(frozen=True)
class Block:
    """One LTI piece of a controller: it reads the errors of `channels` and drives their
    commands. `integrating[j]` is True for state j that anti-windup may freeze.

    source: a python-control StateSpace, or the StateMatrices of one (then `system` builds
    the StateSpace on first use).
    """

    source: control.StateSpace | StateMatrices
    channels: tuple[int, ...]
    integrating: tuple[bool, ...]

    @functools.cached_property
    def system(self) -> control.StateSpace:
        """The block's law as a python-control StateSpace."""
        src = self.source
        return src.statespace() if isinstance(src, StateMatrices) else src

    @property
    def dt(self) -> float:
        """Sample time (s) of a discrete law, 0 for a continuous one."""
        return float(self.source.dt or 0.0)

    @property
    def state_labels(self) -> list[str]:
        return list(self.source.state_labels)

    @property
    def nstates(self) -> int:
        return int(self.source.nstates)

    @property
    def discrete(self) -> bool:
        return bool(self.dt)

    def settled_state(self, e0: np.ndarray) -> np.ndarray:
        """The state at rest under a constant error e0 (V): integrating states 0, the others
        at their steady state (0 where the rest has no unique one)."""
        a, b, _, _ = self.matrices()
        x = np.zeros(a.shape[0])
        rest = ~np.array(self.integrating, dtype=bool)
        if rest.any():
            a_rr = a[np.ix_(rest, rest)] - (np.eye(int(rest.sum())) if self.discrete else 0.0)
            with contextlib.suppress(np.linalg.LinAlgError):
                x[rest] = -np.linalg.solve(a_rr, b[rest] @ np.asarray(e0, dtype=float))
        return x

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) as float arrays."""
        s = self.source
        if isinstance(s, StateMatrices):
            return s.a, s.b, s.c, s.d
        return tuple(np.asarray(m, dtype=float).reshape(shape) for m, shape in (
            (s.A, (s.nstates, s.nstates)), (s.B, (s.nstates, s.ninputs)),
            (s.C, (s.noutputs, s.nstates)), (s.D, (s.noutputs, s.ninputs))))


@dataclass(frozen=True)
class ModalStructure:
    """What a modal controller is made of: sensor voltages -> mode errors (T_in, 5 x 6), one
    SISO law per mode, mode commands -> channel commands (T_out, 6 x 5). Modes in MODES order."""

    sensor_to_mode: np.ndarray
    mode_to_channel: np.ndarray
    laws: tuple[Block, ...]


@dataclass(frozen=True)
class Controller:
    """A controller between the six error voltages and the six amplifier commands (V).

    kind: "pid" | "modal" | "transfer_function" | "state_space" (how it was made); blocks: the
    LTI pieces; sample_time: None for an analog law, else the digital rate's period (s);
    discretisation: "zoh" | "tustin" for continuous blocks run digitally; delay: one-sample
    computation delay (digital only); output_limit: |U_out| (V) clip of a digital output;
    anti_windup: "conditional" | "none"; gains: the per-channel PID gains (kind "pid") or per-mode
    gains (kind "modal", where a mode law is a PID), for gain-plane maps; modal: the structure
    of a modal controller.
    """

    kind: str
    blocks: tuple[Block, ...]
    sample_time: float | None = None
    discretisation: str = "zoh"
    delay: bool = False
    output_limit: float = math.inf
    anti_windup: str = "conditional"
    gains: Mapping[str, Gains] = field(default_factory=dict)
    modal: ModalStructure | None = None

    def __post_init__(self) -> None:
        if self.nstates > MAX_STATES:
            raise ParameterError(f"controller: {self.nstates} states, at most {MAX_STATES} "
                                 "(the cost of its loop's analysis grows as the cube)")
        seen = sorted(k for b in self.blocks for k in b.channels)
        if seen != list(range(N_CH)):
            raise ParameterError("controller: the blocks must cover each channel exactly once")
        dts = {b.dt for b in self.blocks if b.discrete}
        if dts:
            if len(dts) > 1 or any(not b.discrete for b in self.blocks):
                raise ParameterError("controller: all blocks must share one sample time")
            if self.sample_time is None or not math.isclose(dts.pop(), self.sample_time,
                                                             rel_tol=1e-9):
                raise ParameterError("controller: a discrete law needs sample_time = its dt")
        if self.discretisation not in DISCRETISATIONS:
            raise ParameterError(f"controller.discretisation: expected one of "
                                 f"{', '.join(DISCRETISATIONS)}, got {self.discretisation!r}")
        if self.anti_windup not in ANTI_WINDUP:
            raise ParameterError(f"controller.anti_windup: expected one of "
                                 f"{', '.join(ANTI_WINDUP)}, got {self.anti_windup!r}")
        if self.delay and self.sample_time is None:
            raise ParameterError("controller.delay: only for a digital controller "
                                 "(set sample_time)")
        if self.sample_time is not None and not self.sample_time > 0:
            raise ParameterError(f"controller.sample_time: must be > 0, got {self.sample_time}")
        if not self.output_limit > 0:
            raise ParameterError(f"controller.output_limit: must be > 0, got "
                                 f"{self.output_limit}")
        if math.isfinite(self.output_limit) and not self.digital:
            raise ParameterError("controller.output_limit: only for a digital controller (an "
                                 "analog output saturates through the amplifier's current "
                                 "limit)")

    @property
    def digital(self) -> bool:
        return self.sample_time is not None

    @property
    def decentralised(self) -> bool:
        """True when every block is SISO (one channel)."""
        return all(len(b.channels) == 1 for b in self.blocks)

    @property
    def nstates(self) -> int:
        return sum(b.nstates for b in self.blocks)

    def rate_options(self) -> dict[str, Any]:
        """How the law runs (sample_time, discretisation, delay, output_limit, anti_windup),
        as keyword options of the constructors: the same law with other gains runs alike."""
        return {"sample_time": self.sample_time, "discretisation": self.discretisation,
                "delay": self.delay, "output_limit": self.output_limit,
                "anti_windup": self.anti_windup}

    def discretised(self) -> Controller:
        """The digital controller with every block discrete at sample_time (as run)."""
        if self.sample_time is None:
            raise ParameterError("controller: an analog controller has no sample time")
        import control

        method = "zoh" if self.discretisation == "zoh" else "bilinear"
        blocks = tuple(b if b.discrete else replace(
            b, source=control.c2d(b.system, self.sample_time, method=method))
            for b in self.blocks)
        return replace(self, blocks=blocks)

    def as_statespace(self) -> control.StateSpace:
        """The whole law as one 6 x 6 StateSpace, inputs e_<ch> (V), outputs uout_<ch> (V).

        Block states are stacked in block order; a digital controller is returned discrete.
        """
        import control

        ctl = self.discretised() if self.digital else self
        a_s, b_s, c_s, d_s, names = [], [], [], [], []
        for n, blk in enumerate(ctl.blocks):
            a, b, c, d = blk.matrices()
            a_s.append(a)
            pick = np.zeros((len(blk.channels), N_CH))
            pick[np.arange(len(blk.channels)), list(blk.channels)] = 1.0
            b_s.append(b @ pick)
            c_s.append(pick.T @ c)
            d_s.append(pick.T @ d @ pick)
            names += [f"b{n}.{s}" for s in blk.state_labels]
        a = scipy.linalg.block_diag(*a_s) if a_s else np.zeros((0, 0))
        b = np.vstack(b_s)
        c = np.hstack(c_s)
        d = np.sum(d_s, axis=0)
        dt = ctl.sample_time if ctl.digital else 0
        return control.ss(a, b, c, d, dt, inputs=[f"e_{ch}" for ch in CHANNELS],
                          outputs=[f"uout_{ch}" for ch in CHANNELS], states=names,
                          name=f"controller_{self.kind}")


# ---------------------------------------------------------------------------- PID

def pid_block(gains: Gains, channel: int | None, name: str) -> Block:
    """G_c = kp + ki/s + kd s/(1 + td s) (eq. 14) as a Block, states (integral, dfilter).

    The realisation is the paper's: dx_I/dt = e, td dx_D/dt = e - x_D, U_out = kp e + ki x_I
    + (kd/td)(e - x_D). With ki = 0 there is no integrator state (PD control).
    """
    kp, ki, kd, td = gains.kp, gains.ki, gains.kd, gains.td
    if ki > 0.0:
        a = np.array([[0.0, 0.0], [0.0, -1.0 / td]])
        b = np.array([[1.0], [1.0 / td]])
        c = np.array([[ki, -kd / td]])
        states = [f"{name}.integral", f"{name}.dfilter"]
        integrating = (True, False)
    else:
        a = np.array([[-1.0 / td]])
        b = np.array([[1.0 / td]])
        c = np.array([[-kd / td]])
        states = [f"{name}.dfilter"]
        integrating = (False,)
    d = np.array([[kp + kd / td]])
    law = StateMatrices(a, b, c, d, tuple(states), (f"e_{name}",), (f"uout_{name}",),
                        f"pid_{name}")
    return Block(law, () if channel is None else (channel,), integrating)


def pid(kp: float | Sequence[float], ki: float | Sequence[float],
        kd: float | Sequence[float], td: float | Sequence[float] = 3e-6, **options: Any
        ) -> Controller:
    """The paper's decentralised PID: one law per channel. Each gain is a number (all
    channels) or six numbers (CHANNELS order); kp (V/V), ki (1/s), kd (s), td (s).
    `options` are Controller fields (sample_time, discretisation, delay, ...)."""
    values = {}
    for key, v in (("kp", kp), ("ki", ki), ("kd", kd), ("td", td)):
        arr = np.broadcast_to(np.asarray(v, dtype=float), (N_CH,))
        values[key] = arr
    gains = {ch: Gains(**{k: float(values[k][n]) for k in values})
             for n, ch in enumerate(CHANNELS)}
    return pid_from_gains(gains, **options)


def pid_from_gains(gains: Mapping[str, Gains], **options: Any) -> Controller:
    """The decentralised PID from per-channel Gains (keys CHANNELS)."""
    blocks = tuple(pid_block(gains[ch], n, ch) for n, ch in enumerate(CHANNELS))
    return Controller("pid", blocks, gains=dict(gains), **options)


def pid_from_parameters(p: Parameters, **options: Any) -> Controller:
    """The decentralised PID of the parameter set's [control] gains (today's controller)."""
    return pid_from_gains(dict(zip(CHANNELS, p.control.channel_gains(), strict=True)),
                          **options)


# ---------------------------------------------------------------------------- any LTI

def separate_integrators(sys: control.StateSpace, rtol: float = 1e-9
                         ) -> tuple[control.StateSpace, tuple[bool, ...]]:
    """An equivalent realisation with the integrating modes (s = 0, or z = 1 if discrete)
    decoupled into their own states, and the flags of those states.

    Ordered real Schur form puts the integrating eigenvalues first; a Sylvester solve removes
    the coupling block, so A becomes block diagonal and the integrating states are exactly the
    ones conditional anti-windup may freeze.
    """
    import control

    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = a.shape[0]
    if n == 0:
        return sys, ()
    # balance first: a companion form from a transfer function can hold entries of 1e26
    # while its poles lie near 1e5 (a better-conditioned Schur form below)
    a, (scaling, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
    b, c = b / scaling[:, None], c * scaling
    discrete = bool(sys.dt)
    # relative to the fastest pole (a discrete law's poles lie within the unit circle): the
    # largest entry of A is no measure, a companion form's reaches 1e12 with a 500 Hz notch
    scale = 1.0 if discrete else max(1.0, float(np.abs(np.linalg.eigvals(a)).max()))

    def integrating(re: float, im: float = 0.0) -> bool:
        lam = complex(re, im)
        return abs(lam - (1.0 if discrete else 0.0)) <= rtol * scale

    t, z, k = scipy.linalg.schur(a, output="real", sort=integrating)
    if k == 0:
        return control.ss(a, b, c, d, sys.dt, inputs=sys.input_labels,
                          outputs=sys.output_labels, name=sys.name), (False,) * n
    if k < n:
        x = scipy.linalg.solve_sylvester(t[:k, :k], -t[k:, k:], -t[:k, k:])
        left = np.eye(n)
        left[:k, k:] = -x  # T' = L T L^-1 with L = [[I, -X], [0, I]]
        right = np.eye(n)
        right[:k, k:] = x
        t = left @ t @ right
        t[:k, k:] = 0.0
        z = z @ right  # states x = Z R x'
    bn = np.linalg.solve(z, b)
    cn = c @ z
    names = [f"int{j}" for j in range(k)] + [f"x{j}" for j in range(n - k)]
    out = control.ss(t, bn, cn, d, sys.dt, inputs=sys.input_labels, outputs=sys.output_labels,
                     states=names, name=sys.name)
    return out, (True,) * k + (False,) * (n - k)


def lti_block(system: control.LTI, channels: Sequence[int], name: str) -> Block:
    """A Block from any python-control LTI (TransferFunction or StateSpace) over `channels`,
    with its integrating modes separated."""
    import control

    order = (sum(max(len(np.trim_zeros(np.atleast_1d(den), "f")) - 1, 0)
                 for row in system.den for den in row)
             if isinstance(system, control.TransferFunction) else system.nstates)
    if order > MAX_STATES:  # refused before a realisation of that order is built
        raise ParameterError(f"controller {name}: order {order}, at most {MAX_STATES} states "
                             "(the cost of its loop's analysis grows as the cube)")
    sys = control.ss(system)
    if sys.ninputs != len(channels) or sys.noutputs != len(channels):
        raise ParameterError(f"controller {name}: expected {len(channels)} inputs and "
                             f"outputs, got {sys.ninputs} and {sys.noutputs}")
    if sys.nstates and not np.all(np.isfinite(np.asarray(sys.A, dtype=float))):
        raise ParameterError(f"controller {name}: matrices must be finite")
    sep, flags = separate_integrators(sys)
    labels = [f"{name}.{s}" for s in sep.state_labels]
    sep = control.ss(sep.A, sep.B, sep.C, sep.D, sep.dt, states=labels,
                     inputs=[f"e_{CHANNELS[k]}" for k in channels],
                     outputs=[f"uout_{CHANNELS[k]}" for k in channels], name=name)
    return Block(sep, tuple(channels), flags)


def from_lti(systems: control.LTI | Sequence[control.LTI] | Mapping[str, control.LTI],
             kind: str = "transfer_function", **options: Any) -> Controller:
    """A controller from python-control systems: one 6 x 6 system (MIMO), six SISO systems
    (CHANNELS order), or a mapping by channel name or by "vertical"/"lateral" (SISO each)."""
    import control

    if isinstance(systems, Mapping):
        per = {}
        for n, ch in enumerate(CHANNELS):
            direction = "vertical" if n < 4 else "lateral"
            if ch in systems:
                per[n] = systems[ch]
            elif direction in systems:
                per[n] = systems[direction]
            else:
                raise ParameterError(f"controller: no law for channel {ch} (give it or "
                                     f"'{direction}')")
        blocks = tuple(lti_block(per[n], (n,), ch) for n, ch in enumerate(CHANNELS))
    elif isinstance(systems, control.LTI) and systems.ninputs == N_CH:
        blocks = (lti_block(systems, tuple(range(N_CH)), "mimo"),)
    else:
        seq = list(systems) if not isinstance(systems, control.LTI) else [systems] * N_CH
        if len(seq) != N_CH:
            raise ParameterError(f"controller: expected six SISO laws, got {len(seq)}")
        blocks = tuple(lti_block(s, (n,), ch) for n, (s, ch) in enumerate(
            zip(seq, CHANNELS, strict=True)))
    dts = {b.dt for b in blocks if b.discrete}
    if dts and "sample_time" not in options:
        options["sample_time"] = dts.pop()
    return Controller(kind, blocks, **options)


__all__ = ["MAX_STATES", "Block", "Controller", "ModalStructure", "StateMatrices", "from_lti",
           "lti_block", "pid", "pid_block", "pid_from_gains", "pid_from_parameters",
           "separate_integrators"]
