"""Momentum observer (De Luca et al. 2006): convergence to a known applied torque, the projector
split of its compensation (paper, Remark 1), the state estimate and prediction over the command
delay, and the compensated loop at shallow insertion with delay and encoder noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rcmqp.app.experiments import Realism, base_scenario, case_scenario, simulate_case
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.sim.sensing import SensedRobot, Sensing
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.observer import (
    CONTROL_STATE_GAIN,
    DEFAULT_GAIN,
    SENSING_ACCELERATION_NOISE,
    MomentumObserver,
    ObservedBackend,
    StateEstimator,
    state_gain_for_noise,
)

TAU_EXT = np.array([1.0, -2.0, 0.5, 1.0, 0.2, -0.1, 0.1])
GAIN = 50.0  # K_O [1/s]: time constant 20 ms


def _run(weight: float, duration: float = 1.5, known=None, history: bool = True):
    sc = SpiralScenario(alpha=0.5, duration=duration, turns=1.0)  # exact model, no tissue, no friction
    backend = ObservedBackend(ClosedForm(), GAIN, free_weight=weight, constrained_weight=weight, known=known,
                              history=history)
    controller, sim = sc.build(backend)
    sim.external.append(lambda model, data, t: data.qfrc_applied.__iadd__(TAU_EXT))
    log = RunLog()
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


def test_without_history_the_loop_is_the_same_and_keeps_nothing_per_step():
    """``history=False`` (robot sessions, open-ended): the same commands bit for bit, no per-step record kept."""
    kept, log_kept, _ = _run(weight=1.0, duration=0.3)
    bare, log_bare, _ = _run(weight=1.0, duration=0.3, history=False)
    assert len(kept.history["t"]) == 300 and all(len(v) == 0 for v in bare.history.values())
    np.testing.assert_array_equal(log_bare.arrays()["tau"], log_kept.arrays()["tau"])


def test_compensation_rejects_the_disturbance_and_splits_with_the_projector():
    _, log_off, _ = _run(weight=0.0, duration=1.0)
    backend, log_on, _ = _run(weight=1.0, duration=1.0)
    tip_off, tip_on = np.abs(log_off.tip_error).mean(), np.abs(log_on.tip_error).mean()
    rcm_off, rcm_on = np.abs(log_off.rcm_residual).mean(), np.abs(log_on.rcm_residual).mean()
    assert tip_on < 0.2 * tip_off and rcm_on < 0.2 * rcm_off
    h = backend.arrays()
    np.testing.assert_allclose(h["free"][-1] + h["constrained"][-1], -h["r"][-1], atol=1e-12)
    problem = backend.inner.problem  # the problem the compensation was split with (at the estimated state)
    Jc = problem.levels[0].jacobian
    # the free part N_cᵀ τ̂ does not accelerate the RCM residual: J_c M⁻¹ N_cᵀ τ̂ = 0
    np.testing.assert_allclose(Jc @ problem.Minv @ h["free"][-1], 0.0, atol=1e-9)


def test_a_measured_torque_is_not_estimated_and_is_compensated_at_once():
    """Given τ_ext as measured, the compensation −(r + τ_m) cancels the push in the period it acts: the run is the
    undisturbed one, r reads only its Euler error, and the lagging observer's run is not."""
    backend, log_known, _ = _run(weight=1.0, duration=0.5, known=lambda q, t: TAU_EXT)
    h = backend.arrays()
    np.testing.assert_allclose(h["free"] + h["constrained"], -(h["r"] + TAU_EXT), atol=1e-12)
    sc = SpiralScenario(alpha=0.5, duration=0.5, turns=1.0)
    undisturbed = ObservedBackend(ClosedForm(), GAIN)
    controller, sim = sc.build(undisturbed)
    log = RunLog()
    run_loop(controller, SimulatedRobot(sim), sc.steps, log, progress=False)
    # the torque-rate limit (1 N m per period) holds back the first two periods' 2 N m step of the compensation:
    # measured 2e-5 N m in r (the lagging observer's r carries the 2 N m) and 5e-5 m of tip error (of 1.7 mm)
    assert np.abs(h["r"] - undisturbed.arrays()["r"]).max() < 1e-3
    _, log_lagging, _ = _run(weight=1.0, duration=0.5)
    error = [np.abs(run.tip_error).max() for run in (log_known, log_lagging, log)]
    assert abs(error[0] - error[2]) < 0.1 * error[2] and error[1] > 2 * error[2], error


