"""The P-law: designed accelerations are realized exactly with a perfect model."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp import ClosedForm, Controller, TaskStack
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.trajectory import FixedPoint, Spiral
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.metrics import summarize
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import random_state, tool_points

# Accelerations are O(1..100) and come out of a few products with M⁻¹ (cond ≲ 1e4): round-off
# ~1e-11; a wrong sign or missing term in the law is O(1).
TOL_ACC = 1e-8


def _controller(robot, rng, q):
    p_r, p_t, _ = tool_points(robot, q)
    stack = TaskStack([
        RCM(FixedPoint(p_t + 0.5 * (p_r - p_t) + 0.003 * rng.standard_normal(3))),
        TipTracking(Spiral(p_t + 0.005 * rng.standard_normal(3))),
        NullSpaceImpedance(),
    ])
    ctrl = Controller(robot, stack)
    ctrl.reset(q + 0.1 * rng.standard_normal(robot.n), check_trocar=False)  # trocar placed at q, not at q0
    return ctrl


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), t=st.floats(0.0, 20.0))
def test_designed_accelerations_are_realized(robot, seed, t):
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    ctrl = _controller(robot, rng, q)
    tau = ctrl.step(q, dq, t)
    ddq = pin.aba(robot.model, robot.model.createData(), q, dq, tau)
    constraint, task = ctrl.problem.levels
    np.testing.assert_allclose(constraint.jacobian @ ddq + constraint.bias, constraint.acc_des, atol=TOL_ACC)
    if not task.ill_conditioned:  # a damped level (next to an arm singularity) is met in least squares only
        np.testing.assert_allclose(task.jacobian @ ddq + task.bias, task.acc_des, atol=TOL_ACC)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_free_torque_does_not_disturb_constraint_and_posture_stays_in_null_space(robot, seed):
    """Changing τ_0 changes τ only in directions that leave both levels' accelerations alone (down
    to the first damped level: a damped level is met in the least-squares sense only, so the free
    torque may move its rows; the levels above it stay exact)."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    ctrl = _controller(robot, rng, q)
    tau_a = ctrl.step(q, dq, 1.0)
    problem = ctrl.problem
    ctrl.stack.posture.q_ref = ctrl.stack.posture.q_ref + rng.standard_normal(robot.n)
    tau_b = ctrl.step(q, dq, 1.0)
    delta = np.linalg.solve(problem.M, tau_b - tau_a)
    assert np.linalg.norm(tau_b - tau_a) > 1e-3
    exact = []
    for level in problem.levels:
        if level.ill_conditioned:
            break
        exact.append(level.jacobian)
    A = np.vstack(exact)
    # Each torque carries round-off ~ eps·cond(M) ≈ 1e-12 of its own size (gravity included, as
    # τ_0 + h is the free reference), and A M⁻¹ maps it to accelerations: the bound scales with
    # ‖A M⁻¹‖·‖τ‖, not with the size of the change.
    scale = np.linalg.norm(A @ np.linalg.inv(problem.M)) * max(np.linalg.norm(tau_a), np.linalg.norm(tau_b))
    np.testing.assert_allclose(A @ delta, 0.0, atol=1e-12 * scale)


def test_gains_enter_as_force_level_pd(robot):
    """With zero velocity and feed-forward, a_c = Λ_c⁻¹ (−K_P x_c)."""
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, _ = tool_points(robot, q)
    rcm = RCM(FixedPoint(p_t + 0.5 * (p_r - p_t) + np.array([0.002, -0.001, 0.0])), kp=1500.0)
    ctrl = Controller(robot, TaskStack([rcm, TipTracking(FixedPoint(p_t))]))
    ctrl.step(q, np.zeros(7), 0.0)
    level = ctrl.problem.levels[0]
    Jc, Minv = level.jacobian, ctrl.problem.Minv
    expected = (Jc @ Minv @ Jc.T) @ (-1500.0 * level.rows.error)
    np.testing.assert_allclose(level.acc_des, expected, rtol=1e-12)
    assert np.allclose(rcm.kd, 2 * np.sqrt(1500.0))


