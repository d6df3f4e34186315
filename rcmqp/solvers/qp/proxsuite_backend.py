"""proxsuite dense QP kept across control steps (init once per stage, update + warm-started solve)."""

from __future__ import annotations

import time

import numpy as np
import proxsuite

from rcmqp.solvers.qp.backend import STAGE_TIME_DECAY, QPBackend, SolveTimeModel
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

_PROXQP = proxsuite.proxqp

STAGE_MAX_ITER = {"hard": 30, "fixed": 30}
"""Default per-stage caps on the outer iterations overriding ``max_iter``. proxsuite has no native
time limit and declares an infeasible QP only after many iterations (it usually runs into the cap), so
the stage that is expected to fail (the all-hard QP, tried first with ``hard_first`` or in cascade
mode) gets a low cap: a feasible hard QP warm-started from the previous step took at most 16
iterations on the spiral (measured), and a hard QP cut by the cap is not lost, the next stage
returns the same torque by the exact penalty."""

BUDGET_INNER_ITER = 1
"""Inner iterations per outer one when the step's time budget, not ``iteration_budget``, sets the
total K; then ``max_iter`` = K // (inner + 1), since proxsuite counts up to outer x (inner + 1)
iterations. Warm-started solves in a running loop need up to ~8 outer iterations of 1-2 inner ones
(tightened spiral): with 8 inner per outer the outer cap (K // 9, ~6) cut them and the weighted
stage failed on most steps (tip error 13 mm instead of 0.5 mm); 1 keeps them. Cold starts on fuzzed
relaxed stages: 110 x 1 solved 175 of 180 and 36 x 3 177 with the right answer; 2 inner per outer
reported "solved" with torques 0.2 N m off the optimum."""

RELAXED_EPS = 1e-7
"""Absolute tolerance [1] of the relaxed stage (residuals and duality gap; relative 1e-9): at 1e-9
proxsuite stalled on half of the fuzzed relaxed stages it solves at 1e-7, whose torques are within
1e-5 N m of an exact solver's."""

RELAXED_PRIMAL_INF = 1e-9
"""proxsuite's primal infeasibility tolerance in the relaxed stage (default 1e-4): that stage always
has a solution, and at 1e-4 warm-started solves declared it infeasible after 1-5 iterations."""

ITERATION_BUDGET = 600
"""Total iterations one proxsuite solve may run. Its caps multiply (``max_iter`` outer iterations,
each with up to ``max_iter_in`` inner ones: 100 × 50 ran 1,364 iterations, 13 ms, in one solve), so
``max_iter_in`` is set to ``ITERATION_BUDGET // max_iter`` (at least 1). 30 × 20 (the default): with
30 × 10 the relaxed stage of a step with the torque box at 0.3 of the FR3's sometimes stopped
unconverged at 187 iterations (and the step fell back), 30 × 20 converged on every run tried."""


