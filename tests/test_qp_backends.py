"""QP backends: equal to the closed form with inactive limits, within bounds with active ones,
finite and bounded on infeasible steps."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.limits import JointLimits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings
from rcmqp.solvers.qp.stages import STICKY_RETRY
from rcmqp.solvers.registry import available_solvers, make_backend

# (backend name, solver, relative tolerance vs the closed form with inactive limits).
# Exact active-set solvers (daqp, quadprog, qpoases) solve the KKT system directly: measured
# ≤ 1e-11, asserted 1e-9. proxsuite runs at eps_abs 1e-9 (persistent) / 1e-10 (qpsolvers
# proxqp); piqp and clarabel (interior point) at 1e-10 gaps; osqp at eps 1e-9 with polishing.
# All are asserted at 1e-6 or tighter.
BACKENDS = [
    ("proxsuite", None, 1e-6),
    ("qp", "daqp", 1e-9),
    ("qp", "quadprog", 1e-9),
    ("qp", "osqp", 1e-6),
    ("qp", "piqp", 1e-6),
    ("qp", "clarabel", 1e-6),
    ("qp", "proxqp", 1e-6),
    ("casadi", "qpoases", 1e-9),
    ("casadi", "daqp", 1e-9),
]
BACKEND_IDS = [f"{n}-{s}" if s else n for n, s, _ in BACKENDS]
MODES = ("weighted", "cascade")
SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.panda()


@pytest.fixture(scope="module")
def terms(robot) -> ModelTerms:
    t = ModelTerms(robot)
    t.require("tool_ref")
    t.require("tool_tip")
    return t


def random_state(robot: RobotModel, terms: ModelTerms, seed: int):
    """q inside the limits (0.2 rad margin), dq ~ N(0, 0.3) rad/s, trocar within 2 mm of the shaft
    at 20-80 % of its length, tip reference within 1 cm of the tip."""
    rng = np.random.default_rng(seed)
    lim = robot.limits
    q = rng.uniform(lim.q_min + 0.2, lim.q_max - 0.2)
    dq = rng.normal(0.0, 0.3, robot.n)
    terms.update(q, dq, 0.0)
    ref = terms.frame(robot.frame_id("tool_ref"))
    p_t = terms.frame(robot.frame_id("tool_tip")).position
    trocar = p_t + rng.uniform(0.2, 0.8) * (ref.position - p_t) + ref.rotation[:, :2] @ rng.uniform(-2e-3, 2e-3, 2)
    target = p_t + rng.uniform(-0.01, 0.01, 3)
    return q, dq, trocar, target


def controller(robot, q, trocar, target, backend=None, check_trocar: bool = True) -> Controller:
    stack = TaskStack([RCM(FixedPoint(trocar)), TipTracking(FixedPoint(target)), NullSpaceImpedance()])
    ctrl = Controller(robot, stack, backend=backend)
    ctrl.reset(q, check_trocar)
    return ctrl


def backend(name, solver, robot, **kwargs) -> QPBackend:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_backend(name, solver=solver, robot=robot, **kwargs)


def rcm_residual(problem, tau) -> float:
    """|A_c M⁻¹ (τ − h) − r_c|_∞ [m/s²]."""
    lv = problem.levels[0]
    return float(np.abs(lv.jacobian @ (problem.Minv @ (tau - problem.h)) - lv.target).max())


@pytest.fixture(scope="module")
def scaled_form(robot) -> QPFormulation:
    """The QP data of the FR3 limits with torques x10, to tell which states leave them inactive
    (built once: tracing its limit Function costs ~60 ms, and many drawn states are rejected)."""
    return QPFormulation(robot.limits.scaled_torque(10.0))


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("name", "solver", "rtol"), BACKENDS, ids=BACKEND_IDS)
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_inactive_limits_give_closed_form_torque(robot, terms, scaled_form, name, solver, rtol, mode, seed):
    scale = 10.0  # FR3 torque limits x10: inactive on ~70 % of the random states
    q, dq, trocar, target = random_state(robot, terms, seed)
    reference = controller(robot, q, trocar, target)
    tau_cf = reference.step(q, dq, 0.0)
    problem = reference.problem
    assume(not problem.ill_conditioned)  # a damped level is met in least squares by the closed form only
    # keep only states where the closed form is strictly inside every limit (1 % margin)
    form = scaled_form
    form.build(problem, None)
    qdd = problem.Minv @ (tau_cf - problem.h)
    assume(np.all(np.abs(tau_cf) < 0.99 * scale * robot.limits.tau_max))
    assume(np.all(qdd > 0.99 * form.acc_lo) and np.all(qdd < 0.99 * form.acc_hi))
    assume(not form.joint_rows_widened)  # widened rows: the true joint rows are active
    be = backend(name, solver, robot, torque_limit_scale=scale, mode=mode, rate_from_zero=False)
    ctrl = controller(robot, q, trocar, target, be)
    tau = ctrl.step(q, dq, 0.0)
    assert be.status == "solved"
    assert np.linalg.norm(tau - tau_cf) <= rtol * np.linalg.norm(tau_cf)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("name", "solver", "rtol"), BACKENDS, ids=BACKEND_IDS)
def test_active_limits_respected(robot, terms, name, solver, rtol, mode):
    """FR3 torque limits x0.3 and a rate bound around a perturbed previous command: the solver's own
    torque (before the clip into the box) within the torque and rate bounds to the solver tolerance,
    the RCM held whenever the status does not name it."""
    be = backend(name, solver, robot, torque_limit_scale=0.3, mode=mode)
    rng = np.random.default_rng(7)
    statuses = []
    for seed in range(12):
        q, dq, trocar, target = random_state(robot, terms, 1000 + seed)
        ctrl = controller(robot, q, trocar, target, be)
        reference = controller(robot, q, trocar, target)
        tau_cf = reference.step(q, dq, 0.0)
        tau_prev = np.clip(
            tau_cf + rng.uniform(-3, 3, robot.n), -0.3 * robot.limits.tau_max, 0.3 * robot.limits.tau_max
        )
        g = reference.terms.g  # gravity at this state
        be.command_prev = tau_prev - g
        be_command = be.command_prev
        tau = ctrl.step(q, dq, 0.0)
        statuses.append(be.status)
        assert be.status == "solved" or be.status.startswith(("relaxed:", "fallback:solver"))
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 0.3 * robot.limits.tau_max + 1e-12)
        if be.status.startswith("fallback"):
            continue
        raw = be.raw_torque
        assert np.all(np.isfinite(tau)) and np.all(np.isfinite(raw))
        tau_max = 0.3 * robot.limits.tau_max
        tol = be.feas_tol * (1 + tau_max)  # the acceptance tolerance of a stage, scaled as in its check
        assert np.all(np.abs(raw) <= tau_max + tol)
        assert np.all(np.abs((raw - g) - be_command) <= robot.limits.tau_rate_max * 1e-3 + tol)
        assert np.all(np.abs(tau) <= tau_max + 1e-12)
        if "rcm" not in be.status:
            scale = 1.0 + np.abs(ctrl.problem.levels[0].target).max()
            assert rcm_residual(ctrl.problem, tau) <= 1e-5 * scale
    assert any(s != "solved" for s in statuses)  # the limits really were active


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("name", "solver", "rtol"), BACKENDS, ids=BACKEND_IDS)
def test_infeasible_step_is_finite_and_bounded(robot, terms, name, solver, rtol, mode):
    """Joint 1 at 1 mm from its upper limit moving towards it at 2.5 rad/s needs ~2500 rad/s² of
    braking, which ±87 N m cannot give: the primary QP is infeasible."""
    q, dq, trocar, target = random_state(robot, terms, 3)
    q[0] = robot.limits.q_max[0] - 1e-3
    dq[0] = 2.5
    be = backend(name, solver, robot, mode=mode, rate_from_zero=False)
    ctrl = controller(robot, q, trocar, target, be, check_trocar=False)  # q[0] moved: the trocar is off too
    tau = ctrl.step(q, dq, 0.0)
    assert be.status.startswith(("relaxed:", "fallback"))
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= robot.limits.tau_max + 1e-12)
    # and an impossible rate bound on top: previous command far from zero (full torque 0)
    g = ctrl.terms.g
    be.command_prev = -g
    tau = ctrl.step(q, dq, 0.0)
    assert be.status.startswith(("relaxed:", "fallback"))
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 1.0 + 1e-12)


class Broken(QPBackend):
    """A QP backend whose solver always raises: every step ends in the fallback."""

    def _solve_qp(self, qp, allowance):
        raise RuntimeError("solver crashed")


def test_a_solver_that_cannot_be_built_falls_back(robot, terms):
    """A solver whose setup raises: every step is the fallback with status "fallback:solver"."""

    class Unbuildable(Broken):
        def _setup(self, qp):
            raise RuntimeError("no such plugin")

    q, dq, trocar, target = random_state(robot, terms, 5)
    be = Unbuildable(robot.limits, rate_from_zero=False)
    ctrl = controller(robot, q, trocar, target, be)
    for _ in range(2):
        tau = ctrl.step(q, dq, 0.0)
        assert be.status == "fallback:solver" and np.all(np.isfinite(tau))


def test_failing_solver_falls_back_to_the_closed_form(robot, terms):
    """Where the closed form keeps the limits (FR3 torques x10), the fallback is the closed-form torque."""
    problem, tau_cf = _inactive_state(robot, terms, 10.0)
    be = Broken(robot.limits.scaled_torque(10.0), rate_from_zero=False)
    point = FixedPoint(np.zeros(3))
    be.bind(robot, TaskStack([RCM(point), TipTracking(point), NullSpaceImpedance()]))  # the stack of _inactive_state
    be.command_prev = None
    tau = be.solve(problem)
    assert be.status == "fallback:solver" and be.raw_torque is None
    assert np.allclose(tau, tau_cf, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_fallback_keeps_the_joint_rows(robot, terms, scale):
    """Joint 1 near its upper limit and moving towards it, joint 4 near its lower limit and moving
    away (FR3 torques x scale, a rate bound around the gravity torque): the fallback's
    acceleration lies within the step's joint rows (those every QP stage keeps) and its torque in
    the box, on every state, while the clipped closed form leaves the rows on many of them."""
    be = Broken(robot.limits.scaled_torque(scale))
    lim = robot.limits
    rng = np.random.default_rng(11)
    outside = 0
    for seed in range(20):
        q, dq, trocar, target = random_state(robot, terms, 300 + seed)
        q[0] = lim.q_max[0] - rng.uniform(1e-3, 0.1)
        dq[0] = rng.uniform(0.5, 2.5)
        q[3] = lim.q_min[3] + rng.uniform(1e-3, 0.1)
        dq[3] = rng.uniform(0.0, 1.0)
        ctrl = controller(robot, q, trocar, target, be, check_trocar=False)  # q moved: the trocar is off
        be.command_prev = rng.uniform(-1.0, 1.0, robot.n)
        tau = ctrl.step(q, dq, 0.0)
        assert be.status == "fallback:solver"
        form, problem = be.form, ctrl.problem
        assert np.all(tau >= form.step_limits.tau_lo) and np.all(tau <= form.step_limits.tau_hi)
        qdd = problem.Minv @ (tau - problem.h)
        room = 1e-9 * (1 + np.abs(qdd))
        assert np.all(qdd >= form.acc_lo - room) and np.all(qdd <= form.acc_hi + room)
        clipped = form.clip_torque(ClosedForm().solve(problem))
        qdd_clipped = problem.Minv @ (clipped - problem.h)
        outside += bool(np.any(qdd_clipped < form.acc_lo - room) or np.any(qdd_clipped > form.acc_hi + room))
    assert outside >= 5


def test_compiled_fallback_equals_the_numpy_one(robot, terms, monkeypatch):
    """With no certified answer (the solver forced to fail), the compiled QP returns the numpy QP's
    fallback torque on states near a joint limit: the same formula, traced."""
    from rcmqp.solvers.compiled.qp import CompiledQP, _CompiledConic

    monkeypatch.setattr(_CompiledConic, "solve", lambda self: False)
    lim = robot.limits
    rng = np.random.default_rng(12)
    for seed in range(6):
        q, dq, trocar, target = random_state(robot, terms, 400 + seed)
        q[0] = lim.q_max[0] - rng.uniform(1e-3, 0.1)
        dq[0] = rng.uniform(0.5, 2.5)
        previous = rng.uniform(-1.0, 1.0, robot.n)
        numpy_be = Broken(lim)
        ctrl = controller(robot, q, trocar, target, numpy_be, check_trocar=False)
        numpy_be.command_prev = previous
        tau_n = ctrl.step(q, dq, 0.0)
        compiled = CompiledQP("daqp", limits=lim, jit=False, closed_form_first=False)
        ctrl_c = controller(robot, q, trocar, target, compiled, check_trocar=False)
        compiled._qp.previous[:-1] = previous
        tau_c = ctrl_c.step(q, dq, 0.0)
        assert compiled.status == numpy_be.status == "fallback:solver"
        assert np.abs(tau_c - tau_n).max() <= 1e-9 * max(1.0, np.abs(tau_n).max())


def test_tip_is_relaxed_before_the_rcm(robot, terms):
    """A tip target 1 m away under FR3 torque bounds: the tip is relaxed, the RCM stays exact
    (both modes; on steps where even the RCM alone is infeasible the status names it too)."""
    lim = robot.limits
    for mode in MODES:
        limits = JointLimits(tau_max=lim.tau_max, tau_rate_max=lim.tau_rate_max)
        be = backend("qp", "daqp", robot, mode=mode, limits=limits, rate_from_zero=False)
        statuses = []
        for seed in range(6):
            q, dq, trocar, target = random_state(robot, terms, 20 + seed)
            ctrl = controller(robot, q, trocar, target + np.array([1.0, 0.0, 0.0]), be)
            tau = ctrl.step(q, dq, 0.0)
            statuses.append(be.status)
            assert be.status in ("relaxed:tip", "relaxed:rcm+tip")
            if be.status == "relaxed:tip":
                assert rcm_residual(ctrl.problem, tau) <= 1e-8 * (1 + np.abs(ctrl.problem.levels[0].target).max())
        assert "relaxed:tip" in statuses


def test_make_backend_errors_list_solvers(robot):
    with pytest.raises(InvalidInputError, match="daqp"):
        make_backend("qp", solver="no-such-solver", robot=robot)
    with pytest.raises(InvalidInputError, match="proxsuite"):
        make_backend("nonsense")
    assert "daqp" in available_solvers()["qpsolvers"]
    assert isinstance(make_backend("closed-form"), ClosedForm)
    with pytest.raises(InvalidInputError, match="mode"):
        QPSettings(mode="lexicographic")


STICKY_BACKENDS = [("proxsuite", None, 1e-6), ("qp", "daqp", 1e-9), ("qp", "quadprog", 1e-9), ("casadi", "daqp", 1e-9)]


def _inactive_state(robot, terms, scale: float):
    """A random state whose closed-form torque is strictly inside the limits (scaled torque box)."""
    for seed in range(100, 200):
        q, dq, trocar, target = random_state(robot, terms, seed)
        ref = controller(robot, q, trocar, target)
        tau_cf = ref.step(q, dq, 0.0)
        form = QPFormulation(robot.limits.scaled_torque(scale))
        form.build(ref.problem, None)
        qdd = ref.problem.Minv @ (tau_cf - ref.problem.h)
        if (not form.joint_rows_widened and np.all(np.abs(tau_cf) < 0.99 * scale * robot.limits.tau_max)
                and np.all(qdd > 0.99 * form.acc_lo) and np.all(qdd < 0.99 * form.acc_hi)):
            return ref.problem, tau_cf
    raise AssertionError("no state with inactive limits found")


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("name", "solver", "rtol"), STICKY_BACKENDS, ids=[f"{n}-{s}" for n, s, _ in STICKY_BACKENDS])
@pytest.mark.parametrize("sticky", [True, False])
def test_sticky_stage_choice(robot, terms, name, solver, rtol, mode, sticky):
    """After the all-hard stage failed (tip 20 m away, beyond 10x the FR3 torques), the next steps
    skip it; when the hard problem is feasible again the next stage returns the closed-form torque
    with status "solved", and the step after that tries the hard stage again. With sticky=False the
    hard stage runs every step."""
    scale = 10.0
    be = backend(name, solver, robot, torque_limit_scale=scale, mode=mode, hard_first=True, sticky=sticky,
                 rate_from_zero=False)
    q, dq, trocar, target = random_state(robot, terms, 21)
    far = controller(robot, q, trocar, target + np.array([20.0, 0.0, 0.0]), be)
    far.step(q, dq, 0.0)
    assert be.stage_log[0] == ("hard", False) and be.status == "relaxed:tip"
    be.command_prev = None
    be.solve(far.problem)
    assert be.status == "relaxed:tip"
    assert (be.stage_log[0][0] == "hard") is (not sticky)
    problem, tau_cf = _inactive_state(robot, terms, scale)
    be.command_prev = None
    tau = be.solve(problem)
    assert be.status == "solved"
    assert (be.stage_log[0][0] == "hard") is (not sticky)
    assert np.linalg.norm(tau - tau_cf) <= rtol * np.linalg.norm(tau_cf)
    be.command_prev = None
    tau = be.solve(problem)
    assert be.stage_log == [("hard", True)] and be.status == "solved"
    assert np.linalg.norm(tau - tau_cf) <= rtol * np.linalg.norm(tau_cf)


def test_proxsuite_stage_objects_are_independent(robot, terms):
    """proxsuite keeps one object per stage: a failing hard stage rebuilds only its own object, the
    weighted stage keeps its warm start (it solves consecutive infeasible steps in few iterations)
    and the hard stage runs with its own low iteration cap."""
    be = backend("proxsuite", None, robot, hard_first=True, sticky=False, rate_from_zero=False)
    q, dq, trocar, target = random_state(robot, terms, 21)
    far = controller(robot, q, trocar, target + np.array([100.0, 0.0, 0.0]), be)
    far.step(q, dq, 0.0)
    weighted = be.solvers["weighted"]
    for _ in range(3):
        be.command_prev = None
        be.solve(far.problem)
        assert be.stage_log == [("hard", False), ("weighted", True)]
        assert be.solvers["weighted"] is weighted
        assert be.iterations <= 5  # warm start from the identical previous step
    assert be.solvers["hard"].settings.max_iter == 30
    assert be.solvers["weighted"].settings.max_iter == be.max_iter


def test_proxsuite_retries_a_warm_infeasible_stage_cold(robot):
    """A stress loop (tip target 10 cm off, kp 20 000, torque box x0.15) driven by daqp, proxsuite on the same
    states and previous commands: warm started, proxsuite called the weighted stage infeasible on 5 of these
    124 steps where daqp solved it (1 to 1.5 N m apart); with a cold retry it solves each, torques within
    1e-8 N m of daqp's (measured 4e-10)."""
    from rcmqp.app.scenarios import SpiralScenario, posture
    from rcmqp.sim.simulation import Simulation

    scenario = SpiralScenario()
    _, p_t, _ = scenario.initial_points(robot)

    def qp_controller(solver):
        stack = TaskStack([RCM(FixedPoint(scenario.trocar_center(robot)), kp=1500.0, kd=2 * np.sqrt(1500.0)),
                           TipTracking(FixedPoint(p_t + [0.0, 0.1, 0.0]), kp=2e4, kd=2 * np.sqrt(2e4)),
                           posture(robot, scenario.q0, 5.0, scenario.dt)])
        ctrl = Controller(robot, stack, backend("qp", solver, robot, torque_limit_scale=0.15))
        ctrl.reset(scenario.q0)
        return ctrl

    daqp, prox = qp_controller("daqp"), qp_controller("proxsuite")
    simulation = Simulation(robot, scenario.trocar(robot), dt=scenario.dt)
    simulation.reset(scenario.q0)
    for k in range(124):
        q, dq, t = simulation.state()
        prox.backend.command_prev = daqp.backend.command_prev.copy()
        command = daqp.command(q, dq, t)
        other = prox.command(q, dq, t)
        assert daqp.backend.stage_log[0] == ("weighted", True), k  # the stress state keeps it feasible
        assert prox.backend.stage_log[0] == ("weighted", True), (k, prox.backend.outcome.log)
        np.testing.assert_allclose(other, command, rtol=0, atol=1e-8, err_msg=str(k))
        simulation.step(command)


