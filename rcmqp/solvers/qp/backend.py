"""Common logic of the QP backends: stages, priority modes, fallbacks and the per-step status.

An adapter (one small file per solver) only implements :meth:`QPBackend._setup` and
:meth:`QPBackend._solve_qp` on the standard form of :class:`~rcmqp.solvers.qp.formulation.QPFormulation`.

Per step (``status`` after :meth:`QPBackend.solve`):

- "solved": every task row of every level met.
- "relaxed:<tasks>": the tasks named ('+'-joined, by priority) were relaxed because the limits made
  the stack infeasible; the tasks not named are met. In weighted mode level 1 is relaxed only in
  the last stage ("relaxed": every level soft); in cascade mode each level minimised its own
  violation with the levels above held.
- "+joint_braking" is appended where the joint rows had to open towards the braking torque (the
  torque box could not deliver the braking they asked for, see
  :func:`~rcmqp.solvers.qp.data.compatible_acceleration_bounds`).
- "fallback:<reason>": no stage gave an accepted answer (reason "time" when the step's time budget
  was spent, else "solver"): the closed-form torque moved towards the braking torque until it
  keeps the joint rows and the torque box (:func:`~rcmqp.solvers.qp.data.fallback_torque`), so the
  joint limits hold on these steps too.

Bounded time (``QPSettings.time_budget``, wall time per step, counted from the start of
:meth:`QPBackend.step`, so the model and stack evaluation included; each adapter has a default): the
last :data:`FINISH_SHARE` of the budget is kept for the fallback and the end of the step. A stage
before the relaxed one may use :data:`STAGE_SHARE` of what is left, the relaxed stage all of it;
the adapter hands that to its solver as a native time limit or as an iteration cap from the
measured time per iteration (adapters with ``bounded_solve``). A stage starts only if that time
covers what it needs: for a bounded solver :data:`MIN_STAGE_SHARE` of the budget, else the longest
recent stage (a decaying maximum of its CPU time: a wait for the CPU on a loaded machine says
nothing about the next solve). Otherwise the step ends in the fallback ("fallback:time"). So a
step overruns its budget only where a solver without a limit of its own runs longer than it
recently did. Every solver exception becomes a failed stage (and, if none is left, the fallback).

Sticky stage choice (``QPSettings.sticky``, on by default): the all-hard QP of the cascade or of
``hard_first`` is skipped on the steps after it failed, until a later stage finds the hard problem
feasible again (the weighted stage's or the cascade's violations are all near zero, within
√feas_tol scaled: in the cascade the hard stage is then tried in the same step, with
``hard_first`` on the next). Likewise the weighted stage (level 1 hard) is skipped on the steps
after it failed (not for time: a stage the budget cut stays first): the relaxed stage runs first,
and where its level-1 rows come out nearly met the weighted stage runs first again, from that same
step on (its answer is used where it has one). A skipped stage is tried again at the latest every
:data:`STICKY_RETRY` steps. A run of bad steps then costs one stage per step, not two.

The solver's own torque is kept in :attr:`QPBackend.raw_torque` (before any clipping); the returned
torque is that one clipped into the step's torque box (it moves by at most the solver tolerance:
``clipped_steps`` counts the steps where clipping changed it by more than 1e-9 N m).
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Sequence

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.limits.base import Limit
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, Capabilities
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp import data
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

STAGE_TIME_DECAY = 0.95
"""Decay per stage of the longest recent stage time (CPU), below which a further stage is not started."""

STAGE_TIME_GROWTH = 2.0
"""Most the longest-recent-stage estimate grows by in one stage: a single slow stage (a CPU hiccup
on a shared machine: 1.8 ms once in ~1,200 qpoases stages that otherwise took < 0.4 ms) no longer
keeps the next stages of a solver without a limit of its own from starting for tens of steps."""

FINISH_SHARE = 0.1
"""Share of the step's time budget kept for what follows the last stage (the fallback: ~40 µs)."""

STAGE_SHARE = 0.5
"""Share of what is left of the budget that a stage before the relaxed one may use (the relaxed
stage, which always has a solution, gets the rest)."""

DAQP_TIME_BUDGET = 1e-3
"""Default per-step time budget [s] of the daqp backends (an exact active-set solver, 10-100 µs per
stage); the others get :attr:`QPBackend.default_time_budget`."""

STICKY_RETRY = 20
"""A stage skipped after it failed (sticky stage choice) is tried again every this many steps, so
that a solver whose other stages never show it feasible again (osqp's weighted answers meet the
rows only to ~1e-5) is not kept from it for the rest of a run."""

MIN_STAGE_SHARE = 0.05
"""A bounded solver's stage starts only with at least this share of the budget to use."""

