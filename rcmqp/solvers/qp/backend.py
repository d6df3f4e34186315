"""The common part of the QP backends: the stages of a step (:mod:`~rcmqp.solvers.qp.stages`) on one
solver adapter, bounded by a :class:`~rcmqp.solvers.qp.budget.Budget`; the fallback and the status."""

from __future__ import annotations

from abc import abstractmethod
from contextlib import suppress
from dataclasses import replace

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.qp import QP
from rcmqp.limits.joint_limits import JointLimits, chosen
from rcmqp.limits.step import fallback_torque
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, Capabilities
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp.budget import Allowance, Budget
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings, violation
from rcmqp.solvers.qp.stages import Outcome, Stage, StickyChoice, plan, walk

CLIP_TOLERANCE = 1e-9
"""Clipping into the torque box by more than this [N m] counts as a clipped step."""


class QPBackend(Backend):
    """The step QP (:mod:`rcmqp.solvers.qp.formulation`) on one solver adapter: limits (default the stack's, else
    the robot's), :class:`QPSettings` or keyword overrides of them, feas_tol (the scaled tolerance within which
    an answer must keep its stage's constraints)."""

    name = "qp"
    capabilities = Capabilities(inequality_rows=True, limits=True)
    default_iterations: int | None = 200
    """The adapter's work cap per stage where the budget gives none (None: the solver's own)."""

    def __init__(
        self, limits: JointLimits | None = None, settings: QPSettings | None = None,
        feas_tol: float = 1e-6, **options,
    ) -> None:
        QPSettings.check_tolerance(feas_tol, "QP backend")
        self.settings = QPSettings.resolve(settings, options, self.name)
        budget = self.settings.budget  # the adapter's default cap where it gives none
        self.budget: Budget = replace(budget, iterations=budget.iterations or self.default_iterations)
        self.limits = limits
        self.feas_tol = feas_tol
        self.form: QPFormulation | None = None
        self.outcome = Outcome()
        self.sticky = StickyChoice(self.settings.sticky)
        self._closed_form = ClosedForm()
        self._closed_form_ok = True
        self._step_ends: float | None = None
        self._setup_ok = True
        self.reset()  # no previous command, warm start, solver objects (self.solvers), counters
        if limits is not None:
            self.form = QPFormulation(limits, self.settings)

    # ---- Backend API ------------------------------------------------------------------------
    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self.settings.check_period(stack.dt, self.name)
        limits = chosen(self.limits, stack, robot)
        if self.form is None or self.form.limits is not limits:  # not the limits of an earlier bind
            self.form = QPFormulation(limits, self.settings)
        self.form.bind(robot.n)
        try:  # the fallback's torque, where the closed form can solve the stack
            self._closed_form.bind(robot, stack)
            self._closed_form_ok = not stack.has_bounds
        except InvalidInputError:
            self._closed_form_ok = False
        self.reset()

    def reset(self) -> None:
        """Forget the previous command (the next rate bound starts from zero, or is off with
        ``rate_from_zero=False``), the warm start, the solver objects, the sticky choice and the counters."""
        n = 0 if self.form is None else self.form.n
        self.command_prev: np.ndarray | None = np.zeros(n) if self.settings.rate_from_zero and n else None
        self.raw_torque: np.ndarray | None = None
        self.warm_start: np.ndarray | None = None
        """The last accepted solution x (for adapters that warm start), or None."""
        self.solvers: dict = {}  # the adapter's persistent solver objects (per stage, or stage and layout)
        self.status = "none"
        self.sticky.reset()
        self.clipped_steps = 0

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """As :meth:`Backend.step`; a deadline counts from here (the model and stack evaluation included)."""
        self._step_ends = self.budget.start()
        try:
            return super().step(terms, stack, q, dq, t)
        finally:
            self._step_ends = None

    def solve(self, problem: Problem) -> np.ndarray:
        if self.form is None:
            raise InvalidInputError(f"{self.name}: no limits; pass limits= or use it in a Controller")
        form = self.form
        step_ends = self.budget.start() if self._step_ends is None else self._step_ends
        pattern = form.pattern
        qp = form.build(problem, self.command_prev)
        if form.pattern != pattern:
            self.warm_start, self.solvers = None, {}
            try:  # a solver that cannot even be built fails every stage (the fallback), never the step
                self._setup(qp)
                self._setup_ok = True
            except Exception:
                self._setup_ok = False
        levels = len(form.pattern)
        stages = plan(self.settings.mode, levels, self.settings.hard_first)
        self.outcome = outcome = walk(stages, lambda stage, held, last: self._attempt(step_ends, stage, held, last),
                                      form.level_violation, self._nearly_met, self.sticky)
        if outcome.x is None:
            tau = self._fallback(problem)
            self.raw_torque = None
            status = "fallback:time" if outcome.out_of_time else "fallback:solver"
        else:
            x = outcome.x
            self.warm_start = x
            self.raw_torque = x[:form.n].copy()
            tau = form.clip_torque(self.raw_torque)
            if np.max(np.abs(tau - self.raw_torque)) > CLIP_TOLERANCE:
                self.clipped_steps += 1
            names = [] if outcome.stage.exact == levels else form.relaxed_tasks(x, self.feas_tol)
            status = "relaxed:" + "+".join(names) if names else "solved"
            if form.joint_rows_widened:
                status += "+joint_braking"
        self.status = status
        self.command_prev = tau - problem.g
        return tau

    @property
    def stage_log(self) -> list[tuple[str, bool]]:
        """The stages tried on the last step, in order, and whether each gave an accepted answer."""
        return [(name, reason == "solved") for name, reason in self.outcome.log if reason != "skipped"]

    # ---- stages -----------------------------------------------------------------------------
    def _attempt(self, step_ends: float, stage: Stage, held: dict, last: bool) -> tuple[np.ndarray | None, str]:
        """One stage: (x, "solved") if the adapter's answer keeps the stage's constraints, else (None, reason)."""
        if not self._setup_ok:
            return None, "error"
        allowance = self.budget.allowance(step_ends, last)
        if allowance is None:
            return None, "time"
        form = self.form
        qp = form.stage(stage.name, {i: np.zeros(form.level_rows[i].size) if v is None else v for i, v in held.items()})
        try:  # any solver failure is a failed stage, never a crash
            x, reason = self._solve_qp(qp, allowance)
        except Exception:
            return None, "error"
        if x is None:
            return None, reason
        finite = x.shape == qp.g.shape and bool(np.all(np.isfinite(x)))
        return (x, "solved") if finite and violation(qp, x) <= self.feas_tol else (None, "inaccurate")

    def _nearly_met(self, x: np.ndarray, levels: int) -> bool:
        """Whether the first ``levels`` levels' row violations in x are all within √feas_tol (scaled)."""
        form, tol = self.form, np.sqrt(self.feas_tol)
        return all(bool(np.all(np.abs(form.level_violation(x, i)) <= tol * form.qp.scale[form.level_rows[i]]))
                   for i in range(levels))

    def _fallback(self, problem: Problem) -> np.ndarray:
        """The closed-form torque (else the previous command's) made to keep the joint rows and the
        torque box (:func:`~rcmqp.limits.step.fallback_torque`)."""
        form = self.form
        tau = None
        if self._closed_form_ok:
            with suppress(Exception):
                tau = self._closed_form.solve(problem)
        if tau is None or not np.all(np.isfinite(tau)):
            tau = np.array(problem.g if self.command_prev is None else self.command_prev + problem.g, dtype=float)
            if not np.all(np.isfinite(tau)):
                tau = np.zeros(form.n)
        kept = fallback_torque(NUMPY, form.state, tau, form.step_limits)
        return form.clip_torque(kept if np.all(np.isfinite(kept)) else tau)

    # ---- adapter hooks ----------------------------------------------------------------------
    def _setup(self, qp: QP) -> None:
        """Called when the QP's row pattern is first known (or changes); build persistent objects."""

    @abstractmethod
    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        """Solve ``qp`` (its stage: ``qp.stage``) within ``allowance``: (x, "solved") or (None, a reason:
        "infeasible", "iterations", "time", "failed")."""