@pytest.mark.parametrize("plugin", ["qpoases", "daqp"])
def test_a_solver_cut_by_its_iteration_cap_ends_in_the_fallback(robot, terms, plugin):
    """A casadi plugin allowed one iteration (nWSR / iter_limit) on a step whose QP needs more
    (limits x0.3, a target 1 m away): every stage is cut, the step is "fallback:solver" with a
    finite torque inside the step's torque box and no solver answer."""
    q, dq, trocar, target = random_state(robot, terms, 7)
    be = backend("qp", f"casadi:{plugin}", robot, budget=Budget(iterations=1), torque_limit_scale=0.3,
                 rate_from_zero=False)
    ctrl = controller(robot, q, trocar, target + np.array([1.0, 0.0, 0.0]), be)
    tau = ctrl.step(q, dq, 0.0)
    assert [stage for stage, _ in be.stage_log] == ["weighted", "relaxed"]
    assert be.status == "fallback:solver" and be.raw_torque is None
    form = be.form
    assert np.all(np.isfinite(tau))
    assert np.all(tau >= form.step_limits.tau_lo) and np.all(tau <= form.step_limits.tau_hi)


def test_qpoases_refuses_a_cpu_time_limit_it_would_ignore(robot):
    """casadi's qpOASES has no clock: its CPUtime option would be accepted and never act."""
    with pytest.raises(InvalidInputError, match="CPUtime"):
        backend("qp", "casadi:qpoases", robot, plugin_options={"CPUtime": 1e-4})


