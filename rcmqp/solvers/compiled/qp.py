"""The weighted limited QP of any stack with its data traced into the compiled step, solved by daqp (working
set kept between steps) or a casadi conic, certified by its KKT conditions (docs/backends.md)."""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import daqp
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI
from rcmqp.formulation.qp import level_pattern, qp_data, relaxed_names, scaled_violation, stage_slack, task_groups
from rcmqp.limits.base import LimitState
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.limits.step import BIG, SortedLimits, fallback_torque, sort_limits, step_limits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Capabilities
from rcmqp.solvers.compiled.trace import BoundFunction, CompiledBackend, CompiledStep, StepTrace, compile_function
from rcmqp.solvers.qp.backend import CLIP_TOLERANCE
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.qp.casadi_backend import _default_options, quiet_stdout
from rcmqp.solvers.qp.formulation import QPSettings

PLUGINS = ("daqp", "qpoases")
"""conic plugins offered (exact active-set solvers)."""

CLOSED_FORM_ROWS = 1e-9
"""Scaled residual of a level's rows [1] under which the closed form counts as meeting them."""


class CompiledQP(CompiledBackend):
    """The weighted limited QP of any stack, compiled: plugin "daqp" or "qpoases", limits (default the stack's,
    else the robot's), QPSettings (mode "weighted"; its budget's iterations replace max_iter), feas_tol (KKT
    certificate), closed_form_first (the closed form unsolved where it is the minimizer); docs/backends.md."""

    capabilities = Capabilities(inequality_rows=True, limits=True, compiled=True)

    def __init__(self, plugin: str = "daqp", limits=None, settings: QPSettings | None = None, max_iter: int = 200,
                 feas_tol: float = 1e-6, jit: bool = True, closed_form_first: bool = True, **options) -> None:
        if plugin not in PLUGINS:
            raise InvalidInputError(f"compiled QP: plugin must be one of {PLUGINS}, got {plugin!r}")
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available on this machine")
        settings = QPSettings.resolve(settings, options, "compiled QP")
        if settings.mode != "weighted":
            raise InvalidInputError(f"compiled QP supports mode 'weighted' only, got {settings.mode!r}")
        self.null_space_compensation = settings.null_space_compensation
        self.jit = jit
        self.plugin = plugin
        self.name = f"qp-compiled-{plugin}"
        self.settings = settings
        self.limits = limits
        self.max_iter = settings.budget.iterations or max_iter
        self.budget = Budget(iterations=self.max_iter)
        """Its solve is bounded by iterations only (casadi's conics take no time limit), also under a deadline."""
        self.feas_tol = feas_tol
        self.closed_form_first = closed_form_first
        self._qp: _CompiledConic | None = None
        self.reset()

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        limits = self.limits
        if limits is None:
            limits = stack.limits if stack.limits else robot.limits
        if isinstance(limits, JointLimits) and limits.n != robot.n:
            raise InvalidInputError(f"compiled QP: the limits have {limits.n} joints, the robot {robot.n}")
        self._sorted = sort_limits(limits, robot.n)
        self._trace = StepTrace(robot, stack, self.null_space_compensation)
        self._compiled = self._qp = None

    def _build(self, data) -> CompiledStep:
        outputs = _qp_outputs(self._trace, self.settings, self._sorted, self.plugin == "daqp")
        compiled = CompiledStep(self._trace, data, self.jit, "qp_step", outputs)
        compiled.previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
        self._qp = _CompiledConic(self, compiled, compiled.previous)
        return compiled

    def reset(self) -> None:
        """Forget the previous command (the rate bound starts from a zero command, or is off for
        one step with ``rate_from_zero=False``), the solver's working set and the counters."""
        if self._qp is not None:
            self._qp.previous[:-1] = 0.0
            self._qp.previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
            self._qp.models.clear()
        self.status = "none"
        self.clipped_steps = 0
        self.raw_torque: np.ndarray | None = None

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

    def _run(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        compiled = self._prepare(terms)
        self.problem = problem = compiled.run(q, dq, t)
        qp = self._qp
        braking = "+joint_braking" if qp.widened[0] > 0.5 else ""
        if self.closed_form_first and qp.closed_form_ok[0] > 0.5:
            tau = compiled.tau  # the certified minimizer (see _qp_outputs)
            self.raw_torque = tau.copy()
            self.status = "solved" + braking
            qp.stage = "closed-form"
        elif self._solved(qp):
            self.raw_torque = qp.raw.copy()
            tau = qp.tau
            if qp.verdict[1] > 0.5:
                self.clipped_steps += 1
            self.status = qp.relaxed_status() + braking
        else:
            self.raw_torque = None
            tau = qp.fallback
            self.status = "fallback:solver"
        np.subtract(tau, problem.g, out=qp.command)
        qp.previous[-1] = 1.0
        return tau, qp.command

    @staticmethod
    def _solved(qp: _CompiledConic) -> bool:
        """Whether the solver gave a certified answer; a solver error (casadi refuses ill-posed data
        with an exception) is a failed solve, so the step ends in the fallback, never in a crash."""
        try:
            return qp.solve()
        except Exception:
            qp.models.clear()
            return False

    def solve(self, problem):
        raise InvalidInputError(f"{self.name}: evaluates whole steps (Controller); use QPBackend for a given problem")


def _qp_outputs(trace: StepTrace, s: QPSettings, lims: SortedLimits, row_major: bool) -> list:
    """The QP outputs of the traced step (its rate bound on the trace's previous command): H, g, the rows
    [A; C] (``row_major``: their transpose, daqp's memory order), [lb; b; l], [ub; b; u], the fallback
    torque, the row scales, widened, and whether the closed form is the minimizer."""
    problem, n, previous = trace.problem, trace.n, trace.previous
    state = LimitState(problem.q, problem.dq, problem.M, problem.Minv, problem.h, problem.g, previous[:n],
                       previous[n], s.dt)
    limits = step_limits(CASADI, lims, state, s.brake_fraction, s.brake_acc, s.brake_acc_min)
    qp = qp_data(CASADI, problem, limits, s)
    # the closed form τ_cf meets every level exactly (none damped) and no limit binds it: then it is the
    # QP's minimizer (the same objective; constraints it satisfies cannot move a convex problem's optimum)
    tau = trace.tau
    rows_met = scaled_violation(CASADI, qp.A[:, :n] @ tau, qp.b, qp.b) <= CLOSED_FORM_ROWS if qp.b.numel() else 1
    free = ca.fmax(scaled_violation(CASADI, qp.C[:, :n] @ tau, qp.l, qp.u),
                   scaled_violation(CASADI, tau, qp.lb[:n], qp.ub[:n])) <= 0.0
    certified = ca.logic_and(ca.logic_and(trace.damped == 0, rows_met), free)
    # solved in x' = [p; m; y] with τ = L y, M = L Lᵀ: H' = diag(slack weights, I) is constant, the torque box
    # becomes rows L y, the slack bounds stay simple bounds (daqp's go first)
    chol = _cholesky(problem.M)
    slack = qp.g.numel() - n
    rows = ca.vertcat(ca.horzcat(ca.DM.zeros(n, slack), chol), ca.horzcat(qp.A[:, n:], qp.A[:, :n] @ chol),
                      ca.horzcat(qp.C[:, n:], qp.C[:, :n] @ chol))
    grad = ca.vertcat(qp.g[n:], chol.T @ qp.g[:n])
    lower = ca.vertcat(qp.lb[n:], qp.lb[:n], qp.b, qp.l)
    upper = ca.vertcat(qp.ub[n:], qp.ub[:n], qp.b, qp.u)
    return [grad, rows.T if row_major else rows, lower, upper, chol, fallback_torque(CASADI, state, tau, limits),
            qp.scale, ca.SX(limits.widened) > 0, certified]


def _cholesky(m: ca.SX) -> ca.SX:
    """The lower triangular L with m = L Lᵀ of a symmetric positive definite m, unrolled."""
    n = m.shape[0]
    low = [[ca.SX(0)] * n for _ in range(n)]
    for j in range(n):
        low[j][j] = ca.sqrt(m[j, j] - sum((low[j][k] ** 2 for k in range(j)), ca.SX(0)))
        for i in range(j + 1, n):
            low[i][j] = (m[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), ca.SX(0))) / low[j][j]
    return ca.vertcat(*[ca.horzcat(*row) for row in low])


