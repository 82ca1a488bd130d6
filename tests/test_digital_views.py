"""Frequency views and tuning of a digital controller: the sampled loop's, against `margins`,
a time-domain run of the sampled-data loop, hand formulas, and the analog limit T -> 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from maglev_twin.analysis.frequency import (
    COMPLIANCE_DOFS,
    compliance_system,
    compliances,
    frequency_views,
    hold_gain,
    loop_poles,
    named_loops,
    pair_stiffness,
    sampled_compliance,
    siso_response,
    view_grid,
)
from maglev_twin.analysis.linear_model import build_linear_model, zoh
from maglev_twin.analysis.margins import channel_loop, closed_loop_stable, loop_margins
from maglev_twin.analysis.tuning import FastLoop, objective_value, tune
from maglev_twin.controllers.controller import pid_from_gains, pid_from_parameters
from maglev_twin.io.frequency_plot import loops_figure, stiffness_figure
from maglev_twin.io.scenario import load_scenario, scenario_from_dict
from maglev_twin.io.tuned_scenario import tuned_scenario_data
from maglev_twin.model.parameters import CHANNELS, Gains
from maglev_twin.model.plant import build_plant

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
DIGITAL = SCENARIOS / "digital_20khz.toml"


def test_frequency_views_are_the_sampled_loop_of_margins() -> None:
    """digital_20khz: L and M_s are margins' (channel_loop, loop_margins) on z = e^{jωT}; the
    grid ends at Nyquist and is refined at the least damped pole (ln z / T); the tuning's fast
    path scores the same M_s and compliance peaks; the figures say the loop and Nyquist."""
    sc = load_scenario(DIGITAL)
    t = sc.controller.sample_time
    views = frequency_views(sc.params, sc.controller, sc.name)
    assert views.dt == t and views.nyquist_hz == pytest.approx(1e4)
    assert views.omega[-1] == pytest.approx(np.pi / t, rel=1e-12)
    model = build_linear_model(sc.params, controller=sc.controller)
    stable = closed_loop_stable(model)
    for k in (0, 4):
        ch = CHANNELS[k]
        ref = loop_margins(channel_loop(model, k), ch, closed_loop_stable=stable)
        assert views.margins[ch].ms == pytest.approx(ref.ms, rel=1e-12)
        assert views.sensitivity[ch].max() == pytest.approx(ref.ms, rel=1e-3)
    assert views.margins["z1"].ms == pytest.approx(1.922, abs=1e-3)  # README
    # the least damped pole (yaw, zeta 0.22 at 84 Hz) has its refinement points
    poles = np.concatenate(loop_poles(model, named_loops(model)))
    assert np.all(np.abs(poles.imag) <= np.pi / t * (1 + 1e-9))
    lam = min((s for s in np.linalg.eigvals(model.a) if abs(s) > 1e-12 and s.imag > 0),
              key=lambda z: -np.log(abs(z)) / abs(np.log(z)))
    s = np.log(lam) / t
    zeta = -s.real / abs(s)
    assert 0.1 < zeta < 0.3
    near = views.omega[np.abs(views.omega - s.imag) < zeta * abs(s)]
    assert np.diff(near).max() < 0.051 * zeta * abs(s)
    _, ms, comp = FastLoop(sc.params).peaks(sc.controller)
    for name in ms:
        assert ms[name] == pytest.approx(views.margins[name].ms, rel=1e-6)
    for dof in comp:
        assert comp[dof] == pytest.approx(views.compliance_peaks[dof].value, rel=1e-6)
    data = views.as_dict()
    assert data["loop"] == "discrete-time loop at 20 kHz, zoh, delay 1 sample"
    assert data["sample_time_s"] == t
    assert "Nyquist frequency 10000 Hz" in loops_figure(views).texts[0].get_text()
    assert "e^{-jωT} H0(ω)" in stiffness_figure(views).axes[0].get_title()


def test_sampled_compliance_is_what_a_lock_in_measures() -> None:
    """The heave compliance of a digital PD (20 kHz, delay) at 312.5 Hz (64 samples a period)
    against a time-domain run of the sampled-data loop: the continuous plant driven by
    cos(ωt) and the held, delayed command, every 1/16 sample, from rest for 0.2 s (30 time
    constants of the least damped mode); the displacement's Fourier component at ω over the
    last 10 periods (agreement 4e-11)."""
    sc = load_scenario(DIGITAL)
    p = sc.params.with_gains("vertical", ki=0.0).with_gains("lateral", ki=0.0)
    ctl = pid_from_parameters(p, **sc.controller.rate_options())
    t, sub, period = ctl.sample_time, 16, 64
    w = 2 * np.pi / (period * t)
    plant = build_plant(p)
    n = plant.a.shape[0]
    a = np.zeros((n + 2, n + 2))  # plant + oscillator (cos, sin)
    a[:n, :n] = plant.a
    a[:n, n] = plant.b[:, plant.inputs.index("f_z")]
    a[n:, n:] = [[0.0, -w], [w, 0.0]]
    b = np.zeros((n + 2, 6))
    b[:n] = plant.b[:, plant.columns([f"uamp_{ch}" for ch in CHANNELS])]
    phi, gam = zoh(a, b, t / sub)
    phi_t, gam_t = zoh(a, b, t)  # one sample at once where nothing is recorded
    vs = plant.c[plant.rows([f"vs_{ch}" for ch in CHANNELS])]
    heave = plant.c[plant.outputs.index("z")]
    k = ctl.as_statespace()
    ak, bk, ck, dk = (np.asarray(m, float) for m in (k.A, k.B, k.C, k.D))
    x = np.zeros(n + 2)
    x[n] = 1.0
    xc, held = np.zeros(ak.shape[0]), np.zeros(6)
    samples = round(0.2 / t)
    record = []
    for step in range(samples):
        e = -vs @ x[:n]
        y = ck @ xc + dk @ e
        xc = ak @ xc + bk @ e
        u, held = held, y  # the computation delay
        if step < samples - 10 * period:
            x = phi_t @ x + gam_t @ u
            continue
        for _ in range(sub):
            record.append(heave @ x[:n])
            x = phi @ x + gam @ u
    tk = (np.arange(len(record)) + (samples - 10 * period) * sub) * t / sub
    measured = 2 * np.mean(np.array(record) * np.exp(-1j * w * tk))
    model = build_linear_model(p, controller=ctl)
    row = [d for d, _, _ in COMPLIANCE_DOFS].index("heave")
    exact = sampled_compliance(model, np.array([w]))[row, 0]
    assert abs(measured / exact - 1) < 1e-8
    # the transfer from a held force to the sampled displacement lags it by half a sample
    held_force = siso_response(compliance_system(model, "heave"), np.array([w]))[0]
    assert np.angle(held_force / exact) == pytest.approx(-w * t / 2, rel=0.02)


def test_digital_pd_pair_stiffness_by_hand() -> None:
    """k + jωc of a digital PD at 1 kHz: ZOH of K_d s/(1 + T_d s) is (K_d/T_d)(z - 1)/(z - a),
    a = e^{-T/T_d}; the delay z^-1 and the hold's (1 - z^-1)/(jωT) follow."""
    p = load_scenario(DIGITAL).params
    g = Gains(kp=5.0, ki=0.0, kd=0.002, td=2.5e-5)
    t = 5e-5
    ctl = pid_from_gains({ch: g for ch in CHANNELS}, sample_time=t, delay=True)
    w = 2 * np.pi * 1000.0
    kw = pair_stiffness(p, ctl, np.array([w]))[0, 0]
    z, e = np.exp(1j * w * t), p.electronics
    law = g.kp + g.kd / g.td * (z - 1) / (z - np.exp(-t / g.td))
    hand = (p.current_stiffness * e.sensor_gain * e.amplifier_gain * law / z
            * (1 - 1 / z) / (1j * w * t)
            / ((1 + 1j * w * e.sensor_time_constant) * (1 + 1j * w * e.amplifier_time_constant))
            - p.position_stiffness)
    assert kw == pytest.approx(hand, rel=1e-10)
    assert hold_gain(np.array([w]), t)[0] == pytest.approx((1 - 1 / z) / (1j * w * t))


