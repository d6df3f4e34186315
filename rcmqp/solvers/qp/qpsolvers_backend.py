"""Any QP solver installed for qpsolvers, selected by name (a new problem per call)."""

from __future__ import annotations

import numpy as np
import qpsolvers
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.qp import QP
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance
from rcmqp.solvers.qp.formulation import inequality_form

TIGHT_SETTINGS: dict[str, dict] = {
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "check_duality_gap": True},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "verbose": False},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "verbose": False},
}
"""Per-solver settings used by default: tight tolerances (the exact active-set solvers need none).
Keyword ``solver_options`` override them."""

ITERATION_OPTION = {"daqp": ("iter_limit", 200), "proxqp": ("max_iter", 30), "osqp": ("max_iter", 20000),
                    "piqp": ("max_iter", 200), "clarabel": ("max_iter", 200)}
"""Per solver, the option the work cap sets and its default cap (proxqp's one-shot solve caps outer
iterations only: the persistent "proxsuite" backend bounds the total)."""

STAGE_SETTINGS: dict[str, dict[str, dict]] = {
    "proxqp": {"relaxed": {"eps_abs": 1e-7, "eps_rel": 1e-9, "eps_duality_gap_abs": 1e-7, "eps_duality_gap_rel": 1e-9}},
}
"""Per-solver and stage overrides of the settings: proxqp's relaxed stage at 1e-7 (as the persistent
proxsuite backend's, see :data:`~rcmqp.solvers.qp.proxsuite_backend.RELAXED_EPS`)."""

HARD_FIRST = ("osqp",)
"""Solvers run with ``hard_first=True`` by default (ADMM converges badly with the L1 slack weights)."""

BOX_AS_ROWS = ("quadprog", "clarabel", "cvxopt", "ecos", "scs")
"""Solvers without native bounds: their finite bounds are passed as inequality rows."""

TIME_LIMIT = ("osqp", "clarabel", "daqp")
"""Solvers given a deadline's stage time as their ``time_limit`` [s] (left out without one: osqp
rejects 0, daqp reads it as "off")."""

SPARSE_SOLVERS = ("osqp", "clarabel", "scs", "highs", "gurobi", "mosek", "ecos", "cvxopt")


def installed_solvers() -> list[str]:
    """Names of the QP solvers qpsolvers finds installed."""
    return sorted(qpsolvers.available_solvers)


class QpsolversBackend(QPBackend):
    """``qpsolvers.solve_problem`` with ``solver`` (daqp, quadprog, osqp, piqp, clarabel, proxqp, ...): a new
    solver problem per call, rows and bounds at ±BIG left out (docs/backends.md, "Adapters")."""

    def __init__(self, solver: str = "daqp", solver_options: dict | None = None, **options) -> None:
        if solver not in qpsolvers.available_solvers:
            raise InvalidInputError(
                f"qpsolvers solver {solver!r} is not installed; available: {', '.join(installed_solvers())}"
            )
        if solver in HARD_FIRST and options.get("settings") is None:
            options.setdefault("hard_first", True)
        cap, self.default_iterations = ITERATION_OPTION.get(solver, (None, None))
        super().__init__(**options)
        self.solver = solver
        self.name = f"qp-{solver}"
        budget_options = {cap: self.budget.iterations} if cap else {}
        self.solver_options = {**TIGHT_SETTINGS.get(solver, {}), **budget_options, **(solver_options or {})}
        self._stage_options = {stage: {**self.solver_options, **override, **(solver_options or {})}
                               for stage, override in STAGE_SETTINGS.get(solver, {}).items()}

    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        box_rows = self.solver in BOX_AS_ROWS
        A, b, G, h, lb, ub = inequality_form(qp, box_rows)
        lb, ub = (None, None) if box_rows else (lb, ub)
        G, h = (G, h) if h.size else (None, None)
        H = qp.H
        if self.solver in SPARSE_SOLVERS:
            H, A, G = sp.csc_matrix(H), sp.csc_matrix(A), None if G is None else sp.csc_matrix(G)
        problem = qpsolvers.Problem(H, qp.g, G, h, A, b, lb, ub)
        options = self._stage_options.get(qp.stage, self.solver_options)
        if self.solver in TIME_LIMIT and np.isfinite(allowance.seconds):
            options = {**options, "time_limit": max(allowance.seconds, 1e-6)}
        solution = qpsolvers.solve_problem(problem, solver=self.solver, **options)
        if not solution.found or solution.x is None:
            return None, "time" if allowance.expired() else "failed"
        return np.asarray(solution.x, dtype=float), "solved"