class _CompiledConic:
    """The solver and the KKT check of a :class:`CompiledQP`, bound to its compiled step's arrays: daqp called
    directly on them (its working set kept from step to step: the warm start), or a casadi conic (qpoases)."""

    def __init__(self, backend: CompiledQP, compiled: CompiledStep, previous: np.ndarray) -> None:
        n, problem = compiled.n, compiled.problem
        grad, rows, lower, upper, chol, self.fallback, scale, self.widened, self.closed_form_ok = compiled.extra
        nx = grad.size
        nc, slack = lower.size - (nx - n), nx - n
        self.previous = previous  # bound to the data Function: previous command, rate flag
        self.command = previous[:n]  # τ − g of the last step [N m]
        self.tau_lo, self.tau_hi = lower[slack:slack + n], upper[slack:slack + n]  # the torque box [N m]
        self.x, self.lam_a, self.lam_x = np.zeros(nx), np.zeros(nc), np.zeros(nx)
        self.models = {}
        self.daqp = backend.plugin == "daqp"
        # the stages' constant parts: H', and the bounds and weights of the slacks (in x' order)
        pattern = level_pattern(problem)
        self.hess, self.hess_diagonal = np.zeros((nx, nx)), np.zeros(nx)
        self.lbx, self.ubx = np.full(nx, -BIG), np.full(nx, BIG)
        self._stages = {}
        for stage in ("weighted", "relaxed"):
            lb_s, ub_s, g_s, h_s = stage_slack(pattern, backend.settings, stage)
            self._stages[stage] = (np.diag(np.concatenate([h_s, np.ones(n)])), lb_s, ub_s, g_s)
        self._grad, self._lower, self._upper, self._slack = grad, lower, upper, slack
        self._configure("weighted")
        if self.daqp:
            self.data = (grad, rows.reshape(nc, nx), upper, lower)
            self.sense = np.zeros(slack + nc, dtype=np.intc)
            eq = slack + n + sum(lv.size for lv in problem.levels)
            self.sense[slack + n:eq] = 5  # the task equality rows
            self.settings = {"iter_limit": backend.max_iter, "zero_tol": 1e-13, "primal_tol": 1e-9}
            self.solver = SimpleNamespace(call=self._daqp)  # under the name of a bound Function's call
        else:
            opts = {"error_on_fail": False, **_default_options(backend.plugin, backend.max_iter)}
            self.x0, cost = np.zeros(nx), np.zeros(1)
            with quiet_stdout():
                conic = ca.conic("compiled_qp", backend.plugin, {"h": ca.Sparsity.dense(nx, nx),
                                                                 "a": ca.Sparsity.dense(nc, nx)}, opts)
                self.solver = BoundFunction(conic, [self.hess, grad, rows, lower[slack:], upper[slack:], self.lbx,
                                                    self.ubx, self.x0], [self.x, cost, self.lam_a, self.lam_x])
        groups = task_groups(problem.levels)
        check, _ = compile_function("compiled_qp_check", *_kkt_check(n, nx, nc, backend.feas_tol, groups, self.daqp),
                                    compiled.jit_active)
        self.raw, self.tau, self.verdict, self.violated = np.zeros(n), np.zeros(n), np.zeros(2), np.zeros(len(groups))
        self.checker = BoundFunction(check, [self.x, self.lam_a, self.lam_x, self.hess_diagonal, grad, rows,
                                             lower[slack:], upper[slack:], self.lbx, self.ubx, scale, chol],
                                     [self.raw, self.tau, self.verdict, self.violated])
        self.groups, self._statuses = groups, {}

    def solve(self) -> bool:
        """Solve the weighted QP in the buffers, then, if it has no certified answer, the relaxed
        one (every task row soft, the joint rows kept); True if one was accepted."""
        self.stage = "weighted"
        if self._solve():
            return True
        self._configure("relaxed")
        try:
            if self._solve():
                return True
            self.models.clear()  # daqp: set up afresh after a step without an answer
            return False
        finally:
            self._configure("weighted")  # the buffers as the next step's weighted stage expects them
            self.stage = "relaxed"

    def _configure(self, stage: str) -> None:
        """The stage's H' and slack bounds and weights (the next data Function call rewrites the latter)."""
        hess, lb_s, ub_s, g_s = self._stages[stage]
        k = self._slack
        self.hess[...] = hess
        self.hess_diagonal[:] = hess.diagonal()
        self.lbx[:k], self.ubx[:k] = lb_s, ub_s
        self._lower[:k], self._upper[:k], self._grad[:k] = lb_s, ub_s, g_s
        self.stage = stage

    def _solve(self) -> bool:
        ok = self.solver.call() is not False  # daqp's call says whether it found an answer
        if ok:
            self.checker.call()
            ok = bool(self.verdict[0] > 0.5)
        if ok and not self.daqp:
            self.x0[:] = self.x  # qpoases takes the last answer as its initial guess
        return ok

    def _daqp(self) -> bool:
        """daqp on the buffers, one model per stage (each keeps pointers to them and its own constant H'): set
        up on first use (or after a step without an answer), else refreshed, so each solve starts from the
        working set of that stage's previous solve."""
        model = self.models.get(self.stage)
        grad, rows, upper, lower = self.data
        if model is None:
            model = self.models[self.stage] = daqp.Model()
            model.setup(self._stages[self.stage][0], grad, rows, upper, lower, self.sense)
            model.settings = self.settings
        else:  # naming the arrays refreshes daqp's data from them (blower with bupper)
            model.update(f=grad, A=rows, bupper=upper)
        x, _, flag, info = model.solve()
        if flag != 1:
            return False
        self.x[:] = x
        lam, k = info["lam"], self._slack
        self.lam_x[:k] = lam[:k]
        self.lam_a[:] = lam[k:]
        return True

    def relaxed_status(self) -> str:
        """"solved", or "relaxed:<tasks>" naming the tasks with a row violated beyond the tolerance."""
        key = self.violated.tobytes()
        status = self._statuses.get(key)
        if status is None:
            names = relaxed_names(self.groups, self.violated > 0.5)
            status = self._statuses[key] = "relaxed:" + "+".join(names) if names else "solved"
        return status


