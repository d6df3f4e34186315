"""Any stack's step traced into one casadi Function that reads pinocchio's Data in place (see docs/backends.md)."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.evaluate import StepInputs, evaluate
from rcmqp.formulation.ops import CASADI
from rcmqp.formulation.problem import Level, Problem
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.terms import FrameState
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import closed_form_torque, excess
from rcmqp.tasks.base import BoundRows, TaskRows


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
    """The symbolic step of ``stack`` on ``robot``: :func:`evaluate` and :func:`closed_form_torque` on casadi
    symbols. ``problem`` is the symbolic Problem, ``tau`` the closed-form torque [N m], ``command`` τ − g."""

    def __init__(self, robot, stack: TaskStack, null_space_compensation: bool = True) -> None:
        model = robot.model
        n = model.nv
        self.robot, self.stack, self.n = robot, stack, n
        sym = ca.SX.sym
        self.mass, self.h, self.g = sym("M", n, n), sym("h", n), sym("g", n)
        self.jac_world = sym("J", 6, n)
        self.state = sym("state", 2 * n + 1)  # q, q̇, t
        q, dq, time = self.state[:n], self.state[n:2 * n], self.state[2 * n]
        # the tasks' frames and the tool reference and tip, on their parent joints
        frame_ids = sorted({f for t in stack.row_tasks for f in t.frame_ids}
                           | {robot.frame_id(f) for f in (robot.ref_frame, robot.tip_frame)})
        self.joints = sorted({model.frames[f].parentJoint for f in frame_ids})
        self.joint_inputs = {j: (sym(f"R{j}", 3, 3), sym(f"p{j}", 3), sym(f"v{j}", 6), sym(f"a{j}", 6))
                             for j in self.joints}
        frames = {fid: frame_from_joint(*self.joint_inputs[model.frames[fid].parentJoint], self.jac_world,
                                        model.frames[fid].placement, _support(model, fid, n)) for fid in frame_ids}
        # a signal written as a formula of t is traced; the others are inputs, set each step
        signals, self.signal_slices, size = {}, {}, 0
        for t in stack.row_tasks:
            expr = t.signal_expression(CASADI, time) if t.signal_size else None
            if expr is not None and expr.shape != (t.signal_size, 1):
                raise InvalidInputError(f"{t.name}: signal_expression must give {t.signal_size} values, "
                                        f"got shape {expr.shape}")
            signals[t.name] = expr
            if expr is None:
                self.signal_slices[t.name] = slice(size, size + t.signal_size)
                size += t.signal_size
        self.signals = sym("signals", size)
        for name, sl in self.signal_slices.items():
            signals[name] = self.signals[sl]
        self.params = {t.name: sym(f"params_{t.name}", len(t.parameters())) for t in stack.tasks}
        self.chol = cholesky(self.mass)  # M = L Lᵀ (pinocchio's M is symmetric: row- or column-major alike)
        self.minv = minv = inverse_from_cholesky(self.chol)  # written into pinocchio's Data.Minv
        inputs = StepInputs(q, dq, time, self.mass, minv, self.h, self.g, frames, signals, self.params, stack.dt)
        self.problem = evaluate(CASADI, stack, inputs)
        self.tau = closed_form_torque(CASADI, self.problem, null_space_compensation)
        self.command = self.tau - self.g  # what a Franka arm takes (it adds g itself)
        self.damped = sum((lv.ill_conditioned for lv in self.problem.levels if lv.size), ca.SX(0))  # > 0: damped
        self.previous = sym("previous", n + 1)  # the previous command τ − g [N m], then 1 if there is one
        # > 0 where the command exceeds the robot's torque limit, or its change the torque rate × dt
        lim = robot.limits
        self.over_torque = excess(CASADI, self.command, lim.tau_max)
        self.over_rate = ca.if_else(self.previous[n] > 0, excess(CASADI, self.command - self.previous[:n],
                                                                 lim.tau_rate_max * stack.dt), -1.0)

    def inputs(self) -> list:
        joint_inputs = [x for j in self.joints for x in self.joint_inputs[j]]
        params = [self.params[t.name] for t in self.stack.tasks]
        return [self.mass, self.h, self.g, self.jac_world, *joint_inputs, self.state, self.previous,
                self.signals, *params]

    def data_views(self, data: pin.Data) -> list[np.ndarray]:
        """The arrays of ``data`` in the order of :meth:`inputs` (before the own arrays)."""
        views = [data.M, data.nle, data.g, data.J]
        for j in self.joints:
            views += [data.oMi[j].rotation, data.oMi[j].translation, data.v[j].vector, data.a[j].vector]
        return views


def cholesky(m: ca.SX) -> ca.SX:
    """The lower triangular L with m = L Lᵀ of a symmetric positive definite m, unrolled."""
    n = m.shape[0]
    low = [[ca.SX(0)] * n for _ in range(n)]
    for j in range(n):
        low[j][j] = ca.sqrt(m[j, j] - sum((low[j][k] ** 2 for k in range(j)), ca.SX(0)))
        for i in range(j + 1, n):
            low[i][j] = (m[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), ca.SX(0))) / low[j][j]
    return ca.vertcat(*[ca.horzcat(*row) for row in low])


def inverse_from_cholesky(low: ca.SX) -> ca.SX:
    """(L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹ of a lower triangular L (forward substitution on its triangle), exactly symmetric."""
    inv = ca.solve(ca.tril(low), ca.SX.eye(low.shape[0]))
    return inv.T @ inv


def _support(model: pin.Model, fid: int, n: int) -> np.ndarray:
    """The velocity indices of the joints that move frame ``fid`` (bool, (n,))."""
    support = np.zeros(n, dtype=bool)
    for j in model.supports[model.frames[fid].parentJoint]:
        if j > 0:
            support[model.joints[j].idx_v:model.joints[j].idx_v + model.joints[j].nv] = True
    return support


def compile_function(name: str, inputs: list, outputs: list, jit: bool) -> tuple[ca.Function, bool]:
    """``ca.Function`` of the graph, JIT-compiled when asked and a C compiler allows (then True),
    else interpreted in casadi's SX virtual machine; a subexpression traced twice is computed once."""
    outputs = ca.cse([ca.densify(o) for o in outputs])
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


def _level_arrays(level: Level) -> list:
    """A level's arrays in a fixed order: rows, Λ⁻¹, Λ, X, a, ill-conditioned, then its bounds."""
    return [*level.rows, level.inertia_inv, level.inertia, level.projected, level.acc_des,
            ca.SX(float(level.ill_conditioned)) if isinstance(level.ill_conditioned, bool) else level.ill_conditioned,
            *(level.bounds or ())]


_MATRICES = {0, 6, 7, 8, 11}
"""The positions in :func:`_level_arrays` of matrices (the Jacobians, Λ⁻¹, Λ, X); the rest are vectors."""


class ProblemOutput:
    """A symbolic :class:`Problem` as one flat Function output, and the same Problem as numpy views of it."""

    def __init__(self, problem: Problem) -> None:
        self.layout = layout = _Layout()
        self.levels = [[layout.add(x, matrix=i in _MATRICES) for i, x in enumerate(_level_arrays(lv))]
                       for lv in problem.levels]
        self.tau0 = layout.add(problem.tau0)
        self.frames = {fid: (layout.add(f.rotation, matrix=True), layout.add(f.position), layout.add(f.velocity))
                       for fid, f in problem.frames.items()}
        self.symbolic = problem

    def expression(self) -> ca.SX:
        return self.layout.expression()

    def views(self, buffer: np.ndarray, state: np.ndarray, data: pin.Data) -> Problem:
        """The Problem whose arrays are views of ``buffer`` (the output), ``state`` and ``data``."""
        view, n = self.layout.view, len(data.g)
        levels = []
        for level, index in zip(self.symbolic.levels, self.levels, strict=True):
            v = [view(buffer, i) for i in index]
            bounds = BoundRows(*v[11:17]) if level.bounds is not None else None
            levels.append(Level(TaskRows(*v[:6]), level.task_names, level.slices, v[6], v[7], v[8], v[9], v[10],
                                bounds, level.bound_names, level.bound_slices))
        frames = {fid: FrameState(view(buffer, r), view(buffer, p), None, view(buffer, v), None)
                  for fid, (r, p, v) in self.frames.items()}
        return Problem(state[:n], state[n:2 * n], 0.0, data.M, data.Minv, data.nle, data.g, levels,
                       view(buffer, self.tau0), frames)


class CompiledStep:
    """A traced step's Function bound to one pinocchio Data and own arrays (:meth:`run`; ``previous``: the
    trace's previous command and flag); ``extra_outputs`` (written into ``extra``, column-major) add a QP's data."""

    def __init__(self, trace: StepTrace, data: pin.Data, jit: bool, name: str, extra_outputs: list = ()) -> None:
        n = trace.n
        self.output = ProblemOutput(trace.problem)
        outputs = [trace.tau, trace.command, ca.vertcat(trace.damped, trace.over_torque, trace.over_rate),
                   trace.minv, self.output.expression(), *extra_outputs]
        function, self.jit_active = compile_function(name, trace.inputs(), outputs, jit)
        self.tau, self.command, self.flags = np.zeros(n), np.zeros(n), np.zeros(3)  # damped, torque and rate excess
        buffer = np.zeros(self.output.layout.size)
        self.state = np.zeros(2 * n + 1)  # q, q̇, t
        self.previous = np.zeros(n + 1)
        self.signals = np.zeros(trace.signals.numel())
        self.extra = [np.zeros(function.size1_out(i) * function.size2_out(i)) for i in range(5, len(outputs))]
        views = trace.data_views(data)
        if any(arr.flags.owndata for arr in views):  # a copy would be read once
            raise RuntimeError(f"{name}: pinocchio returned a copy, not a view of Data")
        # a task's parameter vector is read in place where parameters() always returns it, else copied
        params, self.copied = [], []
        for task in trace.stack.tasks:
            vector = task.parameters()
            if task.parameters() is not vector:
                vector = np.zeros(len(vector))
                self.copied.append((task, vector))
            params.append(vector)
        self.bound = BoundFunction(function, [*views, self.state, self.previous, self.signals, *params],
                                   [self.tau, self.command, self.flags, data.Minv, buffer, *self.extra])
        self.problem = self.output.views(buffer, self.state, data)
        self.data, self.model, self.n = data, trace.robot.model, n
        self._terms = pin.computeAllTerms
        self.call = self.bound.call
        self.signal_tasks = [(t, sl) for t in trace.stack.row_tasks if (sl := trace.signal_slices.get(t.name))]
        self._q, self._dq, self._t = self.state[:n], self.state[n:2 * n], 2 * n

    def run(self, q: np.ndarray, dq: np.ndarray, t: float) -> Problem:
        """Model terms, signals, parameters and one Function call at q [rad], q̇ [rad/s], t [s]."""
        self._terms(self.model, self.data, q, dq)  # M, h, g, J, the joints' kinematics; M⁻¹ comes from the Function
        self._q[...] = q  # (an Ellipsis index is the cheapest whole-array assignment)
        self._dq[...] = dq
        self.state[self._t] = t
        for task, sl in self.signal_tasks:
            self.signals[sl] = task.signal(t)
        for task, vector in self.copied:
            vector[...] = task.parameters()
        self.call()
        self.problem.t = t
        return self.problem


class CompiledBackend(Backend):
    """A backend whose step is a traced Function (:meth:`_build`), built on the Data of the terms it is
    attached to (or first stepped with); ``jit``: compiled to machine code where a C compiler exists."""

    jit_active = False
    _trace: StepTrace | None = None
    _compiled: CompiledStep | None = None

    def attach(self, terms) -> None:
        self._prepare(terms)

    def _prepare(self, terms) -> CompiledStep:
        """The compiled step bound to ``terms``' Data (built at the first call for that Data)."""
        compiled = self._compiled
        if compiled is None or compiled.data is not terms.data:
            if self._trace is None:
                raise RuntimeError(f"{self.name}: bind() was not called")
            compiled = self._compiled = self._build(terms.data)
            self.jit_active = compiled.jit_active
        return compiled

    def _build(self, data: pin.Data) -> CompiledStep:
        raise NotImplementedError

    def _run(self, terms, q: np.ndarray, dq: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The step's torque and τ − g [N m] (this backend's arrays: copy them to keep them)."""
        raise NotImplementedError

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self._run(terms, q, dq, t)[0].copy()

    def command(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """τ − g [N m] as the step computed it (the previous command of the next step's rate bound)."""
        return self._run(terms, q, dq, t)[1].copy()
