"""Backends: the closed-form P-law, QP formulations and the paper's baselines."""

from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm

__all__ = ["Backend", "ClosedForm"]
