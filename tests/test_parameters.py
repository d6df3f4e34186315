"""A task parameter changed between steps acts at the next step, on the numpy and the compiled backends."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.formulation.stack import TaskStack
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking

SCENARIO = SpiralScenario()
BACKENDS = {
    "closed-form": lambda robot: ClosedForm(),
    "closed-form-compiled": lambda robot: CompiledClosedForm(jit=False),
    "qp-compiled": lambda robot: CompiledQP("daqp", limits=robot.limits, jit=False),
    "qp-compiled-binding": lambda robot: CompiledQP("daqp", limits=robot.limits.scaled_torque(0.05), jit=False),
}


def _change(stack, q0: np.ndarray) -> None:
    """New gains through set_gains, a plain assignment and an in-place edit, and a new posture reference."""
    stack.task("tip").set_gains(3000.0)
    stack.task("rcm").kd = np.full(2, 60.0)
    stack.task("nullspace").kp[3] = 40.0
    stack.task("nullspace").q_ref = q0 + 0.05


@pytest.mark.parametrize("name", list(BACKENDS))
def test_a_changed_parameter_acts_at_the_next_step(name):
    robot = SCENARIO.robot()
    q0 = SCENARIO.q0
    rng = np.random.default_rng(11)
    q, dq, t = q0 + 0.01 * rng.standard_normal(robot.n), 0.1 * rng.standard_normal(robot.n), 1.0
    changed = Controller(robot, SCENARIO.stack(robot), BACKENDS[name](robot))
    changed.reset(q0)
    before = changed.step(q, dq, t)  # the step (and a compiled Function) built with the old parameters
    changed.reset(q0)  # the same history as the fresh controller's (the QP's rate bound)
    _change(changed.stack, q0)
    after = changed.step(q, dq, t)

    stack = SCENARIO.stack(robot)
    fresh = Controller(robot, stack, BACKENDS[name](robot))
    fresh.reset(q0)
    _change(stack, q0)  # the new parameters before the first step
    expected = fresh.step(q, dq, t)

    scale = 1.0 + np.abs(expected).max()
    assert np.abs(after - before).max() > 1e-3 * scale  # the change matters
    np.testing.assert_allclose(after, expected, rtol=0, atol=1e-13 * scale)
    assert changed.backend.status == fresh.backend.status


class CopiedParameters(TipTracking):
    """A tip task whose parameters() builds a new vector at each call (as a task without
    :func:`~rcmqp.tasks.base.pack_parameters` may): a compiled step must copy it every step."""

    def parameters(self) -> np.ndarray:
        return np.concatenate((self.kp, self.kd))


def test_a_task_returning_new_parameter_arrays_is_read_each_step():
    robot, q0 = SCENARIO.robot(), SCENARIO.q0
    dq = np.full(robot.n, 0.05)

    def controller(kp: float) -> Controller:
        stack = TaskStack([RCM(SCENARIO.trocar(robot)), CopiedParameters(SCENARIO.reference(robot), kp=kp),
                           NullSpaceImpedance()])
        ctrl = Controller(robot, stack, CompiledClosedForm(jit=False))
        ctrl.reset(q0)
        return ctrl

    changed = controller(1000.0)
    before = changed.step(q0, dq, 1.0)
    changed.stack.task("tip").set_gains(3000.0)
    after = changed.step(q0, dq, 1.0)
    expected = controller(3000.0).step(q0, dq, 1.0)
    scale = 1.0 + np.abs(expected).max()
    assert np.abs(after - before).max() > 1e-3 * scale
    np.testing.assert_allclose(after, expected, rtol=0, atol=1e-13 * scale)
