"""osqp kept across control steps: one solver object per stage, set up once on the QP's fixed
sparsity pattern and updated in place."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from rcmqp.formulation.qp import QP
from rcmqp.limits.step import BIG
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance
from rcmqp.solvers.qp.formulation import csc_structure, hessian_structure

SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "verbose": False}
"""Default osqp settings: tight tolerances with polishing (at its default 1e-3 osqp was off by up
to 0.07 N m with a bound active); ``max_iter`` comes from the budget."""

RELAXED_SETTINGS = {"eps_abs": 1e-8, "eps_rel": 1e-8}
"""The relaxed stage's tolerances (1e-9 is often out of reach there; docs/backends.md)."""

_STATUS = osqp.SolverStatus
_SOLVED = int(_STATUS.OSQP_SOLVED)
_REASONS = {int(_STATUS.OSQP_TIME_LIMIT_REACHED): "time", int(_STATUS.OSQP_MAX_ITER_REACHED): "iterations",
            int(_STATUS.OSQP_PRIMAL_INFEASIBLE): "infeasible"}


class OsqpBackend(QPBackend):
    """One ``osqp.OSQP`` object per stage, built on first use, updated in place and warm started; the work cap is its
    ``max_iter``, a deadline its ``time_limit``, ``hard_first`` on; ``solver_options`` override :data:`SETTINGS`."""

    name = "qp-osqp"
    default_iterations = 20000

    def __init__(self, solver_options: dict | None = None, **options) -> None:
        if options.get("settings") is None:
            options.setdefault("hard_first", True)
        super().__init__(**options)
        self.solver_options = {**SETTINGS, "max_iter": self.budget.iterations, **(solver_options or {})}

    def _setup(self, qp: QP) -> None:
        n, m, nx = qp.n, qp.A.shape[0] + qp.C.shape[0], qp.H.shape[0]
        self._eye = np.eye(nx)
        rows = np.vstack([qp.A, qp.C, self._eye]) != 0.0  # [A; C; I]: the constant slack and identity entries
        rows[:m, :n] = True  # J M⁻¹ and M⁻¹ change every step
        self._P, self._p_index = csc_structure(hessian_structure(qp))  # indices into H's flat memory
        self._A, self._a_index = csc_structure(rows)
        self._l, self._u = np.zeros(m + nx), np.zeros(m + nx)
        self._zeros_x, self._zeros_y = np.zeros(nx), np.zeros(m + nx)

    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        l, u = self._l, self._u
        np.concatenate([qp.b, qp.l, qp.lb], out=l)
        np.concatenate([qp.b, qp.u, qp.ub], out=u)
        l[l <= -BIG], u[u >= BIG] = -np.inf, np.inf
        p_values = qp.H.reshape(-1)[self._p_index]
        a_values = np.vstack([qp.A, qp.C, self._eye]).reshape(-1)[self._a_index]
        solver = self.solvers.get(qp.stage)
        if solver is None:
            solver = self.solvers[qp.stage] = osqp.OSQP()
            options = {**self.solver_options, **(RELAXED_SETTINGS if qp.stage == "relaxed" else {})}
            P = sp.csc_matrix((p_values, self._P.indices, self._P.indptr), shape=self._P.shape)
            A = sp.csc_matrix((a_values, self._A.indices, self._A.indptr), shape=self._A.shape)
            solver.setup(P=P, q=qp.g, A=A, l=l, u=u, **options)
        else:
            solver.update(q=qp.g, l=l, u=u, Px=p_values, Ax=a_values)
        if np.isfinite(allowance.seconds):
            solver.update_settings(time_limit=max(allowance.seconds, 1e-6))  # osqp rejects 0
        result = solver.solve(raise_error=False)
        status = result.info.status_val
        self.last_status = result.info.status
        if status != _SOLVED:
            solver.warm_start(x=self._zeros_x, y=self._zeros_y)  # a failed iterate is no start for the next step
            return None, _REASONS.get(status, "failed")
        return np.array(result.x), "solved"
