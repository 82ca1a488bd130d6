"""Frequency responses by Hessenberg elimination, against 30-digit solves and hand cases."""

from pathlib import Path

import control
import mpmath
import numpy as np
import pytest

from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_loop
from maglev_twin.analysis.response import FrequencyResponse, SingularResponseError, responses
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


def loop_of(name: str, channel: int, sets: tuple[str, ...] = ()) -> control.StateSpace:
    """The loop broken at `channel` of Table 1 ("table1") or of a shipped scenario."""
    if name == "table1":
        model = build_linear_model(Parameters())
    else:
        sc = load_scenario(SCENARIOS / f"{name}.toml", list(sets))
        model = build_linear_model(sc.params, controller=sc.controller)
    return control.ss(channel_loop(model, channel))


@pytest.mark.parametrize(("name", "channel"), [("table1", 2), ("pid_notch", 2),
                                               ("digital_20khz", 0)])
def test_loop_responses_agree_with_30_digit_solves(name, channel):
    """Loops whose states span many decades of scale (µm, A, V; a companion form with entries
    near 5e17; a sampled loop on z = e^{jωT}) on the Hessenberg route, to 1e-10 of the loop's
    largest |L| over the points: its error is absolute, not relative to |L| there (worst
    measured 1.7e-11; the notch loop at 100 kHz, where |L| is 1.5e-5, is off by 5e-13, which is
    1.4e-8 of |L| on a Zen 3 host and 3.4e-8 on a Zen 4 one, with the same packages: 1e-7 of
    |L| at each point is asked too)."""
    loop = loop_of(name, channel)
    dt = float(loop.dt) if loop.dt else 0.0
    omega = FREQUENCIES[np.pi / dt > FREQUENCIES] if dt else FREQUENCIES
    points = np.exp(1j * omega * dt) if dt else 1j * omega
    response = FrequencyResponse(loop.A, loop.B, loop.C, loop.D, dt)
    got = response(omega)[0, 0]
    assert response.method == "hessenberg"
    want = exact(loop, points)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(got, want, rtol=1e-7)  # and 1e-7 of |L| at each point


def test_a_long_sample_time_falls_back_to_the_dense_solve():
    """At T = 0.025 s (p T = 14.8, near the longest sample time the analysis accepts) the
    sampled loop holds e^{pT} of the unstable plant: the Hessenberg route is off by 2e-5 (the
    first call's check sees it) and the system takes the dense solve, within 1e-7 of a
    30-digit solve (7e-9 measured)."""
    loop = loop_of("digital_20khz", 0, ("controller.sample_time=0.025",))
    omega = 2 * np.pi * np.array([0.16, 1.0, 9.0])
    response = FrequencyResponse(loop.A, loop.B, loop.C, loop.D, float(loop.dt))
    got = response(omega)[0, 0]
    assert response.method == "dense"
    np.testing.assert_allclose(got, exact(loop, np.exp(1j * omega * float(loop.dt))),
                               rtol=1e-7)


def test_shapes_are_checked_and_a_pole_on_a_point_is_singular():
    a, w = np.array([[0.0, 1.0], [-4.0, -0.4]]), np.array([1.0])
    with pytest.raises(ValueError, match="B: expected shape"):
        responses(a, np.arange(6.0).reshape(3, 2), [[1.0, 0.0]], np.zeros((1, 2)), w)
    with pytest.raises(ValueError, match="C: expected shape"):
        responses(a, np.ones((2, 1)), np.ones((2, 3)), np.zeros((3, 1)), w)
    with pytest.raises(ValueError, match="A: expected a square"):
        responses(np.ones((2, 3)), np.ones((2, 1)), np.ones((1, 2)), [[0.0]], w)
    with pytest.raises(ValueError, match="omega"):
        responses(a, np.ones((2, 1)), np.ones((1, 2)), [[0.0]], np.array([1j]))
    with pytest.raises(SingularResponseError, match="singular between 0 and 0 Hz: a pole on the "
                                               "imaginary axis"):
        responses([[0.0]], [[1.0]], [[1.0]], [[0.0]], np.array([0.0]))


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
    dense = FrequencyResponse(a, b, c, d, method="dense")(w)  # the route fixed, as asked
    np.testing.assert_allclose(dense, got, rtol=1e-14, atol=1e-16)
    with pytest.raises(ValueError, match="method"):
        FrequencyResponse(a, b, c, d, method="lu")
    static = FrequencyResponse(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)),
                               [[1.5, -2.0]])(w)
    assert static.shape == (1, 2, 4) and np.all(static[0, 0] == 1.5)


def test_a_discrete_integrator_at_z():
    """x+ = x + u, y = x: 1/(z - 1) on the unit circle."""
    w = np.array([0.5, 2.0, 3.0])
    got = responses([[1.0]], [[1.0]], [[1.0]], [[0.0]], w, dt=1.0)[0, 0]
    np.testing.assert_allclose(got, 1.0 / (np.exp(1j * w) - 1.0), rtol=1e-14)


def test_the_dense_route_bounds_its_work_array_and_agrees_across_chunks():
    """A 300-state system takes the dense route in chunks of RESPONSE_CHUNK_BYTES (46 points
    here, not 256: 256 points of a 1234-state loop took 6 GB): 100 points in three chunks,
    each equal to a solve at that point alone."""
    from maglev_twin.analysis.response import RESPONSE_CHUNK_BYTES

    n = 300
    rng = np.random.default_rng(3)
    a = rng.standard_normal((n, n)) - 30.0 * np.eye(n)
    b, c, d = rng.standard_normal((n, 2)), rng.standard_normal((1, n)), np.zeros((1, 2))
    assert RESPONSE_CHUNK_BYTES // (16 * n * n) == 46
    omega = np.geomspace(1.0, 1e4, 100)
    got = FrequencyResponse(a, b, c, d, method="dense")(omega)
    for k in (0, 45, 46, 99):
        want = c @ np.linalg.solve(1j * omega[k] * np.eye(n) - a, b) + d
        np.testing.assert_allclose(got[:, :, k], want, rtol=1e-12)
