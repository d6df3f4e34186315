"""Joint limits: validation, the FR3 preset, torque scaling."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits


def test_fr3_preset_values():
    assert FR3_LIMITS.n == 7
    assert FR3_LIMITS.tau_max.tolist() == [87, 87, 87, 87, 12, 12, 12]
    assert FR3_LIMITS.q_max[3] == pytest.approx(-0.1518)
    assert np.all(FR3_LIMITS.tau_rate_max == 1000.0)


def test_scaled_torque_keeps_the_rest():
    half = FR3_LIMITS.scaled_torque(0.5)
    np.testing.assert_allclose(half.tau_max, FR3_LIMITS.tau_max / 2)
    np.testing.assert_array_equal(half.q_min, FR3_LIMITS.q_min)
    with pytest.raises(InvalidInputError, match="scale"):
        FR3_LIMITS.scaled_torque(0.0)


@pytest.mark.parametrize(
    ("change", "match"),
    [({"q_min": np.ones(2)}, "q_min must be below"), ({"dq_max": np.array([1.0, -1.0])}, "dq_max"),
     ({"tau_max": np.ones(3)}, r"tau_max must have shape \(2,\)")],
)
def test_invalid_limits(change, match):
    kwargs = {"q_min": -np.ones(2), "q_max": np.ones(2), "dq_max": np.ones(2), "tau_max": np.ones(2),
              "tau_rate_max": np.ones(2)} | change
    with pytest.raises(InvalidInputError, match=match):
        JointLimits(**kwargs)


def test_optional_entries_validate():
    from rcmqp.limits.joint_limits import checked

    with pytest.raises(InvalidInputError, match="tau_max"):
        JointLimits(tau_max=[1.0, -1.0])
    with pytest.raises(InvalidInputError, match="margin"):
        JointLimits([-1.0, -1.0], [1.0, 1.0], margin=1.0)
    with pytest.raises(InvalidInputError, match=r"a margin \(0.1 rad\) needs q_min and q_max"):
        JointLimits(tau_max=np.ones(7), margin=0.1)
    with pytest.raises(InvalidInputError, match="q_min and q_max together"):
        JointLimits(q_min=-np.ones(7))
    with pytest.raises(InvalidInputError, match="limits for 2 joints, the robot has 7"):
        checked(JointLimits(tau_max=np.ones(2)), 7)
    with pytest.raises(InvalidInputError, match="must be a rcmqp"):
        checked([FR3_LIMITS], 7)
    only_torque = JointLimits(tau_max=np.ones(7))
    assert only_torque.n == 7 and not only_torque.has_motion_limits and only_torque.tau_rate_max is None
    assert checked(JointLimits(), 7).n == 0 and FR3_LIMITS.has_motion_limits


def test_backend_takes_the_stack_limits():
    """A QP backend without limits of its own uses the stack's (here only a torque limit), else all
    four of the robot's."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.limits.joint_limits import ENTRIES
    from rcmqp.solvers.registry import make_backend

    robot = RobotModel.panda()
    stack = TaskStack([RCM(FixedPoint([0.5, 0.0, 0.3])), TipTracking(FixedPoint([0.5, 0.0, 0.2])),
                       NullSpaceImpedance()], limits=JointLimits(tau_max=np.full(7, 5.0)))
    be = make_backend("qp", solver="daqp")
    Controller(robot, stack, be)
    assert [name for name in ENTRIES if getattr(be.form.limits, name) is not None] == ["tau_max"]
    be2 = make_backend("qp", solver="daqp")
    Controller(robot, TaskStack([RCM(FixedPoint([0.5, 0.0, 0.3])), NullSpaceImpedance()]), be2)
    assert all(getattr(be2.form.limits, name) is not None for name in ENTRIES)


