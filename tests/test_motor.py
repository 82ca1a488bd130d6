"""The linear motor's trapezoidal move and tracking law."""

import numpy as np
import pytest

from maglev_twin.model.motor import MotorController, Trapezoid


@pytest.mark.parametrize("distance", [0.05, -0.02, 0.001])
def test_trapezoid_reaches_distance_within_limits(distance: float) -> None:
    move = Trapezoid(distance, vmax=0.2, amax=2.0, start=0.01)
    t = np.linspace(0.0, move.start + move.duration + 0.01, 20001)
    x, v, a = move.reference(t)
    assert x[0] == 0.0 and x[-1] == pytest.approx(distance, abs=1e-15)
    assert np.abs(v).max() <= 0.2 + 1e-12 and np.abs(a).max() <= 2.0
    # v is the derivative of x and a of v (to the grid's resolution)
    dt = t[1] - t[0]
    assert np.abs(np.diff(x) / dt - 0.5 * (v[1:] + v[:-1])).max() < 1e-3 * 0.2
    assert np.sign(v[np.argmax(np.abs(v))]) == np.sign(distance)


def test_trapezoid_durations_by_hand() -> None:
    move = Trapezoid(0.05, vmax=0.2, amax=2.0)  # 0.1 s up, 0.15 s cruise, 0.1 s down
    assert move.accel_time == pytest.approx(0.1)
    assert move.cruise_time == pytest.approx(0.15)
    triangle = Trapezoid(0.001, vmax=0.2, amax=2.0)  # never reaches vmax
    assert triangle.cruise_time == 0.0
    assert triangle.accel_time == pytest.approx(np.sqrt(0.001 / 2.0))


def test_motor_law_feedforward_and_feedback() -> None:
    motor = MotorController(mass=10.0, bandwidth_hz=10.0, damping=1.0, force_limit=50.0)
    w = 2 * np.pi * 10.0
    assert motor.kp == pytest.approx(10.0 * w * w)
    assert motor.force(0.0, 0.0, 2.0, 0.0, 0.0) == pytest.approx(20.0)  # m a
    assert motor.force(1e-3, 0.0, 0.0, 0.0, 0.0) == pytest.approx(motor.kp * 1e-3)
    assert motor.force(1.0, 0.0, 0.0, 0.0, 0.0) == 50.0  # clipped
    assert motor.force(0.0, 0.0, 0.0, 0.0, 0.01) == pytest.approx(-motor.kd * 0.01)