CLIP_TOLERANCE = 1e-9
"""Clipping into the torque box by more than this [N m] counts as a clipped step."""


class SolveTimeModel:
    """A solver's time per solve [s] as fixed + per_iteration × iterations, fitted to its recent
    solves (exponentially forgetting least squares), to turn a time limit into an iteration cap.

    Until ``min_samples`` solves were seen, ``prior`` [s] per iteration (and no fixed part) is
    assumed; the fit is used with the safety factor ``margin``.
    """

    def __init__(self, prior: float = 2e-5, forget: float = 0.98, margin: float = 1.5, min_samples: int = 5) -> None:
        self.prior, self.forget, self.margin, self.min_samples = prior, forget, margin, min_samples
        self._sums = np.zeros(5)  # Σw, Σw k, Σw k², Σw t, Σw k t
        self._samples = 0
        self.fixed, self.per_iteration = 0.0, prior

    def add(self, iterations: int, seconds: float) -> None:
        """Record one solve and refit."""
        k = float(iterations)
        self._sums *= self.forget
        self._sums += (1.0, k, k * k, seconds, k * seconds)
        self._samples += 1
        w, sk, skk, st, skt = self._sums
        det = w * skk - sk * sk
        if self._samples < self.min_samples:
            return
        if det <= 1e-9 * w * skk:  # all solves took the same number of iterations
            self.fixed, self.per_iteration = 0.0, st / max(sk, 1e-12) if sk > 0 else self.prior
            return
        slope = (w * skt - sk * st) / det
        if slope <= 0.0:
            self.fixed, self.per_iteration = 0.0, st / max(sk, 1e-12)
            return
        self.per_iteration, self.fixed = slope, max((st - slope * sk) / w, 0.0)

    def iterations(self, seconds: float) -> float:
        """How many iterations fit into ``seconds`` (≥ 0; inf for an infinite time)."""
        if not np.isfinite(seconds):
            return float("inf")
        return max(0.0, (seconds - self.margin * self.fixed) / (self.margin * self.per_iteration))


