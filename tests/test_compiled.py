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
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.solvers.base import Clipped
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks import RCM, AxisAlignment, NullSpaceImpedance, TipTracking
from rcmqp.tasks.tip import FramePosition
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


def _frame_positions(robot, q, frames):
    terms = ModelTerms(robot)
    ids = [terms.require(f) for f in frames]
    terms.update(q, np.zeros(robot.n), 0.0)
    return [terms.frame(i).position for i in ids]


def _tolerance(problem) -> float:
    """Relative torque tolerance: round-off amplified by cond(M) and, through the recursion, by each
    level's Λ⁻¹ (the two paths evaluate the same formulas in a different operation order)."""
    return ROUND_OFF * np.linalg.cond(problem.M) * np.prod([np.linalg.cond(lv.inertia_inv) for lv in problem.levels])


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1.0))


def _round_off_spread(controller, q: np.ndarray, dq: np.ndarray, t: float, tau: np.ndarray, draws: int = 8) -> float:
    """How far the numpy path's own torque moves when q and q̇ move by one unit of round-off (relative eps, random
    signs): the stack's sensitivity to round-off, measured. The cond(M)·∏cond(Λ⁻¹) estimate misses some of it: a
    shared weighted level (tip + elbow) measured 2.9e-10 against an estimate of 1.7e-10."""
    rng, spread = np.random.default_rng(0), 0.0
    for _ in range(draws):
        controller.reset(q, check_trocar=False)
        eps = np.finfo(float).eps
        moved = controller.step(q * (1 + eps * rng.standard_normal(q.size)),
                                dq * (1 + eps * rng.standard_normal(q.size)), t)
        spread = max(spread, _rel(moved, tau))
    return spread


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
        tau_ref = reference.step(q, dq, t)
        tau = compiled.step(q, dq, t)
        assert _rel(tau, tau_ref) < _tolerance(reference.problem)
        np.testing.assert_array_equal(compiled.problem.g, reference.problem.g)
        np.testing.assert_array_equal(compiled.command(q, dq, t), tau - reference.problem.g)
        _assert_same_problem(compiled.problem, reference.problem, t)
        frames, ref_frames = compiled.problem.frames, reference.problem.frames
        for frame in (robot.ref_frame, robot.tip_frame):
            fid = robot.frame_id(frame)
            np.testing.assert_allclose(frames[fid].position, ref_frames[fid].position, atol=1e-15)
            np.testing.assert_allclose(frames[fid].rotation, ref_frames[fid].rotation, atol=1e-15)