class ProxsuiteBackend(QPBackend):
    """One ``proxsuite.proxqp.dense.QP`` object per stage, kept for the whole run.

    eps_abs, eps_rel: tolerances on the residuals (proxsuite's unscaled ∞-norms; the relative part
    matters because the slack weights put 1e5-1e7 into g, so a purely absolute 1e-9 dual residual
    is at machine precision and is reached only by luck); max_iter caps the iterations of every
    solve and ``stage_max_iter`` (default :data:`STAGE_MAX_ITER`) per stage, and the product of
    outer and inner caps stays within ``iteration_budget`` (:data:`ITERATION_BUDGET`): an infeasible
    step must not run for milliseconds; where the step's time budget leaves fewer iterations (at
    the measured time per iteration) the caps come from it (:meth:`_cap_iterations`), since
    proxsuite has no time limit of its own. The relaxed stage runs at :data:`RELAXED_EPS`. mu_eq is
    passed to ``init`` (setting ``default_mu_eq`` has no effect); ``check_duality_gap`` stays on
    because warm starts otherwise report "solved" on wrong active sets (gap tolerance eps_abs
    absolute + 1e-10 relative).

    Each stage (hard, weighted, relaxed, ...) has its own object, so each warm starts from its own
    previous result (consecutive infeasible steps warm start the weighted or relaxed stage from the
    previous step's answer) and a failing stage does not disturb the others. The first solve of an
    object starts from the equality-constrained guess; after a failed solve that object is rebuilt,
    since its internal state (penalties, warm start) then stalls even feasible problems.
    ``warm=False`` starts every solve from the equality-constrained guess. :meth:`reset` drops all
    objects.
    """

    name = "qp-proxsuite"
    bounded_solve = True

    def __init__(
        self,
        limits=None,
        settings: QPSettings | None = None,
        eps_abs: float = 1e-9,
        eps_rel: float = 1e-12,
        max_iter: int = 30,
        iteration_budget: int = ITERATION_BUDGET,
        mu_eq: float = 1e-7,
        feas_tol: float | None = None,
        stage_max_iter: dict[str, int] | None = None,
        warm: bool = True,
        **options,
    ) -> None:
        super().__init__(limits, settings, feas_tol if feas_tol is not None else max(1e-6, 100 * eps_abs), **options)
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel
        self.max_iter = max_iter
        self.iteration_budget = iteration_budget
        self.max_step_iterations = 0
        self.stage_max_iter = {**STAGE_MAX_ITER, **(stage_max_iter or {})}
        self.mu_eq = mu_eq
        self.warm = warm
        self.qp = None
        self.iterations = 0
        self.last_status = None
        self._qps: dict[str, object] = {}
        self._initialized: set[str] = set()
        self._caps: dict[str, tuple[int, int]] = {}
        self._solve_time = SolveTimeModel()
        self._update_time = 0.0

    def _new_qp(self, form: QPFormulation, stage: str):
        """A fresh proxsuite object for ``stage`` with this backend's settings."""
        qp = _PROXQP.dense.QP(form.nx, form.m_eq, form.C.shape[0], True)
        st = qp.settings
        max_iter = min(self.max_iter, self.stage_max_iter.get(stage, self.max_iter))
        relaxed = stage == "relaxed"
        st.eps_abs = max(self.eps_abs, RELAXED_EPS) if relaxed else self.eps_abs
        st.eps_rel = max(self.eps_rel, 1e-9) if relaxed else self.eps_rel
        st.max_iter = max_iter
        st.max_iter_in = max(1, self.iteration_budget // max_iter)  # the caps multiply: bound the product
        st.check_duality_gap = True
        st.eps_duality_gap_abs = st.eps_abs
        # a purely absolute gap is unreachable with the 1e7 slack weights
        st.eps_duality_gap_rel = 1e-9 if relaxed else 1e-10
        if relaxed:  # feasible by construction: an infeasibility claim is numerical (seen after warm starts)
            st.eps_primal_inf = RELAXED_PRIMAL_INF
        self._caps[stage] = (st.max_iter, st.max_iter_in)
        st.initial_guess = _PROXQP.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS  # first solve
        st.verbose = False
        self._qps[stage] = qp
        self._initialized.discard(stage)
        return qp

    def _setup(self, form: QPFormulation) -> None:
        self._qps = {}
        self._initialized = set()
        self.qp = None

    def reset(self) -> None:
        """Also forget proxsuite's own warm starts: the next solves use fresh objects."""
        super().reset()
        if self.form is not None and self._qps:
            self._setup(self.form)

    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
        stage = form.stage
        qp = self._qps.get(stage)
        if qp is None:
            qp = self._new_qp(form, stage)
        self.qp = qp
        start = time.thread_time()
        if stage not in self._initialized:
            qp.init(form.H, form.g, form.A, form.b, form.C, form.l, form.u, form.lb, form.ub, mu_eq=self.mu_eq)
            self._initialized.add(stage)
        else:
            qp.update(
                H=form.H, g=form.g, A=form.A, b=form.b, C=form.C, l=form.l, u=form.u, l_box=form.lb, u_box=form.ub
            )
        solve_start = time.thread_time()
        self._update_time = max(STAGE_TIME_DECAY * self._update_time, solve_start - start)
        capped = self._cap_iterations(qp, stage)
        qp.solve()
        info = qp.results.info
        self.iterations = int(info.iter)
        self._solve_time.add(self.iterations, time.thread_time() - solve_start)
        self.max_step_iterations = self.iterations if not self.stage_log else self.max_step_iterations + self.iterations
        self.last_status = info.status
        if info.status != _PROXQP.QPSolverOutput.PROXQP_SOLVED:
            cut = capped and info.status == _PROXQP.QPSolverOutput.PROXQP_MAX_ITER_REACHED
            self.timed_out = self.timed_out or cut
            self._new_qp(form, stage)  # poisoned state: rebuild this stage's object, keep the others
            return None
        if self.warm:
            qp.settings.initial_guess = _PROXQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        return np.array(qp.results.x)

    def _cap_iterations(self, qp, stage: str) -> bool:
        """Outer and inner iteration caps of this solve: the stage's own, or, where the time the
        stage may use (:attr:`solve_time_limit`, less the measured update time) holds fewer
        iterations (:class:`~rcmqp.solvers.qp.backend.SolveTimeModel` of the recent solves), that
        total as :data:`BUDGET_INNER_ITER` inner ones per outer one (outer x (inner + 1), what
        proxsuite may count, stays within it). True if the budget set the caps."""
        outer, inner = self._caps[stage]
        total = self._solve_time.iterations(self.solve_time_limit - self._update_time)
        capped = total < outer * inner
        if capped:
            inner = min(inner, BUDGET_INNER_ITER)
            outer = max(1, int(total) // (inner + 1))
        qp.settings.max_iter, qp.settings.max_iter_in = outer, inner
        return capped
