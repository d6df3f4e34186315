"""clarabel kept across control steps: one solver object per stage and row layout, built once on
the QP's fixed sparsity pattern and updated in place."""

from __future__ import annotations

import clarabel
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.qp import QP
from rcmqp.limits.step import BIG
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance
from rcmqp.solvers.qp.formulation import csc_structure, hessian_structure, inequality_form

SETTINGS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "verbose": False}
"""Default clarabel settings (tight tolerances; ``max_iter`` comes from the budget). Presolve is
always off: it would drop rows, and a solver with dropped rows cannot be updated in place."""

_REASONS = {"CallbackTerminated": "time", "MaxIterations": "iterations", "PrimalInfeasible": "infeasible",
            "AlmostPrimalInfeasible": "infeasible"}


class _Layout:
    """One row layout for clarabel (Ax + s = b) of :func:`inequality_form`'s rows: the equalities in a zero cone,
    the ``≤`` rows in a nonnegative one; the CSC patterns of P (upper H) and A with their entries' places in
    the dense arrays, and the stage's solver (built on first use)."""

    def __init__(self, qp: QP, stacked: np.ndarray, n_eq: int, task_rows: int) -> None:
        n = qp.n
        self.cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(stacked.shape[0] - n_eq)]
        self.P, self.p_index = csc_structure(hessian_structure(qp))
        rows = stacked != 0.0  # the constant slack and bound entries
        rows[: qp.A.shape[0], :n] = True  # J M⁻¹ and M⁻¹ change every step
        rows[n_eq : n_eq + task_rows, :n] = True
        self.A, self.a_index = csc_structure(rows)
        self.solver: clarabel.DefaultSolver | None = None


class ClarabelBackend(QPBackend):
    """One ``clarabel.DefaultSolver`` per stage and row layout, built on first use, then updated in place; the work cap
    is its ``max_iter``, a deadline a termination callback. ``solver_options`` override :data:`SETTINGS`."""

    name = "qp-clarabel"

    def __init__(self, solver_options: dict | None = None, **options) -> None:
        super().__init__(**options)
        self.solver_options = {**SETTINGS, "max_iter": self.budget.iterations, **(solver_options or {})}
        self._settings = clarabel.DefaultSettings()
        for key, value in self.solver_options.items():
            if not hasattr(self._settings, key):
                raise InvalidInputError(f"{self.name}: unknown clarabel setting {key!r} in solver_options")
            setattr(self._settings, key, value)
        self._settings.presolve_enable = False
        self._allowance = Allowance(None)

    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        self._allowance = allowance  # building the data counts
        A_eq, b_eq, G, h, lb, ub = inequality_form(qp, box_rows=True)
        stacked, b = np.vstack([A_eq, G]), np.concatenate([b_eq, h])
        hi, lo = qp.u < BIG, qp.l > -BIG
        key = (qp.stage, *(m.tobytes() for m in (qp.lb == qp.ub, hi, lo, np.isfinite(ub), np.isfinite(lb))))
        layout = self.solvers.get(key)  # a layout with its solver
        if layout is None:
            layout = self.solvers[key] = _Layout(qp, stacked, A_eq.shape[0], int(hi.sum() + lo.sum()))
        p_values = qp.H.reshape(-1)[layout.p_index]
        a_values = stacked.reshape(-1)[layout.a_index]
        if layout.solver is None:
            P, A = layout.P.copy(), layout.A.copy()
            P.data, A.data = p_values, a_values
            layout.solver = clarabel.DefaultSolver(P, qp.g.copy(), A, b, layout.cones, self._settings)
            if self.budget.deadline:
                layout.solver.set_termination_callback(lambda info: self._allowance.expired())
        else:
            layout.solver.update(P=p_values, q=qp.g.copy(), A=a_values, b=b)
        solution = layout.solver.solve()
        status = str(solution.status)
        self.last_status = status
        if status != "Solved":
            return None, _REASONS.get(status, "failed")
        return np.array(solution.x), "solved"
