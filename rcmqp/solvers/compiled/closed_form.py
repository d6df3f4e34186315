"""The closed form with the whole step (task rows and law) in one compiled casadi Function.

:class:`CompiledClosedForm` is a drop-in backend, ``Controller(robot, stack, CompiledClosedForm())``,
for the stack of the paper: exactly one 2d :class:`~rcmqp.tasks.RCM` in the constraint level, one
:class:`~rcmqp.tasks.TipTracking` in the task level and an optional
:class:`~rcmqp.tasks.NullSpaceImpedance`; both frames must hang on the same joint. Any other stack is
refused at bind with :class:`~rcmqp.exceptions.InvalidInputError` (use :class:`ClosedForm`).

Per step (``Controller`` calls :meth:`CompiledClosedForm.fused_step` instead of building a
:class:`~rcmqp.formulation.problem.Problem`): pinocchio's ``computeAllTerms`` and the Cholesky M⁻¹, the two
reference trajectories in Python, then one call of a casadi SX Function through a preallocated
``Function.buffer()``. The Function reads pinocchio's ``Data`` memory in place (M⁻¹, h, the world
joint Jacobians, the frames' joint placement, velocity and drift acceleration): nothing is copied
in. It forms the frames' kinematics, the RCM and tip rows, the posture torque and the law of
:class:`ClosedForm` (same operation order), and writes τ and the log quantities
(:class:`CompiledStep`). With ``jit=True`` (default) the Function is compiled to machine code by
the system C compiler at bind (about half a second; 0.4 µs per call); ``jit=False``, or no
compiler, interprets it in casadi's SX virtual machine (no build time; about 4 µs per call).

After a step ``controller.terms`` holds q, q̇, t and g only (its frames, M, M⁻¹ and h are not
refreshed) and ``controller.problem`` is None; :meth:`CompiledClosedForm.solve` still solves a
given :class:`~rcmqp.formulation.problem.Problem` as :class:`ClosedForm` does. Task gains are read at bind; the
posture reference is re-read whenever ``NullSpaceImpedance.q_ref`` is replaced (as ``reset`` does).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.tasks.nullspace import NullSpaceImpedance
from rcmqp.tasks.rcm import RCM
from rcmqp.tasks.tip import TipTracking


@dataclass
class CompiledStep:
    """What :class:`~rcmqp.runtime.log.RunLog` records of the last compiled step (views into the
    Function's output, overwritten by the next step).

    t [s]; q [rad], dq [rad/s]; rcm_error (2,) [m]; tip_error (3,) [m]; trocar, p_ref, p_tip (3,)
    [m]; constraint_jacobian (2,n), task_jacobian (3,n); constraint_offset, task_offset: bias − acc_des
    [m/s^2], so that J q̈ + offset is the level's acceleration mismatch.
    """

    t: float
    q: np.ndarray
    dq: np.ndarray
    rcm_error: np.ndarray
    tip_error: np.ndarray
    trocar: np.ndarray
    p_ref: np.ndarray
    p_tip: np.ndarray
    constraint_jacobian: np.ndarray
    constraint_offset: np.ndarray
    task_jacobian: np.ndarray
    task_offset: np.ndarray


def _skew(d: ca.SX) -> ca.SX:
    return ca.vertcat(ca.horzcat(0, -d[2], d[1]), ca.horzcat(d[2], 0, -d[0]), ca.horzcat(-d[1], d[0], 0))


def _frame(rotation_j, position_j, v_j, a_j, jac_world, placement: pin.SE3, support: np.ndarray):
    """World-aligned rotation, position, Jacobian (6,n), velocity and drift of a frame fixed on a
    joint, from the joint's placement, local velocity / drift acceleration and the world Jacobians.
    (pinocchio's getFrameJacobian / getFrameVelocity / getFrameClassicalAcceleration in
    LOCAL_WORLD_ALIGNED.)"""
    r_f = ca.DM(placement.rotation)
    t_f = ca.DM(placement.translation)
    rotation = rotation_j @ r_f
    position = position_j + rotation_j @ t_f
    v_lin, w = v_j[:3], v_j[3:]
    a_lin, alpha = a_j[:3], a_j[3:]
    v_point = v_lin + ca.cross(w, t_f)  # frame origin's velocity, joint axes
    velocity = ca.vertcat(rotation_j @ v_point, rotation_j @ w)
    drift = ca.vertcat(rotation_j @ (a_lin + ca.cross(alpha, t_f) + ca.cross(w, v_point)), rotation_j @ alpha)
    jac = jac_world @ ca.diag(ca.DM(support.astype(float)))  # only the frame's supporting joints
    jac = ca.vertcat(jac[:3, :] - _skew(position) @ jac[3:, :], jac[3:, :])
    return rotation, position, jac, velocity, drift


class CompiledClosedForm(ClosedForm):
    """:class:`ClosedForm` evaluated as one compiled casadi Function per step (see module doc)."""

    name = "closed-form-compiled"

    def __init__(self, null_space_compensation: bool = True, jit: bool = True) -> None:
        super().__init__(null_space_compensation)
        self.jit = jit
        self.last_step: CompiledStep | None = None
        self._data: pin.Data | None = None

    # ---- bind: check the stack, build the Function ------------------------------------------

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        levels = stack.levels
        if not (len(levels) == 2 and len(levels[0]) == 1 and len(levels[1]) == 1
                and type(levels[0][0]) is RCM and type(levels[1][0]) is TipTracking
                and levels[0][0].residual == "2d"):
            raise InvalidInputError(
                "closed-form-compiled supports exactly [RCM(residual='2d'), TipTracking, optional "
                f"NullSpaceImpedance]; got {[t.name for t in stack.tasks]} - use ClosedForm for other stacks")
        if stack.posture is not None and type(stack.posture) is not NullSpaceImpedance:
            raise InvalidInputError("closed-form-compiled: the posture task must be a NullSpaceImpedance")
        self.robot, self.stack = robot, stack
        self.rcm, self.tip, self.posture = levels[0][0], levels[1][0], stack.posture
        model = robot.model
        frames = [model.frames[model.getFrameId(task.frame)] for task in (self.rcm, self.tip)]
        joints = {f.parentJoint for f in frames}
        if len(joints) != 1:
            raise InvalidInputError("closed-form-compiled: the RCM and tip frames must hang on the same joint")
        self.joint = joints.pop()
        self._build(model, frames)
        self._data = None

    def _expressions(self, model: pin.Model, frames: list) -> dict:
        """The step's SX graph: the Function's inputs (``inputs``, ``input_names``), the closed-form
        torque ``tau`` [N m], the log vector ``aux``, and intermediates a subclass may reuse:
        ``q``, ``dq``, ``minv``, ``h``, the RCM and tip Jacobians ``jc``, ``jt`` and their
        acceleration targets ``r_c``, ``r_t`` (acc_des − bias [m/s²]) and the free reference ``free``
        (τ_0, or τ_0 + h with null-space compensation) [N m]."""
        n = model.nv
        sym = ca.SX.sym
        minv_t, h, jac_world = sym("MinvT", n, n), sym("h", n), sym("J", 6, n)
        rot_j, pos_j, v_j, a_j = sym("R", 3, 3), sym("p", 3), sym("v", 6), sym("a", 6)
        state = sym("state", 2 * n)  # q, dq
        refs = sym("refs", 18)  # p_c, v_c, a_c, p_d, v_d, a_d
        params = sym("params", 10 + 3 * n)  # kp_c, kd_c, kp_t, kd_t, kp_n, kd_n, q_ref
        q, dq = state[:n], state[n:]
        p_c, v_c, a_c, p_d, v_d, a_d = (refs[3 * i:3 * i + 3] for i in range(6))
        kp_c, kd_c, kp_t, kd_t = params[0:2], params[2:4], params[4:7], params[7:10]
        kp_n, kd_n, q_ref = params[10:10 + n], params[10 + n:10 + 2 * n], params[10 + 2 * n:]
        support = np.zeros(n, dtype=bool)
        for j in model.supports[self.joint]:
            if j > 0:
                idx, nvj = model.joints[j].idx_v, model.joints[j].nv
                support[idx:idx + nvj] = True
        ref, tip = (_frame(rot_j, pos_j, v_j, a_j, jac_world, f.placement, support) for f in frames)
        minv = minv_t.T  # pinocchio's row-major M⁻¹ read as column-major is its transpose

        # RCM rows (RCM.rows, residual 2d)
        rotation, position, jac_r, vel_r, drift_r = ref
        bt = rotation[:, :2].T
        d = position - p_c
        dm, wm = _skew(d), _skew(vel_r[3:])
        jc = bt @ (jac_r[:3, :] + dm @ jac_r[3:, :])
        bias_c = bt @ (drift_r[:3] - a_c + dm @ drift_r[3:] + wm @ (wm @ d - 2.0 * (vel_r[:3] - v_c)))
        e_c = bt @ d
        edot_c = jc @ dq - bt @ v_c
        pd_c = -(kd_c * edot_c + kp_c * e_c)
        # tip rows (TipTracking.rows)
        _, p_t, jac_t, vel_t, drift_t = tip
        jt, bias_t = jac_t[:3, :], drift_t[:3]
        e_t = p_t - p_d
        pd_t = -(kd_t * (vel_t[:3] - v_d) + kp_t * e_t)
        # the stack's levels (TaskStack.evaluate)
        x = minv @ jc.T
        inertia_c = jc @ x
        acc_c = inertia_c @ pd_c
        lam_c = ca.inv(inertia_c)
        free_minv = minv - (x @ lam_c) @ x.T
        inertia_t = jt @ (free_minv @ jt.T)
        acc_t = a_d + inertia_t @ pd_t
        if self.posture is not None:
            tau0 = -(kd_n * dq + kp_n * (q - q_ref))
        else:
            tau0 = ca.SX.zeros(n)
        # the law (ClosedForm.solve)
        tau_c = jc.T @ (lam_c @ ((acc_c - bias_c) + x.T @ h))
        free = tau0 + h if self.null_space_compensation else tau0
        j_free_minv = jt @ free_minv
        lam_f = ca.inv(inertia_t)
        f_f = lam_f @ ((acc_t - bias_t) - jt @ (minv @ (tau_c - h)))
        tau_f = jt.T @ f_f + free - jt.T @ (lam_f @ (j_free_minv @ free))
        tau = tau_f - jc.T @ (lam_c @ (x.T @ tau_f)) + tau_c

        aux = ca.vertcat(e_c, e_t, position, p_t, bias_c - acc_c, bias_t - acc_t,
                         ca.vec(jc.T), ca.vec(jt.T))
        return dict(
            inputs=[minv_t, h, jac_world, rot_j, pos_j, v_j, a_j, state, refs, params],
            input_names=["MinvT", "h", "J", "R", "p", "v", "a", "state", "refs", "params"],
            tau=tau, aux=aux, q=q, dq=dq, minv=minv, h=h, jc=jc, jt=jt,
            r_c=acc_c - bias_c, r_t=acc_t - bias_t, free=free,
        )

    def _compile(self, name: str, inputs: list, outputs: list, input_names: list, output_names: list) -> ca.Function:
        """``ca.Function`` of the graph, JIT-compiled when ``self.jit`` and a C compiler allow
        (sets :attr:`jit_active`), else interpreted in casadi's SX virtual machine."""
        args = (name, inputs, outputs, input_names, output_names)
        self.jit_active = False
        if self.jit:
            try:
                function = ca.Function(*args, {"jit": True, "compiler": "shell",
                                               "jit_options": {"flags": ["-O2"]}})
                self.jit_active = True
                return function
            except Exception as err:  # no C compiler: the same Function, interpreted
                warnings.warn(f"{self.name}: JIT compilation failed ({err}); using casadi's SX VM", stacklevel=4)
        return ca.Function(*args)

    def _build(self, model: pin.Model, frames: list) -> None:
        n = model.nv
        ex = self._expressions(model, frames)
        self._function = self._compile("closed_form_step", ex["inputs"], [ex["tau"], ex["aux"]],
                                       ex["input_names"], ["tau", "aux"])
        self._allocate(n)

    def _allocate(self, n: int) -> None:
        """The arrays bound to the Function's inputs and outputs, and the log record's views."""
        self._state = np.zeros(2 * n)
        self._refs = np.zeros(18)
        self._params = np.zeros(10 + 3 * n)
        self._tau = np.zeros(n)
        self._aux = np.zeros(16 + 5 * n)
        a = self._aux
        self._views = dict(
            q=self._state[:n], dq=self._state[n:], trocar=self._refs[:3],
            rcm_error=a[0:2], tip_error=a[2:5], p_ref=a[5:8], p_tip=a[8:11],
            constraint_offset=a[11:13], task_offset=a[13:16],
            constraint_jacobian=a[16:16 + 2 * n].reshape(2, n), task_jacobian=a[16 + 2 * n:].reshape(3, n),
        )
        self._record = CompiledStep(t=0.0, **self._views)

    def _attach(self, data: pin.Data) -> None:
        """Bind the Function's inputs to ``data``'s memory (pinocchio hands out views of it)."""
        views, own = self._input_arrays(data)
        for arr in views:
            if arr.flags.owndata:  # a copy would be read once and never again
                raise RuntimeError(f"{self.name}: pinocchio returned a copy, not a view of Data")
        inputs = views + own
        # the buffer must only be called while the Function and these arrays are alive: keep all
        self._buffer, self._evaluate = self._function.buffer()
        for i, arr in enumerate(inputs):
            # casadi reads column-major memory: a Fortran-ordered array (J, R) is bound as its
            # C-ordered transpose, the same bytes; M⁻¹ is C-ordered and transposed in the Function
            raw = arr.T if arr.ndim == 2 and not arr.flags.c_contiguous else arr
            if not raw.flags.c_contiguous:
                raise RuntimeError(f"{self.name}: pinocchio returned a non-contiguous view")
            self._buffer.set_arg(i, memoryview(raw))
        self._bind_results()
        self._inputs = inputs
        self._data = data

    def _input_arrays(self, data: pin.Data) -> tuple[list, list]:
        """The Function's input arrays in order: views of ``data`` first, then this object's own."""
        j = self.joint
        placement = data.oMi[j]
        views = [data.Minv, data.nle, data.J, placement.rotation, placement.translation, data.v[j].vector,
                 data.a[j].vector]
        return views, [self._state, self._refs, self._params]

    def _bind_results(self) -> None:
        """Bind the Function's outputs to preallocated arrays (a subclass adds its own)."""
        self._buffer.set_res(0, memoryview(self._tau))
        self._buffer.set_res(1, memoryview(self._aux))

    def _refresh_params(self) -> None:
        n = self.robot.n
        p = self._params
        p[0:2], p[2:4], p[4:7], p[7:10] = self.rcm.kp, self.rcm.kd, self.tip.kp, self.tip.kd
        if self.posture is not None:
            if self.posture.q_ref.shape != (n,):
                raise InvalidInputError(f"{self.posture.name}: not bound to this robot")
            p[10:10 + n], p[10 + n:10 + 2 * n], p[10 + 2 * n:] = self.posture.kp, self.posture.kd, self.posture.q_ref

    # ---- the step -------------------------------------------------------------------------------

    def fused_step(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """Joint torque [N m] (gravity included) at q [rad], q̇ [rad/s], t [s]; updates terms.q,
        terms.dq, terms.t, terms.g and :attr:`last_step`."""
        self._evaluate_step(terms, q, dq, t)
        return self._tau.copy()

    def _evaluate_step(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> None:
        """Model terms, references and one call of the Function (its outputs land in the bound
        arrays); updates ``terms`` and :attr:`last_step` as :meth:`fused_step` documents."""
        model, data = terms.model, terms.data
        if data is not self._data:
            self._attach(data)
        self._refresh_params()  # gains and posture reference may change between steps (set_gains, reset)
        pin.computeAllTerms(model, data, q, dq)
        pin.cholesky.decompose(model, data)
        pin.cholesky.computeMinv(model, data)  # into data.Minv, which the Function reads
        p_c, v_c, a_c = self.rcm.trocar_state(t)
        p_d, v_d, a_d = self.tip.reference(t)
        np.concatenate((p_c, v_c, a_c, p_d, v_d, a_d), out=self._refs)
        np.concatenate((q, dq), out=self._state)
        self._evaluate()
        terms.q, terms.dq, terms.t, terms.g = q, dq, t, data.g.copy()
        record = self._record
        record.t = t
        self.last_step = record
