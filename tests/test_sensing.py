"""The sensing wrapper: seeded noise, velocity estimate, one period of delay, torque-rate limit."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.loop import SimulatedRobot
from rcmqp.sim.sensing import FR3_SENSING, IDEAL_SENSING, SensedRobot, Sensing


class FakeIO:
    """A RobotIO moving at constant joint velocity v [rad/s]; records what is written."""

    def __init__(self, n: int = 3, dt: float = 1e-3, v: float = 0.5) -> None:
        self.dt, self.n, self.v = dt, n, v
        self.k = 0
        self.written: list[np.ndarray] = []

    def read(self):
        t = self.k * self.dt
        return np.full(self.n, self.v * t), np.full(self.n, self.v), t

    def write(self, command):
        self.written.append(np.array(command))
        self.k += 1


def _reads(sensing: Sensing, steps: int = 200) -> np.ndarray:
    io = SensedRobot(FakeIO(), sensing)
    out = []
    for _ in range(steps):
        q, dq, _ = io.read()
        out.append(np.concatenate([q, dq]))
        io.write(np.zeros(3))
    return np.array(out)


def test_noise_is_seeded_and_has_the_given_std():
    s = Sensing(noise_std=1e-4, seed=3)
    a, b = _reads(s), _reads(s)
    np.testing.assert_array_equal(a, b)
    c = _reads(Sensing(noise_std=1e-4, seed=4))
    assert not np.allclose(a, c)
    clean = _reads(IDEAL_SENSING)
    noise = (a - clean)[:, :3]
    assert noise.std() == pytest.approx(1e-4, rel=0.15)
    np.testing.assert_array_equal(a[:, 3:], clean[:, 3:])  # no cutoff: true velocity


def test_velocity_estimate_is_filtered_finite_difference():
    r = _reads(Sensing(velocity_cutoff_hz=50.0), 300)
    np.testing.assert_allclose(r[-1, 3:], 0.5, rtol=1e-9)  # a ramp is differentiated exactly
    fake = FakeIO(v=0.0)  # at rest, then a velocity step of 1 rad/s from k = 1 on
    io = SensedRobot(fake, Sensing(velocity_cutoff_hz=50.0))
    a = 1e-3 / (1e-3 + 1 / (2 * np.pi * 50.0))
    _, dq, _ = io.read()
    np.testing.assert_array_equal(dq, 0.0)
    for k in range(1, 6):
        fake.read = lambda k=k: (np.full(3, 1e-3 * k), np.full(3, 1.0), k * 1e-3)
        _, dq, _ = io.read()
        np.testing.assert_allclose(dq, 1.0 - (1.0 - a) ** k, rtol=1e-9)  # first-order lag of the difference


def test_delay_is_exactly_one_period():
    fake = FakeIO()
    io = SensedRobot(fake, Sensing(delay_steps=1))
    commands = [np.full(3, float(k + 1)) for k in range(5)]
    for c in commands:
        io.write(c)
    np.testing.assert_array_equal(fake.written[0], np.zeros(3))
    for k in range(1, 5):
        np.testing.assert_array_equal(fake.written[k], commands[k - 1])


def test_torque_rate_limit_is_held():
    fake = FakeIO()
    io = SensedRobot(fake, Sensing(torque_rate_limit=1000.0))
    target = np.array([10.0, -3.0, 0.5])
    for _ in range(15):
        io.write(target)
    applied = np.array(fake.written)
    rate = np.abs(np.diff(np.vstack([np.zeros(3), applied]), axis=0)) / fake.dt
    assert rate.max() <= 1000.0 + 1e-9
    np.testing.assert_allclose(applied[0], [1.0, -1.0, 0.5])  # 1 N m per 1 ms step
    np.testing.assert_allclose(applied[9], [10.0, -3.0, 0.5])
    np.testing.assert_allclose(applied[-1], target)


def test_delay_and_rate_limit_compose_and_wrap_a_simulation():
    sc = SpiralScenario(duration=0.05)
    _, sim = sc.build()
    io = SensedRobot(SimulatedRobot(sim), FR3_SENSING)
    assert io.simulation is sim and io.dt == sim.dt
    io.write(np.full(7, 5.0))
    np.testing.assert_array_equal(sim.data.ctrl, np.zeros(7))  # delayed
    io.write(np.full(7, 5.0))
    np.testing.assert_allclose(sim.data.ctrl, np.full(7, 1.0))  # arrived, rate limited
    q, dq, t = io.read()
    assert q.shape == (7,) and dq.shape == (7,) and t == pytest.approx(2e-3)


def test_invalid_settings_raise():
    for bad in ({"noise_std": -1.0}, {"velocity_cutoff_hz": 0.0}, {"delay_steps": 1.5}, {"torque_rate_limit": 0.0}):
        with pytest.raises(InvalidInputError):
            Sensing(**bad)
