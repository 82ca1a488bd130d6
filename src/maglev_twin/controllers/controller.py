"""The six control channels: sensor lag, PID with filtered derivative, amplifier lag (eq. 12-14).

Per channel, state [v_s, x_I, x_D, i] and inputs [u, U_r]:

    T_s dv_s/dt = A_s u - v_s                    sensor voltage (V), u in m
    e = U_r - v_s                                error voltage (V)
    dx_I/dt = e                                  integrator (V s)
    T_d dx_D/dt = e - x_D                        derivative filter (V)
    U_out = K_p e + K_i x_I + (K_d/T_d)(e - x_D)  = G_c(s) e (V)
    T_a di/dt = A_a U_out - i                    control current (A)

The same matrices serve the linear model (continuous) and the twin (discretised exactly by
zero-order hold of u over a step, so the discrete loop converges to the continuous one as dt
shrinks). Over each step the twin applies the exact *mean* of the channel current over that
step (given the state at the step's start and u held), not its start value, which would add
about one step of delay. State order everywhere: channel-major, CHANNEL_STATES within a
channel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.linalg import expm

from ..model.parameters import CHANNELS, Parameters

CHANNEL_STATES: tuple[str, ...] = ("sensor_v", "integral", "dfilter", "current")
N_CH = len(CHANNELS)
N_CS = len(CHANNEL_STATES)


class ControllerRate(StrEnum):
    """Continuous: the whole channel advances every physics step. Digital: the PID samples."""

    CONTINUOUS = "continuous"
    DIGITAL = "digital"


@dataclass(frozen=True)
class ChannelMatrices:
    """Continuous per-channel matrices, stacked over the six channels.

    a: (6, 4, 4), b: (6, 4, 2) for inputs [u, U_r], c_out: (6, 4) and d_out: (6, 2) give U_out.
    """

    a: np.ndarray
    b: np.ndarray
    c_out: np.ndarray
    d_out: np.ndarray


def channel_matrices(p: Parameters) -> ChannelMatrices:
    """The six channels' continuous state-space matrices from the parameters."""
    e = p.electronics
    g = p.control.arrays()
    kp, ki, kd, td = g["kp"], g["ki"], g["kd"], g["td"]
    a = np.zeros((N_CH, N_CS, N_CS))
    b = np.zeros((N_CH, N_CS, 2))
    c_out = np.zeros((N_CH, N_CS))
    d_out = np.zeros((N_CH, 2))
    # sensor
    a[:, 0, 0] = -1.0 / e.sensor_time_constant
    b[:, 0, 0] = e.sensor_gain / e.sensor_time_constant
    # integrator of e = U_r - v_s
    a[:, 1, 0] = -1.0
    b[:, 1, 1] = 1.0
    # derivative filter
    a[:, 2, 0] = -1.0 / td
    a[:, 2, 2] = -1.0 / td
    b[:, 2, 1] = 1.0 / td
    # PID output
    c_out[:, 0] = -(kp + kd / td)
    c_out[:, 1] = ki
    c_out[:, 2] = -kd / td
    d_out[:, 1] = kp + kd / td
    # amplifier
    gain = e.amplifier_gain / e.amplifier_time_constant
    a[:, 3, :] = gain * c_out
    a[:, 3, 3] -= 1.0 / e.amplifier_time_constant
    b[:, 3, :] = gain * d_out
    return ChannelMatrices(a, b, c_out, d_out)


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of dx/dt = a x + b w over dt (stacked matrices)."""
    n, m = a.shape[-1], b.shape[-1]
    ad = np.empty_like(a)
    bd = np.empty_like(b)
    for k in range(a.shape[0]):
        block = np.zeros((n + m, n + m))
        block[:n, :n] = a[k] * dt
        block[:n, n:] = b[k] * dt
        phi = expm(block)
        ad[k], bd[k] = phi[:n, :n], phi[:n, n:]
    return ad, bd


def zoh_mean(a: np.ndarray, b: np.ndarray, dt: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ZOH transition (A_d, B_d) and the exact step mean (Phi_bar, Gamma_bar), stacked.

    With w held over [0, dt], x(tau) = e^{a tau} x_0 + int_0^tau e^{a s} ds b w, and its mean
    over the step is x_bar = Phi_bar x_0 + Gamma_bar w with Phi_bar = (1/dt) int_0^dt e^{a tau}
    dtau and Gamma_bar = (1/dt) int_0^dt int_0^tau e^{a s} ds b dtau. All four come from one
    expm of the augmented system z = [x; w; xi], dx/dt = a x + b w, dw/dt = 0, dxi/dt = x
    (xi(dt) = int_0^dt x dtau).
    """
    n, m = a.shape[-1], b.shape[-1]
    ad, bd = np.empty_like(a), np.empty_like(b)
    phibar, gammabar = np.empty_like(a), np.empty_like(b)
    for k in range(a.shape[0]):
        block = np.zeros((2 * n + m, 2 * n + m))
        block[:n, :n] = a[k] * dt
        block[:n, n:n + m] = b[k] * dt
        block[n + m:, :n] = np.eye(n) * dt
        phi = expm(block)
        ad[k], bd[k] = phi[:n, :n], phi[:n, n:n + m]
        phibar[k], gammabar[k] = phi[n + m:, :n] / dt, phi[n + m:, n:n + m] / dt
    return ad, bd, phibar, gammabar


