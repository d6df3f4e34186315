"""Backends: the closed-form P-law, the paper's baselines, QP backends, wrappers, and the registry."""

from __future__ import annotations

import importlib

from rcmqp.solvers.base import Backend, BackendWrapper, Capabilities, Clipped
from rcmqp.solvers.registry import (
    ALIASES,
    CLASSES,
    CONTROLLERS,
    available_solvers,
    backend_name,
    backends,
    entry,
    make_backend,
)

_LAZY = {
    **CLASSES,
    "QPFormulation": "rcmqp.solvers.qp.formulation",
    "QPSettings": "rcmqp.solvers.qp.formulation",
    "Budget": "rcmqp.solvers.qp.budget",
    "ObservedBackend": "rcmqp.solvers.observer",
}
"""Exported names imported on first use (a solver package is loaded only when its backend is)."""

__all__ = [  # the _LAZY names resolve through __getattr__
    "ALIASES", "CONTROLLERS", "Backend", "BackendWrapper", "Capabilities", "Clipped", "available_solvers",
    "backend_name", "backends", "entry", "make_backend", *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rcmqp.solvers' has no attribute {name!r}")