def test_digital_views_tend_to_the_analog_ones() -> None:
    """digital_20khz's gains without the delay at T = 2 and 1 us against the analog loop, below
    10 kHz: compliance, pair stiffness and the z1 loop's M_s converge at first order in T (ZOH
    runs the derivative filter with gain (T/T_d)/(1 - e^{-T/T_d}), 2 % high at T = 1 us);
    tustin's compliance at 1 us is within 0.3 % (its stiffness keeps the hold's lag ωT/2)."""
    p = load_scenario(DIGITAL).params
    omega = 2 * np.pi * np.geomspace(1.0, 1e4, 120)
    analog = build_linear_model(p)
    comp_a = np.array([siso_response(compliance_system(analog, d), omega)
                       for d, _, _ in COMPLIANCE_DOFS])
    k_a = pair_stiffness(p, analog.controller, omega)
    coarse_grid = 2 * np.pi * np.geomspace(1.0, 1e6, 600)  # the peak is refined off it
    ms_a = loop_margins(channel_loop(analog, 0), omega=coarse_grid).ms

    def errors(t: float, method: str = "zoh") -> tuple[float, float, float]:
        model = build_linear_model(p, controller=pid_from_parameters(
            p, sample_time=t, discretisation=method))
        comp = np.abs(sampled_compliance(model, omega) / comp_a - 1).max()
        k = np.abs(pair_stiffness(p, model.controller, omega) / k_a - 1).max()
        ms = (abs(loop_margins(channel_loop(model, 0), omega=coarse_grid).ms / ms_a - 1)
              if method == "zoh" else 0.0)
        return float(comp), float(k), float(ms)

    coarse, fine = errors(2e-6), errors(1e-6)
    assert fine[0] < 0.03 and fine[1] < 0.04 and fine[2] < 0.01
    assert all(1.8 < c / f < 2.2 for c, f in zip(coarse, fine, strict=True))
    comp, _, _ = errors(1e-6, "tustin")  # the stiffness keeps the hold's lag ωT/2
    assert comp < 3e-3


