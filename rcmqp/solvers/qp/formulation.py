"""The step QP in x = [τ; p; m] for any number of priority levels, per step and stage, its settings and the
forms solvers take (the form and the stages: docs/backends.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.qp import (
    QP,
    level_pattern,
    level_slack,
    qp_data,
    relaxed_names,
    scaled_violation,
    stage_qp,
    task_groups,
)
from rcmqp.limits.joint_limits import JointLimits, checked
from rcmqp.limits.step import BIG, CompiledStepLimits, LimitState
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
        if not isinstance(self.budget, Budget):
            raise InvalidInputError(f"budget must be a rcmqp.solvers.qp.budget.Budget, got {self.budget!r}")
        for names, holds, what in ((("level_l1", "relaxed_l1"), lambda v: 0 <= v < math.inf, "non-negative and finite"),
                                   (("dt", "level_l2", "relaxed_l2", "cascade_reg", "brake_acc", "brake_acc_min"),
                                    lambda v: 0 < v < math.inf, "positive and finite"),
                                   (("level_ratio", "brake_fraction"), lambda v: 0 < v <= 1, "in (0, 1]")):
            for name in names:
                if not holds(getattr(self, name)):
                    raise InvalidInputError(f"{name} must be {what}, got {getattr(self, name)}")

    @classmethod
    def resolve(cls, settings: QPSettings | None, options: dict, owner: str) -> QPSettings:
        """``settings``, or those of keyword ``options`` (not both); an unknown option raises naming ``owner``."""
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        try:
            return settings or cls(**options)
        except TypeError as err:
            raise InvalidInputError(f"{owner}: unknown QP option ({err}); see QPSettings") from None

    @staticmethod
    def check_tolerance(feas_tol: float, owner: str) -> None:
        """Raise unless the scaled feasibility tolerance is positive and finite (else every step is a fallback)."""
        if not 0 < feas_tol < math.inf:
            raise InvalidInputError(f"{owner}: feas_tol must be positive and finite, got {feas_tol}")

    def check_period(self, dt: float, owner: str) -> None:
        """Raise unless ``dt`` is the stack's control period [s]: the rate box and the braking look-ahead use it."""
        if self.dt != dt:
            raise InvalidInputError(f"{owner}: QP setting dt = {self.dt} s is not the control period {dt} s (the "
                                    "torque-rate box and the joint braking use it); pass dt= the controller's period")

    def level_weights(self, i: int) -> tuple[float, float]:
        """(w1, w2) of level i ≥ 1 (0-based) in the weighted stage."""
        f = self.level_ratio ** (i - 1)
        return self.level_l1 * f, self.level_l2 * f


def hessian_structure(qp: QP) -> np.ndarray:
    """Where H can be non-zero, upper triangle (bool, (nx, nx)): the torque block (M⁻¹ times the
    stage's cost factor) and the diagonal (the slack weights)."""
    mask = np.eye(qp.H.shape[0], dtype=bool)
    mask[:qp.n, :qp.n] = True
    return np.triu(mask)


def csc_structure(mask: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """The CSC matrix with the structure of ``mask`` (values 1), for sparse solvers set up once,
    and per stored entry its index in the flat row-major memory of a dense array of that shape."""
    cols, rows = np.nonzero(mask.T)  # column-major order: CSC's
    return sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=mask.shape), rows * mask.shape[1] + cols


def inequality_form(qp: QP, box_rows: bool, fix: bool = True) -> tuple[np.ndarray, ...]:
    """(A, b, G, h, lb, ub) of ``qp`` for solvers of A x = b, G x ≤ h, lb ≤ x ≤ ub: with ``fix`` the variables fixed
    by lb == ub as equalities, the rows' finite sides (``box_rows``: also the bounds') as G's rows, ±inf unbounded."""
    fixed, eye = (qp.lb == qp.ub) & fix, np.eye(qp.H.shape[0])
    lb = np.where(fixed | (qp.lb <= -BIG), -np.inf, qp.lb)
    ub = np.where(fixed | (qp.ub >= BIG), np.inf, qp.ub)
    hi, lo = qp.u < BIG, qp.l > -BIG
    G, h = [qp.C[hi], -qp.C[lo]], [qp.u[hi], -qp.l[lo]]
    if box_rows:
        up, down = np.isfinite(ub), np.isfinite(lb)
        G, h = [*G, eye[up], -eye[down]], [*h, ub[up], -lb[down]]
    return np.vstack([qp.A, eye[fixed]]), np.concatenate([qp.b, qp.lb[fixed]]), np.vstack(G), np.concatenate(h), lb, ub


