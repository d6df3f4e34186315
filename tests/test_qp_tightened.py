"""QP backends in closed loop with MuJoCo: limits held in the simulated joint state, never by the
safety layer.

1. Tightened torque limits (FR3 x0.28) on a fast spiral (T = 2 s): before the joint rows accounted
   for the braking the torque and rate bounds leave (and before the relaxed stage stopped dropping
   them), joint 1 reached 3.83 rad/s against 2.62. Measured now (daqp, weighted): peak joint speed
   0.79 of its limit, RCM residual max 0.005 mm vs 0.029 mm for the clipped closed form.
2. A posture reference beyond joint 4's upper limit, pulled with a stiff spring (FR3 limits): the
   joint is driven onto its limit and must stop there, also when every step is the fallback.
Asserted on MuJoCo's q, q̇ (the log records the simulated state), on the safety layer's counters
(it never had to change a QP command: no clipped and no rate-limited step) and on the solver's own
torque before the clip into the box (``raw_torque``, ``clipped_steps``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rcmqp import RCM, Controller, NullSpaceImpedance, TaskStack
from rcmqp.app.experiments import BackendChoice
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.solvers.compiled import daqp_c
from rcmqp.solvers.compiled import qp as compiled_qp
from rcmqp.solvers.compiled.daqp_c import VERIFIED, headers_digest
from rcmqp.solvers.qp.casadi_backend import CasadiBackend
from rcmqp.solvers.registry import make_backend
from tests.test_qp_backends import Broken

SCALE = 0.28


def _closed_loop(controller: Controller, simulation, steps: int, monitor: bool = True) -> tuple[dict, SafetyLayer]:
    safety = SafetyLayer(ramp_time=0.0) if monitor else SafetyLayer(ramp_time=0.0, monitor=None)
    log = RunLog()
    run_loop(controller, SimulatedRobot(simulation), steps, log, progress=False, safety=safety)
    return log.arrays(), safety


@pytest.fixture(scope="module")
def spiral() -> dict:
    scenario = SpiralScenario(duration=2.0)
    robot = scenario.robot()
    out = {}
    for name in ("closed-form", "qp"):
        choice = BackendChoice(name if name == "qp" else "P", "daqp" if name == "qp" else None, SCALE)
        be, residual = choice.build(robot), choice.residual
        sc = replace(scenario, residual=residual)
        if name == "closed-form":
            out[name] = simulate(sc, be, progress=False, limits=robot.limits.scaled_torque(SCALE))[1]
            continue
        controller, simulation = sc.build(be)
        arrays, safety = _closed_loop(controller, simulation, sc.steps)
        out[name] = {"arrays": arrays, "safety": safety, "backend": be, "robot": robot, "scenario": sc}
    return out


def _assert_joint_limits_held(arrays: dict, limits, tol: float = 1e-9) -> None:
    """q within [q_min, q_max] and |q̇| ≤ q̇_max, to ``tol`` [rad, rad/s]: the joint rows' one-step
    look-ahead and MuJoCo's integration of the same model agree to rounding, not exactly (a joint
    held at its limit ends 1e-13 rad past it)."""
    q, dq = arrays["q"], arrays["dq"]
    assert np.all(q <= limits.q_max + tol) and np.all(q >= limits.q_min - tol)
    assert np.all(np.abs(dq) <= limits.dq_max + tol)


def test_tightened_spiral_keeps_joints_inside(spiral):
    run = spiral["qp"]
    _assert_joint_limits_held(run["arrays"], run["robot"].limits)


def test_tightened_spiral_limits_bind_and_qp_beats_clipping(spiral):
    run, cf = spiral["qp"], spiral["closed-form"]
    status = run["arrays"]["status"]
    assert cf["status_counts"].get("clipped", 0) > 50  # the limits really bind
    assert np.sum(status == "relaxed:tip") > 0
    assert not any(str(s).startswith(("fallback", "relaxed:rcm")) for s in status)
    rcm_max = float(np.abs(run["arrays"]["rcm_residual"]).max())
    assert rcm_max < 0.5 * cf["rcm_residual_max_abs_m"]


def test_safety_layer_never_changes_the_qp_command(spiral):
    run = spiral["qp"]
    safety, be = run["safety"], run["backend"]
    assert safety.steps == len(run["arrays"]["t"])
    assert safety.rate_limited_steps == 0 and safety.clipped_steps == 0
    assert be.clipped_steps == 0  # the solver's own torque needed no clipping into its box
    command = run["arrays"]["tau"]
    rate = np.abs(np.diff(np.vstack([np.zeros(command.shape[1]), command]), axis=0)) / 1e-3
    assert rate.max() <= run["robot"].limits.tau_rate_max.max() * (1 + 1e-9)
    full = command + run["arrays"]["gravity"]
    assert np.all(np.abs(full) <= SCALE * run["robot"].limits.tau_max + 1e-9)


@pytest.mark.parametrize(("scale", "path", "steps"), [(SCALE, "C", 2000), (0.18, "C", 2000), (0.18, "conic", 400)])
def test_compiled_qp_equals_the_numpy_qp_where_limits_bind(spiral, monkeypatch, scale, path, steps):
    """The closed loop's states replayed with the box at x0.28 (some steps bind) and x0.18 (every step binds): the
    compiled QP (daqp's C solver warm-started, or casadi's conic where that is not verified) gives the numpy weighted
    QP's status on every step and its torque to 1e-8 (relative, as tests/test_compiled_qp.py; measured ≤ 3e-9)."""
    if path == "conic":
        monkeypatch.setattr(compiled_qp, "library", lambda: None)
    elif headers_digest() != VERIFIED:
        pytest.skip("casadi's daqp headers are not the verified ones")
    run = spiral["qp"]
    robot, sc, arrays = run["robot"], run["scenario"], run["arrays"]
    limits = robot.limits.scaled_torque(scale)
    compiled = Controller(robot, sc.stack(robot), compiled_qp.CompiledQP("daqp", limits=limits, jit=False))
    numpy = Controller(robot, sc.stack(robot), CasadiBackend("daqp", limits=limits, sticky=False))
    for ctrl in (compiled, numpy):
        ctrl.reset(sc.q0)
    statuses = []
    for q, dq, t in zip(arrays["q"][:steps], arrays["dq"][:steps], arrays["t"][:steps], strict=True):
        tau_c, tau_n = compiled.command(q, dq, t), numpy.command(q, dq, t)
        assert compiled.backend.status == numpy.backend.status
        assert np.abs(tau_c - tau_n).max() <= 1e-8 * max(1.0, np.abs(tau_n).max())
        statuses.append(numpy.backend.status)
    assert (compiled.backend._qp.stages["weighted"].daqp is not None) == (path == "C")
    binding = sum(s != "solved" for s in statuses)
    assert binding == len(statuses) if scale < SCALE else 50 < binding < len(statuses)


