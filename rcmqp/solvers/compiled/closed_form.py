"""The closed form of any equality stack as one compiled casadi Function per step.

:class:`CompiledClosedForm` is a drop-in backend, ``Controller(robot, stack, CompiledClosedForm())``,
for every stack of equality tasks written to the task pattern (:mod:`rcmqp.tasks.base`): the
Function is traced from the same task rows and level algebra as :class:`ClosedForm`
(:mod:`rcmqp.solvers.compiled.trace`), so both give the same torque to round-off.

Per step: pinocchio's ``computeAllTerms`` and the Cholesky M⁻¹ into ``Data`` (the numpy path's
M⁻¹, so both differ by round-off in the law only), the state and time, the
signals that are not traced as formulas of time and the tasks' parameters (read again whenever a
public attribute of a task was assigned, so :meth:`~rcmqp.tasks.base.RowTask.set_gains` and a new
posture reference act at once) into own arrays, then one call of the Function through a preallocated
buffer, which reads ``Data`` in place and writes τ, τ − g (the command the control loop sends,
:meth:`CompiledClosedForm.step_without_gravity`) and the step's problem. With ``jit=True``
(default) the Function is compiled to machine code by the system C compiler at bind (about a
second); without a compiler it is interpreted in casadi's SX virtual machine (a few µs slower).

After a step, ``problem`` is a :class:`~rcmqp.formulation.problem.Problem` of views (overwritten
by the next step) and ``controller.terms`` holds the state, M, M⁻¹, h, g and the used frames'
rotation, position and velocity (not their Jacobians).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Capabilities, torque_without_gravity
from rcmqp.solvers.closed_form import ClosedForm, _status
from rcmqp.solvers.compiled.trace import BoundFunction, StepTrace, TracedProblem, check_views, compile_function


class CompiledStep:
    """The per-step inputs and outputs of a traced stack Function, bound to one pinocchio Data.

    ``extra_inputs`` (symbols and the arrays bound to them) and ``extra_outputs`` (expressions,
    written into the flat arrays ``extra``, column-major) add a subclass's QP data. ``command`` is
    τ − g [N m], the torque without gravity (the Function reads g from ``Data``).
    """

    def __init__(self, trace: StepTrace, data: pin.Data, extra_inputs: list[tuple], extra_outputs: list, jit: bool,
                 name: str) -> None:
        n = trace.n
        self.trace = trace
        layout, index = trace.problem_layout()
        gravity = ca.SX.sym("g", n)
        outputs = [trace.tau, layout.expression(), *extra_outputs, torque_without_gravity(trace.tau, gravity)]
        inputs = trace.inputs() + [s for s, _ in extra_inputs] + [gravity]
        function, self.jit_active = compile_function(name, inputs, outputs, jit)
        self.tau = np.zeros(n)
        self.command = np.zeros(n)
        self.problem_buffer = np.zeros(layout.size)
        self.state = np.zeros(2 * n + 1)  # q, q̇, t
        self.signals = np.zeros(trace.signals.numel())
        self.params = np.zeros(trace.params.numel())
        self.extra = [np.zeros(function.size1_out(i) * function.size2_out(i)) for i in range(2, len(outputs) - 1)]
        views = trace.data_views(data)
        check_views([*views, data.g], name)
        own = [self.state, self.signals, self.params, *(a for _, a in extra_inputs)]
        self.bound = BoundFunction(function, [*views, *own, data.g],
                                   [self.tau, self.problem_buffer, *self.extra, self.command])
        self.traced = TracedProblem(trace, layout, index, self.problem_buffer, data, self.state)
        self.data, self.model, self.n = data, trace.robot.model, n
        self.call = self.bound.call
        self.problem = self.traced.problem
        self.damped = self.traced.damped
        stack = trace.stack
        self.signal_tasks = [(t, trace.signal_slices[t.name]) for t in stack.row_tasks
                             if t.signal_size and t.name not in trace.traced_signals]
        self.param_tasks = [(t, trace.param_slices[t.name]) for t in stack.tasks]
        self._q, self._dq, self.n2 = self.state[:n], self.state[n:2 * n], 2 * n
        self._adopted: ModelTerms | None = None
        self.data_views = {"M": data.M, "Minv": data.Minv, "h": data.nle, "g": data.g}

    def evaluate(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float):
        """Model terms, signals, parameters and one Function call; returns the step's problem."""
        model, data = self.model, self.data
        pin.computeAllTerms(model, data, q, dq)
        pin.cholesky.decompose(model, data)
        pin.cholesky.computeMinv(model, data)  # into data.Minv, which the Function reads
        self._q[...] = q  # (an Ellipsis index is the cheapest whole-array assignment)
        self._dq[...] = dq
        self.state[self.n2] = t
        signals = self.signals
        for task, sl in self.signal_tasks:
            signals[sl] = task.signal(t)
        params = self.params
        for task, sl in self.param_tasks:
            params[sl] = task.parameters()
        self.call()
        problem = self.problem
        problem.t = t
        if self._adopted is not terms:  # views: handed over once
            terms.adopt(q, dq, t, self.data_views, self.traced.frames)
            self._adopted = terms
        terms.q, terms.dq, terms.t = q, dq, t
        return problem


class CompiledClosedForm(ClosedForm):
    """:class:`ClosedForm` evaluated as one compiled casadi Function per step (see module doc)."""

    name = "closed-form-compiled"
    capabilities = Capabilities(levels=None, inequality_rows=False, limits=False, compiled=True)

    def __init__(self, null_space_compensation: bool = True, jit: bool = True) -> None:
        super().__init__(null_space_compensation)
        self.jit = jit
        self.jit_active = False
        self._compiled: CompiledStep | None = None
        self._trace: StepTrace | None = None
        self._command_in_function = type(self).step is CompiledClosedForm.step
        """The Function's τ − g is the command (not where a subclass replaces :meth:`step`: a QP's torque)."""

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self._trace = StepTrace(robot, stack, self.null_space_compensation)
        self._compiled = None

    def _extras(self, terms: ModelTerms) -> tuple[list[tuple], list]:
        """Further Function inputs (symbol, bound array) and outputs after τ and the problem (a
        subclass's QP data)."""
        return [], []

    def attach(self, terms: ModelTerms) -> None:
        self.prepare(terms)

    def prepare(self, terms: ModelTerms) -> CompiledStep:
        """The compiled step bound to ``terms``' Data (built at the first call for that Data)."""
        compiled = self._compiled
        if compiled is None or compiled.data is not terms.data:
            if self._trace is None:
                raise RuntimeError(f"{self.name}: bind() was not called")
            compiled = CompiledStep(self._trace, terms.data, *self._extras(terms), self.jit, "closed_form_step")
            self.jit_active = compiled.jit_active
            self._compiled = compiled
        return compiled

    def _evaluate(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> CompiledStep:
        compiled = self._compiled
        if compiled is None or compiled.data is not terms.data:
            compiled = self.prepare(terms)
        self.problem = compiled.evaluate(terms, q, dq, t)
        self.status = "ok" if compiled.damped.item() == 0.0 else _status(self.problem)
        return compiled

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self._evaluate(terms, q, dq, t).tau.copy()

    def step_without_gravity(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """:meth:`step`'s torque without gravity [N m], as the Function computed it (τ − g)."""
        if not self._command_in_function:
            return torque_without_gravity(self.step(terms, stack, q, dq, t), terms.g)
        return self._evaluate(terms, q, dq, t).command.copy()
