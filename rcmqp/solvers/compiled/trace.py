"""Any stack's control step traced into one casadi SX Function, read from pinocchio's Data in place.

:class:`StepTrace` calls the same functions as the numpy path — each task's ``rows``, the level
algebra of :mod:`rcmqp.formulation.levels`, the posture torque — with ``ops = CASADI`` on symbolic
inputs, so nothing of the law is written twice. The Function's inputs are views of pinocchio's
``Data`` (M, M⁻¹, h, the world joint Jacobians, the placement, velocity and drift acceleration of
each joint that carries a used frame) plus three own arrays (state and time, the tasks' signals
that are not traced as formulas of time, their parameters). Its outputs land in preallocated
arrays that :class:`TracedProblem` exposes as a :class:`~rcmqp.formulation.problem.Problem` of
numpy views (what the log and wrappers read).
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.levels import prioritized_acceleration, project_level
from rcmqp.formulation.ops import CASADI
from rcmqp.formulation.problem import Level, Problem
from rcmqp.formulation.stack import LevelLayout, TaskStack, weighted_rows
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import BoundRows, TaskRows
from rcmqp.tasks.nullspace import posture_torque


def frame_from_joint(rotation_j, position_j, v_j, a_j, jac_world, placement: pin.SE3, support: np.ndarray
                     ) -> FrameState:
    """World-aligned kinematics of a frame fixed on a joint, from the joint's world placement, its
    local velocity / classical drift and pinocchio's world joint Jacobians (what getFrameJacobian,
    getFrameVelocity and getFrameClassicalAcceleration return in LOCAL_WORLD_ALIGNED)."""
    r_f, t_f = ca.DM(placement.rotation), ca.DM(placement.translation)
    rotation = rotation_j @ r_f
    position = position_j + rotation_j @ t_f
    v_lin, w = v_j[:3], v_j[3:]
    a_lin, alpha = a_j[:3], a_j[3:]
    v_point = v_lin + ca.cross(w, t_f)  # the frame origin's velocity, joint axes
    velocity = ca.vertcat(rotation_j @ v_point, rotation_j @ w)
    drift = ca.vertcat(rotation_j @ (a_lin + ca.cross(alpha, t_f) + ca.cross(w, v_point)), rotation_j @ alpha)
    jac = jac_world @ ca.diag(ca.DM(support.astype(float)))  # only the joints that move this frame
    jac = ca.vertcat(jac[:3, :] - CASADI.skew(position) @ jac[3:, :], jac[3:, :])
    return FrameState(rotation, position, jac, velocity, drift)


class _Layout:
    """Offsets of named blocks in one flat output vector (column-major matrices)."""

    def __init__(self) -> None:
        self.parts: list = []
        self.blocks: list[tuple[int, tuple[int, ...]]] = []
        self.size = 0

    def add(self, expr, matrix: bool = False) -> int:
        """Append ``expr`` (a vector, or a matrix if ``matrix``); returns its block index."""
        expr = ca.SX(expr)
        shape = expr.shape if matrix else (expr.shape[0],)
        index = len(self.blocks)
        self.blocks.append((self.size, shape))
        self.parts.append(ca.vec(expr))
        self.size += expr.numel()
        return index

    def view(self, buffer: np.ndarray, index: int) -> np.ndarray:
        start, shape = self.blocks[index]
        if len(shape) == 1:
            return buffer[start:start + shape[0]]
        rows, cols = shape
        return buffer[start:start + rows * cols].reshape(cols, rows).T  # column-major block

    def expression(self) -> ca.SX:
        return ca.vertcat(*self.parts) if self.parts else ca.SX(0, 1)


class StepTrace:
    """The symbolic step of ``stack`` on ``robot`` (see the module doc).

    ``tau`` [N m] is the prioritized closed-form torque, ``qdd0`` the free acceleration, ``levels``
    the symbolic (ProjectedLevel, rows, bounds) per level; :meth:`compile` turns chosen outputs into
    a Function bound to a Data and preallocated arrays.
    """

    def __init__(self, robot, stack: TaskStack, null_space_compensation: bool = True) -> None:
        model = robot.model
        n = model.nv
        self.robot, self.stack, self.n = robot, stack, n
        sym = ca.SX.sym
        self.minv_t, self.mass, self.h = sym("MinvT", n, n), sym("M", n, n), sym("h", n)
        self.jac_world = sym("J", 6, n)
        self.state = sym("state", 2 * n + 1)  # q, q̇, t
        q, dq, time = self.state[:n], self.state[n:2 * n], self.state[2 * n]
        self.q, self.dq = q, dq
        minv = self.minv_t.T  # pinocchio's row-major M⁻¹ read as column-major is its transpose
        self.minv = minv
        # frames: the tasks' and the log's (the tool reference and tip), on their parent joints
        self.frame_ids = sorted({f for t in stack.row_tasks for f in t.frame_ids}
                                | {robot.frame_id(f) for f in (robot.ref_frame, robot.tip_frame)})
        joints = sorted({model.frames[f].parentJoint for f in self.frame_ids})
        self.joints = joints
        self.joint_inputs = {j: (sym(f"R{j}", 3, 3), sym(f"p{j}", 3), sym(f"v{j}", 6), sym(f"a{j}", 6)) for j in joints}
        self.frames: dict[int, FrameState] = {}
        for fid in self.frame_ids:
            frame = model.frames[fid]
            support = np.zeros(n, dtype=bool)
            for j in model.supports[frame.parentJoint]:
                if j > 0:
                    support[model.joints[j].idx_v:model.joints[j].idx_v + model.joints[j].nv] = True
            self.frames[fid] = frame_from_joint(*self.joint_inputs[frame.parentJoint], self.jac_world,
                                                frame.placement, support)
        # signals and parameters of every task, in stack order
        tasks = stack.row_tasks
        self.signal_slices, self.param_slices = {}, {}
        s_size = p_size = 0
        for t in tasks:
            self.signal_slices[t.name] = slice(s_size, s_size + t.signal_size)
            s_size += t.signal_size
            p = len(t.parameters())
            self.param_slices[t.name] = slice(p_size, p_size + p)
            p_size += p
        if stack.posture is not None:
            self.param_slices[stack.posture.name] = slice(p_size, p_size + 3 * n)
            p_size += 3 * n
        self.signals, self.params = sym("signals", s_size), sym("params", p_size)
        # a signal written as a formula of t is traced; the others are inputs, set each step
        self.traced_signals = {}
        for t in tasks:
            expr = t.signal_expression(CASADI, time) if t.signal_size else None
            if expr is not None:
                if expr.shape != (t.signal_size, 1):
                    raise InvalidInputError(f"{t.name}: signal_expression must give {t.signal_size} values, "
                                            f"got shape {expr.shape}")
                self.traced_signals[t.name] = expr
        # the levels, with the same functions as TaskStack.evaluate
        free = minv
        self.levels: list = []
        for tasks_i in stack.levels:
            rows_each, bounds_each = [], []
            for t in tasks_i:
                frames = [self.frames[f] for f in t.frame_ids]
                signal = self.traced_signals.get(t.name)
                if signal is None:
                    signal = self.signals[self.signal_slices[t.name]]
                args = (CASADI, frames, q, dq, signal, self.params[self.param_slices[t.name]])
                if t.size:
                    rows = t.rows(*args)
                    rows_each.append(rows if t.weight == 1.0 else weighted_rows(rows, t.weight))
                if t.bound_size:
                    bounds_each.append(t.bounds(*args, stack.dt))
            rows = TaskRows(*(ca.vertcat(*x) for x in zip(*rows_each, strict=True))) if rows_each else None
            projected = None
            if rows is not None:
                projected, free = project_level(CASADI, minv, free, rows.jacobian, rows.acc_ff, rows.pd_force,
                                                stack.ill_conditioned)
            self.levels.append((projected, rows, bounds_each))
        posture = stack.posture
        if posture is not None:
            pp = self.params[self.param_slices[posture.name]]
            self.tau0 = posture_torque(q, dq, pp[:n], pp[n:2 * n], pp[2 * n:])
        else:
            self.tau0 = ca.SX.zeros(n)
        free_reference = self.tau0 + self.h if null_space_compensation else self.tau0
        self.qdd0 = minv @ (free_reference - self.h)
        qdd = prioritized_acceleration(CASADI, [(p, r.jacobian, r.bias) for p, r, _ in self.levels if p is not None],
                                       self.qdd0)
        self.tau = self.mass @ qdd + self.h

    # ---- the problem as outputs -------------------------------------------------------------

    def problem_layout(self) -> tuple[_Layout, list]:
        """A flat layout of everything a :class:`Problem` holds, and the per-level block indices."""
        layout = _Layout()
        index = []
        for projected, rows, bounds_each in self.levels:
            bounds = None
            if bounds_each:  # the level's inequality rows, stacked (jacobian, bias, lower, upper, value, rate)
                stacked = zip(*bounds_each, strict=True)
                bounds = [layout.add(ca.vertcat(*x), matrix=i == 0) for i, x in enumerate(stacked)]
            if rows is None:
                index.append((None, None, bounds))
                continue
            index.append((
                [layout.add(x, matrix=i == 0) for i, x in enumerate(rows)],
                [layout.add(x, matrix=i < 3) for i, x in enumerate(
                    (projected.inertia_inv, projected.inertia, projected.projected, projected.acc_des,
                     projected.ill_conditioned))],
                bounds,
            ))
        tau0 = layout.add(self.tau0)
        frames = {fid: [layout.add(f.rotation, matrix=True), layout.add(f.position), layout.add(f.velocity)]
                  for fid, f in self.frames.items()}
        flags = [p.ill_conditioned for p, _, _ in self.levels if p is not None]
        damped = layout.add(ca.vertcat(sum(flags, ca.SX(0))))  # > 0: some level was damped
        return layout, [index, tau0, frames, damped]

    def inputs(self) -> list:
        joint_inputs = [x for j in self.joints for x in self.joint_inputs[j]]
        return [self.minv_t, self.mass, self.h, self.jac_world, *joint_inputs, self.state, self.signals, self.params]

    def data_views(self, data: pin.Data) -> list[np.ndarray]:
        """The arrays of ``data`` in the order of :meth:`inputs` (before the own arrays)."""
        views = [data.Minv, data.M, data.nle, data.J]
        for j in self.joints:
            views += [data.oMi[j].rotation, data.oMi[j].translation, data.v[j].vector, data.a[j].vector]
        return views


def compile_function(name: str, inputs: list, outputs: list, jit: bool) -> tuple[ca.Function, bool]:
    """``ca.Function`` of the graph, JIT-compiled when asked and a C compiler allows (then True),
    else interpreted in casadi's SX virtual machine."""
    outputs = [ca.densify(o) for o in outputs]
    if jit:
        try:
            options = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"]}}
            return ca.Function(name, inputs, outputs, options), True
        except Exception as err:  # no C compiler: the same Function, interpreted
            warnings.warn(f"{name}: JIT compilation failed ({err}); using casadi's SX VM", stacklevel=3)
    return ca.Function(name, inputs, outputs), False