def test_closed_form_rejects_rank_deficient_constraint(robot):
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, _ = tool_points(robot, q)
    with pytest.raises(InvalidInputError, match="full row rank"):
        Controller(robot, TaskStack([RCM(FixedPoint(0.5 * (p_r + p_t)), residual="3d"), TipTracking(FixedPoint(p_t))]))


class Recorded(SimulatedRobot):
    """The simulated robot, recording per step the state the controller read, MuJoCo's joint
    acceleration of that step and the controller's designed RCM and tip accelerations."""

    def __init__(self, simulation, controller) -> None:
        super().__init__(simulation)
        self.controller = controller
        self.rows: list[tuple] = []

    def write(self, command) -> None:
        super().write(command)
        p = self.controller.problem
        self.rows.append((p.q.copy(), p.dq.copy(), p.t, self.simulation.data.qacc.copy(),
                          p.levels[0].acc_des.copy(), p.levels[1].acc_des[:3].copy()))


def _mujoco_points(simulation, data, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """RCM residual B_rᵀ (p_r − p_c(t)) and tip position [m] at q from MuJoCo's own kinematics
    (evaluated in the scratch ``data``)."""
    data.qpos[:] = q
    mujoco.mj_kinematics(simulation.model, data)
    rotation = data.site_xmat[simulation.ref_site].reshape(3, 3)
    residual = rotation[:, :2].T @ (data.site_xpos[simulation.ref_site] - simulation.trocar(t)[0])
    return residual, data.site_xpos[simulation.tip_site].copy()


# The check below differentiates MuJoCo's forward kinematics twice along the path
# q(s) = q + s q̇ + s²/2 q̈ (q̈ from MuJoCo), t + s, with a central difference of step S: truncation
# ~S²·|d⁴x/ds⁴| plus round-off ~1e-16/S² ≈ 1e-8 m/s² (2e-8 measured on these runs). A missing term
# of the RCM bias (ω×(ω×d), the Coriolis 2ω×v_rel, α×d, p̈_c) changes the RCM acceleration by
# 1e-3..4e-3 m/s² on the same runs, while the library's own rows still agree with themselves.
S = 1e-4
TOL_ACC_INDEPENDENT = 1e-6


@pytest.mark.parametrize(("duration", "amplitude"), [(20.0, 0.0), (5.0, 0.04)])
def test_closed_loop_spiral_is_exact_with_perfect_model(duration, amplitude):
    """Spiral at α = 0.5 in MuJoCo, same model, no tissue (static and moving trocar). Besides the
    run's own rows, the RCM residual and tip accelerations that MuJoCo realizes, from MuJoCo's
    kinematics (not pinocchio's) and MuJoCo's q̈, must equal the designed ones."""
    scenario = SpiralScenario(alpha=0.5, duration=duration, trocar_amplitude=amplitude)
    controller, simulation = scenario.build()
    io = Recorded(simulation, controller)
    log = run_loop(controller, io, scenario.steps, RunLog(), False)
    metrics = summarize(log.arrays(), scenario.dt, 0.0, "closed-form", 0.5)
    assert metrics["steps"] == scenario.steps
    assert max(metrics["rcm_residual_mean_abs_m"]) < 1e-5
    assert max(metrics["tip_error_mean_abs_m"]) < 1e-4
    # the library's rows with MuJoCo's joint acceleration, at every control step
    assert metrics["constraint_acc_error_max"] < 1e-9
    assert metrics["task_acc_error_max"] < 1e-9
    # independent: d²/ds² of MuJoCo's kinematics along the realized motion, every 10th step
    scratch = mujoco.MjData(simulation.model)
    for q, dq, t, qacc, rcm_des, tip_des in io.rows[::10]:
        (r_m, tip_m), (r_0, tip_0), (r_p, tip_p) = (
            _mujoco_points(simulation, scratch, q + s * dq + 0.5 * s * s * qacc, t + s) for s in (-S, 0.0, S))
        np.testing.assert_allclose((r_p - 2 * r_0 + r_m) / S**2, rcm_des, rtol=0, atol=TOL_ACC_INDEPENDENT)
        np.testing.assert_allclose((tip_p - 2 * tip_0 + tip_m) / S**2, tip_des, rtol=0, atol=TOL_ACC_INDEPENDENT)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), compensate=st.booleans())
