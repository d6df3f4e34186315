"""Every backend by name: one table (closed forms, baselines, ``qp-<solver>``), its aliases, one factory."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from rcmqp.exceptions import InvalidInputError
from rcmqp.extras import EXTRAS, installed, require
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.solvers.base import Backend, Clipped

QP_ADAPTERS: dict[str, str] = {
    "proxsuite": "rcmqp.solvers.qp.proxsuite_backend.ProxsuiteBackend",
    "osqp": "rcmqp.solvers.qp.osqp_backend.OsqpBackend",
    "clarabel": "rcmqp.solvers.qp.clarabel_backend.ClarabelBackend",
}
"""Solver (its Python package) -> its adapter class; other solvers run through qpsolvers or casadi."""

CLASSES: dict[str, str] = {
    "ClosedForm": "rcmqp.solvers.closed_form",
    "CompiledClosedForm": "rcmqp.solvers.compiled.closed_form",
    "ZApproach": "rcmqp.solvers.baselines.z_approach",
    "UdwadiaKalaba": "rcmqp.solvers.baselines.udwadia_kalaba",
    "QPBackend": "rcmqp.solvers.qp.backend",
    "QpsolversBackend": "rcmqp.solvers.qp.qpsolvers_backend",
    "CasadiBackend": "rcmqp.solvers.qp.casadi_backend",
    "CompiledQP": "rcmqp.solvers.compiled.qp",
    **{path.rpartition(".")[2]: path.rpartition(".")[0] for path in QP_ADAPTERS.values()},
}
"""Class name -> module of every backend class (``rcmqp.solvers`` exports them by these names)."""

ALIASES: dict[str, str] = {
    "P": "closed-form", "Z": "z-approach", "UK": "udwadia-kalaba", "UK-original": "udwadia-kalaba-original",
    "compiled": "closed-form-compiled", "compiled:closed-form": "closed-form-compiled", "proxsuite": "qp-proxsuite",
}
"""Other spellings of table names: the paper's controllers P, Z, UK and the CLI's ``--backend compiled``."""

_ALIAS = {k.lower(): v for k, v in ALIASES.items()}

CONTROLLERS = ("P", "Z", "UK", "UK-original")
"""The paper's controllers (aliases above): the projected law, the Z and the Udwadia–Kalaba baselines."""


def backend_class(name: str) -> type[Backend]:
    """The class called ``name`` in :data:`CLASSES`, or at the dotted path ``name`` (imported on first use)."""
    module, _, cls = f"{CLASSES[name]}.{name}".rpartition(".") if name in CLASSES else name.rpartition(".")
    return getattr(importlib.import_module(module), cls)


@dataclass(frozen=True)
class Entry:
    """A row of the table: the class (name or dotted path) and its fixed arguments, the RCM residual its law needs
    ("2d" or "3d"), and whether it is a QP (limits are constraints; else they clip its torque)."""

    cls: str
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    residual: str = "2d"
    qp: bool = False

    def build(self, limits: JointLimits | None = None, **options) -> Backend:
        backend = backend_class(self.cls)(*self.args, **self.kwargs, **({"limits": limits} if self.qp else {}),
                                          **options)
        if limits is not None and not self.qp:
            if not isinstance(limits, JointLimits) or limits.tau_max is None:
                raise InvalidInputError(f"backend {backend.name!r} clips to a JointLimits' tau_max, got {limits!r}")
            backend = Clipped(backend, limits.tau_max)
        return backend


CLOSED_FORMS: dict[str, Entry] = {
    "closed-form": Entry("ClosedForm"),
    "closed-form-compiled": Entry("CompiledClosedForm"),
    "z-approach": Entry("ZApproach"),
    "udwadia-kalaba": Entry("UdwadiaKalaba", residual="3d"),
    "udwadia-kalaba-original": Entry("UdwadiaKalaba", kwargs={"original": True}, residual="3d"),
}