def test_each_entry_bounds_only_its_part():
    """A None entry leaves its part unbounded (±BIG) and the others as with all four: the torque box is
    ±tau_max from tau_max alone and the rate box from tau_rate_max alone; the joint rows come from the position
    and velocity entries only; a margin moves the position limits inwards."""
    import pinocchio as pin

    from rcmqp.formulation.ops import NUMPY
    from rcmqp.limits import LimitState
    from rcmqp.limits.step import BIG, ROUNDING_MARGIN, step_limits
    from rcmqp.model.robot import RobotModel

    robot, lim = RobotModel.panda(), FR3_LIMITS
    q = (lim.q_min + lim.q_max) / 2 + 0.4 * (lim.q_max - lim.q_min) * np.sign(np.arange(7) - 3)
    M = pin.crba(robot.model, robot.model.createData(), q)
    M = np.triu(M) + np.triu(M, 1).T
    h, g, previous = np.linspace(-3, 3, 7), np.linspace(2, -2, 7), np.linspace(-1, 1, 7)
    state = LimitState(q, np.full(7, 1.5), M, np.linalg.inv(M), h, g, previous, 1.0, 1e-3)

    def step(**entries):
        return step_limits(NUMPY, JointLimits(**entries), state, 0.25, 5.0, 0.5)

    rate_step = lim.tau_rate_max * 1e-3 * (1 - ROUNDING_MARGIN)
    free = step()
    assert np.all(free.acc_lo == -BIG) and np.all(free.tau_hi == BIG) and free.widened == 0
    torque = step(tau_max=lim.tau_max)
    np.testing.assert_array_equal(torque.tau_hi, lim.tau_max)
    assert np.all(torque.acc_hi == BIG)
    rate = step(tau_rate_max=lim.tau_rate_max)
    np.testing.assert_allclose(rate.tau_hi, g + previous + rate_step, rtol=0, atol=1e-12)
    motion = step(q_min=lim.q_min, q_max=lim.q_max, dq_max=lim.dq_max)
    assert np.all(motion.tau_hi == BIG) and np.all(np.abs(motion.acc_hi) < BIG)
    assert np.any(motion.acc_hi != step(dq_max=lim.dq_max).acc_hi)  # the position limit binds somewhere
    inside = step(q_min=lim.q_min, q_max=lim.q_max, margin=0.05)
    moved = step(q_min=lim.q_min + 0.05, q_max=lim.q_max - 0.05)
    for a, b in zip(inside, moved, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.any(inside.acc_hi != step(q_min=lim.q_min, q_max=lim.q_max).acc_hi)


def test_a_robot_needs_every_entry():
    from rcmqp.model.robot import PANDA_FLANGE, RobotModel, panda_urdf_path

    with pytest.raises(InvalidInputError, match="missing q_min, q_max, dq_max, tau_rate_max"):
        RobotModel.from_urdf(panda_urdf_path(), PANDA_FLANGE, None, JointLimits(tau_max=FR3_LIMITS.tau_max))


def test_a_robot_and_the_safety_layer_reject_missing_entries():
    """A robot built any way (here replace) needs every entry (the controller's q check reads q_min), and the
    safety layer both torque entries (it used to put the FR3's rate limit in place of a missing one)."""
    from dataclasses import replace

    from rcmqp.model.robot import RobotModel
    from rcmqp.runtime.safety import SafetyLayer

    only_torque = JointLimits(tau_max=FR3_LIMITS.tau_max)
    with pytest.raises(InvalidInputError, match="a robot needs these JointLimits entries; missing q_min"):
        replace(RobotModel.panda(), limits=only_torque)
    with pytest.raises(InvalidInputError, match="SafetyLayer needs these JointLimits entries; missing tau_rate_max"):
        SafetyLayer.from_limits(only_torque)
    layer = SafetyLayer.from_limits(replace(only_torque, tau_rate_max=np.full(7, 50.0)))
    assert np.all(layer.tau_rate_max == 50.0)


def test_an_empty_list_of_limits_is_an_error_not_the_robots():
    """``[]`` (the removed list form's "no limits") raises, naming the parameter, in a stack and in the compiled QP
    (whose ``or`` took it for "not given" and used all of the robot's limits); JointLimits() is "no limits"."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.solvers.registry import make_backend

    tasks = [RCM(FixedPoint([0.5, 0.0, 0.3])), TipTracking(FixedPoint([0.5, 0.0, 0.2])), NullSpaceImpedance()]
    with pytest.raises(InvalidInputError, match=r"TaskStack: limits must be a rcmqp\.limits\.JointLimits or None"):
        TaskStack(tasks, limits=[])
    with pytest.raises(InvalidInputError, match=r"limits must be a rcmqp\.limits\.JointLimits, got \[\]"):
        Controller(RobotModel.panda(), TaskStack(tasks), make_backend("qp", "compiled:daqp", limits=[]))


def test_limits_keep_their_validated_values():
    """The entries are read-only copies: changing the array given, or writing into an entry (the shared FR3
    preset), cannot make validated limits invalid."""
    given = np.ones(3)
    limits = JointLimits(tau_max=given)
    given[0] = -5.0
    assert limits.tau_max.tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="read-only"):
        FR3_LIMITS.tau_max[0] = 0.0
    assert FR3_LIMITS.scaled_torque(0.5).tau_max[0] == 43.5


def test_limits_compare_by_value():
    """Equal entries and margin are equal limits (and hash alike); one entry changed or missing is not."""
    copy = JointLimits(*(np.array(getattr(FR3_LIMITS, name)) for name in
                         ("q_min", "q_max", "dq_max", "tau_max", "tau_rate_max")))
    assert copy == FR3_LIMITS and hash(copy) == hash(FR3_LIMITS) and len({copy, FR3_LIMITS}) == 1
    assert FR3_LIMITS.scaled_torque(0.5) != FR3_LIMITS
    assert JointLimits(tau_max=FR3_LIMITS.tau_max) != JointLimits(tau_max=FR3_LIMITS.tau_max,
                                                                  tau_rate_max=FR3_LIMITS.tau_rate_max)
    assert JointLimits(FR3_LIMITS.q_min, FR3_LIMITS.q_max, margin=0.1) != JointLimits(FR3_LIMITS.q_min,
                                                                                     FR3_LIMITS.q_max)
    assert FR3_LIMITS != "FR3"


def test_a_scalar_entry_is_named():
    with pytest.raises(InvalidInputError, match=r"JointLimits\.tau_max must be a 1-D array, one value per joint"):
        JointLimits(tau_max=87.0)


def test_a_qp_bound_again_takes_the_new_stack_limits():
    """Both QPs resolve their limits at each bind: bound to a second stack, they keep that stack's limits, not
    the first's."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.solvers.registry import make_backend

    robot = RobotModel.panda()
    first, second = JointLimits(tau_max=np.full(7, 5.0)), JointLimits(tau_max=np.full(7, 7.0))
    for solver in ("daqp", "compiled:daqp"):
        be = make_backend("qp", solver=solver)
        for limits in (first, second):
            Controller(robot, TaskStack([RCM(FixedPoint([0.5, 0.0, 0.3])), NullSpaceImpedance()], limits=limits), be)
            assert (be.form.limits if solver == "daqp" else be._limits) is limits


@pytest.mark.parametrize("solver", ["daqp", "compiled:daqp"])
def test_a_qp_at_another_control_period_is_refused_unless_its_dt_is_that_period(solver):
    """The QP's rate box is tau_rate_max · dt of its settings: at a 0.5 ms controller the default 1 ms let the
    command change twice as fast as the robot allows; a mismatch raises, the matching dt keeps the rate."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.model.terms import ModelTerms
    from rcmqp.solvers.registry import make_backend

    robot, dt = RobotModel.panda(), 5e-4
    q = np.array([0.1, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])
    terms = ModelTerms(robot)
    ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    terms.update(q, np.zeros(7), 0.0)
    p_ref, p_tip = terms.frame(ref).position, terms.frame(tip).position

    def stack():  # a tip target 5 cm off: the rate box binds on the first steps
        return TaskStack([RCM(FixedPoint(0.5 * (p_ref + p_tip))), TipTracking(FixedPoint(p_tip + 0.05), kp=5000.0),
                          NullSpaceImpedance()])

    with pytest.raises(InvalidInputError, match=r"qp-(compiled-)?daqp: QP setting dt = 0.001 s is not the control "
                                                r"period 0.0005"):
        Controller(robot, stack(), make_backend("qp", solver=solver, robot=robot), dt=dt)
    controller = Controller(robot, stack(), make_backend("qp", solver=solver, robot=robot, dt=dt), dt=dt)
    controller.reset(q)
    previous, steps = np.zeros(7), []
    for k in range(5):
        command = controller.command(q, np.zeros(7), k * dt)
        steps.append(np.max(np.abs(command - previous) / (robot.limits.tau_rate_max * dt)))
        previous = command
    assert 0.99 < max(steps) <= 1.0  # the rate box binds and holds at this period


def test_the_fallback_of_a_step_with_a_non_finite_task_signal_holds_the_previous_command():
    """A tip target that turns NaN after the first (checked) call: both QPs end in the fallback with the previous
    command kept, finite (the compiled QP's fallback was NaN on every step from then on)."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.model.terms import ModelTerms
    from rcmqp.solvers.registry import make_backend

    robot = RobotModel.panda()
    q = np.array([0.1, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])
    terms = ModelTerms(robot)
    ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    terms.update(q, np.zeros(7), 0.0)
    p_ref, p_tip = terms.frame(ref).position, terms.frame(tip).position

    def target(t):
        return p_tip + (5e-3 if t < 1.5e-3 else np.nan), np.zeros(3), np.zeros(3)

    commands = {}
    for solver in ("daqp", "compiled:daqp"):
        stack = TaskStack([RCM(FixedPoint(0.5 * (p_ref + p_tip))), TipTracking(target), NullSpaceImpedance()])
        controller = Controller(robot, stack, make_backend("qp", solver=solver, robot=robot))
        controller.reset(q)
        commands[solver] = [controller.command(q, np.zeros(7), k * 1e-3) for k in range(4)]
        assert controller.backend.status == "fallback:solver"
        for before, after in zip(commands[solver][1:], commands[solver][2:], strict=False):
            assert np.all(np.isfinite(after)) and np.array_equal(after, before)
    np.testing.assert_allclose(commands["compiled:daqp"], commands["daqp"], rtol=0, atol=1e-9)