@pytest.mark.parametrize("solver", ["casadi:qpoases", "compiled:qpoases"])
def test_qpoases_prints_nothing(robot, terms, solver, capfd):
    """qpOASES's licence banner (printed from C whenever casadi creates its memory) does not reach
    the user's standard output, while Python's own output still does."""
    q, dq, trocar, target = random_state(robot, terms, 7)
    ctrl = controller(robot, q, trocar, target, backend("qp", solver, robot))
    ctrl.step(q, dq, 0.0)
    print("still here")
    out = capfd.readouterr().out
    assert "qpOASES" not in out and out.strip() == "still here"


@pytest.mark.parametrize("sticky", [True, False])
def test_after_a_failed_weighted_stage_the_relaxed_one_runs_first(robot, terms, sticky):
    """A trocar 30 cm off the shaft under the FR3 torques: the RCM cannot be held, the weighted
    stage (RCM hard) fails. On the next steps the relaxed stage runs first (sticky); once
    the RCM can be held again the weighted stage is tried in the same step and its answer (the
    closed form) used, and from then on it runs first again."""
    scale = 1.0
    be = backend("qp", "daqp", robot, torque_limit_scale=scale, sticky=sticky, rate_from_zero=False)
    q, dq, trocar, target = random_state(robot, terms, 21)
    ref = terms.frame(robot.frame_id("tool_ref")).rotation
    off = controller(robot, q, trocar + 0.3 * ref[:, 0], target, be, check_trocar=False)
    off.step(q, dq, 0.0)
    assert be.stage_log == [("weighted", False), ("relaxed", True)] and "rcm" in be.status
    be.command_prev = None
    be.solve(off.problem)
    assert be.stage_log == ([("relaxed", True)] if sticky else [("weighted", False), ("relaxed", True)])
    problem, tau_cf = _inactive_state(robot, terms, scale)
    be.command_prev = None
    tau = be.solve(problem)
    assert be.status == "solved" and np.linalg.norm(tau - tau_cf) <= 1e-9 * np.linalg.norm(tau_cf)
    assert be.stage_log == ([("relaxed", True), ("weighted", True)] if sticky else [("weighted", True)])
    be.command_prev = None
    be.solve(problem)
    assert be.stage_log == [("weighted", True)]


