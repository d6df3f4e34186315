"""The compiled QP (the whole step's QP data traced into one casadi Function, casadi conic) against
the numpy QP of the same stack and limits, the closed form with inactive limits, bounds held
before any clipping, the relaxed stage and the fallback."""

from __future__ import annotations

import gc
import weakref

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
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.qp.casadi_backend import CasadiBackend
from rcmqp.solvers.qp.formulation import QPFormulation
from rcmqp.solvers.registry import make_backend
from rcmqp.tasks import RCM, FramePosition, NullSpaceImpedance, TipTracking, WorkspaceBox

PLUGINS = ("daqp", "qpoases")
REL = 1e-8
"""Relative torque tolerance between the compiled and the numpy QP (the same QP data to round-off,
both exact active-set solvers; measured ≤ 1e-10 on these states)."""


def _state(robot, seed: int):
    """q inside the limits (0.2 rad margin), dq ~ N(0, 0.3) rad/s, trocar within 2 mm of the shaft
    at 20-80 % of its length, tip target within 1 cm of the tip; the elbow's position."""
    rng = np.random.default_rng(seed)
    lim = robot.limits
    q = rng.uniform(lim.q_min + 0.2, lim.q_max - 0.2)
    dq = rng.normal(0.0, 0.3, robot.n)
    terms = ModelTerms(robot)
    ref, tip, elbow = (terms.require(f) for f in (robot.ref_frame, robot.tip_frame, "panda_link4"))
    terms.update(q, dq, 0.0)
    p_r, rotation, p_t = terms.frame(ref).position, terms.frame(ref).rotation, terms.frame(tip).position
    trocar = p_t + rng.uniform(0.2, 0.8) * (p_r - p_t) + rotation[:, :2] @ rng.uniform(-2e-3, 2e-3, 2)
    return q, dq, trocar, p_t + rng.uniform(-0.01, 0.01, 3), terms.frame(elbow).position


def _stack(kind: str, trocar, target, elbow) -> TaskStack:
    rcm, tip = RCM(FixedPoint(trocar)), TipTracking(FixedPoint(target))
    if kind == "paper":
        return TaskStack([rcm, tip, NullSpaceImpedance()])
    height = FramePosition("panda_link4", FixedPoint(elbow + 0.01), kp=100.0, axes="z", name="elbow")
    if kind == "three":
        return TaskStack([rcm, tip, height, NullSpaceImpedance()])
    box = WorkspaceBox(target - 0.05, target + 0.05)  # an inequality level between tip and elbow
    return TaskStack([rcm, [tip, box], height, NullSpaceImpedance()])


def _pair(robot, seed, kind, plugin, scale):
    """A compiled and a numpy QP controller on the same stack, state and (scaled) limits."""
    q, dq, trocar, target, elbow = _state(robot, seed)
    limits = robot.limits.scaled_torque(scale)
    stack = _stack(kind, trocar, target, elbow)
    compiled = Controller(robot, stack, CompiledQP(plugin, limits=limits, jit=False))
    # the compiled QP has no sticky stage choice: the numpy QP without it takes the same stages
    numpy = Controller(robot, stack, CasadiBackend(plugin, limits=limits, sticky=False))
    for ctrl in (compiled, numpy):
        ctrl.reset(q)
    return compiled, numpy, q, dq


@pytest.mark.parametrize("kind", ["paper", "three", "bounded"])
@pytest.mark.parametrize("plugin", PLUGINS)
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([0.3, 1.0, 10.0]))
def test_compiled_qp_equals_the_numpy_qp(robot, kind, plugin, seed, scale):
    """Same torque, same status and the solver's own answer inside every bound, for stacks of two and
    three levels, with an inequality level, limits inactive (x10) and active (x0.3), over two steps
    (the second with the rate bound of the first command)."""
    compiled, numpy, q, dq = _pair(robot, seed, kind, plugin, scale)
    for t in (0.0, 1e-3):
        tau_c, tau_n = compiled.step(q, dq, t), numpy.step(q, dq, t)
        assert compiled.backend.status == numpy.backend.status
        assert np.linalg.norm(tau_c - tau_n) <= REL * max(np.linalg.norm(tau_n), 1.0)
        raw = compiled.backend.raw_torque
        if raw is not None:  # the solver's answer itself, before the clip into the box
            form = numpy.backend.form
            assert np.all(raw >= form.step_limits.tau_lo - 1e-7) and np.all(raw <= form.step_limits.tau_hi + 1e-7)
        dq = dq + 1e-3 * np.linalg.solve(numpy.problem.M, tau_n - numpy.problem.h)
        q = q + 1e-3 * dq


