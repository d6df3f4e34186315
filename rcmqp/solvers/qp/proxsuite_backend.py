"""proxsuite dense QP kept across control steps (one object per stage, updated and warm started)."""

from __future__ import annotations

import numpy as np
import proxsuite

from rcmqp.formulation.qp import QP
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance

_PROXQP = proxsuite.proxqp

RELAXED_EPS = 1e-7
"""Absolute tolerance [1] of the relaxed stage (relative 1e-9), where 1e-9 stalls (docs/backends.md)."""

RELAXED_PRIMAL_INF = 1e-9
"""Primal infeasibility tolerance of the relaxed stage (feasible by construction; the default 1e-4
declared it infeasible after warm starts)."""


class ProxsuiteBackend(QPBackend):
    """One ``proxsuite.proxqp.dense.QP`` per stage, kept for the run (rebuilt after a failure): eps_abs, eps_rel
    tolerances, max_iter outer iterations, mu_eq; ``warm=False``: no warm start (docs/backends.md, "Adapters")."""

    name = "qp-proxsuite"
    default_iterations = 630

    def __init__(self, eps_abs: float = 1e-9, eps_rel: float = 1e-12, max_iter: int = 30, mu_eq: float = 1e-7,
                 feas_tol: float | None = None, warm: bool = True, **options) -> None:
        super().__init__(feas_tol=feas_tol if feas_tol is not None else max(1e-6, 100 * eps_abs), **options)
        self.eps_abs, self.eps_rel, self.mu_eq, self.warm = eps_abs, eps_rel, mu_eq, warm
        total = self.budget.iterations
        self.max_iter = max(1, min(max_iter, total // 2))
        self.max_iter_in = max(1, total // self.max_iter - 1)
        self.iterations = 0
        self.last_status = None
        self._initialized: set[str] = set()

    def _new_qp(self, qp: QP):
        """A fresh proxsuite object for ``qp``'s stage with this backend's settings."""
        solver = _PROXQP.dense.QP(qp.H.shape[0], qp.A.shape[0], qp.C.shape[0], True)
        st = solver.settings
        relaxed = qp.stage == "relaxed"
        st.eps_abs = max(self.eps_abs, RELAXED_EPS) if relaxed else self.eps_abs
        st.eps_rel = max(self.eps_rel, 1e-9) if relaxed else self.eps_rel
        st.max_iter, st.max_iter_in = self.max_iter, self.max_iter_in
        st.check_duality_gap = True  # warm starts otherwise report "solved" on wrong active sets
        st.eps_duality_gap_abs = st.eps_abs
        st.eps_duality_gap_rel = 1e-9 if relaxed else 1e-10  # a purely absolute gap is out of reach
        if relaxed:
            st.eps_primal_inf = RELAXED_PRIMAL_INF
        st.initial_guess = _PROXQP.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS  # first solve
        st.verbose = False
        self.solvers[qp.stage] = solver
        self._initialized.discard(qp.stage)
        return solver

    def _init(self, solver, qp: QP) -> None:
        solver.init(qp.H, qp.g, qp.A, qp.b, qp.C, qp.l, qp.u, qp.lb, qp.ub, mu_eq=self.mu_eq)
        self._initialized.add(qp.stage)

    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        stage = qp.stage
        solver = self.solvers.get(stage) or self._new_qp(qp)  # a new one after a reset
        if stage not in self._initialized:
            self._init(solver, qp)
        else:
            solver.update(H=qp.H, g=qp.g, A=qp.A, b=qp.b, C=qp.C, l=qp.l, u=qp.u, l_box=qp.lb, u_box=qp.ub)
        solver.solve()
        info, spent = solver.results.info, 0
        warm = solver.settings.initial_guess == _PROXQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        if warm and info.status == _PROXQP.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE and info.iter_ext < self.max_iter:
            spent, outer = int(info.iter), int(info.iter_ext)  # a warm "infeasible" is not proven: one cold retry
            solver = self._new_qp(qp)
            solver.settings.max_iter = self.max_iter - outer  # in the outer iterations left
            self._init(solver, qp)
            solver.solve()
            solver.settings.max_iter = self.max_iter
            info = solver.results.info
        self.iterations, self.last_status = spent + int(info.iter), info.status
        if info.status != _PROXQP.QPSolverOutput.PROXQP_SOLVED:
            self._new_qp(qp)  # poisoned state: rebuild this stage's object, keep the others
            reached = info.status == _PROXQP.QPSolverOutput.PROXQP_MAX_ITER_REACHED
            return None, "iterations" if reached else "infeasible"
        if self.warm:
            solver.settings.initial_guess = _PROXQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        return np.array(solver.results.x), "solved"