def test_tune_digital_scenario() -> None:
    """digital_20khz as a PD with the vertical K_d at 3 ms (sampled-loop M_s 3.55, zone C): a
    short search (56 candidates) lowers the worst M_s (to 3.38) within the start's
    compliance peaks (re-assessed by direct solves, and by margins' loop_margins); the tuned
    scenario stays digital. (Its lift-off: the CLI's, test_tuning.py.)"""
    sc = load_scenario(DIGITAL, ["parameters.control.vertical.kd=0.003",
                                 "parameters.control.vertical.ki=0",
                                 "parameters.control.lateral.ki=0"])
    p = sc.params
    result = tune(p, sc.controller, seed=0, popsize=1, maxiter=1, polish=20)
    assert result.improved and result.controller.rate_options() == sc.controller.rate_options()
    fast = FastLoop(p)
    _, ms0, _ = fast.peaks(sc.controller)
    _, ms1, _ = fast.peaks(result.controller)
    assert objective_value(ms1, list(ms1)) == pytest.approx(result.score, rel=1e-12)
    assert max(ms1.values()) < max(ms0.values())
    model = build_linear_model(p, controller=result.controller)
    stable = closed_loop_stable(model)
    for k in (0, 4):
        ref = loop_margins(channel_loop(model, k), closed_loop_stable=stable).ms
        assert ms1[CHANNELS[k]] == pytest.approx(ref, rel=1e-6)
    _, peaks = compliances(model, view_grid(model, named_loops(model)))
    assert all(peaks[d].value <= result.bounds[d] for d in peaks)
    data = tuned_scenario_data(sc.data, "pid", result.gains, "test")
    tuned = scenario_from_dict(data, "tuned", base_dir=SCENARIOS)
    assert tuned.controller.rate_options() == sc.controller.rate_options()
    for key in ("kp", "kd"):
        assert getattr(tuned.controller.gains["z1"], key) == pytest.approx(
            getattr(result.gains["vertical"], key), rel=1e-5)