@pytest.fixture(scope="module")
def scaled_form(robot) -> QPFormulation:
    """The QP data of the FR3 limits with torques x10, to tell which states leave them inactive
    (built once: tracing its limit Function costs ~60 ms, and many drawn states are rejected)."""
    return QPFormulation(robot.limits.scaled_torque(10.0))


@pytest.mark.parametrize("closed_form_first", [True, False])
@pytest.mark.parametrize("plugin", PLUGINS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1))
def test_inactive_limits_give_the_closed_form_torque(robot, scaled_form, plugin, closed_form_first, seed):
    """Three levels, limits x10 and the closed form's acceleration strictly inside the joint rows:
    the compiled QP returns the closed-form torque, certified without a solve (closed_form_first)
    or solved."""
    q, dq, trocar, target, elbow = _state(robot, seed)
    stack = _stack("three", trocar, target, elbow)
    reference = Controller(robot, stack)
    reference.reset(q)
    tau_cf = reference.step(q, dq, 0.0)
    limits = robot.limits.scaled_torque(10.0)
    form, problem = scaled_form, reference.problem
    form.build(problem, None)  # the previous command unknown: no rate bound (as rate_from_zero=False)
    qdd = problem.Minv @ (tau_cf - problem.h)
    assume(reference.backend.status == "ok" and np.all(np.abs(tau_cf) < 0.99 * 10.0 * robot.limits.tau_max))
    assume(np.all(qdd > 0.99 * form.acc_lo) and np.all(qdd < 0.99 * form.acc_hi) and not form.joint_rows_widened)
    # the weighted QP's L1 penalties are exact only where they exceed the rows' multipliers: where a level's rows
    # cost more torque than its weight, the numpy QP (same data, another path) relaxes them too, not a claim here
    numpy = Controller(robot, stack, CasadiBackend(plugin, limits=limits, rate_from_zero=False))
    numpy.reset(q)
    numpy.step(q, dq, 0.0)
    assume(numpy.backend.status == "solved")
    compiled = Controller(robot, stack, CompiledQP(plugin, limits=limits, rate_from_zero=False, jit=False,
                                                   closed_form_first=closed_form_first))
    compiled.reset(q)
    tau = compiled.step(q, dq, 0.0)
    assert compiled.backend.status == "solved"
    assert compiled.backend._qp.stage == ("closed-form" if closed_form_first else "weighted")
    assert np.linalg.norm(tau - tau_cf) <= 1e-9 * np.linalg.norm(tau_cf)


def test_infeasible_hard_rows_relax_and_keep_the_joint_rows(robot):
    """Joint 1 at 1 mm from its upper limit moving towards it at 2.5 rad/s: the RCM and tip cannot
    both be met inside the limits; the relaxed stage gives a torque in the box, with joint 1's
    acceleration inside its row, and names the relaxed tasks."""
    q, dq, trocar, target, elbow = _state(robot, 3)
    q[0] = robot.limits.q_max[0] - 1e-3
    dq[0] = 2.5
    stack = _stack("paper", trocar, target, elbow)
    ctrl = Controller(robot, stack, CompiledQP("daqp", jit=False))
    ctrl.reset(q, check_trocar=False)  # q[0] moved after placing the trocar
    numpy = Controller(robot, stack, CasadiBackend("daqp"))
    numpy.reset(q, check_trocar=False)
    tau = ctrl.step(q, dq, 0.0)
    numpy.step(q, dq, 0.0)
    assert ctrl.backend.status.startswith("relaxed:") and ctrl.backend.status == numpy.backend.status
    form = numpy.backend.form
    assert np.all(ctrl.backend.raw_torque >= form.step_limits.tau_lo - 1e-7)
    assert np.all(ctrl.backend.raw_torque <= form.step_limits.tau_hi + 1e-7)
    qdd = np.linalg.solve(numpy.problem.M, tau - numpy.problem.h)
    assert form.acc_lo[0] - 1e-6 <= qdd[0] <= form.acc_hi[0] + 1e-6


