"""The compiled QP (QP data from one casadi Function, casadi conic): the closed form with inactive
limits, bounds and the RCM held with active ones, the clipped closed form when infeasible."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.qp.formulation import joint_acceleration_bounds
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking

PLUGINS = ("daqp", "qpoases")
REL = 1e-9
"""Relative torque tolerance vs the closed form with inactive limits (both solvers are exact
active-set methods; measured ≤ 1e-12 on these states and 7e-14 on the spiral)."""


def _state(robot, seed: int):
    """q inside the limits (0.2 rad margin), dq ~ N(0, 0.3) rad/s, trocar within 2 mm of the shaft
    at 20-80 % of its length, tip target within 1 cm of the tip."""
    rng = np.random.default_rng(seed)
    lim = robot.limits
    q = rng.uniform(lim.q_min + 0.2, lim.q_max - 0.2)
    dq = rng.normal(0.0, 0.3, robot.n)
    terms = ModelTerms(robot)
    ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    terms.update(q, dq, 0.0)
    p_r, rotation, p_t = terms.frame(ref).position, terms.frame(ref).rotation, terms.frame(tip).position
    trocar = p_t + rng.uniform(0.2, 0.8) * (p_r - p_t) + rotation[:, :2] @ rng.uniform(-2e-3, 2e-3, 2)
    return q, dq, trocar, p_t + rng.uniform(-0.01, 0.01, 3)


def _controller(robot, q, trocar, target, backend=None, check_trocar: bool = True) -> Controller:
    stack = TaskStack([RCM(FixedPoint(trocar)), TipTracking(FixedPoint(target)), NullSpaceImpedance()])
    ctrl = Controller(robot, stack, backend)
    ctrl.reset(q, check_trocar)
    return ctrl


def _rcm_residual(problem, tau) -> float:
    """|J_c M⁻¹ (τ − h) − r_c|_∞ [m/s²] on the closed form's problem of the same state."""
    lv = problem.levels[0]
    return float(np.abs(lv.jacobian @ (problem.Minv @ (tau - problem.h)) - lv.target).max())


@pytest.mark.parametrize("plugin", PLUGINS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1), hard_first=st.booleans(), with_rate=st.booleans())
def test_inactive_limits_give_the_closed_form_torque(robot, plugin, seed, hard_first, with_rate):
    scale = 10.0  # FR3 torque limits x10: inactive on most random states
    q, dq, trocar, target = _state(robot, seed)
    reference = _controller(robot, q, trocar, target)
    tau_cf = reference(q, dq, 0.0)
    problem = reference.problem
    lim = robot.limits
    lo, hi = joint_acceleration_bounds(q, dq, lim, 1e-3, np.full(robot.n, 5.0))
    qdd = problem.Minv @ (tau_cf - problem.h)
    assume(np.all(np.abs(tau_cf) < 0.99 * scale * lim.tau_max))
    assume(np.all(qdd > 0.99 * lo) and np.all(qdd < 0.99 * hi))
    backend = CompiledQP(plugin, limits=lim.scaled_torque(scale), hard_first=hard_first, jit=False)
    ctrl = _controller(robot, q, trocar, target, backend)
    if with_rate:  # a previous torque close enough for the rate bound (±1 N m) to stay inactive
        backend.tau_prev = tau_cf + 0.5 * np.sin(np.arange(robot.n))
    tau = ctrl(q, dq, 0.0)
    assert backend.status == "solved"
    assert dict(backend.stage_log)["hard" if hard_first else "weighted"]
    assert np.linalg.norm(tau - tau_cf) <= REL * np.linalg.norm(tau_cf)
    np.testing.assert_array_equal(backend.tau_prev, tau)
    np.testing.assert_array_equal(ctrl.terms.g, reference.terms.g)