def amplifier_mean_weight(dt: float, time_constant: float) -> float:
    """c of the exact step mean c i_0 + (1 - c) target of a first-order lag with its target
    held: c = (T/dt)(1 - exp(-dt/T))."""
    return float(-np.expm1(-dt / time_constant) * time_constant / dt)


def block_diag_stack(blocks: np.ndarray) -> np.ndarray:
    """(k, r, c) stack to a (k r, k c) block-diagonal matrix."""
    k, r, c = blocks.shape
    out = np.zeros((k * r, k * c))
    for j in range(k):
        out[j * r:(j + 1) * r, j * c:(j + 1) * c] = blocks[j]
    return out


@dataclass
class DiscreteController:
    """The six channels stepped at the physics rate dt (s), one instance per simulation.

    `step(u_sensor)` returns the currents (A) to apply over the coming step, the exact mean of
    the channel current over that step given the state now and the sensor displacements (m)
    held over dt (clipped to the limits [low, high] (A) in force), then advances the channel
    states. The current state is clamped to [low, high]; the integrator is frozen while the
    clamp holds and the error would drive it further (conditional integration anti-windup).
    """

    params: Parameters
    dt: float
    rate: ControllerRate = ControllerRate.CONTINUOUS
    sample_steps: int = 1
    delay: bool = False
    state: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        mats = channel_matrices(self.params)
        self.low, self.high = self.params.current_limits()
        # per-channel amplifier gain A_a (A/V): faults.py's amplifier_gain changes one entry
        self.amp_gain = np.full(N_CH, self.params.electronics.amplifier_gain)
        self.reference = np.zeros(N_CH)
        self.state = np.zeros((N_CH, N_CS))
        self._c_out, self._d_out = mats.c_out, mats.d_out
        self._step_count = 0
        if self.rate is ControllerRate.CONTINUOUS:
            ad, bd, phibar, gammabar = zoh_mean(mats.a, mats.b, self.dt)
            # per-channel blocks, summed in a fixed order that fast.py repeats bit for bit
            self._ad, self._bu, self._br = ad, bd[:, :, 0], bd[:, :, 1]
            # the current row of the step mean: i_bar = m x + m_u u + m_r U_r
            self._m = phibar[:, 3, :].copy()
            self._mu, self._mr = gammabar[:, 3, 0].copy(), gammabar[:, 3, 1].copy()
        else:
            self._build_digital(mats)
        self.u_out = np.zeros(N_CH)
        self._nominal = self._fault_state()

    def _fault_state(self) -> tuple[np.ndarray, ...]:
        return tuple(a.copy() for a in self._fault_arrays())

    def _fault_arrays(self) -> list[np.ndarray]:
        arrays = [self.low, self.high, self.amp_gain]
        if self.rate is ControllerRate.CONTINUOUS:
            arrays += [self._ad, self._bu, self._br, self._m, self._mu, self._mr]
        return arrays

    def restore_nominal(self) -> None:
        """Undo fault changes (limits, amplifier gains and their ZOH and mean blocks)."""
        for a, nominal in zip(self._fault_arrays(), self._nominal, strict=True):
            a[...] = nominal

    def channel_row(self, k: int, gain: float = 1.0) -> np.ndarray:
        """[Ad (16), b_u (4), b_r (4), A_a, m (4), m_u, m_r] of channel k, amplifier gain x `gain`.

        The gain scales the amplifier's commanded target: T_a di/dt = gain A_a U_out - i. For
        gain 1 it is the nominal channel exactly (the nominal ZOH and mean blocks). m, m_u, m_r
        is the current row of the step mean (Phi_bar, Gamma_bar of zoh_mean).
        """
        aa = self._nominal[2][k] * gain
        if self.rate is not ControllerRate.CONTINUOUS:
            return np.concatenate([np.zeros(24), [aa], np.zeros(6)])
        if gain == 1.0:
            ad, bu, br, m, mu, mr = (a[k] for a in self._nominal[3:9])
        else:
            mats = channel_matrices(self.params)
            g = aa / self.params.electronics.amplifier_time_constant
            a = mats.a[k:k + 1].copy()
            b = mats.b[k:k + 1].copy()
            a[0, 3, :] = g * mats.c_out[k]
            a[0, 3, 3] -= 1.0 / self.params.electronics.amplifier_time_constant
            b[0, 3, :] = g * mats.d_out[k]
            ad_all, bd_all, pb, gb = zoh_mean(a, b, self.dt)
            ad, bu, br = ad_all[0], bd_all[0, :, 0], bd_all[0, :, 1]
            m, mu, mr = pb[0, 3], gb[0, 3, 0], gb[0, 3, 1]
        return np.concatenate([ad.reshape(-1), bu, br, [aa], m, [mu, mr]])

    def set_channel_row(self, k: int, row: np.ndarray) -> None:
        """Install a channel_row for channel k."""
        if self.rate is ControllerRate.CONTINUOUS:
            self._ad[k] = row[:16].reshape(N_CS, N_CS)
            self._bu[k] = row[16:20]
            self._br[k] = row[20:24]
            self._m[k] = row[25:29]
            self._mu[k], self._mr[k] = row[29], row[30]
        self.amp_gain[k] = row[24]

    def _build_digital(self, mats: ChannelMatrices) -> None:
        """Sensor and amplifier analog at dt, PID (x_I, x_D) sampled every sample_steps."""
        if self.sample_steps < 1:
            raise ValueError("sample_steps must be >= 1")
        e = self.params.electronics
        ts, ta = e.sensor_time_constant, e.amplifier_time_constant
        self._sensor_decay = np.exp(-self.dt / ts)
        self._amp_decay = np.exp(-self.dt / ta)
        self._amp_mean = amplifier_mean_weight(self.dt, ta)  # step mean c i + (1 - c) target
        period = self.dt * self.sample_steps
        pid_a = mats.a[:, 1:3, 1:3]
        pid_b = mats.b[:, 1:3, 1:2]  # (x_I, x_D) driven by the error e, as by U_r
        self._pid_ad, self._pid_bd = zoh(pid_a, pid_b, period)
        self._held = np.zeros(N_CH)

    @property
    def current(self) -> np.ndarray:
        """The control currents (A) now applied."""
        return self.state[:, 3]

    def set_state(self, sensor_u: np.ndarray, current: np.ndarray | None = None) -> None:
        """Start from sensors settled at displacements sensor_u (m), filters at rest."""
        e = self.params.electronics
        self.state[:] = 0.0
        self.state[:, 0] = e.sensor_gain * np.asarray(sensor_u)
        self.state[:, 2] = self.reference - self.state[:, 0]
        if current is not None:
            self.state[:, 3] = current

    def output_voltage(self) -> np.ndarray:
        """U_out (V) of each PID for the present state."""
        c, s = self._c_out, self.state
        out = c[:, 0] * s[:, 0]
        for j in range(1, N_CS):  # fixed summation order (fast.py repeats it)
            out = out + c[:, j] * s[:, j]
        return out + self._d_out[:, 1] * self.reference

    def step(self, sensor_u: np.ndarray) -> np.ndarray:
        """Currents (A) for the coming step (the step mean); then advance the channels by dt."""
        integral = self.state[:, 1].copy()
        if self.rate is ControllerRate.CONTINUOUS:
            s, ad, m = self.state, self._ad, self._m
            mean = m[:, 0] * s[:, 0]
            for j in range(1, N_CS):  # i_bar = m x + m_u u + m_r U_r, fixed summation order
                mean = mean + m[:, j] * s[:, j]
            mean = mean + self._mu * sensor_u
            applied = mean + self._mr * self.reference
            new = ad[:, :, 0] * s[:, None, 0]
            for j in range(1, N_CS):  # x_new = A x + b_u u + b_r U_r, fixed summation order
                new = new + ad[:, :, j] * s[:, None, j]
            new = new + self._bu * sensor_u[:, None]
            s[:] = new + self._br * self.reference[:, None]
            self.u_out = self.output_voltage()
        else:
            applied = self._step_digital(sensor_u)
        np.clip(applied, self.low, self.high, out=applied)
        self._clamp(integral)
        self._step_count += 1
        return applied

    def _step_digital(self, sensor_u: np.ndarray) -> np.ndarray:
        """Advance the digital channels; return the amplifier's exact mean current over the
        step (its target A_a U_out held)."""
        e = self.params.electronics
        s = self.state
        if self._step_count % self.sample_steps == 0:
            error = self.reference - s[:, 0]
            u_now = (self._c_out[:, 1] * s[:, 1] + self._c_out[:, 2] * s[:, 2]
                     + (self._d_out[:, 1]) * error)
            pid = np.einsum("kij,kj->ki", self._pid_ad, s[:, 1:3])
            s[:, 1:3] = pid + self._pid_bd[:, :, 0] * error[:, None]
            self.u_out = self._held if self.delay else u_now
            self._held = u_now
        s[:, 0] = self._sensor_decay * s[:, 0] + (1 - self._sensor_decay) * e.sensor_gain * sensor_u
        target = self.amp_gain * self.u_out
        c = self._amp_mean
        mean = c * s[:, 3] + (1 - c) * target
        s[:, 3] = self._amp_decay * s[:, 3] + (1 - self._amp_decay) * target
        return mean

    def _clamp(self, previous_integral: np.ndarray) -> None:
        s = self.state
        command = self.amp_gain * self.u_out
        error = self.reference - s[:, 0]
        over = (command > self.high) & (error > 0)
        under = (command < self.low) & (error < 0)
        frozen = over | under
        s[frozen, 1] = previous_integral[frozen]
        np.clip(s[:, 3], self.low, self.high, out=s[:, 3])
