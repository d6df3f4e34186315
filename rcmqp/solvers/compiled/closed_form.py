"""The closed form of any equality stack as one compiled casadi Function per step.

:class:`CompiledClosedForm` is a drop-in backend, ``Controller(robot, stack, CompiledClosedForm())``,
for every stack of equality tasks written to the task pattern (:mod:`rcmqp.tasks.base`): the
Function is traced from the same task rows and level algebra as :class:`ClosedForm`
(:mod:`rcmqp.solvers.compiled.trace`), so both give the same torque to round-off.

Per step: pinocchio's ``computeAllTerms`` and the Cholesky M⁻¹ into ``Data``, the tasks' signals
and parameters (read every step, so :meth:`~rcmqp.tasks.base.RowTask.set_gains` and a new posture
reference act at once) into two own arrays, then one call of the Function through a preallocated
buffer, which reads ``Data`` in place and writes τ and the step's problem. With ``jit=True``
(default) the Function is compiled to machine code by the system C compiler at bind (about a
second); without a compiler it is interpreted in casadi's SX virtual machine (a few µs slower).

After a step, ``problem`` is a :class:`~rcmqp.formulation.problem.Problem` of views (overwritten
by the next step) and ``controller.terms`` holds the state, M, M⁻¹, h, g and the used frames'
rotation, position and velocity (not their Jacobians).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Capabilities
from rcmqp.solvers.closed_form import ClosedForm, _status
from rcmqp.solvers.compiled.trace import BoundFunction, StepTrace, TracedProblem, check_views, compile_function


class CompiledStep:
    """The per-step inputs and outputs of a traced stack Function, bound to one pinocchio Data.

    ``extra_inputs`` (symbols and the arrays bound to them) and ``extra_outputs`` (expressions,
    written into the flat arrays ``extra``, column-major) add a subclass's QP data.
    """

    def __init__(self, trace: StepTrace, data: pin.Data, extra_inputs: list[tuple], extra_outputs: list, jit: bool,
                 name: str) -> None:
        n = trace.n
        self.trace = trace
        layout, index = trace.problem_layout()
        outputs = [trace.tau, layout.expression(), *extra_outputs]
        inputs = trace.inputs() + [s for s, _ in extra_inputs]
        function, self.jit_active = compile_function(name, inputs, outputs, jit)
        self.tau = np.zeros(n)
        self.problem_buffer = np.zeros(layout.size)
        self.state = np.zeros(2 * n)
        self.signals = np.zeros(trace.signals.numel())
        self.params = np.zeros(trace.params.numel())
        self.extra = [np.zeros(function.size1_out(i) * function.size2_out(i)) for i in range(2, len(outputs))]
        views = trace.data_views(data)
        check_views(views, name)
        own = [self.state, self.signals, self.params, *(a for _, a in extra_inputs)]
        self.bound = BoundFunction(function, [*views, *own], [self.tau, self.problem_buffer, *self.extra])
        self.traced = TracedProblem(trace, layout, index, self.problem_buffer, data, self.state)
        self.data = data
        stack = trace.stack
        self.signal_tasks = [(t, trace.signal_slices[t.name]) for t in stack.row_tasks if t.signal_size]
        self.param_tasks = [(t, trace.param_slices[t.name]) for t in stack.tasks]
        self._last_params: list = [None] * len(self.param_tasks)  # copied again only when a task replaced them
        self._adopted: ModelTerms | None = None
        self.data_views = {"M": data.M, "Minv": data.Minv, "h": data.nle, "g": data.g}

    def evaluate(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float):
        """Model terms, signals, parameters and one Function call; returns the step's problem."""
        model, data = terms.model, self.data
        pin.computeAllTerms(model, data, q, dq)
        pin.cholesky.decompose(model, data)
        pin.cholesky.computeMinv(model, data)  # into data.Minv, which the Function reads
        n = len(q)
        self.state[:n] = q
        self.state[n:] = dq
        for task, sl in self.signal_tasks:
            self.signals[sl] = task.signal(t)
        last = self._last_params
        for i, (task, sl) in enumerate(self.param_tasks):
            params = task.parameters()
            if params is not last[i]:
                self.params[sl] = params
                last[i] = params
        self.bound.call()
        problem = self.traced.problem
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

    def step(self, terms: ModelTerms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        compiled = self.prepare(terms)
        self.problem = compiled.evaluate(terms, q, dq, t)
        self.status = _status(self.problem)
        return compiled.tau.copy()
