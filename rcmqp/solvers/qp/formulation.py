"""The step QP in x = [τ; p; m] for any number of priority levels, filled in place per step and
stage (the form and the stages: docs/backends.md)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.limits import default_limits
from rcmqp.limits.base import Limit, LimitState
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.solvers.qp import data
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.qp.data import BIG

MODES = ("weighted", "cascade")

CACHED_STAGES = ("hard", "weighted", "relaxed")
"""Stages whose slack bounds and weights do not depend on the step (see :meth:`QPFormulation.configure`)."""


@dataclass
class QPSettings:
    """Options of the step QP (the table in docs/backends.md): priority mode ("weighted" or "cascade"),
    look-ahead dt [s], slack weights, braking, the stage choice and the :class:`Budget` of a step."""

    mode: str = "weighted"
    dt: float = 1e-3
    level_l1: float = 1e5
    level_l2: float = 1.0
    level_ratio: float = 0.1
    relaxed_l1: float = 1e4
    relaxed_l2: float = 1e2
    cascade_reg: float = 1e-6
    brake_fraction: float = 0.25
    brake_acc: float = 5.0
    brake_acc_min: float = 0.5
    null_space_compensation: bool = True
    hard_first: bool = False
    budget: Budget = field(default_factory=Budget)
    sticky: bool = True
    rate_from_zero: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InvalidInputError(f"QP mode must be one of {MODES}, got {self.mode!r}")
        if not self.dt > 0:
            raise InvalidInputError(f"dt must be positive [s], got {self.dt}")
        if not isinstance(self.budget, Budget):
            raise InvalidInputError(f"budget must be a rcmqp.solvers.qp.budget.Budget, got {self.budget!r}")
        for name in ("level_l1", "relaxed_l1"):
            if not getattr(self, name) >= 0:
                raise InvalidInputError(f"{name} must be non-negative, got {getattr(self, name)}")
        for name in ("level_l2", "relaxed_l2", "cascade_reg", "brake_acc", "brake_acc_min"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("level_ratio", "brake_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise InvalidInputError(f"{name} must be in (0, 1], got {getattr(self, name)}")

    def level_weights(self, i: int) -> tuple[float, float]:
        """(w1, w2) of level i ≥ 1 (0-based) in the weighted stage."""
        f = self.level_ratio ** (i - 1)
        return self.level_l1 * f, self.level_l2 * f


def as_limit_objects(limits: Sequence[Limit] | JointLimits) -> list[Limit]:
    """Limit objects from a :class:`JointLimits` (all four kinds) or a sequence of them."""
    return default_limits(limits) if isinstance(limits, JointLimits) else list(limits)


def hessian_structure(form: QPFormulation) -> np.ndarray:
    """Where H can be non-zero, upper triangle (bool, (nx, nx)): the torque block (M⁻¹ times the
    stage's cost factor) and the diagonal (the slack weights)."""
    n, nx = form.n, form.nx
    mask = np.zeros((nx, nx), dtype=bool)
    mask[:n, :n] = True
    mask[np.arange(nx), np.arange(nx)] = True
    return np.triu(mask)


def csc_structure(mask: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """The CSC matrix with the structure of ``mask`` (values 1), for sparse solvers set up once,
    and per stored entry its index in the flat row-major memory of a dense array of that shape."""
    cols, rows = np.nonzero(mask.T)  # column-major order: CSC's
    return sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=mask.shape), rows * mask.shape[1] + cols


class QPFormulation:
    """Fills one preallocated QP (H, g, A, b, C, l, u, lb, ub) per step and stage.

    Standard form read by every adapter: minimize ½ xᵀHx + gᵀx s.t. A x = b, l ≤ C x ≤ u,
    lb ≤ x ≤ ub. C's first n rows are the joint rows, then the task inequality rows. ``tau``
    slices x's torque part [N m]; :meth:`slack` gives the row violations.
    """

    def __init__(self, limits: Sequence[Limit] | JointLimits, settings: QPSettings | None = None) -> None:
        self.limits = as_limit_objects(limits)
        self.settings = settings or QPSettings()
        self.sorted: data.SortedLimits | None = None
        self.n = 0
        self.pattern: tuple = ()
        self.nx = 0
        self.stage = ""
        self.joint_rows_widened = False
        self.levels: list = []
        self.state: LimitState | None = None
        self.step_limits: data.StepLimits | None = None

    def bind(self, n: int) -> None:
        """Check the limits against a robot with ``n`` joints."""
        self.sorted = data.sort_limits(self.limits, n)
        self.n = n
        self.pattern = ()
        self._limits_fn = data.CompiledStepLimits(self.sorted, n)

    # ---- allocation -------------------------------------------------------------------------
    def allocate(self, pattern: tuple[tuple[int, int], ...]) -> None:
        """Allocate for levels with (equality rows, inequality rows) each, in priority order."""
        n = self.n
        m_eq = sum(e for e, _ in pattern)
        m_in = sum(i for _, i in pattern)
        r = m_eq + m_in
        self.pattern, self.m_eq, self.m_in, self.r = pattern, m_eq, m_in, r
        self.nx = nx = n + 2 * r
        self.H = np.zeros((nx, nx))
        self.g = np.zeros(nx)
        self.A = np.zeros((m_eq, nx))
        self.b = np.zeros(m_eq)
        self.C = np.zeros((n + m_in, nx))
        self.l = np.zeros(n + m_in)
        self.u = np.zeros(n + m_in)
        self.lb = np.zeros(nx)
        self.ub = np.zeros(nx)
        self.tau = slice(0, n)
        self.pos = slice(n, n + r)
        self.neg = slice(n + r, nx)
        eye_eq, eye_in = np.eye(m_eq), np.eye(m_in)
        self.A[:, n : n + m_eq] = -eye_eq
        self.A[:, n + r : n + r + m_eq] = eye_eq
        self.C[n:, n + m_eq : n + r] = -eye_in
        self.C[n:, n + r + m_eq :] = eye_in
        self._diag_p = np.arange(n, n + r)
        self._diag_m = np.arange(n + r, nx)
        self._slack_diagonal = np.arange(n, nx) * (nx + 1)  # H's slack diagonal in its flat (C-order) memory
        self._stage_slack: dict[tuple, tuple] = {}
        # slack indices of each level (its equality rows, then its inequality rows)
        self.level_slack, e0, i0 = [], 0, m_eq
        for e, i in pattern:
            self.level_slack.append(np.concatenate([np.arange(e0, e0 + e), np.arange(i0, i0 + i)]))
            e0, i0 = e0 + e, i0 + i
        self._minv_h = np.zeros(n)
        self._minv_free = np.zeros(n)
        self._zeros = np.zeros(n)
        self._scale = np.ones(r)

    # ---- per-step data ----------------------------------------------------------------------
    def build(self, problem: Problem, command_prev: np.ndarray | None) -> None:
        """Fill the step's data from ``problem``; ``command_prev`` [N m] is the previous command
        τ − g for the rate bound (None: no rate bound this step)."""
        if self.sorted is None or problem.n != self.n:
            self.bind(problem.n)
        levels = problem.levels
        pattern = tuple((lv.size, 0 if lv.bounds is None else len(lv.bounds.value)) for lv in levels)
        if pattern != self.pattern:
            self.allocate(pattern)
        self.levels = levels
        s, n, tau = self.settings, self.n, self.tau
        Minv, h = problem.Minv, problem.h
        minv_h = np.matmul(Minv, h, out=self._minv_h)
        e0, i0 = 0, n
        for lv, (e, i) in zip(levels, pattern, strict=True):
            if e:
                a, b = data.task_rows(NUMPY, lv.jacobian, lv.target, Minv, minv_h)
                self.A[e0 : e0 + e, tau] = a
                self.b[e0 : e0 + e] = b
                e0 += e
            if i:
                bd = lv.bounds
                a, lo, hi = data.bound_rows(NUMPY, bd.jacobian, bd.bias, bd.lower, bd.upper, Minv, minv_h)
                self.C[i0 : i0 + i, tau] = a
                self.l[i0 : i0 + i] = lo
                self.u[i0 : i0 + i] = hi
                i0 += i
        self.C[:n, tau] = Minv
        np.matmul(Minv, problem.free_reference(s.null_space_compensation), out=self._minv_free)
        # joint rows and the torque box (data.step_limits, evaluated by a traced Function)
        self.state = state = LimitState(problem.q, problem.dq, problem.M, Minv, h, problem.g,
                                        self._zeros if command_prev is None else command_prev,
                                        0.0 if command_prev is None else 1.0, s.dt)
        self.step_limits = lim = self._limits_fn.evaluate(state, s.brake_fraction, s.brake_acc, s.brake_acc_min)
        self.joint_rows_widened = bool(lim.widened[0] > 0)
        self.acc_lo, self.acc_hi = lim.acc_lo, lim.acc_hi
        np.add(lim.acc_lo, minv_h, out=self.l[:n])
        np.add(lim.acc_hi, minv_h, out=self.u[:n])
        np.clip(self.l[:n], -BIG, BIG, out=self.l[:n])
        np.clip(self.u[:n], -BIG, BIG, out=self.u[:n])
        self.lb[tau] = lim.tau_lo
        self.ub[tau] = lim.tau_hi
        # violation scale of each row: 1 + |its target| (equalities), 1 + |its nearer bound| (inequalities)
        self._scale[: self.m_eq] = 1.0 + np.abs(self.b)
        self._scale[self.m_eq :] = 1.0 + np.minimum(np.abs(self.l[n:]), np.abs(self.u[n:]))
        self.stage = ""

    # ---- stages -----------------------------------------------------------------------------
    def _level(self, i: int, upper: float, l1: float, l2: float, fixed: np.ndarray | None = None) -> None:
        idx = self.level_slack[i]
        p, m = self._diag_p[idx], self._diag_m[idx]
        if fixed is not None:
            self.lb[p] = self.ub[p] = np.maximum(fixed, 0.0)
            self.lb[m] = self.ub[m] = np.maximum(-fixed, 0.0)
        else:
            self.lb[p] = self.lb[m] = 0.0
            self.ub[p] = self.ub[m] = upper
        self.g[p] = self.g[m] = l1
        self.H[p, p] = self.H[m, m] = l2

    def configure(self, stage: str, fixed: dict[int, np.ndarray] | None = None) -> None:
        """Set bounds and weights for ``stage`` (module doc); ``fixed`` maps a level index to the
        violation its rows are held at (stages "level:i" and "fixed")."""
        s = self.settings
        cost = s.cascade_reg if stage.startswith("level:") else 1.0
        if stage in CACHED_STAGES:
            self._cached_levels(stage)
        else:
            self._set_levels(stage, fixed or {})
        tau = self.tau
        np.multiply(self.C[: self.n, tau], cost, out=self.H[tau, tau])
        np.multiply(self._minv_free, -cost, out=self.g[tau])
        self.stage = stage

    def _cached_levels(self, stage: str) -> None:
        """The slack bounds and weights of a stage that does not depend on the step (set once per
        row pattern and settings, then copied in)."""
        s = self.settings
        key = (stage, s.level_l1, s.level_l2, s.level_ratio, s.relaxed_l1, s.relaxed_l2)
        cached = self._stage_slack.get(key)
        n, flat = self.n, self._slack_diagonal
        if cached is None:
            self._set_levels(stage, {})
            self._stage_slack[key] = (self.lb[n:].copy(), self.ub[n:].copy(), self.g[n:].copy(),
                                      self.H.reshape(-1)[flat].copy())
            return
        self.lb[n:], self.ub[n:], self.g[n:] = cached[:3]
        self.H.reshape(-1)[flat] = cached[3]

    def _set_levels(self, stage: str, fixed: dict[int, np.ndarray]) -> None:
        s, k = self.settings, len(self.pattern)
        if stage == "hard":
            for i in range(k):
                self._level(i, 0.0, 0.0, 1.0)
        elif stage == "weighted":
            self._level(0, 0.0, 0.0, 1.0)
            for i in range(1, k):
                self._level(i, BIG, *s.level_weights(i))
        elif stage.startswith("level:"):
            j = int(stage[len("level:") :])
            for i in range(k):
                if i < j:
                    self._check_fixed(fixed, i)
                    self._level(i, 0.0, 0.0, 1.0, fixed[i])
                elif i == j:
                    self._level(i, BIG, 0.0, 1.0)
                else:
                    self._level(i, BIG, 0.0, s.cascade_reg)
        elif stage == "fixed":
            for i in range(k):
                self._check_fixed(fixed, i)
                self._level(i, 0.0, 0.0, 1.0, fixed[i])
        elif stage == "relaxed":
            self._level(0, BIG, s.relaxed_l1, s.relaxed_l2)
            for i in range(1, k):
                self._level(i, BIG, 0.0, s.level_weights(i)[1])  # quadratic only: moderate magnitudes for ALM/ADMM
        else:
            raise InvalidInputError(f"unknown QP stage {stage!r}; stages: hard, weighted, level:<i>, fixed, relaxed")

    def _check_fixed(self, fixed: dict, i: int) -> None:
        if i not in fixed or np.shape(fixed[i]) != self.level_slack[i].shape:
            raise InvalidInputError(f"QP stage: level {i} needs its fixed violation ({self.level_slack[i].size} rows)")

    # ---- reading solutions ------------------------------------------------------------------
    def slack(self, x: np.ndarray) -> np.ndarray:
        """Task-row violations s [m/s² or rad/s²] of solution ``x`` (equality rows, then inequality rows)."""
        return x[self.pos] - x[self.neg]

    def level_violation(self, x: np.ndarray, i: int) -> np.ndarray:
        """The violations of level i's rows (0-based)."""
        return self.slack(x)[self.level_slack[i]]

    def met(self, x: np.ndarray, tol: float) -> np.ndarray:
        """Per task row: True if its violation is below ``tol`` (scaled by 1 + the row's target)."""
        return np.abs(self.slack(x)) <= tol * self._scale

    def relaxed_tasks(self, x: np.ndarray, tol: float) -> list[str]:
        """Names of the tasks with a row violated by more than ``tol`` (scaled) in x, by priority."""
        met = self.met(x, tol)
        names: list[str] = []
        for lv, idx in zip(self.levels, self.level_slack, strict=True):
            eq, ineq = idx[: lv.size], idx[lv.size :]
            for name, sl in zip(lv.task_names, lv.slices, strict=True):
                if not met[eq[sl]].all() and name not in names:
                    names.append(name)
            for name, sl in zip(lv.bound_names, lv.bound_slices, strict=True):
                if not met[ineq[sl]].all() and name not in names:
                    names.append(name)
        return names

    def violation(self, x: np.ndarray) -> float:
        """Largest scaled violation of x's equalities, rows and box (relative to 1 + |bound|)."""
        eq = np.abs(self.A @ x - self.b) / (1.0 + np.abs(self.b))
        cx = self.C @ x
        rows = np.maximum(self.l - cx, cx - self.u) / (1.0 + np.minimum(np.abs(self.l), np.abs(self.u)))
        box = np.maximum(self.lb - x, x - self.ub) / (1.0 + np.minimum(np.abs(self.lb), np.abs(self.ub)))
        return float(max(eq.max(initial=0.0), rows.max(initial=0.0), box.max(initial=0.0)))

    def accept(self, x: np.ndarray | None, tol: float) -> bool:
        """True if x is finite and satisfies the configured stage to the scaled tolerance ``tol``."""
        return x is not None and x.shape == (self.nx,) and bool(np.all(np.isfinite(x))) and self.violation(x) <= tol

    @property
    def torque_lower(self) -> np.ndarray:
        """Lower torque bound of the step [N m] (full torque, torque ∩ rate box)."""
        return self.lb[self.tau]

    @property
    def torque_upper(self) -> np.ndarray:
        """Upper torque bound of the step [N m]."""
        return self.ub[self.tau]

    def clip_torque(self, tau: np.ndarray) -> np.ndarray:
        """τ clipped into the step's torque box [N m]."""
        return np.minimum(np.maximum(tau, self.lb[self.tau]), self.ub[self.tau])
