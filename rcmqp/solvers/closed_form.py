"""The paper's constraint-consistent projected law (the P-approach), as written in MATH.md."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.stack import spd_inverse
from rcmqp.solvers.base import Backend


class ClosedForm(Backend):
    """τ = N_cᵀ τ_f + τ_c with τ_c = J_cᵀ Λ_c (a_c − b_c + J_c M⁻¹ h),
    f_f = Λ_f (a_t − J̇q̇ − J M⁻¹ (τ_c − h)), τ_f = Jᵀ f_f + N̄ τ_0.

    Uses the identity M_f⁻¹ P = N_c M⁻¹, so M_f is never formed or inverted.

    null_space_compensation=True (default) uses τ_0 + h in place of τ_0: N̄ and N_cᵀ remove it
    from both levels, so the designed accelerations are unchanged, but the null-space motion no
    longer falls under gravity (with τ_0 alone, as MATH.md prints it, q̈ = N M⁻¹(τ_0 − h) there).
    """

    name = "closed-form"

    def __init__(self, null_space_compensation: bool = True) -> None:
        self.null_space_compensation = null_space_compensation

    def bind(self, robot, stack) -> None:
        if any(getattr(t, "residual", "2d") == "3d" for t in stack.levels[0]):
            raise InvalidInputError("closed form: the constraint must have full row rank; use residual='2d'")

    def solve(self, problem: Problem) -> np.ndarray:
        # ndarray.dot rather than @: on arrays this small it has half the call overhead. The
        # τ_0 terms are kept separate so that a change of τ_0 moves τ only in the null space, to
        # round-off of the τ_0 terms alone.
        constraint = problem.levels[0]
        Jc, Minv, h = constraint.jacobian, problem.Minv, problem.h
        lam_c = problem.constraint_inertia
        X = Minv.dot(Jc.T)  # M⁻¹ J_cᵀ
        tau_c = Jc.T.dot(lam_c.dot(constraint.target + X.T.dot(h)))
        tau0 = problem.free_reference(self.null_space_compensation)
        if len(problem.levels) == 1:
            tau_f = tau0
        else:
            task = problem.levels[1]
            J = task.jacobian
            J_free_minv = J.dot(problem.free_inverse_inertia)  # J N_c M⁻¹
            lam_f = spd_inverse(task.inertia_inv)  # Λ_f = (J N_c M⁻¹ Jᵀ)⁻¹
            f_f = lam_f.dot(task.target - J.dot(Minv.dot(tau_c - h)))
            tau_f = J.T.dot(f_f) + tau0 - J.T.dot(lam_f.dot(J_free_minv.dot(tau0)))
        # N_cᵀ τ_f = τ_f − J_cᵀ Λ_c J_c M⁻¹ τ_f
        return tau_f - Jc.T.dot(lam_c.dot(X.T.dot(tau_f))) + tau_c
