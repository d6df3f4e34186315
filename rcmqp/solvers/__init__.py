"""Backends: the closed-form P-law, QP formulations and the paper's baselines."""

from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp_backend import QPBackend
from rcmqp.solvers.qp_problem import QPFormulation, QPSettings
from rcmqp.solvers.registry import available_solvers, make_backend
from rcmqp.solvers.udwadia_kalaba import UdwadiaKalaba as UdwadiaKalaba
from rcmqp.solvers.z_approach import ZApproach as ZApproach

__all__ = [
    "Backend",
    "ClosedForm",
    "QPBackend",
    "QPFormulation",
    "QPSettings",
    "available_solvers",
    "make_backend",
]
