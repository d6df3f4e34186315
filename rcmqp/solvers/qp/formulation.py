"""Solver-agnostic QP of one control step, in the joint torque τ, with slack variables.

Gauss's principle for the stack's rows (the QP the closed form solves) plus limits::

    minimize    ½ c (τ − τ0)ᵀ M⁻¹ (τ − τ0) + Σ_i w1_i (p_i + m_i) + ½ w2_i (p_i² + m_i²)
    over        x = [τ (n); p (m); m (m)]                       (nx = n + 2m variables)
    subject to  A M⁻¹ τ − (p − m) = r + A M⁻¹ h                 (m equalities, A = [J_c; J])
                q̈_lo + M⁻¹ h ≤ M⁻¹ τ ≤ q̈_hi + M⁻¹ h             (n rows: q̈ = M⁻¹ (τ − h) bounded)
                τ_lo ≤ τ ≤ τ_hi,  0 ≤ p, m ≤ s_hi               (box)

s = p − m is the slack (violation) of each task row [m/s²]. Bounding p and m by 0 makes a row a
hard equality; opening them makes it soft with the exact-penalty cost w1‖s‖₁ + ½ w2‖s‖². The L1
part is what keeps the closed form exact: if the hard problem is feasible and w1 exceeds the
magnitude of the row's Lagrange multiplier (a task force [N]), s = 0 is optimal, so the slacked
QP returns exactly the hard-QP torque, and with no limit active that is the P-law torque
(docs/math.md). The split p, m ≥ 0 keeps the cost quadratic; w2 > 0 keeps the Hessian positive
definite (quadprog and daqp need it).

Stages (:meth:`QPFormulation.configure`) only change bounds and weights, so every stage of every
step has the same dimensions and one persistent solver object serves them all:

- ``hard``: every task row hard (the Gauss QP plus limits).
- ``weighted``: RCM hard, tip soft with the exact penalty (``tip_l1``, ``tip_l2``).
- ``tip_min``: RCM hard, the tip violation ½‖s_t‖² minimised first; the posture term is scaled by
  ``cascade_reg`` only as a tie-breaker (cascade level 2).
- ``tip_fixed``: RCM hard, the tip violation fixed to a given value, posture cost (cascade level 3).
- ``relaxed``: joint-limit rows dropped, RCM soft (``rcm_l1`` ‖s_c‖₁ + ½ ``rcm_l2`` ‖s_c‖²), tip
  soft (½ ``tip_l2`` ‖s_t‖², so the RCM weighs far more than the tip) and posture cost:
  only the torque box is left, which is never empty, so this stage is always feasible.

Joint position and velocity limits become acceleration bounds by a one-step look-ahead on a
braking (viability) curve, see :func:`joint_acceleration_bounds`.

All arrays are allocated once (:meth:`QPFormulation.allocate`) and filled in place each step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import JointLimits

BIG = 1e9
"""Stands for "unbounded" in bounds handed to solvers (finite: some solvers reject inf)."""

STAGES = ("hard", "weighted", "tip_min", "tip_fixed", "relaxed")
MODES = ("weighted", "cascade")


def joint_acceleration_bounds(
    q: np.ndarray,
    dq: np.ndarray,
    limits: JointLimits,
    dt: float,
    brake_acc: np.ndarray,
    margin: float = 0.0,
    out_lo: np.ndarray | None = None,
    out_hi: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration bounds [rad/s²] that keep joints inside position and velocity limits.

    Method (one-step look-ahead on a viability curve): with d_hi = max(q_max − margin − q, 0),
    d_lo = max(q − q_min − margin, 0) [rad] the distances to the limits, the next-step velocity
    v⁺ = q̇ + q̈ dt must satisfy ``−v_dn ≤ v⁺ ≤ v_up`` with

        v_up = min(q̇_max, sqrt(2 a_b d_hi), d_hi / dt),  v_dn = min(q̇_max, sqrt(2 a_b d_lo), d_lo / dt)

    i.e. at most the speed limit, at most the speed from which braking at ``brake_acc`` a_b
    [rad/s²] stops the joint at the limit, and no crossing of the limit within one step. So
    ``q̈ ∈ [(−v_dn − q̇)/dt, (v_up − q̇)/dt]``. A joint that is already faster than q̇_max (the
    simulated or real arm does not follow the model exactly) must slow down at a_b only: its speed
    cap is max(q̇_max, |q̇| − a_b dt) instead of q̇_max, which asks for −a_b where the plain cap
    would ask for the whole over-speed to vanish in one step (thousands of rad/s², an infeasible
    QP). The position terms stay as they are: a joint at its position limit must stop.

    Feasibility: v_up ≥ 0 ≥ −v_dn always (the distances are clipped at zero, also outside the
    limits), so the interval is never empty and always contains q̈ = −q̇/dt, the stop-now
    acceleration: zero further violation is always reachable by the bounds themselves. A robot
    that starts inside its limits on the viable side of the braking curve needs at most about a_b
    of deceleration to stay there, so the bounds stay compatible with the torque bounds as long
    as a_b is below the deceleration the torque bounds can deliver. Far from the limits the bounds
    are about ±q̇_max/dt and inactive.
    """
    d_hi = np.maximum(limits.q_max - margin - q, 0.0)
    d_lo = np.maximum(q - limits.q_min - margin, 0.0)
    # speed cap: q̇_max, or, for a joint already faster than that (model mismatch, an earlier
    # relaxed step), its speed reduced by a_b dt: an over-speed is removed at a_b, not in one step
    recover = brake_acc * dt
    cap_up = np.maximum(limits.dq_max, dq - recover)
    cap_dn = np.maximum(limits.dq_max, -dq - recover)
    v_up = np.minimum(np.minimum(cap_up, np.sqrt(2.0 * brake_acc * d_hi)), d_hi / dt)
    v_dn = np.minimum(np.minimum(cap_dn, np.sqrt(2.0 * brake_acc * d_lo)), d_lo / dt)
    lo = np.subtract(-v_dn, dq, out=out_lo)
    hi = np.subtract(v_up, dq, out=out_hi)
    lo /= dt
    hi /= dt
    return lo, hi


