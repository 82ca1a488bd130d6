"""Frequency responses by Hessenberg elimination, against 30-digit solves and hand cases."""

from pathlib import Path

import control
import mpmath
import numpy as np
import pytest

from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_loop
from maglev_twin.analysis.response import FrequencyResponse, responses
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import Parameters

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def exact(sys: control.StateSpace, points: np.ndarray) -> np.ndarray:
    """C (pI - A)^-1 B + D of a SISO system at each point, solved with 30 digits."""
    with mpmath.workdps(30):
        a, b = mpmath.matrix(sys.A.tolist()), mpmath.matrix(sys.B[:, 0].tolist())
        c = mpmath.matrix(sys.C[0].tolist()).T
        out = []
        for p in points:
            x = mpmath.lu_solve(mpmath.eye(a.rows) * mpmath.mpc(p.real, p.imag) - a, b)
            out.append(complex((c * x)[0]) + float(sys.D[0, 0]))
    return np.array(out)


FREQUENCIES = 2 * np.pi * np.array([0.16, 120.0, 2967.0, 1.0e5])


@pytest.mark.parametrize(("name", "rtol"), [("Table 1, set B", 1e-8),
                                            ("PID x notch x low-pass", 1e-8),
                                            ("digital, 20 kHz", 1e-8)])
def test_loop_responses_agree_with_30_digit_solves(name, rtol):
    """The loop at channel z1 of three models whose states span many decades of scale (µm,
    A, V; a companion form with entries near 1e26; a sampled loop on z = e^{jωT})."""
    if name == "Table 1, set B":
        model = build_linear_model(Parameters())
    else:
        sc = load_scenario(SCENARIOS / ("pid_notch.toml" if "notch" in name
                                        else "digital_20khz.toml"))
        model = build_linear_model(sc.params, controller=sc.controller)
    loop = control.ss(channel_loop(model, 0))
    dt = float(loop.dt) if loop.dt else 0.0
    omega = FREQUENCIES[np.pi / dt > FREQUENCIES] if dt else FREQUENCIES
    points = np.exp(1j * omega * dt) if dt else 1j * omega
    got = responses(loop.A, loop.B, loop.C, loop.D, omega, dt)[0, 0]
    np.testing.assert_allclose(got, exact(loop, points), rtol=rtol)


def test_hand_cases():
    """1/(s + 3) at jω; a 2 x 2 system with feedthrough, column by column; D alone."""
    w = np.array([0.0, 1.0, 3.0, 1e3])
    np.testing.assert_allclose(responses([[-3.0]], [[1.0]], [[1.0]], [[0.0]], w)[0, 0],
                               1.0 / (1j * w + 3.0), rtol=1e-15)
    a = np.array([[0.0, 1.0], [-4.0, -0.4]])
    b, c, d = np.array([[0.0, 1.0], [1.0, 0.0]]), np.eye(2), np.array([[0.5, 0.0], [0.0, 2.0]])
    got = FrequencyResponse(a, b, c, d)(w)
    for k, om in enumerate(w):
        want = c @ np.linalg.solve(1j * om * np.eye(2) - a, b) + d
        np.testing.assert_allclose(got[:, :, k], want, rtol=1e-14, atol=1e-16)
    static = FrequencyResponse(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)),
                               [[1.5, -2.0]])(w)
    assert static.shape == (1, 2, 4) and np.all(static[0, 0] == 1.5)


def test_a_discrete_integrator_at_z():
    """x+ = x + u, y = x: 1/(z - 1) on the unit circle."""
    w = np.array([0.5, 2.0, 3.0])
    got = responses([[1.0]], [[1.0]], [[1.0]], [[0.0]], w, dt=1.0)[0, 0]
    np.testing.assert_allclose(got, 1.0 / (np.exp(1j * w) - 1.0), rtol=1e-14)