def test_a_stage_daqp_proves_infeasible_is_not_solved_again(spiral, monkeypatch):
    """Where every step binds (x0.18), the weighted stage is solved once per step from the last working set: again
    from the equality rows only where daqp's answer is not certified and is no proof of infeasibility; where daqp
    proves it infeasible the relaxed stage follows at once (the statuses are the numpy QP's: the test above)."""
    if headers_digest() != VERIFIED:
        pytest.skip("casadi's daqp headers are not the verified ones")
    run = spiral["qp"]
    robot, sc, arrays = run["robot"], run["scenario"], run["arrays"]
    backend = compiled_qp.CompiledQP("daqp", limits=robot.limits.scaled_torque(0.18), jit=False)
    controller = Controller(robot, sc.stack(robot), backend)
    controller.reset(sc.q0)
    controller.command(arrays["q"][0], arrays["dq"][0], arrays["t"][0])
    solves = []
    for name, stage in backend._qp.stages.items():
        if stage.daqp is None:
            stage.daqp = compiled_qp.DaqpSolver(*stage._problem)

        def logged(cold, solve=stage.daqp.solve, name=name, stage=stage):
            ok = solve(cold)
            solves.append((name, cold, stage.daqp.result.exitflag))
            return ok
        monkeypatch.setattr(stage.daqp, "solve", logged)
    infeasible = 0
    for q, dq, t in zip(arrays["q"][1:], arrays["dq"][1:], arrays["t"][1:], strict=True):
        solves.clear()
        controller.command(q, dq, t)
        weighted = [(cold, flag) for name, cold, flag in solves if name == "weighted"]
        assert len(weighted) == 1 or (len(weighted) == 2 and weighted[0][1] != daqp_c.INFEASIBLE and weighted[1][0])
        if weighted[-1][1] == daqp_c.INFEASIBLE:
            infeasible += 1
            assert solves[-1][0] == "relaxed" and "rcm" in backend.status
    assert infeasible >= 5  # measured: 10 of the 2000 steps


def _pushed_joint(backend, monitor: bool = True) -> tuple[dict, SafetyLayer, object]:
    """Joint 4 starts 0.45 rad below its upper limit; a stiff posture spring pulls it 1 rad beyond
    (FR3 limits; RCM and posture only, so the null space can move it); 1.5 s in closed loop."""
    q0 = PANDA_READY_Q.copy()
    q0[3] = -0.6
    scenario = SpiralScenario(duration=1.5, q0=q0)
    robot = scenario.robot()
    q_ref = q0.copy()
    q_ref[3] = robot.limits.q_max[3] + 1.0
    _, simulation = scenario.build(backend)
    stack = TaskStack([RCM(scenario.trocar(robot)), NullSpaceImpedance(kp=200.0, q_ref=q_ref)])
    controller = Controller(robot, stack, backend)
    controller.terms.require(robot.tip_frame)  # the log records the tip
    controller.reset(q0)
    arrays, safety = _closed_loop(controller, simulation, scenario.steps, monitor)
    return arrays, safety, robot


def test_posture_pushing_a_joint_onto_its_limit_stops_there():
    """The simulated joint reaches its limit (to 0.02 rad) and stays inside it, below its speed limit."""
    robot = SpiralScenario().robot()
    arrays, safety, robot = _pushed_joint(make_backend("qp", solver="daqp", robot=robot))
    _assert_joint_limits_held(arrays, robot.limits)
    assert arrays["q"][:, 3].max() > robot.limits.q_max[3] - 0.02  # it was really driven onto the limit
    assert safety.rate_limited_steps == 0 and safety.clipped_steps == 0


def test_the_fallback_alone_stops_a_pushed_joint_at_its_limit():
    """The same push with a QP whose solver always fails: every step is the fallback (the closed
    form kept in the joint rows and the box), and the joint still stops at its limit. The fallback
    clips joint by joint, so it cannot keep the RCM against this push (the RCM monitor is off: this
    is about the joint limit)."""
    robot = SpiralScenario().robot()
    arrays, safety, robot = _pushed_joint(Broken(robot.limits), monitor=False)
    assert all(str(s) == "fallback:solver" for s in arrays["status"])
    _assert_joint_limits_held(arrays, robot.limits)
    assert arrays["q"][:, 3].max() > robot.limits.q_max[3] - 0.05
    assert safety.rate_limited_steps == 0 and safety.clipped_steps == 0
