"""proxsuite dense QP kept across control steps (init once, update + warm-started solve)."""

from __future__ import annotations

import numpy as np
import proxsuite

from rcmqp.limits import JointLimits
from rcmqp.solvers.qp_backend import QPBackend
from rcmqp.solvers.qp_problem import QPFormulation, QPSettings

_PROXQP = proxsuite.proxqp


class ProxsuiteBackend(QPBackend):
    """One ``proxsuite.proxqp.dense.QP`` object for the whole run.

    eps_abs, eps_rel: tolerances on the residuals (proxsuite's unscaled ∞-norms; the relative part
    matters because the slack weights put 1e5-1e7 into g, so a purely absolute 1e-9 dual residual
    is at machine precision and is reached only by luck); max_iter caps the
    iterations of every solve (an infeasible step must not run for milliseconds: SOLVERS.md);
    mu_eq is passed to ``init`` (setting ``default_mu_eq`` has no effect); ``check_duality_gap``
    stays on because warm starts otherwise report "solved" on wrong active sets (gap tolerance
    eps_abs absolute + 1e-10 relative). The first solve of an object starts from the
    equality-constrained guess, later ones warm start from the previous result; after a failed
    solve, and always for the relaxed (fallback) stage, the object is rebuilt, since its internal
    state then stalls even feasible problems; :meth:`reset` rebuilds it too.
    """

    name = "qp-proxsuite"

    def __init__(
        self,
        limits: JointLimits | None = None,
        settings: QPSettings | None = None,
        eps_abs: float = 1e-9,
        eps_rel: float = 1e-12,
        max_iter: int = 100,
        mu_eq: float = 1e-7,
        feas_tol: float | None = None,
        **options,
    ) -> None:
        super().__init__(limits, settings, feas_tol if feas_tol is not None else max(1e-6, 100 * eps_abs), **options)
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel
        self.max_iter = max_iter
        self.mu_eq = mu_eq
        self.qp = None
        self.iterations = 0
        self._initialized = False
        self._failed = False

    def _setup(self, form: QPFormulation) -> None:
        qp = _PROXQP.dense.QP(form.nx, form.m, form.n, True)
        st = qp.settings
        st.eps_abs = self.eps_abs
        st.eps_rel = self.eps_rel
        st.max_iter = self.max_iter
        st.max_iter_in = min(self.max_iter, 50)
        st.check_duality_gap = True
        st.eps_duality_gap_abs = self.eps_abs
        st.eps_duality_gap_rel = 1e-10  # a purely absolute gap is unreachable with the 1e7 slack weights
        st.initial_guess = _PROXQP.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS  # first solve
        st.verbose = False
        self.qp = qp
        self._initialized = False
        self._failed = False

    def reset(self) -> None:
        """Also forget proxsuite's own warm start: the next solve uses a fresh object."""
        super().reset()
        if self.qp is not None and self.form is not None:
            self._setup(self.form)

    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
        if self._failed or form.stage == "relaxed":
            # the relaxed stage always starts cold: it follows a failed or rejected solve.
            # after a failed solve the object's state (penalties, warm start, preconditioner) is
            # poisoned: an always-feasible relaxed problem then hits the iteration cap. A fresh
            # object solves it in tens of iterations.
            self._setup(form)
        qp = self.qp
        if not self._initialized:
            qp.init(form.H, form.g, form.A, form.b, form.C, form.l, form.u, form.lb, form.ub, mu_eq=self.mu_eq)
            self._initialized = True
        else:
            qp.update(
                H=form.H, g=form.g, A=form.A, b=form.b, C=form.C, l=form.l, u=form.u, l_box=form.lb, u_box=form.ub
            )
        qp.solve()
        qp.settings.initial_guess = _PROXQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        info = qp.results.info
        self.iterations = int(info.iter)
        self._failed = info.status != _PROXQP.QPSolverOutput.PROXQP_SOLVED
        if self._failed:
            return None
        return np.array(qp.results.x)
