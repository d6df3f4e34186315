"""The paper's constraint-consistent projected law (the P-approach), as written in MATH.md."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.problem import Problem
from rcmqp.solvers.base import Backend


class ClosedForm(Backend):
    """τ = N_cᵀ τ_f + τ_c with τ_c = J_cᵀ Λ_c (a_c − b_c + J_c M⁻¹ h),
    f_f = Λ_f (a_t − J̇q̇ − J M⁻¹ (τ_c − h)), τ_f = Jᵀ f_f + N̄ τ_0.

    Uses the identity M_f⁻¹ P = N_c M⁻¹, so M_f is never formed or inverted.
    """

    name = "closed-form"

    def bind(self, robot, stack) -> None:
        if any(getattr(t, "residual", "2d") == "3d" for t in stack.levels[0]):
            raise InvalidInputError("closed form: the constraint must have full row rank; use residual='2d'")

    def solve(self, problem: Problem) -> np.ndarray:
        constraint = problem.levels[0]
        Jc, Minv, h = constraint.jacobian, problem.Minv, problem.h
        lam_c = problem.constraint_inertia
        X = Minv @ Jc.T  # M⁻¹ J_cᵀ
        tau_c = Jc.T @ (lam_c @ (constraint.target + X.T @ h))
        if len(problem.levels) == 1:
            tau_f = problem.tau0
        else:
            task = problem.levels[1]
            J = task.jacobian
            J_free_minv = J @ problem.free_inverse_inertia  # J N_c M⁻¹
            lam_f = np.linalg.inv(task.inertia_inv)  # Λ_f = (J N_c M⁻¹ Jᵀ)⁻¹
            f_f = lam_f @ (task.target - J @ (Minv @ (tau_c - h)))
            tau0 = problem.tau0
            tau_f = J.T @ f_f + tau0 - J.T @ (lam_f @ (J_free_minv @ tau0))
        # N_cᵀ τ_f = τ_f − J_cᵀ Λ_c J_c M⁻¹ τ_f
        return tau_f - Jc.T @ (lam_c @ (X.T @ tau_f)) + tau_c
