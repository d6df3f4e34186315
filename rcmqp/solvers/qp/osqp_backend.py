"""osqp kept across control steps: one solver object per stage, set up once on the QP's fixed
sparsity pattern and updated in place."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from rcmqp.limits.step import BIG
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings, csc_structure, hessian_structure

SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "verbose": False}
"""Default osqp settings: tight tolerances with polishing (at its default 1e-3 osqp was off by up
to 0.07 N m with a bound active); ``max_iter`` comes from the budget."""

RELAXED_SETTINGS = {"eps_abs": 1e-8, "eps_rel": 1e-8}
"""The relaxed stage's tolerances: on fuzzed states osqp reached 1e-9 within 20,000 iterations on
half of the relaxed stages, 1e-8 on 4 of 5 (where the answer is then accepted, it is checked
like every other solver's)."""

_STATUS = osqp.SolverStatus
_SOLVED = int(_STATUS.OSQP_SOLVED)
_REASONS = {int(_STATUS.OSQP_TIME_LIMIT_REACHED): "time", int(_STATUS.OSQP_MAX_ITER_REACHED): "iterations",
            int(_STATUS.OSQP_PRIMAL_INFEASIBLE): "infeasible"}


class _Pattern:
    """The CSC patterns of P (the upper triangle of H) and of the stacked constraints [A; C; I],
    and where their changing entries are in the formulation's dense arrays."""

    def __init__(self, form: QPFormulation) -> None:
        n, nx, m_eq = form.n, form.nx, form.m_eq
        rows = np.vstack([form.A, form.C]) != 0.0  # the constant slack entries of the task rows
        rows[:, :n] = True  # J M⁻¹ and M⁻¹ change every step
        m = rows.shape[0]
        self.P, self.p_index = csc_structure(hessian_structure(form))  # p_index: into H's flat memory
        self.A, flat = csc_structure(np.vstack([rows, np.eye(nx, dtype=bool)]))
        r = flat // nx  # each stored entry's row in [A; C; I]
        in_a, in_c = r < m_eq, (r >= m_eq) & (r < m)
        self.a_slots, self.a_index = np.flatnonzero(in_a), flat[in_a]  # entries from A
        self.c_slots, self.c_index = np.flatnonzero(in_c), flat[in_c] - m_eq * nx  # from C
        # the identity rows' entries stay 1


class OsqpBackend(QPBackend):
    """One ``osqp.OSQP`` object per stage, set up on its first solve, then updated in place and warm
    started; the work cap is its ``max_iter``, a deadline its ``time_limit``. ``hard_first`` by
    default (ADMM converges badly with the large L1 weights). ``solver_options`` override :data:`SETTINGS`."""

    name = "qp-osqp"
    default_iterations = 20000

    def __init__(self, limits=None, settings: QPSettings | None = None, solver_options: dict | None = None,
                 feas_tol: float = 1e-6, **options) -> None:
        if settings is None:
            options.setdefault("hard_first", True)
        super().__init__(limits, settings, feas_tol, **options)
        self.solver_options = {**SETTINGS, "max_iter": self.budget.iterations, **(solver_options or {})}
        self._pattern: _Pattern | None = None

    def _setup(self, form: QPFormulation) -> None:
        self._pattern = _Pattern(form)
        m = form.m_eq + form.C.shape[0]
        self._l = np.zeros(m + form.nx)
        self._u = np.zeros(m + form.nx)
        self._a_values = np.ones(self._pattern.A.nnz)
        self._zeros_x, self._zeros_y = np.zeros(form.nx), np.zeros(m + form.nx)

    def _solve_qp(self, form: QPFormulation, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        pattern = self._pattern
        m_eq, m = form.m_eq, form.m_eq + form.C.shape[0]
        l, u = self._l, self._u
        l[:m_eq], u[:m_eq] = form.b, form.b
        l[m_eq:m], u[m_eq:m] = form.l, form.u
        l[m:], u[m:] = form.lb, form.ub
        l[l <= -BIG], u[u >= BIG] = -np.inf, np.inf
        p_values = form.H.reshape(-1)[pattern.p_index]
        a_values = self._a_values
        a_values[pattern.a_slots] = form.A.reshape(-1)[pattern.a_index]
        a_values[pattern.c_slots] = form.C.reshape(-1)[pattern.c_index]
        solver = self.solvers.get(form.stage)
        if solver is None:
            solver = self.solvers[form.stage] = osqp.OSQP()
            options = {**self.solver_options, **(RELAXED_SETTINGS if form.stage == "relaxed" else {})}
            solver.setup(P=self._with(pattern.P, p_values), q=form.g, A=self._with(pattern.A, a_values), l=l, u=u,
                         **options)
        else:
            solver.update(q=form.g, l=l, u=u, Px=p_values, Ax=a_values)
        if np.isfinite(allowance.seconds):
            solver.update_settings(time_limit=max(allowance.seconds, 1e-6))  # osqp rejects 0
        result = solver.solve(raise_error=False)
        status = result.info.status_val
        self.last_status = result.info.status
        if status != _SOLVED:
            solver.warm_start(x=self._zeros_x, y=self._zeros_y)  # a failed iterate is no start for the next step
            return None, _REASONS.get(status, "failed")
        return np.array(result.x), "solved"

    @staticmethod
    def _with(pattern: sp.csc_matrix, values: np.ndarray) -> sp.csc_matrix:
        out = pattern.copy()
        out.data = values.copy()
        return out
