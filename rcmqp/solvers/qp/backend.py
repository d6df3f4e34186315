"""Common logic of the QP backends: stages, priority modes, fallbacks and the per-step status.

An adapter (one small file per solver) only implements :meth:`QPBackend._setup` and
:meth:`QPBackend._solve_qp` on the standard form of :class:`~rcmqp.solvers.qp.formulation.QPFormulation`.

Per step (``status`` after :meth:`QPBackend.solve`):

- "solved": the primary problem solved with every task row met (RCM and tip exact).
- "tip_relaxed": RCM held exactly, the tip relaxed because limits made it infeasible.
- "relaxed": the primary problem failed (infeasible, iteration cap, or an answer that fails the
  feasibility check); the relaxed stage (joint-limit rows dropped, RCM and tip soft) solved.
- "fallback": every QP failed, or the step's time budget (``QPSettings.time_budget``) was spent
  before the next stage could start; the closed-form torque clipped into the torque box.

Bounded time: each stage's solver runs with capped iterations (and, where the solver has one, a
native time limit set to what is left of the budget); between stages the elapsed time is checked,
so a step takes at most about the budget plus one capped solve plus the clipped closed form.

Sticky stage choice (``QPSettings.sticky``, on by default): a stage that is tried first only to
find out whether it is feasible (the all-hard QP of the cascade or of ``hard_first``) is skipped
on the steps after it failed, so consecutive infeasible steps pay one solve, not a failing solve
plus the one that succeeds. Skipping loses nothing: the next stage finds out by itself when the
hard problem is feasible again: the weighted stage returns zero tip slack by the exact penalty
(the step reports "solved" and the next step tries the hard stage again); in the cascade, a tip
violation of tip_min below sqrt(feas_tol) (scaled) makes the same step try the hard stage.

Every returned torque is finite and inside the step's torque box (torque ∩ rate bounds): the
output is clipped into it, which moves a solver answer by at most the solver tolerance.
"""

from __future__ import annotations

import time
from abc import abstractmethod

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

STATUSES = ("solved", "tip_relaxed", "relaxed", "fallback")


