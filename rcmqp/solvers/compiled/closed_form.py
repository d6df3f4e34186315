"""The closed form of any equality stack run as one compiled casadi Function per step (see docs/backends.md)."""

from __future__ import annotations

import numpy as np

from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Capabilities
from rcmqp.solvers.closed_form import check_full_rank_constraint, closed_form_status, closed_form_torque, excess
from rcmqp.solvers.compiled.trace import CompiledBackend, CompiledStep, StepTrace


class CompiledClosedForm(CompiledBackend):
    """:class:`~rcmqp.solvers.closed_form.ClosedForm`'s functions traced into one Function (``jit``: compiled
    to machine code where a C compiler exists); the same torque to round-off."""

    name = "closed-form-compiled"
    capabilities = Capabilities(compiled=True)

    def __init__(self, null_space_compensation: bool = True, jit: bool = True) -> None:
        self.null_space_compensation = null_space_compensation
        self.jit = jit

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        check_full_rank_constraint(stack)
        self._trace = StepTrace(robot, stack, self.null_space_compensation)
        self._compiled = None

    def _build(self, data) -> CompiledStep:
        return CompiledStep(self._trace, data, self.jit, "closed_form_step")

    def _run(self, terms: ModelTerms, q: np.ndarray, dq: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        compiled = self._prepare(terms)
        self.problem = compiled.run(q, dq, t)
        damped, over, rate = compiled.flags.tolist()
        self.status = "ok" if damped == 0.0 and over <= 0.0 and rate <= 0.0 else \
            closed_form_status(self.problem, over > 0.0, rate > 0.0)
        compiled.previous[:-1] = compiled.command
        compiled.previous[-1] = 1.0
        return compiled.tau, compiled.command

    def reset(self) -> None:
        """Forget the previous command (the first step after a reset has no rate flag)."""
        if self._compiled is not None:
            self._compiled.previous[-1] = 0.0

    def solve(self, problem: Problem) -> np.ndarray:
        """The closed form of a given problem (numpy; its status without the rate part)."""
        tau = closed_form_torque(NUMPY, problem, self.null_space_compensation)
        self.status = closed_form_status(problem, excess(NUMPY, tau - problem.g, self._trace.robot.limits.tau_max) > 0)
        return tau
