"""The weighted limited QP of any stack with its data traced into the compiled step, solved by daqp's C solver
(working set kept between steps) or a casadi conic, certified by its KKT conditions (docs/backends.md)."""

from __future__ import annotations

from functools import cache, partial

import casadi as ca
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI
from rcmqp.formulation.qp import level_pattern, qp_data, scaled_violation, stage_slack, task_groups
from rcmqp.limits.joint_limits import JointLimits, chosen
from rcmqp.limits.step import BIG, LimitState, fallback_torque, step_limits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Capabilities
from rcmqp.solvers.compiled.daqp_c import INFEASIBLE, DaqpSolver, library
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

    def __init__(self, plugin: str = "daqp", limits: JointLimits | None = None, settings: QPSettings | None = None,
                 max_iter: int = 200, feas_tol: float = 1e-6, jit: bool = True, closed_form_first: bool = True,
                 **options) -> None:
        if plugin not in PLUGINS:
            raise InvalidInputError(f"compiled QP: plugin must be one of {PLUGINS}, got {plugin!r}")
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available on this machine")
        QPSettings.check_tolerance(feas_tol, "compiled QP backend")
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
        self.settings.check_period(stack.dt, self.name)
        self._limits = chosen(self.limits, stack, robot)
        self._trace = StepTrace(robot, stack, self.null_space_compensation)
        self._compiled = self._qp = None

    def _build(self, data) -> CompiledStep:
        lib = library() if self.plugin == "daqp" else None  # None: daqp through casadi's conic
        outputs, relaxed = _qp_outputs(self._trace, self.settings, self._limits, lib is not None)
        compiled = CompiledStep(self._trace, data, self.jit, "qp_step", outputs)
        compiled.previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
        self._qp = _CompiledConic(self, compiled, outputs, relaxed, lib)
        return compiled

    def reset(self) -> None:
        """Forget the previous command (the rate bound starts from a zero command, or is off for
        one step with ``rate_from_zero=False``), the solver's working set and the counters."""
        if self._qp is not None:
            self._qp.previous[:-1] = 0.0
            self._qp.previous[-1] = 1.0 if self.settings.rate_from_zero else 0.0
            self._qp.restart()
        self.status = "none"
        self.clipped_steps = 0
        self._raw: np.ndarray | None = None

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

    @property
    def raw_torque(self) -> np.ndarray | None:
        """The last step's torque before the clip into the box [N m] (None: it ended in the fallback)."""
        return None if self._raw is None else self._raw.copy()

    def _run(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        compiled = self._prepare(terms)
        self.problem = compiled.run(q, dq, t)
        qp = self._qp
        widened, certified = qp.flags.tolist()
        if certified and self.closed_form_first:
            tau = self._raw = compiled.tau  # the certified minimizer (see _qp_outputs)
            qp.command[:] = compiled.command
            qp.stage, key = "closed-form", (0.0, widened)
        elif verdict := qp.solve():  # the check wrote τ − g into qp.command
            _, clipped, violated = verdict
            tau, self._raw, key = qp.tau, qp.raw, (violated, widened)
            self.clipped_steps += clipped > 0.5
        else:
            tau, self._raw, key = qp.fallback, None, None
            np.subtract(tau, self.problem.g, out=qp.command)
        self.status = qp.status(key)
        qp.previous[-1] = 1.0
        return tau, qp.command

    def solve(self, problem):
        raise InvalidInputError(f"{self.name}: evaluates whole steps (Controller); use QPBackend for a given problem")


STAGES = ("weighted", "relaxed")


def _qp_outputs(trace: StepTrace, s: QPSettings, lims: JointLimits, row_major: bool) -> tuple[list, list]:
    """The data Function's outputs (the weighted stage's g', rows (``row_major``: daqp's order), bounds of [x'; rows],
    L, the fallback torque, the row scales, [widened, the closed form is the minimizer]) and the relaxed stage's
    four arrays, traced (the layout: docs/backends.md)."""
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
    # solved with τ = L y, M = L Lᵀ: H' = diag(slack weights, I) is constant per stage, the torque box becomes the
    # rows L y, y is free (±BIG)
    chol, unbounded, out = trace.chol, ca.DM.ones(n) * BIG, {}
    a_y, c_y, g_y = qp.A[:, :n] @ chol, qp.C[:, :n] @ chol, chol.T @ qp.g[:n]  # once: SX shares no subexpressions
    for stage in STAGES:
        _, _, cols, lb_s, ub_s, g_s = _stage_columns(level_pattern(problem), s, stage, n)
        slack = (n + cols).tolist()
        rows = ca.vertcat(ca.horzcat(ca.DM.zeros(n, cols.size), chol), ca.horzcat(qp.A[:, slack], a_y),
                          ca.horzcat(qp.C[:, slack], c_y))
        out[stage] = [ca.vertcat(g_s, g_y), rows.T if row_major else rows, ca.vertcat(lb_s, -unbounded, qp.lb[:n],
                      qp.b, qp.l), ca.vertcat(ub_s, unbounded, qp.ub[:n], qp.b, qp.u)]
    return [*out["weighted"], chol, fallback_torque(CASADI, state, tau, limits), qp.scale,
            ca.vertcat(ca.SX(limits.widened) > 0, certified)], out["relaxed"]


def _stage_columns(pattern: tuple, settings: QPSettings, stage: str, n: int) -> tuple[np.ndarray, ...]:
    """The slack rows ``stage`` leaves free, H' = diag(their weights, 1 for y), their columns in [p; m] and their
    lower and upper bounds and linear weights (the rows it fixes at 0 have no slack)."""
    lb, ub, g, h = stage_slack(pattern, settings, stage)
    r = lb.size // 2
    kept = np.flatnonzero((lb[:r] != ub[:r]) | (lb[r:] != ub[r:]))
    cols = np.concatenate([kept, r + kept])
    if np.any(np.delete(np.concatenate([lb, ub]), np.concatenate([cols, 2 * r + cols]))):
        raise InvalidInputError(f"compiled QP: stage {stage!r} fixes a slack at a nonzero value")
    return kept, np.concatenate([h[cols], np.ones(n)]), cols, lb[cols], ub[cols], g[cols]


class _CompiledConic:
    """The stages of a :class:`CompiledQP` (weighted, then relaxed where it has no certified answer): the weighted on
    its compiled step's arrays, the relaxed on own arrays taking the weighted's y part and row bounds where it is
    solved; and their shared answer: the raw and the clipped τ, τ − g [N m] and the verdict."""

    def __init__(self, backend: CompiledQP, compiled: CompiledStep, traced: list, relaxed: list, lib) -> None:
        n, problem = compiled.n, compiled.problem
        pairs = list(zip(compiled.extra, traced, strict=True))  # (array, its traced expression)
        constants = [ca.evalf(_constants_of(ca.SX(*expr.shape), expr)).full().ravel(order="F") for expr in relaxed]
        arrays = {"weighted": pairs[:4], "relaxed": list(zip(constants, relaxed, strict=True))}
        *_, self.fallback, scale, self.flags = compiled.extra
        self.previous = compiled.previous  # bound to the data Function: previous command, rate flag
        self.command = self.previous[:n]  # τ − g of the last step [N m], written by the check
        self.groups = task_groups(problem.levels)
        self.status = cache(partial(_status, tuple(dict.fromkeys(name for name, _ in self.groups))))  # no cycle
        self.raw, self.tau, self.verdict = np.zeros(n), np.zeros(n), np.zeros(3)
        shared = (scale, pairs[-4], problem.g, [self.raw, self.tau, self.command, self.verdict], compiled.jit_active)
        equalities, pattern = sum(lv.size for lv in problem.levels), level_pattern(problem)
        self.stages = {stage: _Stage(backend, lib, n, arrays[stage], equalities, self.groups,
                                     *_stage_columns(pattern, backend.settings, stage, n)[:2], *shared,
                                     feasible=stage == "relaxed") for stage in STAGES}
        self._weighted, self._relaxed = self.stages.values()
        self._copies = list(zip(self._relaxed.shared, self._weighted.shared, strict=True))
        self.tau_lo, self.tau_hi = self._weighted.tau_lo, self._weighted.tau_hi  # the torque box [N m]
        self.stage = "weighted"

    def solve(self) -> list | None:
        """Solve the weighted QP, then, if it has no certified answer, the relaxed one (every task row soft, the
        joint rows kept): the accepted stage's verdict, or None; a solver error (casadi refuses ill-posed data with an
        exception) is a failed solve, so the step ends in the fallback, never in a crash."""
        try:
            self.stage = "weighted"
            verdict = self._weighted.solve()
            if verdict is None:
                self.stage = "relaxed"
                for relaxed, weighted in self._copies:
                    relaxed[...] = weighted
                verdict = self._relaxed.solve()
            return verdict
        except Exception:
            self.restart()
            return None

    def restart(self) -> None:
        """The next solve of every stage starts from the equality rows only."""
        for stage in self.stages.values():
            stage.cold = True


def _status(tasks: tuple, key: tuple | None) -> str:
    """The status of (the check's violation code, widened), or of None (the fallback): "solved" or
    "relaxed:<tasks>" naming the ``tasks`` with a row violated beyond the tolerance, "+joint_braking" if widened."""
    if key is None:
        return "fallback:solver"
    code, widened = key
    names = [name for i, name in enumerate(tasks) if int(code) >> i & 1]
    return ("relaxed:" + "+".join(names) if names else "solved") + ("+joint_braking" if widened else "")


class _Stage:
    """One stage's solver on its arrays of the compiled step (g', rows, the bounds of [x'; rows]) and its KKT check:
    daqp's C solver (its working set kept from step to step: the warm start) or a casadi conic; ``feasible``: the stage
    is feasible by construction (the relaxed), so daqp's INFEASIBLE there proves nothing."""

    def __init__(self, backend: CompiledQP, lib, n: int, arrays: list, equalities: int, groups: list,
                 kept: np.ndarray, hess: np.ndarray, scale: np.ndarray, chol: tuple, g: np.ndarray,
                 outputs: list, jit: bool, feasible: bool) -> None:
        (grad, _), (rows, _), (lower, _), (upper, _) = arrays
        nx, m = grad.size, lower.size
        self.x, self.lam = np.zeros(nx), np.zeros(m)  # x' and the multipliers of [x'; rows]
        self.tau_lo, self.tau_hi = lower[nx:nx + n], upper[nx:nx + n]
        a = rows.reshape(m - nx, nx) if lib is not None else rows.reshape(nx, m - nx).T  # the rows' matrix
        self.shared = (grad[nx - n:], a[:, nx - n:], lower[nx:], upper[nx:])  # what does not depend on the stage
        self.cold, self.lib, self.daqp, self.feasible = True, lib, None, feasible
        if lib is not None:  # daqp is set up at the first solve, on the first step's data
            sense = np.zeros(m, dtype=np.intc)
            sense[nx + n:nx + n + equalities] = 5  # the task equality rows
            self._problem = (lib, np.diag(hess), grad, a, upper, lower, sense, self.x, self.lam,
                             backend.max_iter, 1e-13, 1e-9)
        else:
            opts = {"error_on_fail": False, **_default_options(backend.plugin, backend.max_iter)}
            if backend.plugin == "daqp":
                opts["daqp"]["primal_tol"] = 1e-9
            self.x0 = np.zeros(nx)
            with quiet_stdout():
                conic = ca.conic("compiled_qp", backend.plugin, {"h": ca.Sparsity.diag(nx),
                                                                 "a": ca.Sparsity.dense(m - nx, nx)}, opts)
                if backend.plugin == "qpoases":
                    conic = _rows_equilibrated(conic)
                self.conic = BoundFunction(conic, [hess, grad, rows, lower[nx:], upper[nx:], lower[:nx], upper[:nx],
                                                   self.x0], [self.x, np.zeros(1), self.lam[nx:], self.lam[:nx]])
        inputs = [(self.x, None), (self.lam, None), *arrays, (scale, None), chol, (g, None)]
        check = _kkt_check(inputs, kept, hess, backend.feas_tol, groups, lib is not None)
        check, _ = compile_function("compiled_qp_check", *check, jit)
        self.checker = BoundFunction(check, [array for array, _ in inputs], outputs)
        self.verdict = outputs[3]

    def solve(self) -> list | None:
        """daqp from its last working set, again from the equality rows if that gives no certified answer and is not
        daqp's INFEASIBLE on a stage that can be infeasible (at most two solves), or the conic: the verdict if the KKT
        check certifies the answer, else None."""
        if self.lib is None:
            verdict = self._certified() if self.conic.call() is not False else None
            if verdict:
                self.x0[:] = self.x  # qpoases takes the last answer as its initial guess
            return verdict
        daqp = self.daqp
        if daqp is None:
            daqp = self.daqp = DaqpSolver(*self._problem)
        cold = self.cold
        verdict = self._certified() if daqp.solve(cold) else None
        if not (verdict or cold or (daqp.result.exitflag == INFEASIBLE and not self.feasible)):
            verdict = self._certified() if daqp.solve(True) else None
        self.cold = verdict is None
        return verdict

    def _certified(self) -> list | None:
        """The check's verdict on the solver's answer if it certifies it, else None."""
        self.checker.call()
        verdict = self.verdict.tolist()
        return verdict if verdict[0] > 0.5 else None


def _rows_equilibrated(conic: ca.Function) -> ca.Function:
    """``conic`` solving its QP with each row of A and the row's bounds divided by the row's 2-norm (a zero row as it
    is), the rows' multipliers mapped back: qpOASES refuses some relaxed stages on the raw rows (docs/backends.md)."""
    conic.release(conic.checkout())  # its memory made now (under quiet_stdout: qpOASES prints its banner)
    names = conic.name_in()
    sym = {name: ca.MX.sym(name, conic.sparsity_in(name)) for name in names}
    norm = ca.sqrt(ca.sum2(sym["a"] ** 2))
    d = 1.0 / (norm + (norm == 0))
    out = conic.call({**sym, "a": sym["a"] * ca.repmat(d, 1, sym["a"].shape[1]), "lba": d * sym["lba"],
                      "uba": d * sym["uba"], "lam_a0": sym["lam_a0"] / d})
    out["lam_a"] = d * out["lam_a"]
    return ca.Function(conic.name(), [sym[name] for name in names], [out[name] for name in conic.name_out()],
                       names, conic.name_out())


def _kkt_check(inputs: list, kept: np.ndarray, hess: np.ndarray, tol: float, groups: list, transposed: bool
               ) -> tuple[list, list]:
    """The KKT check of ``min ½ xᵀHx + gᵀx, lo ≤ [x; A x] ≤ hi`` (H = diag(``hess``)) on ``inputs`` (array, traced
    expression or None) of x, λ, g, A, lo, hi, the scales, L, gravity: (inputs, outputs: raw and clipped τ, τ − g [N m],
    [KKT ≤ tol and finite, clip moved τ, Σ 2^i over the tasks i with a row violated]); docs/backends.md."""
    symbols = [ca.SX.sym(f"in{i}", *(array.size, 1) if traced is None else traced.shape)
               for i, (array, traced) in enumerate(inputs)]
    x, lam, grad, a_in, lo, hi, scale, chol, gravity = (_constants_of(sym, traced) for sym, (_, traced)
                                                        in zip(symbols, inputs, strict=True))
    k, nx, n = kept.size, x.numel(), chol.shape[0]
    a = a_in.T if transposed else a_in
    z = ca.vertcat(x, a @ x)
    scale_z = 1.0 + ca.fmin(ca.fabs(lo), ca.fabs(hi))
    primal = ca.mmax(ca.fmax(lo - z, z - hi) / scale_z)
    hx, at_lam, lam_x = ca.DM(hess) * x, a.T @ lam[nx:], lam[:nx]
    stationarity = ca.mmax(ca.fabs(hx + grad + at_lam + lam_x)
                           / (1.0 + ca.fabs(hx) + ca.fabs(grad) + ca.fabs(at_lam) + ca.fabs(lam_x)))
    # a multiplier may be nonzero only at its own bound
    gap = ca.fmax(lam, 0.0) * ca.fmax(hi - z, 0.0) + ca.fmax(-lam, 0.0) * ca.fmax(z - lo, 0.0)
    complementarity = ca.mmax(gap / ((1.0 + ca.fabs(lam)) * scale_z))
    # fmax drops NaN and SX simplifies 0·x to 0: a sum of magnitudes is what a NaN or inf reaches
    finite = ca.sum1(ca.fabs(x)) + ca.sum1(ca.fabs(lam)) < ca.inf
    worst = ca.mmax(ca.vertcat(primal, stationarity, complementarity))
    raw = chol @ x[2 * k:]
    tau = ca.fmin(ca.fmax(raw, lo[nx:nx + n]), hi[nx:nx + n])
    bad = ca.fabs(x[:k] - x[k:2 * k]) > tol * scale[kept.tolist()]  # the rows a stage fixes are met
    where = {int(row): i for i, row in enumerate(kept)}
    names = list(dict.fromkeys(name for name, _ in groups))
    violated = [ca.mmax(ca.vertcat(ca.SX(0), *(bad[where[j]] for name, rows in groups if name == task
                                                for j in rows if j in where))) for task in names]
    code = sum((2.0 ** i * v for i, v in enumerate(violated)), ca.SX(0))
    verdict = ca.vertcat(ca.logic_and(worst <= tol, finite), ca.mmax(ca.fabs(tau - raw)) > CLIP_TOLERANCE, code)
    return symbols, [raw, tau, tau - gravity, verdict]


def _constants_of(symbol: ca.SX, traced: ca.SX | None) -> ca.SX:
    """``symbol`` with each entry that its ``traced`` expression has constant (the layout's zeros and ±1, the slacks'
    bounds) replaced by that constant: the check skips their products, on the same values the solver reads."""
    if traced is None:
        return symbol
    traced, out = ca.densify(traced), ca.SX(symbol)
    for i, j in np.ndindex(*symbol.shape):
        if traced[i, j].is_constant():
            out[i, j] = traced[i, j]
    return out