def test_observer_reads_zero_without_disturbance():
    sc = SpiralScenario(alpha=0.5, duration=1.0, turns=0.25)  # exact model: only the Euler error remains
    backend = ObservedBackend(ClosedForm(), GAIN, free_weight=0.0, constrained_weight=0.0)
    controller, sim = sc.build(backend)
    log = RunLog()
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
    run_loop(controller, io, sc.steps, RunLog(), False, safety)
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
        ObservedBackend(ClosedForm(), delay_steps=-1)


# --- the state estimate and the compensated loop off the ideal ------------------------------------


def _excite(t: float) -> np.ndarray:
    """A smooth joint-torque command [N m, without gravity] that moves every joint."""
    return 0.3 * np.sin(2 * np.pi * 1.5 * t + np.arange(7)) * np.array([3, 3, 3, 2, 1, 1, 0.3])


def _free_arm(duration: float = 0.6):
    """The simulated Panda (exact model, no friction) under :func:`_excite`: its true states, the
    commands and the estimator's dt."""
    sc = SpiralScenario(alpha=0.5, duration=duration)
    _, sim = sc.build()
    io = SimulatedRobot(sim)
    states, commands = [], []
    for _ in range(sc.steps):
        q, dq, t = io.read()
        command = _excite(t)
        states.append((q, dq, t))
        commands.append(command)
        io.write(command)
    return sc.robot(), states, commands, sc.dt


def test_state_estimate_follows_the_arm_and_rejects_encoder_noise():
    """Exact model, no noise: the estimate is the simulated state (it integrates as MuJoCo does,
    semi-implicit Euler; pinocchio's and MuJoCo's accelerations differ by round-off, measured
    4e-16). With 1e-5 rad encoder noise, while the joints move at up to 4.6 rad/s, the velocity
    error of the controller's estimate is 0.3 % of a 50 Hz low-passed finite difference's (the
    sensing's estimate, whose lag dominates here); bound 1 %."""
    robot, states, commands, dt = _free_arm()
    exact = StateEstimator(robot, CONTROL_STATE_GAIN)
    noisy = StateEstimator(robot, CONTROL_STATE_GAIN)
    rng = np.random.default_rng(0)
    a = dt / (dt + 1.0 / (2 * np.pi * 50.0))
    applied, q_prev, v_filter = np.zeros(7), None, np.zeros(7)
    err_exact, err_noisy, err_filter = [], [], []
    for (q, dq, t), command in zip(states, commands, strict=True):
        q_hat, dq_hat = exact.update(q, dq, t, applied, np.zeros(7))
        err_exact.append(max(np.abs(q_hat - q).max(), np.abs(dq_hat - dq).max() * dt))
        q_meas = q + rng.normal(0.0, 1e-5, 7)
        _, dq_noisy = noisy.update(q_meas, dq, t, applied, np.zeros(7))
        if q_prev is not None:
            v_filter = v_filter + a * ((q_meas - q_prev) / dt - v_filter)
        q_prev = q_meas
        if t > 0.1:  # after the start transients of both
            err_noisy.append(dq_noisy - dq)
            err_filter.append(v_filter - dq)
        applied = command
    assert max(err_exact) < 1e-12
    rms_noisy, rms_filter = np.sqrt(np.mean(np.square(err_noisy))), np.sqrt(np.mean(np.square(err_filter)))
    assert rms_noisy < 0.01 * rms_filter, (rms_noisy, rms_filter)


def test_prediction_is_the_state_the_arm_reaches_when_the_command_arrives():
    robot, states, commands, dt = _free_arm(0.2)
    estimator = StateEstimator(robot, CONTROL_STATE_GAIN)
    k, delay = 100, 2
    q, dq, _ = states[k]
    q_pred, dq_pred = estimator.predict(q, dq, commands[k:k + delay], np.zeros(7), dt)
    q_true, dq_true, _ = states[k + delay]
    np.testing.assert_allclose(q_pred, q_true, atol=1e-12)
    np.testing.assert_allclose(dq_pred, dq_true, atol=1e-12)