@dataclass
class QPSettings:
    """Options of the QP formulation.

    mode: "weighted" (default; one QP per step with the tip slacked by an exact penalty, so it
    equals the closed form whenever the hard problem is feasible and costs a single solve) or
    "cascade" (strict priority: the hard QP, and if it is infeasible the tip violation minimised
    with the RCM hard, then the posture with that violation fixed: up to three solves).
    dt [s] for the rate and joint-limit look-ahead; brake_acc [rad/s²] scalar or (n,);
    position_margin [rad]; tip_l1 [N] / tip_l2, rcm_l1 / rcm_l2 slack penalties (see module doc);
    torque_excludes_gravity: bound τ − g (the torque libfranka takes) instead of the full τ;
    null_space_compensation: the cost is centred on τ_0 + h instead of τ_0 (as the closed form's
    option of the same name), so what the tasks leave free is gravity-compensated.
    hard_first: in weighted mode, try the all-hard QP first and solve the weighted one only if
    that fails (for solvers, like osqp, that converge badly with the large L1 slack weights).
    time_budget [s]: wall time per step after which no further QP stage is started (checked
    between stages; the step then ends with the clipped closed form, status "fallback"); 0 = off.
    Adapters with a native time limit also pass the remaining budget to the solver.
    sticky: skip the all-hard stage (cascade, or weighted with ``hard_first``) on the steps after
    it failed, until a later stage finds the hard problem feasible again (see
    :mod:`rcmqp.solvers.qp.backend`); False tries it on every step.
    """

    mode: str = "weighted"
    dt: float = 1e-3
    torque_limits: bool = True
    rate_limits: bool = True
    joint_limits: bool = True
    brake_acc: float | np.ndarray = 5.0
    position_margin: float = 0.0
    tip_l1: float = 1e5
    tip_l2: float = 1.0
    rcm_l1: float = 1e4
    rcm_l2: float = 1e2
    cascade_reg: float = 1e-6
    torque_excludes_gravity: bool = False
    null_space_compensation: bool = True
    hard_first: bool = False
    time_budget: float = 2e-3
    sticky: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InvalidInputError(f"QP mode must be one of {MODES}, got {self.mode!r}")
        if not self.dt > 0:
            raise InvalidInputError(f"dt must be positive [s], got {self.dt}")
        if np.any(np.asarray(self.brake_acc) <= 0):
            raise InvalidInputError(f"brake_acc must be positive [rad/s^2], got {self.brake_acc}")
        for name in ("tip_l1", "rcm_l1", "position_margin", "time_budget"):
            if getattr(self, name) < 0:
                raise InvalidInputError(f"{name} must be non-negative, got {getattr(self, name)}")
        for name in ("tip_l2", "rcm_l2", "cascade_reg"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} must be positive, got {getattr(self, name)}")


