"""Backends: the closed-form P-law, QP formulations and the paper's baselines."""

from rcmqp.solvers.base import Backend
from rcmqp.solvers.baselines.udwadia_kalaba import UdwadiaKalaba as UdwadiaKalaba
from rcmqp.solvers.baselines.z_approach import ZApproach as ZApproach
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings
from rcmqp.solvers.registry import available_solvers, make_backend

__all__ = [
    "Backend",
    "ClosedForm",
    "QPBackend",
    "QPFormulation",
    "QPSettings",
    "available_solvers",
    "make_backend",
]