def available_solvers() -> dict[str, list[str]]:
    """QP solvers usable on this machine: own adapters, qpsolvers' and casadi's conic plugins."""
    from rcmqp.solvers.qp.casadi_backend import installed_plugins
    from rcmqp.solvers.qp.qpsolvers_backend import installed_solvers

    adapters = [s for s in QP_ADAPTERS if installed(s)]
    return {"adapters": adapters, "qpsolvers": installed_solvers(), "casadi": installed_plugins()}


def backends() -> dict[str, Entry]:
    """The table: every backend usable on this machine by its ``Backend.name``."""
    from rcmqp.solvers.compiled.qp import PLUGINS

    solvers = available_solvers()
    table = dict(CLOSED_FORMS)
    table |= {f"qp-{s}": Entry(QP_ADAPTERS[s], qp=True) for s in solvers["adapters"]}
    wrapped = [s for s in solvers["qpsolvers"] if f"qp-{s}" not in table]  # own adapters first
    table |= {f"qp-{s}": Entry("QpsolversBackend", (s,), qp=True) for s in wrapped}
    table |= {f"qp-casadi-{p}": Entry("CasadiBackend", (p,), qp=True) for p in solvers["casadi"]}
    table |= {f"qp-compiled-{p}": Entry("CompiledQP", (p,), qp=True) for p in PLUGINS if p in solvers["casadi"]}
    return table


def _solver_list() -> str:
    return ", ".join(name.removeprefix("qp-").replace("-", ":", 1) if name.startswith(("qp-casadi", "qp-compiled"))
                     else name.removeprefix("qp-") for name, e in backends().items() if e.qp)


def backend_name(name: str, solver: str | None = None) -> str:
    """The table name of a spelling: an alias (P, Z, UK, compiled, ...), "compiled:<name>", or
    "qp" / "casadi" with ``solver`` ("daqp", "casadi:qpoases", "compiled:daqp")."""
    key = name.lower().replace("_", "-")
    key = _ALIAS.get(key, key)
    if key in ("qp", "casadi"):
        if solver is None:
            raise InvalidInputError(f"backend {name!r} needs a solver; available: {_solver_list()}")
        s = solver.lower().replace("_", "-")
        return f"qp-casadi-{s}" if key == "casadi" else backend_name(s if ":" in s else f"qp-{s}")
    if solver is not None:
        raise InvalidInputError(f"backend {name!r} takes no solver (got {solver!r}); solvers go with backend 'qp'")
    for family in ("compiled", "casadi"):
        if key.startswith((f"{family}:", f"{family}-")):
            return f"qp-{family}-{key[len(family) + 1:].removeprefix('qp-')}"
    return key


def entry(name: str, solver: str | None = None) -> Entry:
    """The table's entry of a spelling (see :func:`backend_name`); unknown names list the table."""
    key = backend_name(name, solver)
    table = backends()
    if key not in table:
        if key.removeprefix("qp-") in EXTRAS["solvers"]:
            require(f"solver {key.removeprefix('qp-')!r}", "solvers")
        what = f"solver {solver!r}; available: {_solver_list()}" if solver else \
            f"backend {name!r}; registered: {', '.join(table)} (aliases {', '.join(ALIASES)})"
        raise InvalidInputError(f"unknown {what}")
    return table[key]


def make_backend(
    name: str = "qp",
    solver: str | None = None,
    robot=None,
    limits: JointLimits | None = None,
    torque_limit_scale: float | None = None,
    **options,
) -> Backend:
    """The backend ``name`` (any spelling of :func:`backend_name`) built with ``options``; ``limits`` (default
    ``robot.limits`` for a QP) are a QP's constraints or clip a closed form's torque, their tau_max times
    ``torque_limit_scale``."""
    chosen = entry(name, solver)
    if limits is None and robot is not None and (chosen.qp or torque_limit_scale is not None):
        limits = robot.limits
    if torque_limit_scale is not None:
        if not isinstance(limits, JointLimits):
            raise InvalidInputError("torque_limit_scale needs limits= (a JointLimits) or robot=")
        limits = limits.scaled_torque(torque_limit_scale)
    try:
        return chosen.build(limits, **options)
    except TypeError as err:  # a keyword the backend's constructor does not take
        raise InvalidInputError(f"backend {name!r}: unsupported option(s) {sorted(options)} ({err})") from None