def test_estimator_and_observer_stay_inside_the_stability_bound():
    """The documented error polynomial of (q̂, q̇̂, r/M): stable with the chosen α for every K_O
    up to the observer's own limit K_O dt < 2, unstable with a fixed α past K_O dt = α/(1 − α)."""
    def largest_pole(alpha: float, ko_dt: float) -> float:
        beta = alpha**2 / (2 - alpha)
        gamma = ko_dt * beta
        w = np.roots([1.0, alpha + beta + gamma, beta + 2 * gamma, gamma])
        return float(np.abs(w + 1.0).max())

    robot = SpiralScenario().robot()
    for ko in (5.0, 50.0, 200.0, 500.0, 1900.0):
        alpha = StateEstimator.for_observer(robot, ko, 1e-3).alpha[0]
        assert largest_pole(alpha, ko * 1e-3) < 1.0
    alpha = 0.3
    bound = alpha / (1 - alpha)
    assert largest_pole(alpha, 0.95 * bound) < 1.0 < largest_pole(alpha, 1.05 * bound)


@pytest.mark.parametrize("noise", [2e-7, 5e-7, 1e-6, 1e-5])
def test_state_gain_for_noise_is_the_steady_state_kalman_gain(noise):
    """α of :func:`state_gain_for_noise` against the position gain of the steady-state Kalman
    filter solved directly (scipy's discrete Riccati solver) for a position–velocity model with
    white acceleration noise σ_w per period and encoder noise σ_n; capped at 0.5 without noise."""
    from scipy.linalg import solve_discrete_are

    dt = 1e-3
    transition, measure = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    gamma = np.array([[dt**2 / 2], [dt]])
    prior = solve_discrete_are(transition.T, measure.T, SENSING_ACCELERATION_NOISE**2 * gamma @ gamma.T,
                               np.array([[noise**2]]))
    kalman = (prior @ measure.T / (measure @ prior @ measure.T + noise**2))[0, 0]
    assert state_gain_for_noise(noise, dt) == pytest.approx(kalman, rel=1e-8)
    assert state_gain_for_noise(0.0, dt) == 0.5
    with pytest.raises(InvalidInputError, match="noise"):
        state_gain_for_noise(-1e-7, dt)


def test_logged_problem_is_the_measured_state_and_the_command_the_predicted_one():
    """With delay and the state estimate, the log reads the measured state (not the estimate
    one period ahead), and the command sent is the inner torque at the predicted state minus the
    gravity there (the arm adds its own where it is when the command arrives)."""
    sc = SpiralScenario(alpha=0.5, duration=0.05, turns=0.25)
    backend = ObservedBackend(ClosedForm(), delay_steps=1)
    controller, sim = sc.build(backend)
    io = SensedRobot(SimulatedRobot(sim), Sensing(delay_steps=1))
    for _ in range(20):
        q, dq, t = io.read()
        command = controller.command(q, dq, t)
        problem, predicted = controller.problem, backend.inner.problem
        assert problem.t == t and np.array_equal(problem.q, q) and np.array_equal(problem.dq, dq)
        assert predicted.t == pytest.approx(t + sc.dt)
        h = backend.history
        np.testing.assert_allclose(command, backend.inner.solve(predicted) - predicted.g + h["free"][-1]
                                   + h["constrained"][-1], atol=1e-9)
        io.write(command)
        controller.command_sent(command)


@pytest.mark.parametrize(("delay", "noise"), [(1, 5e-7), (2, 5e-7), (1, 1e-5)])
def test_compensated_moving_trocar_stays_bounded_with_delay_and_noise(delay, noise):
    """Case d (α = 0.25, moving trocar) with the observer and the FR3 realism (friction, +10 %
    masses, rate limit, finite-difference velocity), one or two periods of delay, 5e-7 or 1e-5 rad
    encoder noise. Evaluated at the measured state, the compensated P-law leaves the trocar within
    0.1–0.3 s here (the monitor stops it at 5 mm). With the state estimate the RCM residual stays
    below 0.1 mm (its mean is a few µm) and the torque far from the limits. The command's rate
    limit (1 N m per period) binds on 0.2–8 % of the steps. The controller runs on the slowly
    corrected estimate; on the observer's faster one it would bind on 86 % at 1e-5 rad."""
    realism = Realism()
    realism = replace(realism, sensing=replace(realism.sensing, delay_steps=delay, noise_std=noise))
    scenario = case_scenario("d", base_scenario(1.0, turns=0.2))
    result = simulate_case("d", scenario, realism, DEFAULT_GAIN, progress=False)
    m = result.metrics
    assert m["stop_reason"] is None and m["steps"] == scenario.steps
    assert m["rcm_residual_max_abs_m"] < 1e-4 and m["torque_peak_nm"] < 12.0
    step = np.abs(np.diff(result.arrays["tau"], axis=0)).max(axis=1)
    assert np.mean(step >= 0.999 * realism.sensing.torque_rate_limit * scenario.dt) < 0.2
