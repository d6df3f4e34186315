"""Any QP solver installed for qpsolvers, selected by name (a new problem per call)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qpsolvers
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.step import BIG
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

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


@dataclass
class _Layout:
    """Preallocated qpsolvers arrays of one constraint pattern (which variables are fixed, which
    bounds and rows are finite); the values are refilled in place per call."""

    problem: qpsolvers.Problem
    A: np.ndarray
    b: np.ndarray
    fixed: np.ndarray
    lb: np.ndarray | None
    ub: np.ndarray | None
    lb_off: np.ndarray
    ub_off: np.ndarray
    G: np.ndarray | None
    h: np.ndarray | None
    row_hi: np.ndarray
    row_lo: np.ndarray
    box_hi: np.ndarray
    box_lo: np.ndarray


class QpsolversBackend(QPBackend):
    """``qpsolvers.solve_problem`` with ``solver`` (daqp, quadprog, osqp, piqp, clarabel, proxqp, ...): a new
    solver problem per call (a reference, not the 1 kHz path), its arrays allocated once per constraint
    pattern; rows and bounds at ±BIG are left out (docs/backends.md, "Adapters")."""

    def __init__(
        self,
        solver: str = "daqp",
        limits=None,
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
        self.default_iterations = ITERATION_OPTION.get(solver, (None, None))[1]
        super().__init__(limits, settings, feas_tol, **options)
        self.solver = solver
        self.name = f"qp-{solver}"
        cap = ITERATION_OPTION[solver][0] if solver in ITERATION_OPTION else None
        budget_options = {cap: self.budget.iterations} if cap else {}
        self.solver_options = {**TIGHT_SETTINGS.get(solver, {}), **budget_options, **(solver_options or {})}
        self._stage_options = {stage: {**self.solver_options, **override, **(solver_options or {})}
                               for stage, override in STAGE_SETTINGS.get(solver, {}).items()}
        self._layouts: dict[bytes, _Layout] = {}
        self._masks = np.zeros(0, dtype=bool)

    def _setup(self, form: QPFormulation) -> None:
        self._layouts = {}
        self._masks = np.zeros(3 * form.nx + 2 * form.C.shape[0], dtype=bool)

    def _layout(self, form: QPFormulation) -> _Layout:
        """The layout of the configured stage (built on first use of its pattern)."""
        nx, n = form.nx, form.C.shape[0]
        masks = self._masks
        if masks.shape[0] != 3 * nx + 2 * n:
            self._setup(form)
            masks = self._masks
        fixed, lo_inf, hi_inf = masks[:nx], masks[nx : 2 * nx], masks[2 * nx : 3 * nx]
        row_lo_ok, row_hi_ok = masks[3 * nx : 3 * nx + n], masks[3 * nx + n :]
        np.equal(form.lb, form.ub, out=fixed)
        np.less_equal(form.lb, -BIG, out=lo_inf)
        np.greater_equal(form.ub, BIG, out=hi_inf)
        np.greater(form.l, -BIG, out=row_lo_ok)
        np.less(form.u, BIG, out=row_hi_ok)
        key = masks.tobytes()
        layout = self._layouts.get(key)
        if layout is None:
            layout = self._new_layout(form, masks.copy())
            self._layouts[key] = layout
        return layout

    def _new_layout(self, form: QPFormulation, masks: np.ndarray) -> _Layout:
        nx, n, m = form.nx, form.C.shape[0], form.m_eq
        fixed = np.flatnonzero(masks[:nx])
        lb_off = np.flatnonzero(masks[:nx] | masks[nx : 2 * nx])  # fixed (an equality) or unbounded
        ub_off = np.flatnonzero(masks[:nx] | masks[2 * nx : 3 * nx])
        row_lo = np.flatnonzero(masks[3 * nx : 3 * nx + n])
        row_hi = np.flatnonzero(masks[3 * nx + n :])
        eye = np.eye(nx)
        A = np.zeros((m + fixed.size, nx))
        A[m:] = eye[fixed]
        b = np.zeros(m + fixed.size)
        box_rows = self.solver in BOX_AS_ROWS
        box_hi = np.setdiff1d(np.arange(nx), ub_off) if box_rows else np.zeros(0, dtype=int)
        box_lo = np.setdiff1d(np.arange(nx), lb_off) if box_rows else np.zeros(0, dtype=int)
        k = row_hi.size + row_lo.size
        n_ineq = k + box_hi.size + box_lo.size
        G = h = None
        if n_ineq:
            G = np.zeros((n_ineq, nx))
            G[k : k + box_hi.size] = eye[box_hi]
            G[k + box_hi.size :] = -eye[box_lo]
            h = np.zeros(n_ineq)
        lb = ub = None
        if not box_rows:
            lb, ub = np.zeros(nx), np.zeros(nx)
        problem = qpsolvers.Problem(form.H, form.g, G, h, A, b, lb, ub)
        return _Layout(problem, A, b, fixed, lb, ub, lb_off, ub_off, G, h, row_hi, row_lo, box_hi, box_lo)

    def _solve_qp(self, form: QPFormulation, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        # Fixed variables (lb == ub: hard task rows) become equalities and "unbounded" (±BIG)
        # bounds are left out: quadprog reports degenerate pairs x ≤ 0, −x ≤ 0 as inconsistent.
        lay = self._layout(form)
        m = form.m_eq
        lay.A[:m] = form.A
        lay.b[:m] = form.b
        lay.b[m:] = form.lb[lay.fixed]
        if lay.lb is not None:
            lay.lb[:] = form.lb
            lay.ub[:] = form.ub
            lay.lb[lay.lb_off] = -np.inf
            lay.ub[lay.ub_off] = np.inf
        if lay.G is not None:
            i = lay.row_hi.size
            j = i + lay.row_lo.size
            k = j + lay.box_hi.size
            lay.G[:i] = form.C[lay.row_hi]
            np.negative(form.C[lay.row_lo], out=lay.G[i:j])
            lay.h[:i] = form.u[lay.row_hi]
            lay.h[i:j] = -form.l[lay.row_lo]
            lay.h[j:k] = form.ub[lay.box_hi]
            lay.h[k:] = -form.lb[lay.box_lo]
        problem = lay.problem
        if self.solver in SPARSE_SOLVERS:
            G = None if lay.G is None else sp.csc_matrix(lay.G)
            problem = qpsolvers.Problem(sp.csc_matrix(form.H), form.g, G, lay.h, sp.csc_matrix(lay.A), lay.b,
                                        lay.lb, lay.ub)
        options = self._stage_options.get(form.stage, self.solver_options)
        if self.solver in TIME_LIMIT and np.isfinite(allowance.seconds):
            options = {**options, "time_limit": max(allowance.seconds, 1e-6)}
        solution = qpsolvers.solve_problem(problem, solver=self.solver, **options)
        if not solution.found or solution.x is None:
            return None, "time" if allowance.expired() else "failed"
        return np.asarray(solution.x, dtype=float), "solved"
