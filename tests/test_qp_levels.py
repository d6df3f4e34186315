"""The QP for k priority levels: equal to the k-level closed form with inactive limits, strictly
lexicographic (cascade) when a level cannot be met, and inequality rows at any level."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rcmqp import RCM, Controller, NullSpaceImpedance, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.limits import JointLimits
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.qp.formulation import QPFormulation
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks.base import BoundRows, RowTask
from rcmqp.tasks.tip import FramePosition
from tests.test_qp_backends import random_state as backend_state

SCALE = 10.0  # FR3 torque limits x10: inactive on most random states


@pytest.fixture(scope="module")
def terms(robot) -> ModelTerms:
    t = ModelTerms(robot)
    for f in ("tool_ref", "tool_tip", "panda_link4", "panda_link6"):
        t.require(f)
    return t


def random_state(robot, terms, seed: int):
    """The state of :func:`tests.test_qp_backends.random_state`, and references within 1 cm of the
    tip, link 4 and link 6."""
    q, dq, trocar, target = backend_state(robot, terms, seed)
    rng = np.random.default_rng(seed + 1)
    terms.update(q, dq, 0.0)
    near = {f: terms.frame(robot.frame_id(f)).position + rng.uniform(-0.01, 0.01, 3)
            for f in ("panda_link4", "panda_link6")}
    return q, dq, trocar, {"tool_tip": target, **near}


def stack(k: int, trocar, near, tip_offset: np.ndarray | None = None) -> TaskStack:
    """k = 2: RCM; tip. k = 3: + link 4 height. k = 4: RCM; tip x, y; link 4 height; link 6 x
    (6 rows: one direction of the 7 joints is left to the posture)."""
    tip = near["tool_tip"] if tip_offset is None else near["tool_tip"] + tip_offset
    levels: list = [RCM(FixedPoint(trocar)), TipTracking(FixedPoint(tip))]
    if k >= 3:
        levels.append(FramePosition("panda_link4", FixedPoint(near["panda_link4"]), axes="z"))
    if k >= 4:
        levels[1] = FramePosition("tool_tip", FixedPoint(tip), axes="xy", name="tip")
        levels.append(FramePosition("panda_link6", FixedPoint(near["panda_link6"]), axes="x"))
    return TaskStack([*levels, NullSpaceImpedance()])


def qp(robot, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_backend("qp", solver="daqp", robot=robot, rate_from_zero=False, **options)


@pytest.fixture(scope="module")
def scaled_form(robot) -> QPFormulation:
    """The QP data of the FR3 limits with torques x SCALE, to tell which states leave them inactive
    (built once: tracing its limit Function costs ~60 ms, and most drawn states are rejected)."""
    return QPFormulation(robot.limits.scaled_torque(SCALE))


@pytest.mark.parametrize("k", [2, 3, 4])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1))
def test_cascade_equals_closed_form_with_inactive_limits(robot, terms, scaled_form, k, seed):
    """Exact active-set solver (daqp): measured ≤ 1e-11 relative, asserted 1e-8."""
    q, dq, trocar, near = random_state(robot, terms, seed)
    reference = Controller(robot, stack(k, trocar, near))
    reference.reset(q)
    tau_cf = reference.step(q, dq, 0.0)
    problem = reference.problem
    assume(not problem.ill_conditioned)
    form = scaled_form
    form.build(problem, None)
    qdd = problem.Minv @ (tau_cf - problem.h)
    assume(np.all(np.abs(tau_cf) < 0.99 * SCALE * robot.limits.tau_max) and not form.joint_rows_widened)
    assume(np.all(qdd > 0.99 * form.acc_lo) and np.all(qdd < 0.99 * form.acc_hi))
    be = qp(robot, torque_limit_scale=SCALE, mode="cascade")
    ctrl = Controller(robot, stack(k, trocar, near), be)
    ctrl.reset(q)
    tau = ctrl.step(q, dq, 0.0)
    assert be.status == "solved"
    assert np.linalg.norm(tau - tau_cf) <= 1e-8 * np.linalg.norm(tau_cf)


def _level_violations(be, x) -> list[float]:
    return [float(np.linalg.norm(be.form.level_violation(x, i))) for i in range(len(be.form.pattern))]


def test_cascade_is_lexicographic(robot, terms):
    """A tip target 1 m away under FR3 torque limits: level 1 (RCM) is met, the tip violation of the
    3-level cascade equals that of the 2-level one (a lower level never costs a higher one anything),
    and the third level is minimised only after. The weighted mode, with level 3's penalty 10x below
    the tip's, trades a little tip accuracy for level 3 (so the check can tell them apart)."""
    lim = robot.limits
    compared = 0
    for seed in range(8):
        q, dq, trocar, near = random_state(robot, terms, 50 + seed)
        out = {}
        for k in (2, 3):
            be = qp(robot, mode="cascade", limits=JointLimits(tau_max=lim.tau_max))
            ctrl = Controller(robot, stack(k, trocar, near, np.array([1.0, 0.0, 0.0])), be)
            ctrl.reset(q)
            ctrl.step(q, dq, 0.0)
            out[k] = (be.status, _level_violations(be, be.warm_start))
        if "rcm" in out[2][0]:
            continue
        compared += 1
        assert out[2][0] == "relaxed:tip" and out[3][0].startswith("relaxed:tip")
        assert out[3][1][0] <= 1e-9
        assert out[3][1][1] == pytest.approx(out[2][1][1], rel=1e-6)
    assert compared >= 4