class QPBackend(Backend):
    """A backend solving the step QP of :mod:`rcmqp.solvers.qp.formulation`.

    limits: limit objects (:mod:`rcmqp.limits`) or a :class:`JointLimits` (all four kinds); default:
    the stack's ``limits`` if it has any, else all four of the robot's (at :meth:`bind`). settings or
    keyword overrides of :class:`QPSettings` (mode, dt, ...); feas_tol: scaled tolerance with which
    a solver's answer must satisfy the stage's constraints to be accepted.
    """

    name = "qp"
    capabilities = Capabilities(levels=None, inequality_rows=True, limits=True)
    bounded_solve = False
    """True if :meth:`_solve_qp` keeps its solver within :attr:`solve_time_limit`."""
    default_time_budget = 2e-3
    """The step's time budget [s] unless ``time_budget`` is given."""

    def __init__(
        self, limits: Sequence[Limit] | JointLimits | None = None, settings: QPSettings | None = None,
        feas_tol: float = 1e-6, **options,
    ) -> None:
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        if settings is None:
            options.setdefault("time_budget", self.default_time_budget)
        try:
            self.settings = settings or QPSettings(**options)
        except TypeError as err:
            raise InvalidInputError(f"{self.name}: unknown QP option ({err}); see QPSettings") from None
        self.limits = limits
        self.feas_tol = feas_tol
        self.form: QPFormulation | None = None
        self.command_prev: np.ndarray | None = None
        self.raw_torque: np.ndarray | None = None
        self.clipped_steps = 0
        self.status = "none"
        self.stage_log: list[tuple[str, bool]] = []
        self._closed_form = ClosedForm()
        self._closed_form_ok = True
        self._x_prev: np.ndarray | None = None
        self._deadline = float("inf")
        self._step_start: float | None = None
        self.solve_time_limit = float("inf")
        self.timed_out = False
        self._hard_infeasible = False
        self._weighted_infeasible = self._weighted_skipped = False
        self._skipped: dict[str, int] = {}
        self._setup_ok = True
        self._stage_time = 0.0
        if limits is not None:
            self.form = QPFormulation(limits, self.settings)

    # ---- Backend API ------------------------------------------------------------------------
    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        if self.form is None:
            limits = self.limits
            if limits is None:
                limits = stack.limits if getattr(stack, "limits", None) else robot.limits
            self.form = QPFormulation(limits, self.settings)
        self.form.bind(robot.n)
        self._n = robot.n
        try:
            self._closed_form.bind(robot, stack)
        except InvalidInputError:
            self._closed_form_ok = False
        self._closed_form_ok = self._closed_form_ok and not stack.has_bounds
        self.reset()

    def reset(self) -> None:
        """Forget the previous command (the next rate bound starts from zero, or is off with
        ``rate_from_zero=False``), the warm start, the sticky choice and the counters."""
        n = getattr(self, "_n", None)
        self.command_prev = np.zeros(n) if self.settings.rate_from_zero and n else None
        self._x_prev = None
        self.status = "none"
        self._hard_infeasible = False
        self._weighted_infeasible = self._weighted_skipped = False
        self._skipped = {}
        self.clipped_steps = 0
        self.raw_torque = None

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """As :meth:`Backend.step`, with the time budget counted from here (the evaluation of the
        model and the stack is part of the step)."""
        self._step_start = time.perf_counter()
        try:
            return super().step(terms, stack, q, dq, t)
        finally:
            self._step_start = None

    def solve(self, problem: Problem) -> np.ndarray:
        if self.form is None:
            raise InvalidInputError(f"{self.name}: no limits; pass limits= or use it in a Controller")
        form = self.form
        budget = self.settings.time_budget
        start = time.perf_counter() if self._step_start is None else self._step_start
        self._deadline = start + (1.0 - FINISH_SHARE) * budget if budget > 0 else float("inf")
        self.timed_out = False
        nx_before = form.nx
        form.build(problem, self.command_prev)
        if form.nx != nx_before:
            self._x_prev = None
            try:  # a solver that cannot even be built fails every stage (the fallback), never the step
                self._setup(form)
                self._setup_ok = True
            except Exception:
                self._setup_ok = False
        self.stage_log = []
        x, relaxed = self._primary(form)
        if x is None:
            x = self._relaxed(form)
            relaxed = None
        if x is None:
            tau = self._fallback(problem)
            self.raw_torque = None
            status = "fallback:time" if self.timed_out else "fallback:solver"
        else:
            self._x_prev = x
            self.raw_torque = x[form.tau].copy()
            tau = form.clip_torque(self.raw_torque)
            if np.max(np.abs(tau - self.raw_torque)) > CLIP_TOLERANCE:
                self.clipped_steps += 1
            names = form.relaxed_tasks(x, self.feas_tol) if relaxed is None else relaxed
            status = "relaxed:" + "+".join(names) if names else "solved"
            if form.joint_rows_widened:
                status += "+joint_braking"
        self.status = status
        self.command_prev = tau - problem.g
        return tau

    # ---- stages -----------------------------------------------------------------------------
    def remaining_time(self) -> float:
        """Wall time left for the stages of this step [s] (inf without a budget, ≥ 0)."""
        return max(0.0, self._deadline - time.perf_counter())

    def _try(self, form: QPFormulation, stage: str, fixed: dict | None = None) -> np.ndarray | None:
        start, cpu_start = time.perf_counter(), time.thread_time()
        left = self._deadline - start
        self.solve_time_limit = allowed = left if stage == "relaxed" else STAGE_SHARE * left
        need = MIN_STAGE_SHARE * self.settings.time_budget if self.bounded_solve else self._stage_time
        if allowed < need or not self._setup_ok:
            # not enough of the budget left for this solve (or no solver): go to the cheap fallback
            self.timed_out = self._setup_ok
            self.stage_log.append((stage, False))
            return None
        form.configure(stage, fixed)
        try:  # any solver failure is a failed stage, never a crash
            x = self._solve_qp(form)
        except Exception:
            x = None
        # the longest recent stage [s] in CPU time of this thread (a wait for the CPU on a loaded
        # machine says nothing about the next solve), decaying so that one outlier is forgotten and
        # growing at most STAGE_TIME_GROWTH-fold per stage (one hiccup does not block the next stages)
        spent, recent = time.thread_time() - cpu_start, self._stage_time
        grown = min(spent, STAGE_TIME_GROWTH * recent) if recent > 0 else spent
        self._stage_time = max(STAGE_TIME_DECAY * recent, grown)
        ok = form.accept(x, self.feas_tol)
        self.stage_log.append((stage, ok))
        return x if ok else None

    def _skips(self, stage: str, failed: bool) -> bool:
        """Whether a stage that failed on an earlier step is skipped on this one (sticky stage
        choice); every :data:`STICKY_RETRY`-th step it is tried again all the same."""
        if not (self.settings.sticky and failed):
            self._skipped[stage] = 0
            return False
        self._skipped[stage] = (self._skipped.get(stage, 0) + 1) % STICKY_RETRY
        return self._skipped[stage] != 0

    def _try_hard(self, form: QPFormulation) -> np.ndarray | None:
        """The all-hard stage, unless it failed on an earlier step (sticky stage choice)."""
        if self._skips("hard", self._hard_infeasible):
            return None
        x = self._try(form, "hard")
        self._hard_infeasible = x is None
        return x

    def _primary(self, form: QPFormulation) -> tuple[np.ndarray | None, list[str] | None]:
        """The mode's stages before the relaxed one: (x or None, relaxed task names or None = read from x)."""
        if self.settings.mode == "weighted":
            if self.settings.hard_first:
                x = self._try_hard(form)
                if x is not None:
                    return x, []
            self._weighted_skipped = self._skips("weighted", self._weighted_infeasible)
            if self._weighted_skipped:
                return None, None  # the relaxed stage first (see _relaxed)
            x = self._try_weighted(form)
            if x is None:
                self._hard_infeasible = True  # the weighted QP relaxes the hard one: that is infeasible too
                return None, None
            names = form.relaxed_tasks(x, self.feas_tol)
            if all(self._nearly_met(form, i, form.level_violation(x, i)) for i in range(len(form.pattern))):
                self._hard_infeasible = False  # every row (nearly) met: the hard QP is feasible again
            return x, names
        return self._cascade(form)

    def _relaxed(self, form: QPFormulation) -> np.ndarray | None:
        """The relaxed stage; where the weighted stage was skipped (sticky) and the relaxed answer
        nearly meets level 1, then the weighted stage, whose answer is used if it has one."""
        skipped = self.settings.mode == "weighted" and self._weighted_skipped
        x = self._try(form, "relaxed")
        if x is None or not skipped or not self._nearly_met(form, 0, form.level_violation(x, 0)):
            return x
        self._weighted_infeasible = False  # level 1 looks feasible again: weighted first from now on
        x_weighted = self._try_weighted(form)
        return x if x_weighted is None else x_weighted

    def _try_weighted(self, form: QPFormulation) -> np.ndarray | None:
        """The weighted stage; a failure makes it sticky unless the budget cut it (a stage not
        started, or a solver stopped by its time or iteration limit: that says nothing about level 1)."""
        timed_out = self.timed_out
        x = self._try(form, "weighted")
        if x is None and not (self.timed_out and not timed_out):
            self._weighted_infeasible = True
        elif x is not None:
            self._weighted_infeasible = False
        return x

    def _nearly_met(self, form: QPFormulation, level: int, violation: np.ndarray) -> bool:
        """Whether a level's row violations are all within √feas_tol (scaled like the rows)."""
        return bool(np.all(np.abs(violation) <= np.sqrt(self.feas_tol) * form._scale[form.level_slack[level]]))

    def _cascade(self, form: QPFormulation) -> tuple[np.ndarray | None, list[str] | None]:
        """Lexicographic: hard; else level by level, each minimising its violation with the levels
        above held at theirs (level 1 assumed exact first, minimised only if that fails); then all
        levels held with the full posture cost."""
        x = self._try_hard(form)
        if x is not None:
            return x, []
        k = len(form.pattern)
        assumed = k > 1
        fixed = {0: np.zeros(form.level_slack[0].size)} if assumed else {}
        best, i = None, (1 if assumed else 0)
        while i < k:
            x = self._try(form, f"level:{i}", fixed)
            if x is None:
                if assumed:  # level 1 cannot be held exactly: minimise its violation first
                    assumed, fixed, i = False, {}, 0
                    continue
                break
            assumed = False
            fixed[i] = form.level_violation(x, i).copy()
            best, i = x, i + 1
        if best is None:
            self._hard_infeasible = True
            return None, None
        near = all(self._nearly_met(form, j, v) for j, v in fixed.items())
        if len(fixed) == k and near and self._hard_infeasible:
            # the hard stage was skipped and every level is nearly met: try it now (the quadratic
            # level costs never give exactly zero violation)
            x_hard = self._try(form, "hard")
            self._hard_infeasible = x_hard is None
            if x_hard is not None:
                return x_hard, []
        if len(fixed) == k:
            x_fixed = self._try(form, "fixed", fixed)
            if x_fixed is not None:
                best = x_fixed
        return best, None

    def _fallback(self, problem: Problem) -> np.ndarray:
        """The closed-form torque (else the previous command's) made to keep the joint rows and the
        torque box (:func:`~rcmqp.solvers.qp.data.fallback_torque`)."""
        form = self.form
        tau = None
        if self._closed_form_ok:
            try:
                tau = self._closed_form.solve(problem)
            except Exception:
                tau = None
        if tau is None or not np.all(np.isfinite(tau)):
            tau = np.array(problem.g if self.command_prev is None else self.command_prev + problem.g, dtype=float)
            if not np.all(np.isfinite(tau)):
                tau = np.zeros(form.n)
        kept = data.fallback_torque(NUMPY, form.state, tau, form.step_limits)
        return form.clip_torque(kept if np.all(np.isfinite(kept)) else tau)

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
