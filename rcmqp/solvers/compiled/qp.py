"""The weighted limited QP of any stack with its data traced into the compiled step, solved by a casadi
conic and certified by its KKT conditions (see docs/backends.md, "Compiled backends in detail")."""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI
from rcmqp.limits.base import LimitState
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, Capabilities
from rcmqp.solvers.compiled.trace import BoundFunction, CompiledStep, StepTrace, compile_function
from rcmqp.solvers.qp import data
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.qp.casadi_backend import _default_options, quiet_stdout
from rcmqp.solvers.qp.data import BIG
from rcmqp.solvers.qp.formulation import QPSettings, as_limit_objects

PLUGINS = ("daqp", "qpoases")
"""conic plugins offered (exact active-set solvers)."""

CLOSED_FORM_ROWS = 1e-9
"""Scaled residual of a level's rows [1] under which the closed form counts as meeting them."""

CLIP_TOLERANCE = 1e-9
"""A solver answer moved by more than this [N m] into the box counts as a clipped step."""


class CompiledQP(Backend):
    """The weighted limited QP of any stack, compiled: plugin "daqp" or "qpoases", limits (default the
    stack's, else the robot's), QPSettings (mode "weighted"; its budget's iterations replace max_iter), max_iter,
    feas_tol (KKT certificate),
    closed_form_first (return the closed form unsolved where it is the minimizer); docs/backends.md."""

    capabilities = Capabilities(levels=None, inequality_rows=True, limits=True, compiled=True)

    def __init__(self, plugin: str = "daqp", limits=None, settings: QPSettings | None = None, max_iter: int = 200,
                 feas_tol: float = 1e-6, jit: bool = True, closed_form_first: bool = True, **options) -> None:
        if plugin not in PLUGINS:
            raise InvalidInputError(f"compiled QP: plugin must be one of {PLUGINS}, got {plugin!r}")
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available on this machine")
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        try:
            settings = settings or QPSettings(**options)
        except TypeError as err:
            raise InvalidInputError(f"compiled QP: unknown QP option ({err}); see QPSettings") from None
        if settings.mode != "weighted":
            raise InvalidInputError(f"compiled QP supports mode 'weighted' only, got {settings.mode!r}")
        self.null_space_compensation = settings.null_space_compensation
        self.jit = jit
        self.jit_active = False
        self.plugin = plugin
        self.name = f"qp-compiled-{plugin}"
        self.settings = settings
        self.limits = limits
        self.max_iter = settings.budget.iterations or max_iter
        self.budget = Budget(iterations=self.max_iter)
        """Its solve is bounded by iterations only (casadi's conics take no time limit), also under a deadline."""
        self.feas_tol = feas_tol
        self.closed_form_first = closed_form_first
        self.status = "none"
        self.raw_torque: np.ndarray | None = None
        self.clipped_steps = 0
        self._trace: StepTrace | None = None
        self._compiled: CompiledStep | None = None
        self._qp: _CompiledConic | None = None

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        limits = self.limits
        if limits is None:
            limits = stack.limits if stack.limits else robot.limits
        if isinstance(limits, JointLimits) and limits.n != robot.n:
            raise InvalidInputError(f"compiled QP: the limits have {limits.n} joints, the robot {robot.n}")
        self._sorted = data.sort_limits(as_limit_objects(limits), robot.n)
        self._trace = StepTrace(robot, stack, self.null_space_compensation)
        self._compiled = self._qp = None

    def attach(self, terms: ModelTerms) -> None:
        self._prepare(terms)

    def _prepare(self, terms: ModelTerms) -> CompiledStep:
        """The compiled step and conic bound to ``terms``' Data (built at the first call for that Data)."""
        compiled = self._compiled
        if compiled is None or compiled.data is not terms.data:
            if self._trace is None:
                raise RuntimeError(f"{self.name}: bind() was not called")
            previous = np.zeros(self._trace.n + 1)
            previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
            qp = _qp_data(self._trace, self.settings, self._sorted, self.null_space_compensation)
            compiled = CompiledStep(self._trace, terms.data, self.jit, "qp_step", [(qp.previous, previous)],
                                    qp.outputs)
            self.jit_active = compiled.jit_active
            self._compiled = compiled
            self._qp = _CompiledConic(self, compiled, qp, previous)
        return compiled

    def reset(self) -> None:
        """Forget the previous command (the rate bound starts from a zero command, or is off for
        one step with ``rate_from_zero=False``) and the counters."""
        if self._qp is not None:
            self._qp.previous[:-1] = 0.0
            self._qp.previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
        self.status = "none"
        self.clipped_steps = 0
        self.raw_torque = None

    @property
    def command_prev(self) -> np.ndarray | None:
        """The previous command τ − g [N m] the rate bound is centred on (None: rate bound off)."""
        qp = self._qp
        return None if qp is None or qp.previous[-1] == 0.0 else qp.previous[:-1]

    @command_prev.setter
    def command_prev(self, command: np.ndarray | None) -> None:
        qp = self._qp
        if qp is None:
            raise RuntimeError(f"{self.name}: attach() was not called")
        qp.previous[-1] = 0.0 if command is None else 1.0
        if command is not None:
            qp.previous[:-1] = command

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self._step(terms, q, dq, t).copy()

    def command(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """τ − g [N m] of :meth:`step` (the previous command of the next step's rate bound)."""
        self._step(terms, q, dq, t)
        return self._qp.command.copy()

    def _step(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """The step's torque [N m] (one of this backend's arrays: copy it to keep it)."""
        compiled = self._compiled
        if compiled is None or compiled.data is not terms.data:
            compiled = self._prepare(terms)
        self.problem = problem = compiled.run(q, dq, t)
        qp = self._qp
        n = len(q)
        if self.closed_form_first and qp.closed_form_ok[0] > 0.5:
            tau = compiled.tau  # the certified minimizer (see _qp_data)
            self.raw_torque = tau.copy()
            self.status = "solved+joint_braking" if qp.widened[0] > 0.5 else "solved"
            qp.stage = "closed-form"
        elif self._solved(qp):
            self.raw_torque = qp.x[:n].copy()
            tau = qp.tau
            if np.max(np.abs(tau - self.raw_torque)) > CLIP_TOLERANCE:
                self.clipped_steps += 1
            names = qp.relaxed_tasks(self.feas_tol)
            self.status = "relaxed:" + "+".join(names) if names else "solved"
            if qp.widened[0] > 0.5:
                self.status += "+joint_braking"
        else:
            self.raw_torque = None
            tau = qp.fallback
            self.status = "fallback:solver"
        np.subtract(tau, problem.g, out=qp.command)
        qp.previous[n] = 1.0
        return tau

    @staticmethod
    def _solved(qp: _CompiledConic) -> bool:
        """Whether the conic gave a certified answer; a solver error (casadi refuses ill-posed data
        with an exception) is a failed solve, so the step ends in the fallback, never in a crash."""
        try:
            return qp.solve()
        except Exception:
            return False

    def solve(self, problem):
        raise InvalidInputError(f"{self.name}: evaluates whole steps (Controller); use QPBackend for a given problem")


class _TracedQP(NamedTuple):
    """The QP data traced from a step: the previous-command input, the outputs (H, g, A, lba, uba,
    lbx, ubx, fallback, row scales, widened, closed_form_ok) and the row layout."""

    previous: ca.SX
    outputs: list
    m_eq: int
    m_in: int
    row_levels: list[int]
    nx: int
    nc: int


def _qp_data(trace: StepTrace, s: QPSettings, lims, compensate: bool) -> _TracedQP:
    """The weighted QP in x = [τ; p; m] (s = p − m the row violations) from the traced problem, with
    the joint rows and the torque ∩ rate box of :func:`~rcmqp.solvers.qp.data.step_limits`."""
    problem, n = trace.problem, trace.n
    previous = ca.SX.sym("previous", n + 1)  # the previous command τ − g [N m], the rate flag
    command_prev, rate_on = previous[:n], previous[n]
    minv, h, mass = problem.Minv, problem.h, problem.M
    minv_h = minv @ h
    eq_a, eq_b, in_a, in_lo, in_hi, weights = [], [], [], [], [], []
    for i, level in enumerate(problem.levels):
        w = (0.0, 1.0) if i == 0 else s.level_weights(i)
        if level.size:
            a, b = data.task_rows(CASADI, level.jacobian, level.target, minv, minv_h)
            eq_a.append(a)
            eq_b.append(b)
            weights += [(w, i, "eq")] * level.size
        if level.bounds is not None:
            bd = level.bounds
            a, lo, hi = data.bound_rows(CASADI, bd.jacobian, bd.bias, bd.lower, bd.upper, minv, minv_h)
            in_a.append(a)
            in_lo.append(lo)
            in_hi.append(hi)
            weights += [(w, i, "in")] * bd.jacobian.shape[0]
    m_eq = sum(a.shape[0] for a in eq_a)
    m_in = sum(a.shape[0] for a in in_a)
    r = m_eq + m_in
    ordered = [x for x in weights if x[2] == "eq"] + [x for x in weights if x[2] == "in"]
    w1 = ca.DM([w[0] for w, _, _ in ordered])
    w2 = ca.DM([w[1] for w, _, _ in ordered])
    slack_hi = ca.DM([0.0 if lvl == 0 else BIG for _, lvl, _ in ordered])
    # joint rows and the torque ∩ rate box (QPFormulation.build, traced)
    state = LimitState(problem.q, problem.dq, mass, minv, h, problem.g, command_prev, rate_on, s.dt)
    limits = data.step_limits(CASADI, lims, state, s.brake_fraction, s.brake_acc, s.brake_acc_min)
    acc_lo, acc_hi, tau_lo, tau_hi = limits.acc_lo, limits.acc_hi, limits.tau_lo, limits.tau_hi
    widened = ca.SX(limits.widened) > 0
    row_lo = ca.fmax(ca.fmin(acc_lo + minv_h, BIG), -BIG)
    row_hi = ca.fmax(ca.fmin(acc_hi + minv_h, BIG), -BIG)
    free = problem.free_reference(compensate)
    # x = [τ (n); p_eq; p_in; m_eq; m_in]
    eye_eq, eye_in = ca.DM.eye(m_eq), ca.DM.eye(m_in)
    z = ca.DM.zeros
    blocks = []
    if m_eq:
        blocks.append(ca.horzcat(ca.vertcat(*eq_a), -eye_eq, z(m_eq, m_in), eye_eq, z(m_eq, m_in)))
    blocks.append(ca.horzcat(minv, z(n, 2 * r)))
    if m_in:
        blocks.append(ca.horzcat(ca.vertcat(*in_a), z(m_in, m_eq), -eye_in, z(m_in, m_eq), eye_in))
    a_rows = ca.vertcat(*blocks)
    b_eq = ca.vertcat(*eq_b) if m_eq else ca.DM.zeros(0, 1)
    lba = ca.vertcat(b_eq, row_lo, *(in_lo if m_in else []))
    uba = ca.vertcat(b_eq, row_hi, *(in_hi if m_in else []))
    hess = ca.diagcat(minv, ca.diag(ca.vertcat(w2, w2)))
    grad = ca.vertcat(-(minv @ free), w1, w1)
    lbx = ca.vertcat(tau_lo, ca.DM.zeros(2 * r))
    ubx = ca.vertcat(tau_hi, slack_hi, slack_hi)
    fallback = data.fallback_torque(CASADI, state, trace.tau, limits)
    # the closed form τ_cf meets every level exactly (none damped) and no limit binds it: then it
    # is the QP's minimizer (the same objective; constraints it satisfies cannot move a convex
    # problem's optimum), certified without calling the solver
    tau_cf = trace.tau
    limit_checks = [data.scaled_violation(CASADI, minv @ tau_cf, row_lo, row_hi),
                    data.scaled_violation(CASADI, tau_cf, tau_lo, tau_hi)]
    if m_in:
        limit_checks.append(data.scaled_violation(CASADI, ca.vertcat(*in_a) @ tau_cf, ca.vertcat(*in_lo),
                                                  ca.vertcat(*in_hi)))
    rows_met = 1
    if m_eq:
        b_all = ca.vertcat(*eq_b)
        rows_met = data.scaled_violation(CASADI, ca.vertcat(*eq_a) @ tau_cf, b_all, b_all) <= CLOSED_FORM_ROWS
    closed_form_ok = ca.logic_and(ca.logic_and(trace.damped == 0, rows_met),
                                  ca.mmax(ca.vertcat(*limit_checks)) <= 0.0)
    scale = ca.vertcat(1.0 + ca.fabs(b_eq), *([1.0 + ca.fmin(ca.fabs(ca.vertcat(*in_lo)),
                                                                ca.fabs(ca.vertcat(*in_hi)))] if m_in else []))
    outputs = [hess, grad, a_rows, lba, uba, lbx, ubx, fallback, scale, widened, closed_form_ok]
    return _TracedQP(previous, outputs, m_eq, m_in, [lvl for _, lvl, _ in ordered], n + 2 * r, a_rows.shape[0])


class _CompiledConic:
    """The conic and the KKT check of a :class:`CompiledQP`, bound to its compiled step's arrays."""

    def __init__(self, backend: CompiledQP, compiled: CompiledStep, traced: _TracedQP, previous: np.ndarray) -> None:
        n, nx, nc = compiled.n, traced.nx, traced.nc
        (hess, grad, a_t, lba, uba, lbx, ubx, self.fallback, self.scale, self.widened,
         self.closed_form_ok) = compiled.extra
        self.hess, self.grad, self.lba, self.uba, self.lbx, self.ubx = hess, grad, lba, uba, lbx, ubx
        self.a = a_t  # column-major (nc, nx) output: the memory casadi reads as A
        self.previous = previous  # bound to the data Function: previous command, rate flag
        self.command = previous[:n]  # τ − g of the last step [N m]
        opts = {"error_on_fail": False, **_default_options(backend.plugin, backend.max_iter)}
        self.x, self.cost, self.lam_a, self.lam_x = np.zeros(nx), np.zeros(1), np.zeros(nc), np.zeros(nx)
        self.x0 = np.zeros(nx)
        with quiet_stdout():
            self.conic = ca.conic("compiled_qp", backend.plugin, {"h": ca.Sparsity.dense(nx, nx),
                                                                  "a": ca.Sparsity.dense(nc, nx)}, opts)
            self.solver = BoundFunction(self.conic, [hess, grad, a_t, lba, uba, lbx, ubx, self.x0],
                                        [self.x, self.cost, self.lam_a, self.lam_x])
        check, _ = compile_function("compiled_qp_check", *_kkt_check(n, nx, nc, backend.feas_tol),
                                    backend.jit_active)
        self.tau, self.verdict = np.zeros(n), np.zeros(1)
        self.checker = BoundFunction(check, [self.x, self.lam_a, self.lam_x, hess, grad, a_t, lba, uba, lbx, ubx],
                                     [self.tau, self.verdict])
        self.n, self.m_eq, self.m_in = n, traced.m_eq, traced.m_in
        self.warm = backend.plugin == "qpoases"  # daqp takes no initial guess
        self.problem = compiled.problem
        # the relaxed stage (QPFormulation's "relaxed"): level 1 soft too, lower levels quadratic only
        r, s = self.m_eq + self.m_in, backend.settings
        levels = np.array(traced.row_levels, dtype=int)
        slack = np.concatenate([n + np.arange(r), n + r + np.arange(r)])
        first = np.concatenate([levels, levels]) == 0
        self._slack, self._first = slack, first
        self._relaxed = (np.full(2 * r, BIG), np.where(first, s.relaxed_l1, 0.0), np.where(first, s.relaxed_l2, np.nan))
        self.stage = "weighted"

    def solve(self) -> bool:
        """Solve the weighted QP in the buffers, then, if it has no certified answer, the relaxed
        one (every task row soft, the joint rows kept); True if one was accepted."""
        if self._solve():
            self.stage = "weighted"
            return True
        slack, first, nx = self._slack, self._first, len(self.x)
        diagonal = slack * (nx + 1)  # the flat column-major H's diagonal entries of the slacks
        saved = self.ubx[slack].copy(), self.grad[slack].copy(), self.hess[diagonal].copy()
        ub, g1, h2 = self._relaxed
        self.ubx[slack], self.grad[slack] = ub, g1
        self.hess[diagonal] = np.where(first, h2, saved[2])
        self.stage = "relaxed"
        try:
            return self._solve()
        finally:
            self.ubx[slack], self.grad[slack], self.hess[diagonal] = saved

    def _solve(self) -> bool:
        self.solver.call()
        self.checker.call()
        ok = bool(self.verdict[0] > 0.5)
        if ok and self.warm:
            self.x0[:] = self.x
        return ok

    def relaxed_tasks(self, tol: float) -> list[str]:
        """Tasks with a row violated by more than ``tol`` (scaled by 1 + the row's target)."""
        n, r = self.n, self.m_eq + self.m_in
        slack = self.x[n:n + r] - self.x[n + r:]
        bad = np.abs(slack) > tol * self.scale
        if not bad.any():
            return []
        names: list[str] = []
        eq, ineq = 0, self.m_eq
        for lv in self.problem.levels:  # by priority: each level's equality tasks, then its bounds
            for name, sl in zip(lv.task_names, lv.slices, strict=True):
                if bad[eq + sl.start:eq + sl.stop].any() and name not in names:
                    names.append(name)
            for name, sl in zip(lv.bound_names, lv.bound_slices, strict=True):
                if bad[ineq + sl.start:ineq + sl.stop].any() and name not in names:
                    names.append(name)
            eq += lv.size
            ineq += sum(s.stop - s.start for s in lv.bound_slices)
        return names


def _kkt_check(n: int, nx: int, nc: int, tol: float) -> tuple[list, list]:
    """Inputs and outputs of the KKT check of ``min ½ xᵀHx + gᵀx, lba ≤ A x ≤ uba, lbx ≤ x ≤ ubx`` from x
    and casadi's multipliers: τ = x[:n] clipped into the box [N m], and 1 if every scaled KKT measure
    is at most ``tol`` (0 also for a non-finite x or λ)."""
    sym = ca.SX.sym
    x, lam_a, lam_x, hess, grad = sym("x", nx), sym("lam_a", nc), sym("lam_x", nx), sym("H", nx, nx), sym("g", nx)
    a, l_a, u_a, l_x, u_x = sym("A", nc, nx), sym("lba", nc), sym("uba", nc), sym("lbx", nx), sym("ubx", nx)
    ax = a @ x
    scale_a = 1.0 + ca.fmin(ca.fabs(l_a), ca.fabs(u_a))
    scale_x = 1.0 + ca.fmin(ca.fabs(l_x), ca.fabs(u_x))
    primal = ca.fmax(ca.mmax(ca.fmax(l_a - ax, ax - u_a) / scale_a), ca.mmax(ca.fmax(l_x - x, x - u_x) / scale_x))
    hx, at_lam = hess @ x, a.T @ lam_a
    stationarity = ca.mmax(ca.fabs(hx + grad + at_lam + lam_x)
                           / (1.0 + ca.fabs(hx) + ca.fabs(grad) + ca.fabs(at_lam) + ca.fabs(lam_x)))

    def gap(lam, value, lo, hi, scale):
        # a multiplier may be nonzero only at its own bound
        product = ca.fmax(lam, 0.0) * ca.fmax(hi - value, 0.0) + ca.fmax(-lam, 0.0) * ca.fmax(value - lo, 0.0)
        return ca.mmax(product / ((1.0 + ca.fabs(lam)) * scale))

    complementarity = ca.fmax(gap(lam_a, ax, l_a, u_a, scale_a), gap(lam_x, x, l_x, u_x, scale_x))
    not_finite = ca.sum1(0.0 * x) + ca.sum1(0.0 * lam_a) + ca.sum1(0.0 * lam_x)  # NaN if any is (fmax drops NaN)
    worst = ca.mmax(ca.vertcat(primal, stationarity, complementarity)) + not_finite
    tau = ca.fmin(ca.fmax(x[:n], l_x[:n]), u_x[:n])
    return [x, lam_a, lam_x, hess, grad, a, l_a, u_a, l_x, u_x], [tau, worst <= tol]