def test_null_space_motion_is_gauss_optimal(robot, seed, compensate):
    """The law is Gauss's principle: M q̈ − τ_free ∈ range(Aᵀ), with τ_free = τ_0 (compensated,
    null-space motion follows M q̈ = τ_0) or τ_0 − h (the law as printed: gravity acts there)."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    ctrl = _controller(robot, rng, q)
    ctrl.backend = ClosedForm(null_space_compensation=compensate)
    tau = ctrl.step(q, dq, 3.0)
    problem = ctrl.problem
    ddq = pin.aba(robot.model, robot.model.createData(), q, dq, tau)
    free = problem.tau0 if compensate else problem.tau0 - problem.h
    A, _ = problem.stacked()
    rhs = problem.M @ ddq - free
    lam, *_ = np.linalg.lstsq(A.T, rhs, rcond=None)
    np.testing.assert_allclose(A.T @ lam, rhs, atol=1e-9 * (1 + np.linalg.norm(rhs)))


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_a_closed_form_step_beyond_the_torque_limit_says_so(robot, compiled):
    """On random states inside the joint limits with joint speeds up to their limits, the status names
    the steps whose τ − g leaves the FR3's torque box (the closed form keeps no limit), and only those."""
    from rcmqp.solvers import CompiledClosedForm

    rng = np.random.default_rng(11)
    over = within = 0
    for _ in range(60):
        q, _ = random_state(robot, rng)
        dq = robot.limits.dq_max * rng.uniform(-1.0, 1.0, robot.n) * rng.uniform(0.0, 1.0) ** 2
        _, p_t, _ = tool_points(robot, q)
        stack = TaskStack([RCM(FixedPoint(p_t + 0.3 * (tool_points(robot, q)[0] - p_t))),
                           TipTracking(FixedPoint(p_t)), NullSpaceImpedance()])
        ctrl = Controller(robot, stack, CompiledClosedForm(jit=False) if compiled else ClosedForm())
        ctrl.reset(q)
        command = ctrl.command(q, dq, 0.5)
        exceeded = bool(np.any(np.abs(command) > robot.limits.tau_max))
        assert ctrl.backend.status.endswith("over_torque_limit") == exceeded, (ctrl.backend.status, command)
        over += exceeded
        within += not exceeded
    assert over > 0 and within > 0


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_a_closed_form_step_beyond_the_torque_rate_limit_says_so(robot, compiled):
    """Two steps from random states: the second's status names the torque-rate limit exactly when its command
    changed from the first's by more than τ̇_max dt on some joint; the first step after a reset (no previous
    command) never does."""
    from rcmqp.solvers import CompiledClosedForm

    rng = np.random.default_rng(12)
    over = within = 0
    rate_step = robot.limits.tau_rate_max * 1e-3
    for _ in range(40):
        q, _ = random_state(robot, rng)
        dq = rng.normal(0.0, 0.2, robot.n)
        _, p_t, _ = tool_points(robot, q)
        stack = TaskStack([RCM(FixedPoint(p_t + 0.3 * (tool_points(robot, q)[0] - p_t))),
                           TipTracking(FixedPoint(p_t)), NullSpaceImpedance()])
        ctrl = Controller(robot, stack, CompiledClosedForm(jit=False) if compiled else ClosedForm())
        moved = q + rng.normal(0.0, 1e-3, robot.n) * rng.uniform(0.0, 1.0) ** 2
        for _ in range(2):  # the second time after a reset: the previous run's command is forgotten
            ctrl.reset(q)
            first = ctrl.command(q, dq, 0.5)
            assert "over_torque_rate_limit" not in ctrl.backend.status
            second = ctrl.command(moved, dq, 0.501)
            exceeded = bool(np.any(np.abs(second - first) > rate_step))
            assert ctrl.backend.status.endswith("over_torque_rate_limit") == exceeded, (ctrl.backend.status,
                                                                                         second - first)
        over += exceeded
        within += not exceeded
    assert over > 0 and within > 0