class TipFloor(RowTask):
    """A test task with inequality rows only: the tip stays above a height z_min [m]."""

    bound_size = 1
    frames = ("tool_tip",)

    def __init__(self, z_min: float, name: str = "tip_floor") -> None:
        self.name, self.z_min = name, z_min
        self.kp = self.kd = np.zeros(0)

    def bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
               dt: float) -> BoundRows:
        f = frames[0]
        z, vz = f.position[2:3], f.velocity[2:3]
        lo, hi = viable_acceleration_bounds(ops, z, vz, self.z_min, 1e3, 1e3, 5.0, dt)
        return BoundRows(f.jacobian[2:3, :], f.drift[2:3], lo, hi, z, vz)


def test_inequality_rows_hold_and_the_closed_form_refuses_them(robot, terms):
    """A floor 0.01 mm below the tip while the tip reference is 5 cm below it, on level 2 next to the
    tip: the QP keeps the tip's vertical acceleration inside the floor's bounds and names the tip as
    relaxed; the closed form refuses the stack, naming the task."""
    q, dq, trocar, near = random_state(robot, terms, 3)
    dq[:] = 0.0
    terms.update(q, dq, 0.0)
    z = terms.frame(robot.frame_id("tool_tip")).position[2]
    floor = TipFloor(z - 1e-5)
    tip = TipTracking(FixedPoint(near["tool_tip"] - np.array([0.0, 0.0, 0.05])))
    be = qp(robot)
    ctrl = Controller(robot, TaskStack([RCM(FixedPoint(trocar)), [tip, floor], NullSpaceImpedance()]), be)
    ctrl.reset(q)
    tau = ctrl.step(q, dq, 0.0)
    lv = ctrl.problem.levels[1]
    acc = lv.bounds.jacobian @ (ctrl.problem.Minv @ (tau - ctrl.problem.h)) + lv.bounds.bias
    assert lv.bounds.lower[0] - 1e-6 <= acc[0] <= lv.bounds.upper[0] + 1e-6
    assert lv.bounds.lower[0] > -1e3  # the floor is close: its bound is active, not vacuous
    assert be.status == "relaxed:tip"
    with pytest.raises(InvalidInputError, match="tip_floor"):
        Controller(robot, TaskStack([RCM(FixedPoint(trocar)), [tip, floor]]), ClosedForm())