def test_a_skipped_stage_is_retried_every_few_steps(robot, terms):
    """A weighted stage that keeps failing is skipped (sticky) but tried again every STICKY_RETRY
    steps, so that a solver never showing it feasible again is not kept from it for good."""
    be = backend("qp", "daqp", robot, rate_from_zero=False)
    q, dq, trocar, target = random_state(robot, terms, 21)
    ref = terms.frame(robot.frame_id("tool_ref")).rotation
    off = controller(robot, q, trocar + 0.3 * ref[:, 0], target, be, check_trocar=False)
    off.step(q, dq, 0.0)
    tried = []
    for _ in range(2 * STICKY_RETRY):
        be.command_prev = None
        be.solve(off.problem)
        tried.append(be.stage_log[0][0] == "weighted")
    assert be.status.startswith("relaxed:rcm")
    assert sum(tried) == 2 and tried[STICKY_RETRY - 1] and tried[-1]


class _Movable:
    """A point at rest whose position [m] is set from outside (one stack for many states)."""

    def __init__(self) -> None:
        self.p = np.zeros(3)

    def __call__(self, t: float):
        return self.p, np.zeros(3), np.zeros(3)


def test_clarabel_updated_in_place_equals_a_fresh_solver(robot, terms):
    """The persistent clarabel adapter updates its solver objects in place from step to step:
    at each of several states its answer equals that of a fresh backend (which builds its solvers
    there), with binding torque limits (so the slack and bound rows matter)."""
    trocar, target = _Movable(), _Movable()
    states = [random_state(robot, terms, 60 + k) for k in range(4)]
    kept = backend("qp", "clarabel", robot, torque_limit_scale=0.3)
    ctrl = Controller(robot, TaskStack([RCM(trocar), TipTracking(target), NullSpaceImpedance()]), kept)
    trocar.p, target.p = states[0][2], states[0][3]
    ctrl.reset(states[0][0])
    built = []
    for k, (q, dq, p_c, p_t) in enumerate(states):
        trocar.p, target.p = p_c, p_t + np.array([0.3, 0.0, 0.0])
        kept.command_prev = None  # no rate bound: the fresh backend's first step has none either
        tau = ctrl.step(q, dq, k * 1e-3)
        fresh = backend("qp", "clarabel", robot, torque_limit_scale=0.3, rate_from_zero=False)
        same = TaskStack([RCM(FixedPoint(p_c)), TipTracking(FixedPoint(target.p)), NullSpaceImpedance()])
        reference = Controller(robot, same, fresh)
        reference.reset(states[0][0], check_trocar=False)  # the same posture reference as ctrl's
        tau_fresh = reference.step(q, dq, k * 1e-3)
        assert not kept.status.startswith("fallback") and kept.status == fresh.status, (kept.status, fresh.status)
        assert np.linalg.norm(tau - tau_fresh) <= 1e-6 * np.linalg.norm(tau_fresh)
        built.append(len(kept.solvers))
    assert built[-1] == built[0]  # the same solver objects, updated: none built after the first step