@pytest.mark.parametrize("plugin", PLUGINS)
def test_active_limits_keep_bounds_and_rcm(robot, plugin):
    """FR3 torque limits x0.3 and a rate bound around a perturbed previous torque: torques within
    the box, the RCM equality held whenever the QP solved, the tip relaxed on some states."""
    tau_max = 0.3 * robot.limits.tau_max
    backend = CompiledQP(plugin, limits=robot.limits.scaled_torque(0.3), jit=False)
    rng = np.random.default_rng(7)
    statuses = []
    for seed in range(12):
        q, dq, trocar, target = _state(robot, 1000 + seed)
        ctrl = _controller(robot, q, trocar, target, backend)
        reference = _controller(robot, q, trocar, target)
        tau_cf = reference(q, dq, 0.0)
        tau_prev = np.clip(tau_cf + rng.uniform(-3, 3, robot.n), -tau_max, tau_max)
        backend.tau_prev = tau_prev
        tau = ctrl(q, dq, 0.0)
        statuses.append(backend.status)
        assert backend.status in ("solved", "tip_relaxed", "fallback")
        assert np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= tau_max + 1e-12)
        assert np.all(np.abs(tau - tau_prev) <= robot.limits.tau_rate_max * 1e-3 + 1e-12)
        if backend.status != "fallback":
            scale = 1.0 + np.abs(reference.problem.levels[0].target).max()
            assert _rcm_residual(reference.problem, tau) <= 1e-6 * scale
    assert "tip_relaxed" in statuses


@pytest.mark.parametrize("plugin", PLUGINS)
def test_infeasible_step_falls_back_to_the_clipped_closed_form(robot, plugin):
    """Joint 1 at 1 mm from its upper limit moving towards it at 2.5 rad/s needs ~2500 rad/s² of
    braking, which ±87 N m cannot give: the QP is infeasible."""
    q, dq, trocar, target = _state(robot, 3)
    q[0] = robot.limits.q_max[0] - 1e-3
    dq[0] = 2.5
    backend = CompiledQP(plugin, jit=False)
    ctrl = _controller(robot, q, trocar, target, backend, check_trocar=False)  # q[0] moved: trocar off too
    tau_cf = _controller(robot, q, trocar, target, check_trocar=False)(q, dq, 0.0)
    tau = ctrl(q, dq, 0.0)
    assert backend.status == "fallback"
    assert backend.stage_log == (("weighted", False),)
    tau_max = robot.limits.tau_max
    np.testing.assert_allclose(tau, np.clip(tau_cf, -tau_max, tau_max), rtol=1e-11, atol=1e-11)
    # and an impossible rate bound on top: previous torque zero, so |τ| ≤ 1 N m
    backend.tau_prev = np.zeros(robot.n)
    tau = ctrl(q, dq, 0.0)
    assert backend.status == "fallback"
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 1.0 + 1e-12)


def test_hard_first_reports_the_failed_hard_stage(robot):
    """A tip target 1 m away: the all-hard QP fails, the weighted one relaxes the tip."""
    q, dq, trocar, target = _state(robot, 21)
    backend = CompiledQP("daqp", hard_first=True, joint_limits=False, jit=False)
    ctrl = _controller(robot, q, trocar, target + np.array([1.0, 0.0, 0.0]), backend)
    reference = _controller(robot, q, trocar, target + np.array([1.0, 0.0, 0.0]))
    reference(q, dq, 0.0)
    tau = ctrl(q, dq, 0.0)
    assert backend.stage_log == [("hard", False), ("weighted", True)]
    assert backend.status == "tip_relaxed"
    assert _rcm_residual(reference.problem, tau) <= 1e-8 * (1 + np.abs(reference.problem.levels[0].target).max())
    # sticky: the next step skips the hard QP; with the tip reachable again it is met exactly,
    # and the step after tries the hard QP again
    ctrl(q, dq, 0.0)
    assert backend.stage_log == [("weighted", True)]
    ctrl.stack.levels[1][0].reference = FixedPoint(target)
    backend.tau_prev = None
    ctrl(q, dq, 0.0)
    assert backend.stage_log == [("weighted", True)] and backend.status == "solved"
    ctrl(q, dq, 0.0)
    assert backend.stage_log == [("hard", True)] and backend.status == "solved"


