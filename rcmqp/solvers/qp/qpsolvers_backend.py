"""Any QP solver installed for qpsolvers, selected by name (a new problem per call)."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import qpsolvers
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.qp.backend import DAQP_TIME_BUDGET, QPBackend, SolveTimeModel
from rcmqp.solvers.qp.data import BIG
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

TIGHT_SETTINGS: dict[str, dict] = {
    "daqp": {},
    "quadprog": {},
    # proxqp through qpsolvers (one-shot dense.solve) takes no inner-iteration cap: max_iter bounds
    # the outer iterations only; the persistent "proxsuite" backend bounds both
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 30, "check_duality_gap": True},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000, "polishing": True, "verbose": False},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200, "verbose": False},
}
"""Per-solver settings used by default: tight tolerances (the exact active-set solvers need none)
and capped iterations. Keyword ``solver_options`` override them."""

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
"""Solvers given the stage's share of the step's time budget as their ``time_limit`` [s]. osqp 1.1
rejects ``time_limit=0`` (an ``OSQPException``, it does not mean "off") and daqp reads 0 as "off":
without a budget the setting is left out."""

ITERATION_CAP = {"piqp": "iter", "proxqp": "iter_ext"}
"""Solvers without a time limit whose ``max_iter`` is set per stage from the stage's share of the
budget and the measured time per iteration (the value: the ``info`` field counting what
``max_iter`` caps; proxqp's one-shot solve caps outer iterations only)."""


OVERHEAD_WINDOW, OVERHEAD_RANK = 32, 2
"""The overhead a time limit leaves room for is the OVERHEAD_RANK-th largest of the last
OVERHEAD_WINDOW calls' (about their 97th percentile): one call the OS preempted does not take the
next stages' time, an overhead that recurs (clarabel's setup on some problems) does."""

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
    """``qpsolvers.solve_problem`` with ``solver`` (daqp, quadprog, osqp, piqp, clarabel, proxqp, ...).

    qpsolvers builds a new solver problem per call (no warm start): a reference backend and for
    breadth, not the fastest 1 kHz path. Its input arrays, though, are allocated once per
    constraint pattern (a few per run: one per stage) and refilled in place each call; only the
    sparse solvers convert to CSC per call. Rows and bounds at ±BIG (unbounded) are left out.
    """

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
        if solver == "daqp":
            self.default_time_budget = DAQP_TIME_BUDGET
        super().__init__(limits, settings, feas_tol, **options)
        self.solver = solver
        self.name = f"qp-{solver}"
        self.solver_options = {**TIGHT_SETTINGS.get(solver, {}), **(solver_options or {})}
        self._stage_options = {stage: {**self.solver_options, **override, **(solver_options or {})}
                               for stage, override in STAGE_SETTINGS.get(solver, {}).items()}
        self.bounded_solve = solver in TIME_LIMIT or solver in ITERATION_CAP
        self._max_iter = self.solver_options.get("max_iter")
        self._solve_time = SolveTimeModel()
        self._overheads = deque([0.0] * OVERHEAD_WINDOW, maxlen=OVERHEAD_WINDOW)
        self._overhead = 0.0
        """Time [s] of a solver call outside its own time limit (:meth:`_note_overhead`)."""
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

    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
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
        timed = self.solver in TIME_LIMIT
        if timed and self.solve_time_limit <= self._overhead:
            self.timed_out = True  # building the solver's problem alone would take the stage's time
            self._note_overhead(0.0, 0.0)  # a skipped stage took none: skips end within the window
            return None
        start, cpu_start = time.perf_counter(), time.thread_time()
        if self.solver in SPARSE_SOLVERS:
            G = None if lay.G is None else sp.csc_matrix(lay.G)
            problem = qpsolvers.Problem(sp.csc_matrix(form.H), form.g, G, lay.h, sp.csc_matrix(lay.A), lay.b,
                                        lay.lb, lay.ub)
        options = self._stage_options.get(form.stage, self.solver_options)
        capped = self._limit_solve(options)
        solution = qpsolvers.solve_problem(problem, solver=self.solver, **options)
        if timed:
            self._note_overhead(time.perf_counter() - start, solution.solve_time, options.get("time_limit"))
        if self.solver in ITERATION_CAP:
            done = getattr(solution.extras.get("info"), ITERATION_CAP[self.solver], 0)
            self._solve_time.add(int(done), time.thread_time() - cpu_start)
        if not solution.found or solution.x is None:
            # cut by the budget: by the iteration cap it set, or at the time limit it gave
            out_of_time = self.solver in TIME_LIMIT and time.perf_counter() - start >= 0.9 * self.solve_time_limit
            self.timed_out = self.timed_out or capped or out_of_time
            return None
        return np.asarray(solution.x, dtype=float)

    def _note_overhead(self, call_time: float, solver_time: float | None, time_limit: float | None = None) -> None:
        """Track the part of a call [s] its time limit does not control, as a high rank of the
        recent calls' (see ``OVERHEAD_RANK``): building the solver's problem (for clarabel
        0.2-0.6 ms) and, where the solver ran past ``time_limit`` (it checks its clock once per
        iteration), the overshoot."""
        if solver_time is not None:
            controlled = solver_time if time_limit is None else min(solver_time, time_limit)
            self._overheads.append(call_time - controlled)
            self._overhead = sorted(self._overheads)[-OVERHEAD_RANK]

    def _limit_solve(self, options: dict) -> bool:
        """Set the solver's time limit or iteration cap in ``options`` from :attr:`solve_time_limit`;
        True if the budget (not the configured ``max_iter``) sets the iteration cap."""
        limit = self.solve_time_limit
        if self.solver in TIME_LIMIT:
            if np.isfinite(limit):
                options["time_limit"] = max(limit - self._overhead, 1e-6)
            else:
                options.pop("time_limit", None)
        elif self.solver in ITERATION_CAP and self._max_iter is not None:
            cap = int(min(self._solve_time.iterations(limit), self._max_iter))
            options["max_iter"] = max(1, cap)
            return cap < self._max_iter
        return False
