"""Shared helpers of the baseline tests: the spiral stack at the ready pose, random states, and a
perfect-model closed loop integrated with pinocchio's ABA (semi-implicit Euler)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pinocchio as pin

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint, Spiral, TrapezoidalProfile
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.closed_form import ClosedForm

ROBOT = RobotModel.panda()
N = ROBOT.n


def make_stack(duration: float = 20.0, residual: str = "2d", alpha: float = 0.5) -> TaskStack:
    """Trocar α·L from the tip on the shaft at the ready pose, spiral tip reference, posture."""
    terms = ModelTerms(ROBOT)
    fr, ft = terms.require("tool_ref"), terms.require("tool_tip")
    terms.update(PANDA_READY_Q, np.zeros(N), 0.0)
    pr, pt = terms.frame(fr).position, terms.frame(ft).position
    return TaskStack([
        RCM(FixedPoint(pt + alpha * (pr - pt)), residual=residual),
        TipTracking(Spiral(pt, profile=TrapezoidalProfile(duration))),
        NullSpaceImpedance(),
    ])


def closed_loop(backend, residual: str, duration: float, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Perfect model, no tissue: semi-implicit Euler on pin.aba. Returns |RCM residual|, |tip error| [m]."""
    q, dq = PANDA_READY_Q.copy(), np.zeros(N)
    ctrl = Controller(ROBOT, make_stack(duration, residual), backend=backend)
    ctrl.reset(q)
    data = ROBOT.model.createData()
    steps = round(duration / dt)
    rcm, tip = np.zeros(steps), np.zeros(steps)
    for k in range(steps):
        tau = ctrl.step(q, dq, k * dt)
        rcm[k] = np.linalg.norm(ctrl.problem.levels[0].rows.error)
        tip[k] = np.linalg.norm(ctrl.problem.levels[1].rows.error)
        dq = dq + dt * pin.aba(ROBOT.model, data, q, dq, tau)
        q = pin.integrate(ROBOT.model, q, dt * dq)
        assert np.all(np.isfinite(q)), f"state diverged at t={k * dt}"
    return rcm, tip


@cache
def closed_form_loop(residual: str, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`closed_loop` of the P-law, run once per session: the baselines' tests compare with it (read-only)."""
    rcm, tip = closed_loop(ClosedForm(), residual, duration)
    rcm.flags.writeable = tip.flags.writeable = False
    return rcm, tip


def states(count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield PANDA_READY_Q + 0.15 * rng.standard_normal(N), 0.5 * rng.standard_normal(N), float(rng.uniform(0, 20))
