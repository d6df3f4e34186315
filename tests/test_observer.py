"""Momentum observer (De Luca et al. 2006): convergence to a known applied torque, and the
projector split of its compensation (paper, Remark 1)."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.sim.sensing import SensedRobot, Sensing
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.observer import MomentumObserver, ObservedBackend

TAU_EXT = np.array([1.0, -2.0, 0.5, 1.0, 0.2, -0.1, 0.1])
GAIN = 50.0  # K_O [1/s]: time constant 20 ms


def _run(weight: float, duration: float = 1.5):
    sc = SpiralScenario(alpha=0.5, duration=duration, turns=1.0)  # exact model, no tissue, no friction
    backend = ObservedBackend(ClosedForm(), GAIN, free_weight=weight, constrained_weight=weight)
    controller, sim = sc.build(backend)
    sim.external.append(lambda model, data, t: data.qfrc_applied.__iadd__(TAU_EXT))
    log = RunLog(sc.steps, 7, controller.problem_size_rcm())
    run_loop(controller, SimulatedRobot(sim), sc.steps, log, progress=False)
    return backend, log, controller


def test_observer_converges_to_an_applied_constant_torque():
    backend, _, _ = _run(weight=0.0)  # observe only: the arm is pushed by TAU_EXT, the estimate must find it
    h = backend.arrays()
    # ṙ = K_O (τ_ext − r): after 1 s = 50 time constants the lag is gone (e^-50); what is left is the
    # Euler discretization of the momentum integral over the 1 ms period while the arm moves,
    # ~dt·|d/dt(Cᵀq̇ + τ)| ≲ 1e-2 N m here. Tolerance 2.5e-2 N m (≤ 2.5 % of the 1 N m entries).
    late = h["t"] >= 1.0
    np.testing.assert_allclose(h["r"][late], np.broadcast_to(TAU_EXT, h["r"][late].shape), atol=2.5e-2)
    # and the first-order lag: after one time constant about 1 − 1/e of the step
    k = int(np.argmin(np.abs(h["t"] - 1.0 / GAIN)))
    np.testing.assert_allclose(h["r"][k], (1 - np.exp(-1)) * TAU_EXT, atol=0.1 * np.abs(TAU_EXT).max())


def test_compensation_rejects_the_disturbance_and_splits_with_the_projector():
    _, log_off, _ = _run(weight=0.0, duration=1.0)
    backend, log_on, controller = _run(weight=1.0, duration=1.0)
    tip_off, tip_on = np.abs(log_off.tip_error).mean(), np.abs(log_on.tip_error).mean()
    rcm_off, rcm_on = np.abs(log_off.rcm_residual).mean(), np.abs(log_on.rcm_residual).mean()
    assert tip_on < 0.2 * tip_off and rcm_on < 0.2 * rcm_off
    h = backend.arrays()
    np.testing.assert_allclose(h["free"][-1] + h["constrained"][-1], -h["r"][-1], atol=1e-12)
    problem = controller.problem
    Jc = problem.levels[0].jacobian
    # the free part N_cᵀ τ̂ does not accelerate the RCM residual: J_c M⁻¹ N_cᵀ τ̂ = 0
    np.testing.assert_allclose(Jc @ problem.Minv @ h["free"][-1], 0.0, atol=1e-9)


def test_observer_reads_zero_without_disturbance():
    sc = SpiralScenario(alpha=0.5, duration=1.0, turns=0.25)  # exact model: only the Euler error remains
    backend = ObservedBackend(ClosedForm(), GAIN, free_weight=0.0, constrained_weight=0.0)
    controller, sim = sc.build(backend)
    log = RunLog(sc.steps, 7, controller.problem_size_rcm())
    run_loop(controller, SimulatedRobot(sim), sc.steps, log, progress=False)
    assert np.abs(backend.arrays()["r"]).max() < 5e-3
    assert backend.name == "closed-form+observer" and backend.status == "ok"


def _observe_offset_start(observer_delay: int, robot_delay: int, report_sent: bool = True) -> float:
    """Largest |r| [N m] of an observe-only run (exact model, no disturbance) that starts 4 mm off
    the trocar: the first commands jump by several N m and are rate-limited (1000 N m/s) on ~35 steps."""
    sc = SpiralScenario(alpha=0.5, duration=0.3, turns=0.25, trocar_offset=0.004)
    backend = ObservedBackend(ClosedForm(), GAIN, 0.0, 0.0, delay_steps=observer_delay)
    if not report_sent:
        backend.command_sent = lambda command: None  # the observer then sees only its own output
    controller, sim = sc.build(backend)
    safety = SafetyLayer(ramp_time=0.0)
    io = SensedRobot(SimulatedRobot(sim), Sensing(delay_steps=robot_delay))
    run_loop(controller, io, sc.steps, RunLog(sc.steps, 7, 2), False, safety)
    assert safety.rate_limited_steps > 20
    return float(np.abs(backend.arrays()["r"]).max())


@pytest.mark.parametrize("delay", [0, 1])
def test_observer_integrates_the_command_that_reached_the_arm(delay):
    """Fed with the sent (rate-limited) command, delayed as the robot delays it, the observer reads
    only the Euler error (~3e-3 N m, as without limits); its own unlimited output would read the
    clipped part (~12 N m), a wrong delay the command's step changes (~0.5 N m)."""
    assert _observe_offset_start(delay, delay) < 5e-3
    assert _observe_offset_start(delay, delay, report_sent=False) > 5.0
    assert _observe_offset_start(1 - delay, delay) > 0.2


def test_invalid_gains_raise():
    robot = SpiralScenario().robot()
    with pytest.raises(InvalidInputError):
        MomentumObserver(robot, gain=0.0)
    with pytest.raises(InvalidInputError):
        MomentumObserver(robot, gain=np.ones(3))
    with pytest.raises(InvalidInputError):
        ObservedBackend(ClosedForm(), free_weight=1.5)
    with pytest.raises(InvalidInputError, match="delay_steps"):
        MomentumObserver(robot, delay_steps=-1)