@pytest.mark.parametrize("seed", [1, 140])
def test_qpoases_relaxes_as_the_numpy_qp_where_the_weighted_stage_is_infeasible(robot, seed):
    """Box x1, joint seed mod 7 1 mm from its lower limit moving towards it at 2.5 rad/s (the two such states of 250
    where the compiled QP on qpoases ended in the fallback and the numpy qpoases QP relaxed): over two steps, the
    same status, the relaxed stage's, and the same torque (to REL; measured 5e-16)."""
    q, dq, trocar, target, elbow = _state(robot, seed)
    q[seed % 7], dq[seed % 7] = robot.limits.q_min[seed % 7] + 1e-3, -2.5
    stack = _stack("paper", trocar, target, elbow)
    compiled = Controller(robot, stack, CompiledQP("qpoases", jit=False))
    numpy = Controller(robot, stack, CasadiBackend("qpoases", sticky=False))
    for ctrl in (compiled, numpy):
        ctrl.reset(q, check_trocar=False)  # q moved after placing the trocar
    for t in (0.0, 1e-3):
        tau_c, tau_n = compiled.step(q, dq, t), numpy.step(q, dq, t)
        assert compiled.backend.status == numpy.backend.status == "relaxed:rcm+tip+joint_braking"
        assert compiled.backend._qp.stage == "relaxed"
        assert np.linalg.norm(tau_c - tau_n) <= REL * np.linalg.norm(tau_n)
        dq = dq + 1e-3 * np.linalg.solve(numpy.problem.M, tau_n - numpy.problem.h)
        q = q + 1e-3 * dq


@pytest.mark.parametrize(("seed", "scale"), [(1, 0.18), (120, 1.0)])
def test_the_numpy_qpoases_qp_relaxes_as_daqp_where_the_weighted_stage_is_infeasible(robot, seed, scale):
    """Joint seed mod 7 1 mm from a limit moving towards it at 2.5 rad/s, torque box x``scale`` (states where the
    numpy qpoases QP ended in the fallback on the raw rows and daqp relaxed): over two steps, the same status as the
    numpy daqp QP and the same torque (to REL; measured up to 9e-10 over 500 such steps)."""
    q, dq, trocar, target, elbow = _state(robot, seed)
    j, upper = seed % 7, (seed // 7) % 2
    q[j] = robot.limits.q_max[j] - 1e-3 if upper else robot.limits.q_min[j] + 1e-3
    dq[j] = 2.5 if upper else -2.5
    limits, stack = robot.limits.scaled_torque(scale), _stack("paper", trocar, target, elbow)
    qpoases = Controller(robot, stack, CasadiBackend("qpoases", limits=limits, sticky=False))
    daqp = Controller(robot, stack, make_backend("qp", solver="daqp", limits=limits, sticky=False))
    for ctrl in (qpoases, daqp):
        ctrl.reset(q, check_trocar=False)  # q moved after placing the trocar
    for t in (0.0, 1e-3):
        tau_q, tau_d = qpoases.step(q, dq, t), daqp.step(q, dq, t)
        assert qpoases.backend.status == daqp.backend.status == "relaxed:rcm+tip+joint_braking"
        assert np.linalg.norm(tau_q - tau_d) <= REL * np.linalg.norm(tau_d)
        dq = dq + 1e-3 * np.linalg.solve(daqp.problem.M, tau_d - daqp.problem.h)
        q = q + 1e-3 * dq


@pytest.mark.parametrize("cause", ["iteration cap", "solver error"])
def test_a_cut_or_failing_solver_ends_in_the_fallback(robot, monkeypatch, cause):
    """The conic cut by its iteration cap (daqp allowed one iteration) or raising (as casadi does on
    ill-posed data): the step is "fallback:solver", with a finite torque inside the step's torque
    box, and no solver answer."""
    q, dq, trocar, target, elbow = _state(robot, 5)
    stack = _stack("paper", trocar, target + np.array([1.0, 0.0, 0.0]), elbow)
    cap = 1 if cause == "iteration cap" else 200
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(0.3), max_iter=cap, closed_form_first=False,
                         jit=False)
    ctrl = Controller(robot, stack, backend)
    ctrl.reset(q)
    if cause == "solver error":
        ctrl.step(q, dq, 0.0)  # builds the conic
        assert backend.status.startswith(("solved", "relaxed"))

        def crash(*_):
            raise RuntimeError("Ill-posed problem detected")

        weighted = backend._qp.stages["weighted"]  # daqp's C solver, or the conic where it is not verified
        monkeypatch.setattr(*((weighted.daqp, "solve") if weighted.lib else (weighted.conic, "call")), crash)
    tau = ctrl.step(q, dq, 1e-3)
    assert backend.status == "fallback:solver" and backend.raw_torque is None
    assert np.all(np.isfinite(tau))
    assert np.all(tau >= backend._qp.tau_lo) and np.all(tau <= backend._qp.tau_hi)