def _kkt_check(n: int, nx: int, nc: int, tol: float, groups: list, transposed: bool) -> tuple[list, list]:
    """The KKT check of ``min ½ xᵀHx + gᵀx, lba ≤ A x ≤ uba, lbx ≤ x ≤ ubx`` (H diagonal, x = [p; m; y], τ = L y,
    the torque box first in A): the raw and the clipped τ [N m], [scaled KKT ≤ tol and finite, clip moved τ],
    and per task group whether a row is violated beyond tol (inputs, outputs; docs/backends.md)."""
    sym = ca.SX.sym
    x, lam_a, lam_x, hess, grad = sym("x", nx), sym("lam_a", nc), sym("lam_x", nx), sym("H", nx), sym("g", nx)
    a_in = sym("A", *((nx, nc) if transposed else (nc, nx)))
    a = a_in.T if transposed else a_in
    l_a, u_a, l_x, u_x = sym("lba", nc), sym("uba", nc), sym("lbx", nx), sym("ubx", nx)
    r = (nx - n) // 2
    scale, chol = sym("scale", r), sym("L", n, n)
    ax = a @ x
    scale_a = 1.0 + ca.fmin(ca.fabs(l_a), ca.fabs(u_a))
    scale_x = 1.0 + ca.fmin(ca.fabs(l_x), ca.fabs(u_x))
    primal = ca.fmax(ca.mmax(ca.fmax(l_a - ax, ax - u_a) / scale_a), ca.mmax(ca.fmax(l_x - x, x - u_x) / scale_x))
    hx, at_lam = hess * x, a.T @ lam_a
    stationarity = ca.mmax(ca.fabs(hx + grad + at_lam + lam_x)
                           / (1.0 + ca.fabs(hx) + ca.fabs(grad) + ca.fabs(at_lam) + ca.fabs(lam_x)))

    def gap(lam, value, lo, hi, scale):
        # a multiplier may be nonzero only at its own bound
        product = ca.fmax(lam, 0.0) * ca.fmax(hi - value, 0.0) + ca.fmax(-lam, 0.0) * ca.fmax(value - lo, 0.0)
        return ca.mmax(product / ((1.0 + ca.fabs(lam)) * scale))

    complementarity = ca.fmax(gap(lam_a, ax, l_a, u_a, scale_a), gap(lam_x, x, l_x, u_x, scale_x))
    # fmax drops NaN and SX simplifies 0·x to 0: a sum of magnitudes is what a NaN or inf reaches
    finite = ca.sum1(ca.fabs(x)) + ca.sum1(ca.fabs(lam_a)) + ca.sum1(ca.fabs(lam_x)) < ca.inf
    worst = ca.mmax(ca.vertcat(primal, stationarity, complementarity))
    raw = chol @ x[2 * r:]
    tau = ca.fmin(ca.fmax(raw, l_a[:n]), u_a[:n])
    bad = ca.fabs(x[:r] - x[r:2 * r]) > tol * scale
    violated = ca.vertcat(*[ca.mmax(bad[rows.tolist()]) for _, rows in groups]) if groups else ca.SX(0, 1)
    verdict = ca.vertcat(ca.logic_and(worst <= tol, finite), ca.mmax(ca.fabs(tau - raw)) > CLIP_TOLERANCE)
    return [x, lam_a, lam_x, hess, grad, a_in, l_a, u_a, l_x, u_x, scale, chol], [raw, tau, verdict, violated]