def _assert_same_problem(problem, expected, t, round_off: float | None = None):
    """Every level's rows, projection and targets equal the numpy problem's (to round-off, which the
    projections amplify by up to cond(M); ``round_off``: a relative bound measured for the stack instead)."""
    assert problem.t == t and len(problem.levels) == len(expected.levels)
    if round_off is None:
        round_off = _tolerance(expected)
    for level, ref in zip(problem.levels, expected.levels, strict=True):
        assert level.task_names == ref.task_names and level.slices == ref.slices
        assert bool(level.ill_conditioned) == bool(ref.ill_conditioned)
        np.testing.assert_allclose(level.rows.error, ref.rows.error, rtol=0, atol=1e-15)
        np.testing.assert_allclose(level.jacobian, ref.jacobian, rtol=0, atol=1e-13)
        scale = max(1.0, np.abs(ref.acc_des).max(), np.abs(ref.bias).max())
        np.testing.assert_allclose(level.bias, ref.bias, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(level.acc_des, ref.acc_des, rtol=0, atol=round_off * scale)
        np.testing.assert_allclose(level.inertia, ref.inertia, rtol=0, atol=round_off * np.abs(ref.inertia).max())
    np.testing.assert_allclose(problem.tau0, expected.tau0, rtol=0, atol=1e-12)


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
        assert _rel(compiled.step(q, dq, 1.0), reference.step(q, dq, 1.0)) < _tolerance(reference.problem)


def test_replaced_posture_reference_is_used(robot):
    rng = np.random.default_rng(4)
    q, dq = random_state(robot, rng)
    stack = _stack(robot, rng, q, True, True)
    compiled = Controller(robot, stack, CompiledClosedForm(jit=False))
    reference = Controller(robot, stack, ClosedForm())
    reference.reset(q, check_trocar=False)  # the stack's trocar has a random offset
    compiled.step(q, dq, 1.0)
    stack.posture.q_ref = stack.posture.q_ref + rng.standard_normal(robot.n)
    assert _rel(compiled.step(q, dq, 1.0), reference.step(q, dq, 1.0)) < _tolerance(reference.problem)


def test_unsupported_stacks_are_refused(robot):
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, _ = tool_points(robot, q)
    trocar = FixedPoint(0.5 * (p_r + p_t))
    with pytest.raises(InvalidInputError, match="full row rank"):
        Controller(robot, TaskStack([RCM(trocar, residual="3d"), TipTracking(FixedPoint(p_t))]), CompiledClosedForm())


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), compensate=st.booleans())
def test_any_stack_compiles_to_the_closed_form(robot, seed, compensate):
    """One to four levels, shared levels with weights, partial-axis tasks: the traced Function and
    the numpy path give the same torque and problem."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng, speed=0.2)  # surgical speeds: torques of tens of N m, not 1e4
    p_r, p_t, _ = tool_points(robot, q)
    trocar = FixedPoint(p_t + 0.5 * (p_r - p_t) + 0.003 * rng.standard_normal(3))
    near = _frame_positions(robot, q, ("panda_link4", "panda_link6"))  # targets a few cm from where the frames are
    elbow = FramePosition("panda_link4", FixedPoint(near[0] + 0.03 * rng.standard_normal(3)), kp=50.0, axes="z",
                          name="elbow")
    wrist = FramePosition("panda_link6", FixedPoint(near[1] + 0.03 * rng.standard_normal(3)), kp=20.0, axes="x",
                          name="wrist")
    elbow.weight = 0.5
    roll = AxisAlignment(rng.standard_normal(3), axis="x", target=0.1, kp=30.0)
    stacks = [
        [RCM(trocar)],
        [RCM(trocar), TipTracking(Spiral(p_t))],
        [RCM(trocar), TipTracking(Spiral(p_t)), elbow, NullSpaceImpedance()],
        [RCM(trocar), [TipTracking(Spiral(p_t)), elbow], wrist, NullSpaceImpedance(kp=3.0)],
        [RCM(trocar), TipTracking(Spiral(p_t)), roll, NullSpaceImpedance()],
    ]
    for tasks in stacks:
        stack = TaskStack(tasks)
        reference = Controller(robot, stack, ClosedForm(null_space_compensation=compensate))
        compiled = Controller(robot, stack, CompiledClosedForm(null_space_compensation=compensate, jit=False))
        reference.reset(q, check_trocar=False)  # the trocar is placed off the shaft on purpose
        tau_ref, tau = reference.step(q, dq, 2.0), compiled.step(q, dq, 2.0)
        assert compiled.backend.status == reference.backend.status
        if reference.problem.ill_conditioned:
            # a damped level: the damping is a continuous function of the smallest pivot, which the
            # two paths compute by different factorizations (LAPACK Cholesky, unrolled LDLᵀ)
            assert _rel(tau, tau_ref) < 1e-6
            continue
        # round-off: the conditioning estimate, or a few times the stack's own measured sensitivity to it
        twin = Controller(robot, stack, ClosedForm(null_space_compensation=compensate))
        bound = max(_tolerance(reference.problem), 4 * _round_off_spread(twin, q, dq, 2.0, tau_ref))
        assert _rel(tau, tau_ref) < bound
        _assert_same_problem(compiled.problem, reference.problem, 2.0, bound)


def test_changed_gains_are_used_at_the_next_step(robot):
    rng = np.random.default_rng(5)
    q, dq = random_state(robot, rng)
    stack = _stack(robot, rng, q, True, True)
    compiled = Controller(robot, stack, CompiledClosedForm(jit=False))
    reference = Controller(robot, stack, ClosedForm())
    reference.reset(q)
    before = compiled.step(q, dq, 1.0)
    stack.task("tip").set_gains(4000.0)
    stack.task("rcm").set_gains(500.0, 30.0)
    after = compiled.step(q, dq, 1.0)
    assert _rel(after, before) > 1e-3
    assert _rel(after, reference.step(q, dq, 1.0)) < _tolerance(reference.problem)


def test_simulation_log_matches_the_closed_form():
    scenario, steps = SpiralScenario(), 300  # the first 0.3 s of the 20 s spiral
    logs = []
    for backend in (ClosedForm(), CompiledClosedForm(jit=False)):
        controller, simulation = scenario.build(backend)
        log = RunLog()
        run_loop(controller, SimulatedRobot(simulation), steps, log, progress=False)
        logs.append(log.arrays())
    ref, comp = logs
    assert comp["status"].tolist() == ["ok"] * steps
    assert not np.any(np.abs(comp["rcm_residual"]) == 0.0)  # recorded from the compiled step itself
    for name in ("q", "dq", "tau", "tip_error", "rcm_residual", "trocar", "p_ref", "p_tip", "gravity"):
        # closed loop: round-off differences of 1e-14 grow to ~1e-11 over the 300 steps
        np.testing.assert_allclose(comp[name], ref[name], rtol=1e-9, atol=1e-12, err_msg=name)
    for name in ("constraint_acc_error", "task_acc_error"):
        assert np.all(np.abs(comp[name]) < 1e-9), name
        np.testing.assert_allclose(comp[name], ref[name], rtol=0, atol=1e-11, err_msg=name)


def test_python_signals_and_assigned_parameters_are_used(robot):
    """A trajectory without a traced formula (a plain callable) is evaluated in Python each step,
    and a gain assigned directly (not through set_gains) is read at the next step."""
    rng = np.random.default_rng(6)
    q, dq = random_state(robot, rng)
    p_r, p_t, _ = tool_points(robot, q)
    spiral = Spiral(p_t)
    tip = TipTracking(lambda t: spiral(t), kp=800.0)  # on purpose a plain callable: no .expression
    stack = TaskStack([RCM(FixedPoint(p_t + 0.5 * (p_r - p_t))), tip, NullSpaceImpedance()])
    compiled = Controller(robot, stack, CompiledClosedForm(jit=False))
    assert "tip" in compiled.backend._trace.signal_slices  # evaluated in Python each step
    assert "rcm" not in compiled.backend._trace.signal_slices  # traced
    reference = Controller(robot, stack, ClosedForm())
    reference.reset(q)
    for t in (3.0, 7.5):  # the spiral moves between them
        assert _rel(compiled.step(q, dq, t), reference.step(q, dq, t)) < _tolerance(reference.problem)
    before = compiled.step(q, dq, 7.5)
    tip.kp = np.full(3, 3000.0)
    after = compiled.step(q, dq, 7.5)
    assert _rel(after, before) > 1e-3
    assert _rel(after, reference.step(q, dq, 7.5)) < _tolerance(reference.problem)


@pytest.mark.parametrize("make", [
    lambda robot: CompiledClosedForm(),  # τ − g from the Function
    lambda robot: make_backend("qp-compiled-daqp", robot=robot, torque_limit_scale=0.05),  # a subclass's own step
    lambda robot: Clipped(CompiledClosedForm(), 0.05 * robot.limits.tau_max),  # a wrapper
    lambda robot: ClosedForm(),
], ids=["compiled", "compiled-qp", "wrapped", "numpy"])
def test_the_command_is_the_torque_without_gravity_bit_for_bit(robot, make):
    """command (the loop's call) equals step minus the step's gravity."""
    rng = np.random.default_rng(5)
    q0, _ = random_state(robot, rng)
    stack = _stack(robot, rng, q0, True, True)
    one, two = (Controller(robot, stack, make(robot)) for _ in range(2))
    for controller in (one, two):
        controller.reset(q0, check_trocar=False)
    for k in range(4):
        q, dq = random_state(robot, rng)
        command = one.command(q, dq, 0.1 * k, check=False)
        expected = two.step(q, dq, 0.1 * k, check=False) - two.problem.g
        assert command.tobytes() == expected.tobytes(), k
        assert one.backend.status == two.backend.status
        np.testing.assert_array_equal(one.problem.levels[0].rows.error, two.problem.levels[0].rows.error)


@pytest.mark.parametrize("make", [
    lambda robot: ClosedForm(),
    lambda robot: CompiledClosedForm(jit=False),
    lambda robot: make_backend("qp-compiled-daqp", robot=robot, torque_limit_scale=0.05),
], ids=["numpy", "compiled", "compiled-qp"])
def test_command_and_step_check_the_state_and_leave_their_problem(robot, make):
    """After command or step, controller.problem is that step's (state, time, gravity); both refuse a
    non-finite state unless told it was checked."""
    rng = np.random.default_rng(8)
    q0, _ = random_state(robot, rng)
    controller = Controller(robot, _stack(robot, rng, q0, True, True), make(robot))
    controller.reset(q0, check_trocar=False)
    for k, entry in enumerate((controller.command, controller.step, controller.command)):
        q, dq = random_state(robot, rng)
        entry(q, dq, 0.1 * k)
        problem = controller.problem
        assert problem.t == 0.1 * k and np.array_equal(problem.q, q) and np.array_equal(problem.dq, dq)
        reference = ModelTerms(robot)
        reference.update(q, dq, 0.1 * k)
        np.testing.assert_array_equal(problem.g, reference.g)
    bad = q.copy()
    bad[2] = np.nan
    for entry in (controller.command, controller.step):
        with pytest.raises(InvalidInputError, match="NaN"):
            entry(bad, dq, 1.0)


@pytest.mark.parametrize("make", [
    lambda robot: CompiledClosedForm(jit=False),
    lambda robot: make_backend("qp-compiled-daqp", robot=robot, torque_limit_scale=0.05),
], ids=["compiled", "compiled-qp"])
def test_the_step_writes_the_inverse_mass_matrix_it_used_into_the_data(robot, make):
    """The Function inverts M from its own Cholesky factor (pinocchio's is not called) and leaves M⁻¹ in Data.Minv,
    where the problem views it: pinocchio's inverse at each state, to round-off (cond(M) ≈ 1e3: 1e-12 of ‖M⁻¹‖)."""
    import pinocchio as pin

    rng = np.random.default_rng(12)
    q0, _ = random_state(robot, rng)
    controller = Controller(robot, _stack(robot, rng, q0, True, True), make(robot))
    controller.reset(q0, check_trocar=False)
    for k in range(3):
        q, dq = random_state(robot, rng)
        controller.command(q, dq, 0.1 * k)
        expected = pin.computeMinverse(robot.model, robot.model.createData(), q)
        expected = np.triu(expected) + np.triu(expected, 1).T  # pinocchio fills the upper triangle
        minv = controller.problem.Minv
        assert minv is controller.terms.data.Minv or np.shares_memory(minv, controller.terms.data.Minv)
        np.testing.assert_allclose(minv, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
        np.testing.assert_array_equal(minv, minv.T)