def test_clarabel_refuses_an_unknown_setting(robot):
    with pytest.raises(InvalidInputError, match="unknown clarabel setting 'tolerance'"):
        backend("qp", "clarabel", robot, solver_options={"tolerance": 1e-8})


@pytest.mark.parametrize(("name", "solver"), [("qp", "osqp"), ("qp", "daqp"), ("proxsuite", None)])
def test_a_spent_deadline_ends_in_the_fallback_inside_the_box(robot, terms, name, solver):
    """A wall-clock deadline spent before the first stage: no stage starts, the step is
    "fallback:time" with a finite torque inside the step's torque box."""
    q, dq, trocar, target = random_state(robot, terms, 5)
    be = backend(name, solver, robot, budget=Budget(seconds=1e-9), rate_from_zero=False)
    ctrl = controller(robot, q, trocar, target, be)
    tau = ctrl.step(q, dq, 0.0)
    assert be.status == "fallback:time" and be.outcome.out_of_time
    box = be.form.step_limits
    assert np.all(np.isfinite(tau)) and np.all(tau >= box.tau_lo) and np.all(tau <= box.tau_hi)


def test_clarabel_stops_at_the_stage_deadline(robot, terms):
    """With a deadline, clarabel's termination callback ends a solve whose stage time (1 µs) is up:
    reason "time"; with a work cap no callback is set."""
    import time

    from rcmqp.solvers.qp.budget import Allowance

    q, dq, trocar, target = random_state(robot, terms, 5)
    be = backend("qp", "clarabel", robot, torque_limit_scale=0.3, budget=Budget(seconds=10.0))
    ctrl = controller(robot, q, trocar, target + np.array([0.3, 0.0, 0.0]), be)
    ctrl.step(q, dq, 0.0)  # solvers built, the QP of this state in be.form
    assert be.last_status == "Solved"
    x, reason = be._solve_qp(be.form.stage(be.stage_log[-1][0]), Allowance(None, 1e-6, time.perf_counter() + 1e-6))
    assert x is None and reason == "time" and be.last_status == "CallbackTerminated"