def test_jit_matches_the_interpreted_function(robot):
    q, dq, trocar, target = _state(robot, 5)
    jit = CompiledQP("daqp", limits=robot.limits.scaled_torque(0.3))
    ctrl_jit = _controller(robot, q, trocar, target, jit)
    if not jit.jit_active:
        pytest.skip("no C compiler for casadi's JIT")
    ctrl_vm = _controller(robot, q, trocar, target, CompiledQP("daqp", limits=robot.limits.scaled_torque(0.3),
                                                                jit=False))
    rng = np.random.default_rng(5)
    for _ in range(5):
        dq2 = dq + 0.1 * rng.standard_normal(robot.n)
        np.testing.assert_allclose(ctrl_jit(q, dq2, 0.0), ctrl_vm(q, dq2, 0.0), rtol=1e-10, atol=1e-10)
        assert jit.status == ctrl_vm.backend.status


def test_spiral_log_and_rate_bound():
    """The first 0.2 s of the spiral in closed loop: statuses and log quantities recorded, the
    torque rate within 1 N m per step, the torque equal to the closed form (limits inactive)."""
    scenario, steps = SpiralScenario(), 200
    controller, simulation = scenario.build(CompiledQP("daqp", jit=False))
    log = RunLog(steps, controller.robot.n, controller.problem_size_rcm())
    run_loop(controller, SimulatedRobot(simulation), steps, log, progress=False)
    arrays = log.arrays()
    assert arrays["status"].tolist() == ["solved"] * steps
    assert np.all(np.abs(np.diff(arrays["tau"], axis=0)) <= 1.0 + 1e-9)
    assert np.all(np.abs(arrays["rcm_residual"]) < 1e-3)
    cf_controller, cf_simulation = scenario.build(ClosedForm())
    cf_log = RunLog(steps, cf_controller.robot.n, cf_controller.problem_size_rcm())
    run_loop(cf_controller, SimulatedRobot(cf_simulation), steps, cf_log, progress=False)
    np.testing.assert_allclose(arrays["tau"], cf_log.arrays()["tau"], rtol=1e-8, atol=1e-9)


def test_solve_of_a_given_problem_uses_the_casadi_backend(robot):
    q, dq, trocar, target = _state(robot, 8)
    reference = _controller(robot, q, trocar, target)
    tau_cf = reference(q, dq, 0.0)
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(10.0), jit=False)
    _controller(robot, q, trocar, target, backend)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tau = backend.solve(reference.problem)
    assert backend.status == "solved"
    assert np.linalg.norm(tau - tau_cf) <= 1e-6 * np.linalg.norm(tau_cf)


def test_registry_and_refusals(robot):
    backend = make_backend("qp", solver="compiled:daqp", robot=robot, jit=False)
    assert isinstance(backend, CompiledQP) and backend.plugin == "daqp"
    assert isinstance(make_backend("compiled-qp", solver="qpoases", robot=robot, torque_limit_scale=0.5), CompiledQP)
    with pytest.raises(InvalidInputError, match="plugin"):
        CompiledQP("osqp")
    with pytest.raises(InvalidInputError, match="weighted"):
        CompiledQP(mode="cascade")
    _, _, trocar, target = _state(robot, 1)
    with pytest.raises(InvalidInputError, match="supports exactly"):
        Controller(robot, TaskStack([RCM(FixedPoint(trocar))]), CompiledQP(jit=False))
    with pytest.raises(InvalidInputError, match="full row rank"):
        Controller(robot, TaskStack([RCM(FixedPoint(trocar), residual="3d"), TipTracking(FixedPoint(target))]),
                   CompiledQP(jit=False))