def test_jit_matches_the_interpreted_function(robot):
    q, dq, trocar, target, elbow = _state(robot, 11)
    stack = _stack("bounded", trocar, target, elbow)
    backend = CompiledQP("daqp")
    jit, vm = Controller(robot, stack, backend), Controller(robot, stack, CompiledQP("daqp", jit=False))
    if not backend.jit_active:
        pytest.skip("no C compiler for casadi's JIT")
    for ctrl in (jit, vm):
        ctrl.reset(q)
    np.testing.assert_allclose(jit.step(q, dq, 0.0), vm.step(q, dq, 0.0), rtol=0, atol=1e-10)


def test_spiral_runs_solved_and_logs_the_compiled_problem():
    """The first 0.3 s of the spiral: every step solved, the log read from the traced problem, the
    safety layer never changes a command (the QP bounds the command's rate itself)."""
    scenario, steps = SpiralScenario(), 300
    controller, simulation = scenario.build(make_backend("qp", solver="compiled:daqp", robot=scenario.robot()))
    log = RunLog()
    run_loop(controller, SimulatedRobot(simulation), steps, log, progress=False)
    arrays = log.arrays()
    assert set(arrays["status"].tolist()) == {"solved"}
    assert np.abs(arrays["rcm_residual"]).max() < 1e-4
    assert np.all(np.abs(arrays["constraint_acc_error"]) < 1e-8)


def test_refusals(robot):
    with pytest.raises(InvalidInputError, match="plugin"):
        CompiledQP("osqp")
    with pytest.raises(InvalidInputError, match="weighted"):
        CompiledQP("daqp", mode="cascade")
    with pytest.raises(InvalidInputError, match="unknown QP option"):
        CompiledQP("daqp", no_such_option=1)
    assert make_backend("qp", solver="compiled:qpoases", robot=robot).name == "qp-compiled-qpoases"


def test_the_kkt_check_refuses_a_non_finite_answer(robot):
    """The check certifies a solver's answer; NaN or inf in x or a multiplier is never certified (casadi's
    fmax drops NaN, so the check must catch it on its own)."""
    q, dq, trocar, target, elbow = _state(robot, 7)
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(10.0), closed_form_first=False, jit=False,
                         rate_from_zero=False)
    ctrl = Controller(robot, _stack("paper", trocar, target, elbow), backend)
    ctrl.reset(q)
    ctrl.step(q, dq, 0.0)
    qp = backend._qp
    assert qp.stage == "weighted" and qp.verdict[0] == 1.0
    stage = qp.stages["weighted"]
    lam_a = stage.lam[stage.x.size:]  # the rows' multipliers
    for array, bad in ((stage.x, np.nan), (lam_a, np.nan), (stage.x, np.inf)):
        kept = array[3]
        array[3] = bad
        stage.checker.call()
        assert qp.verdict[0] == 0.0
        array[3] = kept
        stage.checker.call()
        assert qp.verdict[0] == 1.0


@pytest.mark.parametrize("scale", [0.3, 10.0])
def test_the_kkt_check_refuses_a_perturbed_answer(robot, scale):
    """Where the entries the trace makes constant enter the check as constants, it still reads every entry of the
    answer: moving any one of x or the multipliers by 1e-3 (1 + |entry|) breaks a KKT condition beyond its 1e-6."""
    q, dq, trocar, target, elbow = _state(robot, 7)
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(scale), closed_form_first=False, jit=False,
                         rate_from_zero=False)
    ctrl = Controller(robot, _stack("paper", trocar, target, elbow), backend)
    ctrl.reset(q)
    ctrl.step(q, dq, 0.0)
    qp = backend._qp
    stage = qp.stages[qp.stage]
    assert qp.verdict[0] == 1.0
    for array in (stage.x, stage.lam):
        for i in range(array.size):
            kept = array[i]
            array[i] += 1e-3 * (1.0 + abs(kept))
            stage.checker.call()
            assert qp.verdict[0] == 0.0, (array is stage.x, i)
            array[i] = kept
    stage.checker.call()
    assert qp.verdict[0] == 1.0


def test_a_discarded_compiled_qp_frees_its_solvers_at_once(robot):
    """No reference cycle keeps a dropped controller's stages (daqp's C workspaces, the check, the arrays) alive
    until the cyclic garbage collector runs: they go with the last reference, as the numpy QP's do."""
    q, dq, trocar, target, elbow = _state(robot, 7)
    backend = CompiledQP("daqp", limits=robot.limits.scaled_torque(0.3), closed_form_first=False, jit=False)
    ctrl = Controller(robot, _stack("paper", trocar, target, elbow), backend)
    ctrl.reset(q)
    ctrl.step(q, dq, 0.0)
    assert backend.status.startswith(("solved", "relaxed"))
    stages = weakref.ref(backend._qp)
    gc.disable()
    try:
        del ctrl, backend
        assert stages() is None
    finally:
        gc.enable()