def violation(qp: QP, x: np.ndarray) -> float:
    """Largest scaled violation of x's equalities, rows and box (relative to 1 + |bound|; ≤ 0: all hold)."""
    parts = ((qp.A @ x, qp.b, qp.b), (qp.C @ x, qp.l, qp.u), (x, qp.lb, qp.ub))
    return max(float(scaled_violation(NUMPY, value, lo, hi)) for value, lo, hi in parts if lo.size)


class QPFormulation:
    """The step QP of a :class:`~rcmqp.formulation.problem.Problem` under ``limits`` in its weighted stage
    (:meth:`build`, :func:`~rcmqp.formulation.qp.qp_data`) and its other stages (:meth:`stage`)."""

    def __init__(self, limits: JointLimits, settings: QPSettings | None = None) -> None:
        self.limits = limits
        self.settings = settings or QPSettings()
        self.n = 0
        self.pattern: tuple = ()
        self.stages: dict[str, QP] = {}  # per stage name its last QP, whose arrays the next one reuses

    def bind(self, n: int) -> None:
        """Check the limits against a robot with ``n`` joints."""
        self._limits_fn = CompiledStepLimits(checked(self.limits, n), n)
        self.n, self.pattern = n, ()

    def build(self, problem: Problem, command_prev: np.ndarray | None) -> QP:
        """The step's QP of ``problem``; ``command_prev`` [N m]: the previous τ − g for the rate bound (None: none)."""
        if problem.n != self.n:
            self.bind(problem.n)
        s, n = self.settings, self.n
        self.state = LimitState(problem.q, problem.dq, problem.M, problem.Minv, problem.h, problem.g,
                                np.zeros(n) if command_prev is None else command_prev,
                                0.0 if command_prev is None else 1.0, s.dt)
        self.step_limits = lim = self._limits_fn.evaluate(self.state, s.brake_fraction, s.brake_acc, s.brake_acc_min)
        self.qp = qp_data(NUMPY, problem, lim, s)
        pattern = level_pattern(problem)
        if pattern != self.pattern:
            self.pattern, self.level_rows, self.groups = pattern, level_slack(pattern), task_groups(problem.levels)
            self.stages = {}
        self.acc_lo, self.acc_hi, self.joint_rows_widened = lim.acc_lo, lim.acc_hi, bool(lim.widened[0] > 0)
        return self.qp

    def stage(self, name: str, fixed: dict[int, np.ndarray] | None = None) -> QP:
        """The step's QP in stage ``name``; ``fixed`` maps a level index to the violation its rows are held at
        (stages "level:i" and "fixed"); its arrays are those of the stage's previous QP, overwritten."""
        self.stages[name] = qp = stage_qp(self.qp, self.pattern, self.settings, name, fixed, self.stages.get(name))
        return qp

    def level_violation(self, x: np.ndarray, i: int) -> np.ndarray:
        """The violations s = p − m [m/s² or rad/s²] of level i's rows (0-based) in solution ``x``."""
        n, r = self.n, self.qp.scale.size
        return (x[n:n + r] - x[n + r:])[self.level_rows[i]]

    def relaxed_tasks(self, x: np.ndarray, tol: float) -> list[str]:
        """Names of the tasks with a row violated by more than ``tol`` (scaled) in x, by priority."""
        n, r = self.n, self.qp.scale.size
        met = np.abs(x[n:n + r] - x[n + r:]) <= tol * self.qp.scale
        return relaxed_names(self.groups, [not met[rows].all() for _, rows in self.groups])

    def clip_torque(self, tau: np.ndarray) -> np.ndarray:
        """τ clipped into the step's torque box [N m]."""
        return np.minimum(np.maximum(tau, self.qp.lb[:self.n]), self.qp.ub[:self.n])