class BoundFunction:
    """A Function called through a preallocated buffer: inputs bound to arrays (pinocchio views
    and own arrays), outputs written into own arrays. Keep it referenced while calling."""

    def __init__(self, function: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        for arr in inputs:
            if arr.ndim == 2 and not (arr.flags.c_contiguous or arr.flags.f_contiguous):
                raise RuntimeError(f"{function.name()}: a non-contiguous input array")
        self.function, self.inputs, self.outputs = function, inputs, outputs
        self.buffer, self.call = function.buffer()
        for i, arr in enumerate(inputs):
            # casadi reads column-major memory: a Fortran-ordered array is bound as its C-ordered
            # transpose (the same bytes); C-ordered 2-D inputs are declared transposed in the graph
            raw = arr.T if arr.ndim == 2 and not arr.flags.c_contiguous else arr
            self.buffer.set_arg(i, memoryview(raw))
        for i, arr in enumerate(outputs):
            self.buffer.set_res(i, memoryview(arr))


def check_views(views: list[np.ndarray], owner: str) -> None:
    """Raise if pinocchio handed out a copy instead of a view of its Data (it would be read once)."""
    for arr in views:
        if arr.flags.owndata:
            raise RuntimeError(f"{owner}: pinocchio returned a copy, not a view of Data")


class TracedProblem:
    """A :class:`Problem` whose arrays are views of a traced Function's output (refreshed in place)."""

    def __init__(self, trace: StepTrace, layout: _Layout, index: list, buffer: np.ndarray, data: pin.Data,
                 state: np.ndarray) -> None:
        n = trace.n
        level_index, tau0, frames, damped = index
        levels = []
        for tasks, (row_idx, proj_idx, bound_idx) in zip(trace.stack.levels, level_index, strict=True):
            lay = LevelLayout.of(tasks)
            bounds = None if bound_idx is None else BoundRows(*(layout.view(buffer, i) for i in bound_idx))
            if row_idx is None:
                empty = np.zeros(0)
                levels.append(Level(TaskRows(np.zeros((0, n)), *(empty,) * 5), (), (), np.zeros((0, 0)),
                                    np.zeros((0, 0)), np.zeros((n, 0)), empty, False, bounds, lay.bound_names,
                                    lay.bound_slices))
                continue
            views = [layout.view(buffer, i) for i in proj_idx]
            levels.append(Level(TaskRows(*(layout.view(buffer, i) for i in row_idx)), lay.names, lay.slices,
                                *views[:4], views[4], bounds, lay.bound_names, lay.bound_slices))
        self.problem = Problem(q=state[:n], dq=state[n:2 * n], t=0.0, M=data.M, Minv=data.Minv,
                               h=data.nle, g=data.g, levels=levels, tau0=layout.view(buffer, tau0))
        self.damped = layout.view(buffer, damped)
        """(1,) > 0 when some level's Λ⁻¹ was damped at the last step."""
        # the frames' rotation, position and velocity (no Jacobian or drift: what the log reads)
        self.frames = {fid: FrameState(layout.view(buffer, i[0]), layout.view(buffer, i[1]), None,
                                       layout.view(buffer, i[2]), None) for fid, i in frames.items()}