class QPFormulation:
    """Fills one preallocated QP (H, g, A, b, C, l, u, lb, ub) per step and stage.

    Standard form read by every adapter: minimize ½ xᵀHx + gᵀx s.t. A x = b, l ≤ C x ≤ u,
    lb ≤ x ≤ ub. ``tau`` slices x's torque part [N m]; ``slack(x)`` gives the row violations.
    """

    def __init__(self, limits: JointLimits, settings: QPSettings | None = None) -> None:
        self.limits = limits
        self.settings = settings or QPSettings()
        self.n = limits.n
        self.m = 0
        self.m_c = 0
        self.nx = 0
        self.stage = ""
        self.joint_rows_active = False

    # ---- allocation -------------------------------------------------------------------------
    def allocate(self, m_c: int, m: int) -> None:
        """Allocate for m task rows, of which the first m_c are the constraint (RCM) level."""
        n = self.n
        self.m_c, self.m, self.nx = m_c, m, n + 2 * m
        nx = self.nx
        self.H = np.zeros((nx, nx))
        self.g = np.zeros(nx)
        self.A = np.zeros((m, nx))
        self.b = np.zeros(m)
        self.C = np.zeros((n, nx))
        self.l = np.zeros(n)
        self.u = np.zeros(n)
        self.lb = np.zeros(nx)
        self.ub = np.zeros(nx)
        self.A[:, n : n + m] = -np.eye(m)
        self.A[:, n + m :] = np.eye(m)
        self.tau = slice(0, n)
        self.pos = slice(n, n + m)
        self.neg = slice(n + m, nx)
        self._diag_p = np.arange(n, n + m)
        self._diag_m = np.arange(n + m, nx)
        # per-step work arrays
        self._minv_h = np.zeros(n)
        self._acc_lo = np.zeros(n)
        self._acc_hi = np.zeros(n)
        self._row_l = np.zeros(n)
        self._row_u = np.zeros(n)
        self._tau_lo = np.zeros(n)
        self._tau_hi = np.zeros(n)
        self._minv_tau0 = np.zeros(n)
        self._brake = np.broadcast_to(np.asarray(self.settings.brake_acc, dtype=float), (n,)).copy()
        self._shift = np.zeros(n)

    # ---- per-step data ----------------------------------------------------------------------
    def build(self, problem: Problem, tau_prev: np.ndarray | None) -> None:
        """Fill the step's data from ``problem``; ``tau_prev`` [N m] is the previous output torque
        (full, gravity included) for the rate bound, or None (no rate bound, e.g. first step)."""
        levels = problem.levels
        m_c = levels[0].jacobian.shape[0]
        m = sum(lv.jacobian.shape[0] for lv in levels)
        if problem.n != self.n:
            raise InvalidInputError(f"QP: the limits have {self.n} joints, the problem {problem.n}")
        if m != self.m or m_c != self.m_c:
            self.allocate(m_c, m)
        s, lim = self.settings, self.limits
        Minv, h = problem.Minv, problem.h
        tau = self.tau
        np.matmul(Minv, h, out=self._minv_h)
        row = 0
        for lv in levels:
            k = lv.jacobian.shape[0]
            block = self.A[row : row + k, tau]
            np.matmul(lv.jacobian, Minv, out=block)
            self.b[row : row + k] = lv.target + block @ h
            row += k
        self.H[tau, tau] = Minv
        self.C[:, tau] = Minv
        np.matmul(Minv, problem.free_reference(s.null_space_compensation), out=self._minv_tau0)
        # joint-limit rows
        if s.joint_limits:
            joint_acceleration_bounds(
                problem.q, problem.dq, lim, s.dt, self._brake, s.position_margin, self._acc_lo, self._acc_hi
            )
            np.add(self._acc_lo, self._minv_h, out=self._row_l)
            np.add(self._acc_hi, self._minv_h, out=self._row_u)
        else:
            self._row_l.fill(-BIG)
            self._row_u.fill(BIG)
        # torque box: torque bounds ∩ rate bounds, torque bounds taking precedence
        if s.torque_excludes_gravity:
            self._shift[:] = problem.g
        else:
            self._shift.fill(0.0)
        lo, hi = self._tau_lo, self._tau_hi
        if s.torque_limits:
            np.negative(lim.tau_max, out=lo)
            hi[:] = lim.tau_max
        else:
            lo.fill(-BIG)
            hi.fill(BIG)
        if s.rate_limits and tau_prev is not None:
            step = lim.tau_rate_max * s.dt
            prev = tau_prev - self._shift
            new_lo = np.minimum(np.maximum(prev - step, lo), hi)
            hi[:] = np.maximum(np.minimum(prev + step, hi), lo)
            lo[:] = new_lo
        lo += self._shift
        hi += self._shift
        self.lb[tau] = lo
        self.ub[tau] = hi
        self.stage = ""

    # ---- stages -----------------------------------------------------------------------------
    def _rows(self, rows: slice, upper: float, l1: float, l2: float) -> None:
        n, m = self.n, self.m
        p = slice(n + rows.start, n + rows.stop)
        q = slice(n + m + rows.start, n + m + rows.stop)
        self.lb[p] = 0.0
        self.lb[q] = 0.0
        self.ub[p] = upper
        self.ub[q] = upper
        self.g[p] = l1
        self.g[q] = l1
        self.H[self._diag_p[rows], self._diag_p[rows]] = l2
        self.H[self._diag_m[rows], self._diag_m[rows]] = l2

    def configure(self, stage: str, tip_violation: np.ndarray | None = None) -> None:
        """Set bounds and weights for ``stage`` (see the module docstring).

        ``tip_violation`` [m/s²] is the fixed tip slack of stage "tip_fixed".
        """
        s, n = self.settings, self.n
        rcm, tip = slice(0, self.m_c), slice(self.m_c, self.m)
        cost = 1.0
        rows_on = True
        if stage == "hard":
            self._rows(rcm, 0.0, 0.0, 1.0)
            self._rows(tip, 0.0, 0.0, 1.0)
        elif stage == "weighted":
            self._rows(rcm, 0.0, 0.0, 1.0)
            self._rows(tip, BIG, s.tip_l1, s.tip_l2)
        elif stage == "tip_min":
            self._rows(rcm, 0.0, 0.0, 1.0)
            self._rows(tip, BIG, 0.0, 1.0)
            cost = s.cascade_reg
        elif stage == "tip_fixed":
            if tip_violation is None or tip_violation.shape != (self.m - self.m_c,):
                raise InvalidInputError("stage 'tip_fixed' needs the tip violation of the tip rows")
            self._rows(rcm, 0.0, 0.0, 1.0)
            self._rows(tip, 0.0, 0.0, 1.0)
            self.lb[n + tip.start : n + tip.stop] = np.maximum(tip_violation, 0.0)
            self.ub[n + tip.start : n + tip.stop] = np.maximum(tip_violation, 0.0)
            self.lb[n + self.m + tip.start : n + self.m + tip.stop] = np.maximum(-tip_violation, 0.0)
            self.ub[n + self.m + tip.start : n + self.m + tip.stop] = np.maximum(-tip_violation, 0.0)
        elif stage == "relaxed":
            self._rows(rcm, BIG, s.rcm_l1, s.rcm_l2)
            self._rows(tip, BIG, 0.0, s.tip_l2)  # quadratic only: moderate magnitudes for ALM/ADMM solvers
            rows_on = False
        else:
            raise InvalidInputError(f"unknown QP stage {stage!r}; stages: {STAGES}")
        tau = self.tau
        if cost != 1.0:
            np.multiply(self.C[:, tau], cost, out=self.H[tau, tau])
        else:
            self.H[tau, tau] = self.C[:, tau]
        np.multiply(self._minv_tau0, -cost, out=self.g[tau])
        if rows_on:
            self.l[:] = self._row_l
            self.u[:] = self._row_u
        else:
            self.l.fill(-BIG)
            self.u.fill(BIG)
        self.joint_rows_active = rows_on
        self.stage = stage

    # ---- reading solutions ------------------------------------------------------------------
    def slack(self, x: np.ndarray) -> np.ndarray:
        """Task-row violations s = A M⁻¹ (τ − h) − r [m/s²] of solution ``x``."""
        return x[self.pos] - x[self.neg]

    def violation(self, x: np.ndarray) -> float:
        """Largest scaled violation of x's equalities, rows and box (relative to 1 + |bound|)."""
        eq = np.abs(self.A @ x - self.b) / (1.0 + np.abs(self.b))
        cx = self.C @ x
        rows = np.maximum(self.l - cx, cx - self.u) / (1.0 + np.maximum(np.abs(self.l), np.abs(self.u)))
        box = np.maximum(self.lb - x, x - self.ub) / (1.0 + np.maximum(np.abs(self.lb), np.abs(self.ub)))
        return float(max(eq.max(initial=0.0), rows.max(initial=0.0), box.max(initial=0.0)))

    def accept(self, x: np.ndarray | None, tol: float) -> bool:
        """True if x is finite and satisfies the configured stage to the scaled tolerance ``tol``."""
        return x is not None and x.shape == (self.nx,) and bool(np.all(np.isfinite(x))) and self.violation(x) <= tol

    @property
    def torque_lower(self) -> np.ndarray:
        """Lower torque bound of the step [N m] (full torque, torque ∩ rate bounds)."""
        return self.lb[self.tau]

    @property
    def torque_upper(self) -> np.ndarray:
        """Upper torque bound of the step [N m]."""
        return self.ub[self.tau]

    def clip_torque(self, tau: np.ndarray) -> np.ndarray:
        """τ clipped into the step's torque box [N m]."""
        return np.minimum(np.maximum(tau, self.lb[self.tau]), self.ub[self.tau])
