"""Any QP solver installed for qpsolvers, selected by name (a new problem per call)."""

from __future__ import annotations

import numpy as np
import qpsolvers
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits import JointLimits
from rcmqp.solvers.qp_backend import QPBackend
from rcmqp.solvers.qp_problem import BIG, QPFormulation, QPSettings

TIGHT_SETTINGS: dict[str, dict] = {
    "daqp": {},
    "quadprog": {},
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 1000, "check_duality_gap": True},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000, "polishing": True, "verbose": False},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200, "verbose": False},
}
"""Per-solver settings used by default: tight tolerances (the exact active-set solvers need none)
and capped iterations. Keyword ``solver_options`` override them."""

HARD_FIRST = ("osqp",)
"""Solvers run with ``hard_first=True`` by default (ADMM converges badly with the L1 slack weights)."""

BOX_AS_ROWS = ("quadprog", "clarabel", "cvxopt", "ecos", "scs")
"""Solvers without native bounds: their finite bounds are passed as inequality rows."""

SPARSE_SOLVERS = ("osqp", "clarabel", "scs", "highs", "gurobi", "mosek", "ecos", "cvxopt")


def installed_solvers() -> list[str]:
    """Names of the QP solvers qpsolvers finds installed."""
    return sorted(qpsolvers.available_solvers)


class QpsolversBackend(QPBackend):
    """``qpsolvers.solve_problem`` with ``solver`` (daqp, quadprog, osqp, piqp, clarabel, proxqp, ...).

    Every call builds a new solver problem (no warm start): a reference backend and for breadth,
    not the fastest 1 kHz path. Joint-limit rows whose bounds are disabled are left out.
    """

    def __init__(
        self,
        solver: str = "daqp",
        limits: JointLimits | None = None,
        settings: QPSettings | None = None,
        solver_options: dict | None = None,
        feas_tol: float = 1e-6,
        **options,
    ) -> None:
        if solver not in qpsolvers.available_solvers:
            raise InvalidInputError(
                f"qpsolvers solver {solver!r} is not installed; available: {', '.join(installed_solvers())}"
            )
        if solver in HARD_FIRST and settings is None:
            options.setdefault("hard_first", True)
        super().__init__(limits, settings, feas_tol, **options)
        self.solver = solver
        self.name = f"qp-{solver}"
        self._eye = np.eye(0)
        self.solver_options = {**TIGHT_SETTINGS.get(solver, {}), **(solver_options or {})}

    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
        # Fixed variables (lb == ub: hard task rows) become equalities and "unbounded" (±BIG)
        # bounds are left out: quadprog reports degenerate pairs x ≤ 0, −x ≤ 0 as inconsistent.
        fixed = form.lb == form.ub
        eye = self._eye if self._eye.shape[0] == form.nx else np.eye(form.nx)
        self._eye = eye
        A = np.vstack([form.A, eye[fixed]])
        b = np.concatenate([form.b, form.lb[fixed]])
        lb = np.where(fixed | (form.lb <= -BIG), -np.inf, form.lb)
        ub = np.where(fixed | (form.ub >= BIG), np.inf, form.ub)
        G_rows, h_rows = [], []
        if form.joint_rows_active:
            lo_ok, hi_ok = form.l > -BIG, form.u < BIG
            G_rows += [form.C[hi_ok], -form.C[lo_ok]]
            h_rows += [form.u[hi_ok], -form.l[lo_ok]]
        if self.solver in BOX_AS_ROWS:
            hi_ok, lo_ok = np.isfinite(ub), np.isfinite(lb)
            G_rows += [eye[hi_ok], -eye[lo_ok]]
            h_rows += [ub[hi_ok], -lb[lo_ok]]
            lb = ub = None
        G = np.vstack(G_rows) if G_rows else None
        h = np.concatenate(h_rows) if h_rows else None
        P = form.H
        if self.solver in SPARSE_SOLVERS:
            P, A = sp.csc_matrix(P), sp.csc_matrix(A)
            G = None if G is None else sp.csc_matrix(G)
        problem = qpsolvers.Problem(P, form.g, G, h, A, b, lb, ub)
        solution = qpsolvers.solve_problem(problem, solver=self.solver, **self.solver_options)
        if not solution.found or solution.x is None:
            return None
        return np.asarray(solution.x, dtype=float)
