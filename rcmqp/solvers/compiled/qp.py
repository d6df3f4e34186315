"""The limited QP step with its data built by one compiled casadi Function: :class:`CompiledQP`.

A drop-in backend, ``Controller(robot, stack, CompiledQP("daqp"))`` or
``make_backend("qp", solver="compiled:daqp", robot=robot)``, for exactly the stack
:class:`~rcmqp.solvers.compiled.closed_form.CompiledClosedForm` supports (2d RCM, tip, optional posture; else
:class:`~rcmqp.exceptions.InvalidInputError`), in the weighted mode of
:mod:`rcmqp.solvers.qp.formulation` (RCM hard, tip slacked by the exact penalty) with torque,
torque-rate and joint-limit bounds. Per step (``Controller`` calls :meth:`CompiledQP.fused_step`):

1. pinocchio's ``computeAllTerms`` and M⁻¹, the references in Python, then one call of a compiled
   SX Function reading pinocchio's ``Data`` in place (as the compiled closed form). Besides the
   closed-form torque and the log quantities it writes the whole QP, straight into the arrays
   bound to the conic's input buffer, in x = [τ (n); p (3); m (3)] (s = p − m the tip slack)::

       minimize   ½ (τ − τ_f)ᵀ M⁻¹ (τ − τ_f) + w1 Σ (p + m) + ½ w2 (‖p‖² + ‖m‖²)
       subject to J_c M⁻¹ τ = r_c + J_c M⁻¹ h                 (RCM, hard)
                  J_t M⁻¹ τ − (p − m) = r_t + J_t M⁻¹ h       (tip, slacked)
                  q̈_lo + M⁻¹ h ≤ M⁻¹ τ ≤ q̈_hi + M⁻¹ h         (joint limits)
                  τ_lo ≤ τ ≤ τ_hi (torque ∩ rate box),  0 ≤ p, m

   with τ_f the free reference (τ_0 + h with null-space compensation), the same data as
   :class:`~rcmqp.solvers.qp.formulation.QPFormulation` in its "weighted" stage (the RCM slack
   variables, fixed at zero there, are left out), the acceleration bounds of
   :func:`~rcmqp.solvers.qp.formulation.joint_acceleration_bounds` and the clipped closed-form torque
   (the fallback).
2. ``casadi.conic`` (daqp by default, qpoases as option) through a preallocated buffer.
3. A second, small compiled Function checks the answer (largest scaled violation of every row and
   bound, NaN if any entry is not finite; the tip slack) and clips τ into the box.

casadi cannot call a conic inside an SX Function, and an MX graph around it would hide the
solver's success flag, so these are three buffer calls; Python only moves no data between them.

Status per step: "solved" (every row met), "tip_relaxed" (RCM held, tip relaxed), "fallback" (the
solver failed or its answer fails the check: the closed-form torque clipped into the torque box,
already computed in step 1, so the step's time stays bounded by one capped solve). With
``hard_first`` the all-hard QP is tried first (same buffers, slack bounds closed), the weighted one
only if that fails and the time budget is not spent; with ``sticky`` (default) a failed hard QP is
skipped on the next steps until the weighted one meets the tip exactly again. Mode "cascade" is not offered here.
:meth:`CompiledQP.solve` (a given :class:`~rcmqp.formulation.problem.Problem`, outside the fused path) uses the
uncompiled :class:`~rcmqp.solvers.qp.casadi_backend.CasadiBackend` with the same plugin and settings.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.qp.casadi_backend import CasadiBackend, _default_options
from rcmqp.solvers.qp.formulation import BIG, QPSettings

PLUGINS = ("daqp", "qpoases")
"""conic plugins offered (exact active-set solvers; both solve this 13-variable QP in µs)."""

TIP_ROWS = 3

_LOG_WEIGHTED_OK = (("weighted", True),)
_LOG_WEIGHTED_FAILED = (("weighted", False),)


class CompiledQP(CompiledClosedForm):
    """The weighted limited QP with compiled problem data and a casadi conic (see module doc).

    plugin: "daqp" or "qpoases"; limits: joint limits (default: the robot's, at bind); settings or
    keyword overrides of :class:`~rcmqp.solvers.qp.formulation.QPSettings` (mode must be "weighted");
    max_iter caps the solver's active-set iterations (50: this QP has 13 variables and 12 rows, the
    spiral with active limits needs fewer; it bounds an infeasible step); feas_tol: scaled tolerance of the answer
    check; jit: compile the Functions to machine code (as :class:`CompiledClosedForm`).
    """

    def __init__(
        self,
        plugin: str = "daqp",
        limits: JointLimits | None = None,
        settings: QPSettings | None = None,
        max_iter: int = 50,
        feas_tol: float = 1e-6,
        jit: bool = True,
        **options,
    ) -> None:
        if plugin not in PLUGINS:
            raise InvalidInputError(f"compiled QP: plugin must be one of {PLUGINS}, got {plugin!r}")
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available on this machine")
        if settings is not None and options:
            raise InvalidInputError("give either settings or keyword options, not both")
        if settings is None:
            # w1/w2 sets the size of the slack's unconstrained optimum (−w1/w2), which the active
            # bounds p, m ≥ 0 cancel: tip_l2 = 1 (QPSettings' default) cost daqp 1e-8 relative
            # accuracy on the spiral, tip_l2 = 100 gives 1e-13; qpoases is exact with either
            options.setdefault("tip_l2", 100.0)
        settings = settings or QPSettings(**options)
        if settings.mode != "weighted":
            raise InvalidInputError(f"compiled QP supports mode 'weighted' only, got {settings.mode!r}")
        super().__init__(null_space_compensation=settings.null_space_compensation, jit=jit)
        self.plugin = plugin
        self.name = f"qp-compiled-{plugin}"
        self.settings = settings
        self.limits = limits
        self.max_iter = max_iter
        self.feas_tol = feas_tol
        self.status = "none"
        self.stage_log: tuple | list = ()  # (stage, accepted) pairs of the last step
        self._warm = plugin == "qpoases"  # daqp takes no initial guess
        self.timed_out = False
        self._reference: CasadiBackend | None = None
        self._qp_in = np.zeros(1)

    # ---- bind ---------------------------------------------------------------------------------

    def bind(self, robot, stack) -> None:
        limits = self.limits if self.limits is not None else robot.limits
        if limits.n != robot.n:
            raise InvalidInputError(f"compiled QP: the limits have {limits.n} joints, the robot {robot.n}")
        self._limits = limits
        super().bind(robot, stack)
        self._reference = CasadiBackend(self.plugin, limits=limits, settings=self.settings, max_iter=self.max_iter,
                                        feas_tol=self.feas_tol)
        self._reference.bind(robot, stack)
        self.reset()

    def reset(self) -> None:
        """Forget the previous torque (no rate bound on the next step) and the sticky stage choice."""
        self._qp_in[-1] = 0.0
        self._hard_infeasible = False
        self.status = "none"
        if self._reference is not None:
            self._reference.reset()

    @property
    def tau_prev(self) -> np.ndarray | None:
        """Previous output torque [N m] for the rate bound (None: no rate bound on the next step)."""
        return self._qp_in[:-1].copy() if self._qp_in[-1] else None

    @tau_prev.setter
    def tau_prev(self, value: np.ndarray | None) -> None:
        if value is None:
            self._qp_in[-1] = 0.0
        else:
            self._qp_in[:-1] = value
            self._qp_in[-1] = 1.0

    def _build(self, model: pin.Model, frames: list) -> None:
        n, s, lim = model.nv, self.settings, self._limits
        ex = self._expressions(model, frames)
        q, dq, minv, h, jc, jt = ex["q"], ex["dq"], ex["minv"], ex["h"], ex["jc"], ex["jt"]
        g_sym, qp_in = ca.SX.sym("g", n), ca.SX.sym("qp_in", n + 1)  # gravity; τ_prev [N m], rate flag
        tau_prev, rate_on = qp_in[:n], qp_in[n]
        ms = 2 * TIP_ROWS
        nx, nc = n + ms, 2 + TIP_ROWS + n
        minv_h = minv @ h
        # cost
        hess = ca.diagcat(minv, s.tip_l2 * ca.DM.eye(ms))
        grad = ca.vertcat(-(minv @ ex["free"]), s.tip_l1 * ca.DM.ones(ms))
        # rows: RCM, tip (with slack), joint-limit accelerations
        eye3 = ca.DM.eye(TIP_ROWS)
        a_rows = ca.vertcat(
            ca.horzcat(jc @ minv, ca.DM.zeros(2, ms)),
            ca.horzcat(jt @ minv, -eye3, eye3),
            ca.horzcat(minv, ca.DM.zeros(n, ms)),
        )
        b_c = ex["r_c"] + jc @ minv_h
        b_t = ex["r_t"] + jt @ minv_h
        if s.joint_limits:
            acc_lo, acc_hi = _acceleration_bounds(q, dq, lim, s)
            row_lo, row_hi = acc_lo + minv_h, acc_hi + minv_h
        else:
            row_lo, row_hi = -BIG * ca.DM.ones(n), BIG * ca.DM.ones(n)
        lba, uba = ca.vertcat(b_c, b_t, row_lo), ca.vertcat(b_c, b_t, row_hi)
        # torque box: torque bounds ∩ rate bounds, torque bounds taking precedence (QPFormulation.build)
        shift = g_sym if s.torque_excludes_gravity else ca.DM.zeros(n)
        tau_max = ca.DM(lim.tau_max) if s.torque_limits else BIG * ca.DM.ones(n)
        lo, hi = -tau_max, tau_max
        if s.rate_limits:
            step = ca.if_else(rate_on > 0, ca.DM(lim.tau_rate_max * s.dt), BIG * ca.DM.ones(n))
            prev = tau_prev - shift
            lo, hi = ca.fmin(ca.fmax(prev - step, lo), hi), ca.fmax(ca.fmin(prev + step, hi), lo)
        lo, hi = lo + shift, hi + shift
        lbx = ca.vertcat(lo, ca.DM.zeros(ms))
        ubx = ca.vertcat(hi, BIG * ca.DM.ones(ms))
        fallback = ca.fmin(ca.fmax(ex["tau"], lo), hi)
        # dense outputs: the buffers are dense arrays (a sparse output would be written compactly)
        outputs = [ca.densify(e) for e in (ex["tau"], ex["aux"], hess, grad, a_rows, lba, uba, lbx, ubx, fallback)]
        self._function = self._compile(
            # inputs in the order of _input_arrays: pinocchio's views (with g), then own arrays
            "compiled_qp_data", ex["inputs"][:7] + [g_sym] + ex["inputs"][7:] + [qp_in], outputs,
            ex["input_names"][:7] + ["gravity"] + ex["input_names"][7:] + ["qp_in"],
            ["tau", "aux", "H", "grad", "A", "lba", "uba", "lbx", "ubx", "fallback"])
        # the answer check: the KKT conditions of the QP (convex, so they certify an optimum)
        self._check = self._compile_plain("compiled_qp_check", *_kkt_check(n, nx, nc, self.feas_tol))
        # the conic on dense patterns; keep it referenced: its buffer uses it
        opts = {"error_on_fail": False, **_default_options(self.plugin, self.max_iter)}
        self._conic = ca.conic("compiled_qp", self.plugin,
                               {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(nc, nx)}, opts)
        self._allocate(n)
        self._nx, self._nc = nx, nc
        self._H, self._g, self._x0, self._x = (np.zeros((nx, nx)), np.zeros(nx), np.zeros(nx), np.zeros(nx))
        self._At = np.zeros((nx, nc))  # column-major A (nc, nx) is this row-major array's memory
        self._lba, self._uba, self._lbx, self._ubx = np.zeros(nc), np.zeros(nc), np.zeros(nx), np.zeros(nx)
        self._cost, self._fallback = np.zeros(1), np.zeros(n)
        self._lam_a, self._lam_x = np.zeros(nc), np.zeros(nx)
        self._verdict, self._kkt, self._tip = np.zeros(2), np.zeros(3), np.zeros(1)
        self._qp_in = np.zeros(n + 1)
        self._conic_buf, self._solve_conic = self._conic.buffer()
        for i, arr in enumerate((self._H, self._g, self._At, self._lba, self._uba, self._lbx, self._ubx, self._x0)):
            self._conic_buf.set_arg(i, memoryview(arr))
        self._conic_buf.set_res(0, memoryview(self._x))
        self._conic_buf.set_res(1, memoryview(self._cost))
        self._conic_buf.set_res(2, memoryview(self._lam_a))
        self._conic_buf.set_res(3, memoryview(self._lam_x))
        self._check_buf, self._run_check = self._check.buffer()
        for i, arr in enumerate((self._x, self._lam_a, self._lam_x, self._H, self._g, self._At, self._lba, self._uba,
                                 self._lbx, self._ubx)):
            self._check_buf.set_arg(i, memoryview(arr))
        # the checked torque goes straight into τ_prev of the next step's rate bound
        for i, arr in enumerate((self._qp_in[:n], self._verdict, self._kkt, self._tip)):
            self._check_buf.set_res(i, memoryview(arr))

    def _compile_plain(self, name: str, inputs: list, outputs: list) -> ca.Function:
        """A small Function, JIT-compiled like the data Function when that one is."""
        if self.jit_active:
            return ca.Function(name, inputs, outputs, {"jit": True, "compiler": "shell",
                                                       "jit_options": {"flags": ["-O2"]}})
        return ca.Function(name, inputs, outputs)

    def _input_arrays(self, data: pin.Data) -> tuple[list, list]:
        views, own = super()._input_arrays(data)
        return views + [data.g], own + [self._qp_in]

    def _bind_results(self) -> None:
        super()._bind_results()
        for i, arr in enumerate((self._H, self._g, self._At, self._lba, self._uba, self._lbx, self._ubx,
                                 self._fallback), start=2):
            self._buffer.set_res(i, memoryview(arr))

    # ---- the step -------------------------------------------------------------------------------

    def _stage(self, stage: str) -> bool:
        """Solve the QP in the buffers and check the answer; True if accepted.

        Accepted iff the KKT conditions hold to ``feas_tol`` (scaled primal violation,
        stationarity and complementarity with sign-correct multipliers): a certificate of the
        optimum that needs no solver status (reading ``stats()`` would cost ~5 µs a step)."""
        self._solve_conic()
        self._run_check()
        return bool(self._verdict[0] > 0.5)

    def fused_step(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """Joint torque [N m] (gravity included, inside the step's torque ∩ rate box) at q [rad],
        q̇ [rad/s], t [s]; sets :attr:`status` and :attr:`stage_log`, updates ``terms`` (q, q̇, t, g)
        and :attr:`last_step`."""
        start = time.perf_counter() if self.settings.hard_first else 0.0
        self._evaluate_step(terms, q, dq, t)
        self.timed_out = False
        n = self.robot.n
        if self.settings.hard_first:
            ok = self._hard_first(start)
        else:
            ok = self._stage("weighted")
            self.stage_log = _LOG_WEIGHTED_OK if ok else _LOG_WEIGHTED_FAILED
        if ok:  # the checked, clipped torque is already in τ_prev
            self.status = "solved" if self._verdict[1] > 0.5 else "tip_relaxed"
            if self._warm:
                self._x0[:] = self._x
        else:
            self.status = "fallback"
            self._qp_in[:n] = self._fallback
        self._qp_in[n] = 1.0
        return self._qp_in[:n].copy()

    def _hard_first(self, start: float) -> bool:
        """The all-hard QP, then (if it failed or was skipped, and the budget allows) the weighted
        one. Sticky stage choice (``QPSettings.sticky``, as :mod:`rcmqp.solvers.qp.backend`): after
        the hard QP failed it is skipped until a weighted solve meets the tip exactly again."""
        n, s = self.robot.n, self.settings
        self.stage_log = []
        if not (s.sticky and self._hard_infeasible):
            self._ubx[n:] = 0.0  # slack closed: every row hard
            ok = self._stage("hard")
            self._ubx[n:] = BIG
            self.stage_log.append(("hard", ok))
            self._hard_infeasible = not ok
            if ok:
                self._verdict[1] = 1.0
                return True
            if s.time_budget > 0 and time.perf_counter() - start > s.time_budget:
                self.timed_out = True
                return False
        ok = self._stage("weighted")
        self.stage_log.append(("weighted", ok))
        # the weighted QP relaxes the hard one: if it fails, so does the hard one; an exact tip
        # (the exact penalty gives zero slack whenever the hard QP is feasible) makes it feasible
        self._hard_infeasible = not (ok and self._verdict[1] > 0.5)
        return ok

    def solve(self, problem: Problem) -> np.ndarray:
        """Solve a given problem with the uncompiled casadi backend of the same plugin and settings."""
        if self._reference is None:
            raise InvalidInputError(f"{self.name}: bind it first (use it in a Controller)")
        tau = self._reference.solve(problem)
        self.status = self._reference.status
        return tau


def _acceleration_bounds(q: ca.SX, dq: ca.SX, lim: JointLimits, s: QPSettings) -> tuple[ca.SX, ca.SX]:
    """:func:`~rcmqp.solvers.qp.formulation.joint_acceleration_bounds` as an SX expression [rad/s²]."""
    n = lim.n
    dt = s.dt
    brake = ca.DM(np.broadcast_to(np.asarray(s.brake_acc, dtype=float), (n,)).copy())
    d_hi = ca.fmax(ca.DM(lim.q_max) - s.position_margin - q, 0.0)
    d_lo = ca.fmax(q - ca.DM(lim.q_min) - s.position_margin, 0.0)
    dq_max = ca.DM(lim.dq_max)
    cap_up = ca.fmax(dq_max, dq - brake * dt)
    cap_dn = ca.fmax(dq_max, -dq - brake * dt)
    v_up = ca.fmin(ca.fmin(cap_up, ca.sqrt(2.0 * brake * d_hi)), d_hi / dt)
    v_dn = ca.fmin(ca.fmin(cap_dn, ca.sqrt(2.0 * brake * d_lo)), d_lo / dt)
    return (-v_dn - dq) / dt, (v_up - dq) / dt


def _kkt_check(n: int, nx: int, nc: int, tol: float) -> tuple[list, list]:
    """Inputs and outputs of the answer check of ``minimize ½ xᵀHx + gᵀx, lba ≤ A x ≤ uba,
    lbx ≤ x ≤ ubx`` from x and casadi's multipliers (λ > 0 at an upper, < 0 at a lower bound).

    Outputs: τ = x[:n] clipped into the box [N m]; the verdict (1 if every KKT measure is at most
    ``tol``, 1 if the tip is met to ``tol``, else 0); the KKT measures (primal violation,
    stationarity residual, complementarity), each scaled to be dimensionless, NaN if x or λ is not
    finite; the largest tip slack |p − m| scaled by 1 + |b_t|.
    """
    sym = ca.SX.sym
    x, lam_a, lam_x, hess, grad = sym("x", nx), sym("lam_a", nc), sym("lam_x", nx), sym("H", nx, nx), sym("g", nx)
    a, l_a, u_a, l_x, u_x = sym("A", nc, nx), sym("lba", nc), sym("uba", nc), sym("lbx", nx), sym("ubx", nx)
    ax = a @ x
    scale_a = 1.0 + ca.fmax(ca.fabs(l_a), ca.fabs(u_a))
    scale_x = 1.0 + ca.fmax(ca.fabs(l_x), ca.fabs(u_x))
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
    kkt = ca.vertcat(primal, stationarity, complementarity) + not_finite
    slack = x[n:n + TIP_ROWS] - x[n + TIP_ROWS:]
    tip = ca.mmax(ca.fabs(slack) / (1.0 + ca.fabs(l_a[2:2 + TIP_ROWS])))
    tau = ca.fmin(ca.fmax(x[:n], l_x[:n]), u_x[:n])
    verdict = ca.vertcat(ca.mmax(kkt) <= tol, tip <= tol)  # 0 for NaN: comparisons with NaN are false
    inputs = [x, lam_a, lam_x, hess, grad, a, l_a, u_a, l_x, u_x]
    return inputs, [ca.densify(e) for e in (tau, verdict, kkt, tip)]
