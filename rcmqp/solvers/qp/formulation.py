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
from rcmqp.formulation.qp import QP, level_pattern, level_slack, qp_data, relaxed_names, stage_slack, task_groups
from rcmqp.limits import default_limits
from rcmqp.limits.base import Limit, LimitState
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.limits.step import BIG, CompiledStepLimits, SortedLimits, StepLimits, sort_limits
from rcmqp.solvers.qp.budget import Budget

MODES = ("weighted", "cascade")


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

    @classmethod
    def resolve(cls, settings: QPSettings | None, options: dict, owner: str) -> QPSettings:
        """``settings``, or those of keyword ``options`` (not both); an unknown option raises naming ``owner``."""
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        try:
            return settings or cls(**options)
        except TypeError as err:
            raise InvalidInputError(f"{owner}: unknown QP option ({err}); see QPSettings") from None

    def level_weights(self, i: int) -> tuple[float, float]:
        """(w1, w2) of level i ≥ 1 (0-based) in the weighted stage."""
        f = self.level_ratio ** (i - 1)
        return self.level_l1 * f, self.level_l2 * f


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


def inequality_form(form: QPFormulation, box_rows: bool) -> tuple[np.ndarray, ...]:
    """(A, b, G, h, lb, ub) of the configured QP for solvers of A x = b, G x ≤ h, lb ≤ x ≤ ub: the variables fixed by
    lb == ub as equalities, the finite sides of the rows (and, ``box_rows``, of the other bounds) as G's rows, the
    bounds at ±inf where unbounded (solvers reject ±BIG pairs such as x ≤ 0, −x ≤ 0 as inconsistent)."""
    fixed, eye = form.lb == form.ub, np.eye(form.nx)
    lb = np.where(fixed | (form.lb <= -BIG), -np.inf, form.lb)
    ub = np.where(fixed | (form.ub >= BIG), np.inf, form.ub)
    hi, lo = form.u < BIG, form.l > -BIG
    G, h = [form.C[hi], -form.C[lo]], [form.u[hi], -form.l[lo]]
    if box_rows:
        up, down = np.isfinite(ub), np.isfinite(lb)
        G, h = [*G, eye[up], -eye[down]], [*h, ub[up], -lb[down]]
    return (np.vstack([form.A, eye[fixed]]), np.concatenate([form.b, form.lb[fixed]]), np.vstack(G), np.concatenate(h),
            lb, ub)


class QPFormulation:
    """Fills one preallocated :class:`~rcmqp.formulation.qp.QP` (H, g, A, b, C, l, u, lb, ub) per step
    (:func:`~rcmqp.formulation.qp.qp_data`) and stage (:meth:`configure`); ``tau`` slices x's torque [N m]."""

    def __init__(self, limits: Sequence[Limit] | JointLimits, settings: QPSettings | None = None) -> None:
        self.limits = default_limits(limits) if isinstance(limits, JointLimits) else list(limits)
        self.settings = settings or QPSettings()
        self.sorted: SortedLimits | None = None
        self.n = self.nx = 0
        self.pattern: tuple = ()
        self.stage = ""
        self.joint_rows_widened = False
        self.state: LimitState | None = None
        self.step_limits: StepLimits | None = None

    def bind(self, n: int) -> None:
        """Check the limits against a robot with ``n`` joints."""
        self.sorted = sort_limits(self.limits, n)
        self.n = n
        self.pattern = ()
        self._limits_fn = CompiledStepLimits(self.sorted, n)

    def build(self, problem: Problem, command_prev: np.ndarray | None) -> None:
        """Fill the step's data from ``problem``; ``command_prev`` [N m] is the previous command
        τ − g for the rate bound (None: no rate bound this step)."""
        if self.sorted is None or problem.n != self.n:
            self.bind(problem.n)
        s, n = self.settings, self.n
        self.state = state = LimitState(problem.q, problem.dq, problem.M, problem.Minv, problem.h, problem.g,
                                        np.zeros(n) if command_prev is None else command_prev,
                                        0.0 if command_prev is None else 1.0, s.dt)
        self.step_limits = lim = self._limits_fn.evaluate(state, s.brake_fraction, s.brake_acc, s.brake_acc_min)
        qp = qp_data(NUMPY, problem, lim, s)
        pattern = level_pattern(problem)
        if pattern != self.pattern:
            self._allocate(pattern, qp)
            self.groups = task_groups(problem.levels)
        for name, value in zip(QP._fields, qp, strict=True):
            getattr(self, name)[...] = value
        self._grad_tau[...] = qp.g[:n]
        self.joint_rows_widened = bool(lim.widened[0] > 0)
        self.acc_lo, self.acc_hi = lim.acc_lo, lim.acc_hi
        self.stage = ""

    def _allocate(self, pattern: tuple[tuple[int, int], ...], qp: QP) -> None:
        """Own arrays of the QP's shapes (adapters may keep references to them) for a new row pattern."""
        n = self.n
        for name, value in zip(QP._fields, qp, strict=True):
            setattr(self, name, np.array(value))
        self.pattern, self.m_eq = pattern, qp.A.shape[0]
        self.nx = nx = qp.H.shape[0]
        r = (nx - n) // 2
        self.tau, self.pos, self.neg = slice(0, n), slice(n, n + r), slice(n + r, nx)
        self.level_slack = level_slack(pattern)
        self._slack_diagonal = np.arange(n, nx) * (nx + 1)  # H's slack diagonal in its flat (C-order) memory
        self._grad_tau = np.zeros(n)

    def configure(self, stage: str, fixed: dict[int, np.ndarray] | None = None) -> None:
        """Set bounds and weights for ``stage`` (:func:`~rcmqp.formulation.qp.stage_slack`); ``fixed`` maps
        a level index to the violation its rows are held at (stages "level:i" and "fixed")."""
        s, n = self.settings, self.n
        slack = stage_slack(self.pattern, s, stage, fixed)
        self.lb[n:], self.ub[n:], self.g[n:] = slack[:3]
        self.H.reshape(-1)[self._slack_diagonal] = slack[3]
        cost = s.cascade_reg if stage.startswith("level:") else 1.0
        tau = self.tau
        np.multiply(self.C[:n, tau], cost, out=self.H[tau, tau])
        np.multiply(self._grad_tau, cost, out=self.g[tau])
        self.stage = stage

    # ---- reading solutions ------------------------------------------------------------------
    def slack(self, x: np.ndarray) -> np.ndarray:
        """Task-row violations s [m/s² or rad/s²] of solution ``x`` (equality rows, then inequality rows)."""
        return x[self.pos] - x[self.neg]

    def level_violation(self, x: np.ndarray, i: int) -> np.ndarray:
        """The violations of level i's rows (0-based)."""
        return self.slack(x)[self.level_slack[i]]

    def relaxed_tasks(self, x: np.ndarray, tol: float) -> list[str]:
        """Names of the tasks with a row violated by more than ``tol`` (scaled) in x, by priority."""
        met = np.abs(self.slack(x)) <= tol * self.scale
        return relaxed_names(self.groups, [not met[rows].all() for _, rows in self.groups])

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
