"""The constraint-consistent projected law (the paper's P-approach) for any number of levels."""

from __future__ import annotations

from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.levels import prioritized_acceleration
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.solvers.base import Backend, Capabilities


def closed_form_torque(ops, problem: Problem, null_space_compensation: bool) -> Any:
    """τ = M q̈ + h [N m], q̈ the prioritized acceleration from q̈_0 = M⁻¹ (τ_ref − h), τ_ref = τ_0 + h
    with null-space compensation, else τ_0 (see docs/math.md)."""
    torque = problem.tau0 if null_space_compensation else problem.tau0 - problem.h
    levels = [(lv, lv.rows.jacobian, lv.rows.bias) for lv in problem.levels if lv.size]
    qdd = prioritized_acceleration(ops, levels, ops.matmul(problem.Minv, torque))
    return ops.matmul(problem.M, qdd) + problem.h


def check_full_rank_constraint(stack) -> None:
    """Raise unless the constraint level has full row rank (no 3-D RCM residual): the closed forms need it."""
    if stack.exact_inverses[0] is not None:  # set where the level holds a 3-D residual
        raise InvalidInputError("closed form: the constraint must have full row rank; use residual='2d'")


def closed_form_status(problem: Problem, over_torque: bool = False, over_rate: bool = False) -> str:
    """"ok", or "damped:<levels>" where a level's Λ⁻¹ was ill-conditioned, "over_torque_limit" and
    "over_torque_rate_limit" (τ − g beyond the robot's torque, or rate × dt, limit), joined by "+"."""
    damped = problem.ill_conditioned
    flags = ((damped, "damped:" + ",".join(damped)), (over_torque, "over_torque_limit"),
             (over_rate, "over_torque_rate_limit"))
    parts = [part for on, part in flags if on]
    return "+".join(parts) if parts else "ok"


def excess(ops, value: Any, bound: Any) -> Any:
    """max_j |value_j| − bound_j: > 0 where some entry leaves ±bound."""
    return ops.max_entry(ops.abs(value) - bound)


class ClosedForm(Backend):
    """τ = M q̈ + h with each level exact in what the levels above leave free (:func:`closed_form_torque`); with
    ``null_space_compensation=False`` the printed law (docs/math.md). A stack with inequality rows is refused."""

    name = "closed-form"
    capabilities = Capabilities()

    def __init__(self, null_space_compensation: bool = True) -> None:
        self.null_space_compensation = null_space_compensation
        self._limits = None  # the robot's, at bind (its status then says when τ − g exceeds them)
        self._previous: np.ndarray | None = None  # the last command τ − g [N m] (None after a reset)

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        check_full_rank_constraint(stack)
        self._limits, self._dt = robot.limits, stack.dt

    def reset(self) -> None:
        self._previous = None

    def solve(self, problem: Problem) -> np.ndarray:
        tau = closed_form_torque(NUMPY, problem, self.null_space_compensation)
        command, lim, previous = tau - problem.g, self._limits, self._previous
        if lim is None:  # not bound (e.g. the fallback of a QP backend): no limits to report on
            self.status = closed_form_status(problem)
            return tau
        self.status = closed_form_status(problem, excess(NUMPY, command, lim.tau_max) > 0, previous is not None
                                         and excess(NUMPY, command - previous, lim.tau_rate_max * self._dt) > 0)
        self._previous = command
        return tau
