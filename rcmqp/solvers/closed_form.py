"""The constraint-consistent projected law (the paper's P-approach) for any number of levels."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.levels import prioritized_acceleration
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.solvers.base import Backend, Capabilities


class ClosedForm(Backend):
    """τ = M q̈ + h with q̈ the prioritized acceleration of :mod:`rcmqp.formulation.levels`: each
    level exact in what the levels above leave free, dynamically consistent (for two levels the
    paper's τ = N_cᵀ τ_f + τ_c).

    null_space_compensation=True (default) starts from q̈_0 = M⁻¹ τ_0 (the free reference τ_0 + h):
    the projections remove it from every level, so the designed accelerations are unchanged, but
    the null-space motion no longer falls under gravity (with τ_0 alone, as the paper prints it,
    q̈ = N M⁻¹(τ_0 − h) there). Equality rows only: a stack with inequality rows is refused.
    """

    name = "closed-form"
    capabilities = Capabilities(levels=None, inequality_rows=False, limits=False, compiled=False)

    def __init__(self, null_space_compensation: bool = True) -> None:
        self.null_space_compensation = null_space_compensation

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        if any(getattr(t, "residual", "2d") == "3d" for t in stack.levels[0]):
            raise InvalidInputError("closed form: the constraint must have full row rank; use residual='2d'")

    def solve(self, problem: Problem) -> np.ndarray:
        # q̈_0 = M⁻¹ (τ_ref − h), τ_ref = τ_0 + h with compensation (q̈_0 = M⁻¹ τ_0), else τ_0
        torque = problem.tau0 if self.null_space_compensation else problem.tau0 - problem.h
        levels = [(lv, lv.rows.jacobian, lv.rows.bias) for lv in problem.levels if lv.size]
        qdd = prioritized_acceleration(NUMPY, levels, problem.Minv.dot(torque))
        self.status = _status(problem)
        return problem.M.dot(qdd) + problem.h


def _status(problem: Problem) -> str:
    for level in problem.levels:
        if level.ill_conditioned:
            return "damped:" + ",".join(problem.ill_conditioned)
    return "ok"