class QPBackend(Backend):
    """A backend solving the step QP of :mod:`rcmqp.solvers.qp.formulation`.

    limits: the joint limits (default: the robot's, taken in :meth:`bind`); settings or keyword
    overrides of :class:`QPSettings` (mode, dt, brake_acc, ...); feas_tol: scaled tolerance with
    which a solver's answer must satisfy the stage's constraints to be accepted.
    """

    name = "qp"

    def __init__(
        self, limits: JointLimits | None = None, settings: QPSettings | None = None, feas_tol: float = 1e-6, **options
    ) -> None:
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        self.settings = settings or QPSettings(**options)
        self.limits = limits
        self.feas_tol = feas_tol
        self.form: QPFormulation | None = None
        self.tau_prev: np.ndarray | None = None
        self.status = "none"
        self.stage_log: list[tuple[str, bool]] = []
        self._closed_form = ClosedForm()
        self._closed_form_ok = True
        self._x_prev: np.ndarray | None = None
        self._deadline = float("inf")
        self.timed_out = False
        self._hard_infeasible = False
        if limits is not None:
            self.form = QPFormulation(limits, self.settings)

    # ---- Backend API ------------------------------------------------------------------------
    def bind(self, robot, stack) -> None:
        if self.limits is None:
            self.limits = robot.limits
        if self.form is None or self.form.limits is not self.limits:
            self.form = QPFormulation(self.limits, self.settings)
        try:
            self._closed_form.bind(robot, stack)
        except InvalidInputError:
            self._closed_form_ok = False
        self.reset()

    def reset(self) -> None:
        """Forget the previous torque (no rate bound on the next step) and the warm start."""
        self.tau_prev = None
        self._x_prev = None
        self.status = "none"
        self._hard_infeasible = False

    def solve(self, problem: Problem) -> np.ndarray:
        if self.form is None:
            raise InvalidInputError(f"{self.name}: no joint limits; pass limits= or use it in a Controller")
        form = self.form
        budget = self.settings.time_budget
        self._deadline = time.perf_counter() + budget if budget > 0 else float("inf")
        self.timed_out = False
        nx_before = form.nx
        form.build(problem, self.tau_prev)
        if form.nx != nx_before:
            self._setup(form)
            self._x_prev = None
        self.stage_log = []
        x, status = self._primary(form)
        if x is None:
            x = self._try(form, "relaxed")
            status = "relaxed"
        if x is None:
            tau = self._fallback(problem)
            status = "fallback"
        else:
            self._x_prev = x
            tau = form.clip_torque(x[form.tau])
        self.status = status
        self.tau_prev = tau
        return tau

    # ---- stages -----------------------------------------------------------------------------
    def remaining_time(self) -> float:
        """Wall time left of this step's budget [s] (inf without a budget, ≥ 0)."""
        return max(0.0, self._deadline - time.perf_counter())

    def _try(self, form: QPFormulation, stage: str, tip_violation: np.ndarray | None = None) -> np.ndarray | None:
        if self.stage_log and time.perf_counter() > self._deadline:
            # budget spent by the earlier stages: no new solve, go to the cheap fallback
            self.timed_out = True
            self.stage_log.append((stage, False))
            return None
        form.configure(stage, tip_violation)
        try:
            x = self._solve_qp(form)
        except (ValueError, ArithmeticError, RuntimeError):
            x = None
        ok = form.accept(x, self.feas_tol)
        self.stage_log.append((stage, ok))
        return x if ok else None

    def _tip_exact(self, form: QPFormulation, x: np.ndarray) -> bool:
        """True if the tip rows of solution x have no slack (to the scaled feasibility tolerance)."""
        scale = 1.0 + np.abs(form.b[form.m_c :])
        return bool(np.all(np.abs(form.slack(x)[form.m_c :]) <= self.feas_tol * scale))

    def _try_hard(self, form: QPFormulation) -> np.ndarray | None:
        """The all-hard stage, unless it failed on the previous step (sticky stage choice)."""
        if self.settings.sticky and self._hard_infeasible:
            return None
        x = self._try(form, "hard")
        self._hard_infeasible = x is None
        return x

    def _primary(self, form: QPFormulation) -> tuple[np.ndarray | None, str]:
        if self.settings.mode == "weighted":
            if self.settings.hard_first:
                x = self._try_hard(form)
                if x is not None:
                    return x, "solved"
            x = self._try(form, "weighted")
            if x is None:
                self._hard_infeasible = True  # the weighted QP relaxes the hard one: that is infeasible too
                return None, ""
            exact = self._tip_exact(form, x)
            if exact:
                self._hard_infeasible = False
            return x, "solved" if exact else "tip_relaxed"
        x = self._try_hard(form)
        if x is not None:
            return x, "solved"
        x = self._try(form, "tip_min")
        if x is None:
            self._hard_infeasible = True
            return None, ""
        violation = form.slack(x)[form.m_c :].copy()
        near = np.abs(violation) <= np.sqrt(self.feas_tol) * (1.0 + np.abs(form.b[form.m_c :]))
        if self._hard_infeasible and np.all(near):
            # skipped hard stage, tip nearly met: tip_min's quadratic penalty never gives exactly
            # zero slack, so the hard QP is tried now (one extra solve on the way back)
            x_hard = self._try(form, "hard")
            self._hard_infeasible = x_hard is None
            if x_hard is not None:
                return x_hard, "solved"
        x_fixed = self._try(form, "tip_fixed", violation)
        return (x if x_fixed is None else x_fixed), "tip_relaxed"

    def _fallback(self, problem: Problem) -> np.ndarray:
        form = self.form
        tau = None
        if self._closed_form_ok:
            try:
                tau = self._closed_form.solve(problem)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                tau = None
        if tau is None or not np.all(np.isfinite(tau)):
            tau = np.array(problem.g if self.tau_prev is None else self.tau_prev, dtype=float)
            if not np.all(np.isfinite(tau)):
                tau = np.zeros(form.n)
        return form.clip_torque(tau)

    @property
    def warm_start(self) -> np.ndarray | None:
        """The last accepted solution x (for adapters that warm start), or None."""
        return self._x_prev

    # ---- adapter hooks ----------------------------------------------------------------------
    def _setup(self, form: QPFormulation) -> None:
        """Called when the QP dimensions are first known (or change); build persistent objects."""

    @abstractmethod
    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
        """Solve the configured standard-form QP in ``form``; None (or raise) on failure."""
