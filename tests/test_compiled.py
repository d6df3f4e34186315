"""The compiled closed form (one casadi Function per step) reproduces ClosedForm on random states."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.trajectory import FixedPoint, SinusoidalPoint, Spiral
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import random_state, tool_points

ROUND_OFF = 100 * np.finfo(float).eps
"""Relative torque tolerance per unit of cond(M): both evaluate the same formulas in a different
operation order (casadi vs numpy), so they differ by round-off amplified by the conditioning. Over
300 random states the worst difference was 50·eps·cond(M) (7.6e-12 relative); on the spiral 3e-14."""


def _stack(robot, rng, q, feed_forward: bool, posture: bool) -> TaskStack:
    p_r, p_t, _ = tool_points(robot, q)
    trocar = SinusoidalPoint(p_t + 0.5 * (p_r - p_t) + 0.003 * rng.standard_normal(3), 0.01, 0.3)
    tasks = [
        RCM(trocar, kp=rng.uniform(100, 3000), feed_forward=feed_forward),
        TipTracking(Spiral(p_t + 0.005 * rng.standard_normal(3)), kp=rng.uniform(100, 3000, 3)),
    ]
    if posture:
        tasks.append(NullSpaceImpedance(kp=rng.uniform(1, 20, robot.n)))
    return TaskStack(tasks)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1.0))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), feed_forward=st.booleans(), posture=st.booleans(),
       compensate=st.booleans())
def test_compiled_torque_and_log_quantities_equal_the_closed_form(robot, seed, feed_forward, posture, compensate):
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    stack = _stack(robot, rng, q, feed_forward, posture)
    reference = Controller(robot, stack, ClosedForm(null_space_compensation=compensate))
    compiled = Controller(robot, stack, CompiledClosedForm(null_space_compensation=compensate, jit=False))
    reference.reset(q + 0.1 * rng.standard_normal(robot.n), check_trocar=False)  # trocar placed at q, not at q0
    for t in (0.0, rng.uniform(0.5, 19.0)):
        tau_ref = reference(q, dq, t)
        tau = compiled(q, dq, t)
        assert _rel(tau, tau_ref) < ROUND_OFF * np.linalg.cond(reference.problem.M)
        assert compiled.problem is None
        np.testing.assert_array_equal(compiled.terms.g, reference.terms.g)
        np.testing.assert_array_equal(compiled.torque_without_gravity(tau), tau - reference.terms.g)
        step, problem = compiled.backend.last_step, reference.problem
        constraint, task = problem.levels
        assert step.t == t
        np.testing.assert_allclose(step.rcm_error, constraint.rows.error, rtol=0, atol=1e-15)
        np.testing.assert_allclose(step.tip_error, task.rows.error, rtol=0, atol=1e-15)
        np.testing.assert_allclose(step.constraint_jacobian, constraint.jacobian, rtol=0, atol=1e-13)
        np.testing.assert_allclose(step.task_jacobian, task.jacobian, rtol=0, atol=1e-13)
        scale = max(1.0, np.abs(constraint.acc_des).max(), np.abs(task.acc_des).max())
        np.testing.assert_allclose(step.constraint_offset, constraint.bias - constraint.acc_des, atol=1e-12 * scale)
        np.testing.assert_allclose(step.task_offset, task.bias - task.acc_des, atol=1e-12 * scale)
        terms = reference.terms
        np.testing.assert_allclose(step.p_ref, terms.frame(terms.robot.model.getFrameId(robot.ref_frame)).position,
                                   atol=1e-15)
        np.testing.assert_allclose(step.p_tip, terms.frame(terms.robot.model.getFrameId(robot.tip_frame)).position,
                                   atol=1e-15)
        np.testing.assert_array_equal(step.trocar, stack.levels[0][0].trocar(t)[0])


def test_jit_compiled_function_matches(robot):
    rng = np.random.default_rng(3)
    q, dq = random_state(robot, rng)
    stack = _stack(robot, rng, q, True, True)
    backend = CompiledClosedForm()
    compiled, reference = Controller(robot, stack, backend), Controller(robot, stack, ClosedForm())
    if not backend.jit_active:
        pytest.skip("no C compiler for casadi's JIT")
    reference.reset(q)
    for _ in range(5):
        q, dq = random_state(robot, rng)
        assert _rel(compiled(q, dq, 1.0), reference(q, dq, 1.0)) < ROUND_OFF * np.linalg.cond(reference.problem.M)


def test_replaced_posture_reference_is_used(robot):
    rng = np.random.default_rng(4)
    q, dq = random_state(robot, rng)
    stack = _stack(robot, rng, q, True, True)
    compiled = Controller(robot, stack, CompiledClosedForm(jit=False))
    reference = Controller(robot, stack, ClosedForm())
    reference.reset(q, check_trocar=False)  # the stack's trocar has a random offset
    compiled(q, dq, 1.0)
    stack.posture.q_ref = stack.posture.q_ref + rng.standard_normal(robot.n)
    assert _rel(compiled(q, dq, 1.0), reference(q, dq, 1.0)) < ROUND_OFF * np.linalg.cond(reference.problem.M)


def test_unsupported_stacks_are_refused(robot):
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, _ = tool_points(robot, q)
    trocar = FixedPoint(0.5 * (p_r + p_t))
    with pytest.raises(InvalidInputError, match="full row rank"):
        Controller(robot, TaskStack([RCM(trocar, residual="3d"), TipTracking(FixedPoint(p_t))]), CompiledClosedForm())
    with pytest.raises(InvalidInputError, match="supports exactly"):
        Controller(robot, TaskStack([RCM(trocar)]), CompiledClosedForm())
    with pytest.raises(InvalidInputError, match="supports exactly"):
        Controller(robot, TaskStack([RCM(trocar), [TipTracking(FixedPoint(p_t)), RCM(trocar, name="b")]]),
                   CompiledClosedForm())


def test_simulation_log_matches_the_closed_form():
    scenario, steps = SpiralScenario(), 300  # the first 0.3 s of the 20 s spiral
    logs = []
    for backend in (ClosedForm(), CompiledClosedForm(jit=False)):
        controller, simulation = scenario.build(backend)
        log = RunLog(steps, controller.robot.n, controller.problem_size_rcm())
        run_loop(controller, SimulatedRobot(simulation), steps, log, progress=False)
        logs.append(log.arrays())
    ref, comp = logs
    assert comp["status"].tolist() == ["ok"] * steps
    for name in ("q", "dq", "tau", "tip_error", "rcm_residual", "trocar", "p_ref", "p_tip", "gravity"):
        # closed loop: round-off differences of 1e-14 grow to ~1e-11 over the 300 steps
        np.testing.assert_allclose(comp[name], ref[name], rtol=1e-9, atol=1e-12, err_msg=name)
    for name in ("constraint_acc_error", "task_acc_error"):
        assert np.all(np.abs(comp[name]) < 1e-9), name
        np.testing.assert_allclose(comp[name], ref[name], rtol=0, atol=1e-11, err_msg=name)
