"""Controller.reset resets the backend: a reused controller's second run equals a new controller's."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint
from rcmqp.solvers.baselines.z_approach import ZApproach
from rcmqp.solvers.registry import make_backend


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.panda()


def _backend(kind: str, robot: RobotModel):
    if kind == "z":
        return ZApproach()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_backend("qp", solver=kind, robot=robot, torque_limit_scale=0.3)


def _run(ctrl: Controller, q0: np.ndarray, steps: int = 40) -> np.ndarray:
    """Torques [N m] along a made-up motion from q0 (no simulation needed: the backend state is
    what is tested)."""
    ctrl.reset(q0, check_trocar=False)  # the first run starts away from the trocar on purpose
    out = []
    for k in range(steps):
        dq = 0.3 * np.sin(0.1 * k + np.arange(q0.size))
        out.append(ctrl.step(q0 + 1e-3 * k * dq, dq, 1e-3 * k))
    return np.array(out)


@pytest.mark.parametrize("kind", ["proxsuite", "daqp", "casadi:qpoases", "z"])
def test_reused_controller_matches_new_one(robot, kind):
    q_a = np.array([0.1, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])
    q_b = np.array([-0.2, -0.2, 0.1, -2.0, 0.1, 1.7, 0.6])
    reused = _controller_at(robot, _backend(kind, robot), q_a)
    _run(reused, q_b)  # a first run elsewhere leaves warm starts, the previous torque, a basis
    second = _run(reused, q_a)
    fresh = _run(_controller_at(robot, _backend(kind, robot), q_a), q_a)
    np.testing.assert_allclose(second, fresh, rtol=0, atol=1e-9)


def _controller_at(robot: RobotModel, backend, q: np.ndarray) -> Controller:
    """A controller whose trocar is half-way along the shaft and tip target 5 mm off, at q."""
    from rcmqp.model.terms import ModelTerms

    terms = ModelTerms(robot)
    terms.require("tool_ref")
    terms.require("tool_tip")
    terms.update(q, np.zeros(robot.n), 0.0)
    ref = terms.frame(robot.frame_id("tool_ref")).position
    tip = terms.frame(robot.frame_id("tool_tip")).position
    stack = TaskStack([RCM(FixedPoint(0.5 * (ref + tip))), TipTracking(FixedPoint(tip + 5e-3)), NullSpaceImpedance()])
    return Controller(robot, stack, backend=backend)
