"""Backends by name: ``make_backend("qp", solver="daqp")`` and friends."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.base import Limit
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm


def available_solvers() -> dict[str, list[str]]:
    """Solvers usable on this machine, per backend family."""
    from rcmqp.solvers.qp.casadi_backend import installed_plugins
    from rcmqp.solvers.qp.qpsolvers_backend import installed_solvers

    return {"proxsuite": ["proxsuite"], "qpsolvers": installed_solvers(), "casadi": installed_plugins()}


def _solver_list() -> str:
    s = available_solvers()
    return ", ".join(["proxsuite"] + s["qpsolvers"] + [f"casadi:{p}" for p in s["casadi"]])


def _qp_factory(family: str, solver: str | None = None) -> Callable[..., Backend]:
    def make(limits=None, **options) -> Backend:
        if family == "proxsuite":
            from rcmqp.solvers.qp.proxsuite_backend import ProxsuiteBackend

            return ProxsuiteBackend(limits=limits, **options)
        if family == "qpsolvers":
            from rcmqp.solvers.qp.qpsolvers_backend import QpsolversBackend

            return QpsolversBackend(solver, limits=limits, **options)
        if family == "osqp":
            from rcmqp.solvers.qp.osqp_backend import OsqpBackend

            return OsqpBackend(limits=limits, **options)
        if family == "clarabel":
            from rcmqp.solvers.qp.clarabel_backend import ClarabelBackend

            return ClarabelBackend(limits=limits, **options)
        if family == "casadi":
            from rcmqp.solvers.qp.casadi_backend import CasadiBackend

            return CasadiBackend(solver, limits=limits, **options)
        from rcmqp.solvers.compiled.qp import CompiledQP

        return CompiledQP(solver, limits=limits, **options)

    return make


def _closed_forms() -> dict[str, Callable[..., Backend]]:
    from rcmqp.solvers.baselines.udwadia_kalaba import UdwadiaKalaba
    from rcmqp.solvers.baselines.z_approach import ZApproach
    from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

    return {
        "closed-form": ClosedForm,
        "closed-form-compiled": CompiledClosedForm,
        "z-approach": ZApproach,
        "udwadia-kalaba": UdwadiaKalaba,
        "udwadia-kalaba-original": lambda **options: UdwadiaKalaba(original=True, **options),
    }


def registered_backends() -> dict[str, Callable[..., Backend]]:
    """Every backend usable on this machine, keyed by its ``Backend.name``: the closed forms and
    baselines, then the QPs ("qp-proxsuite", "qp-<qpsolvers solver>", "qp-casadi-<plugin>",
    "qp-compiled-<plugin>"). Each value builds the backend; QP factories take ``limits=`` and the
    :class:`~rcmqp.solvers.qp.formulation.QPSettings` keywords."""
    from rcmqp.solvers.compiled.qp import PLUGINS

    solvers = available_solvers()
    out = _closed_forms()
    out["qp-proxsuite"] = _qp_factory("proxsuite")
    persistent = ("osqp", "clarabel")  # adapters of their own, kept across steps
    out |= {f"qp-{s}": _qp_factory(s if s in persistent else "qpsolvers", s) for s in solvers["qpsolvers"]}
    out |= {f"qp-casadi-{p}": _qp_factory("casadi", p) for p in solvers["casadi"]}
    out |= {f"qp-compiled-{p}": _qp_factory("compiled", p) for p in PLUGINS if p in solvers["casadi"]}
    return out


def create_backend(name: str, **options) -> Backend:
    """The backend registered as ``name`` (see :func:`registered_backends`), built with ``options``;
    an unknown name or option raises :class:`~rcmqp.exceptions.InvalidInputError` naming it."""
    registry = registered_backends()
    if name not in registry:
        raise InvalidInputError(f"unknown backend {name!r}; registered: {', '.join(registry)}")
    try:
        return registry[name](**options)
    except TypeError as err:  # a keyword the backend's constructor does not take
        raise InvalidInputError(f"backend {name!r}: unsupported option(s) {sorted(options)} ({err})") from None


def make_backend(
    name: str = "qp",
    solver: str | None = None,
    robot=None,
    limits: JointLimits | Sequence[Limit] | None = None,
    torque_limit_scale: float | None = None,
    **options,
) -> Backend:
    """A backend by registered name (:func:`registered_backends`, e.g. "closed-form",
    "qp-proxsuite", "qp-daqp", "qp-compiled-daqp") or as "qp" with solver= "proxsuite", a
    qpsolvers name, "casadi:<plugin>" or "compiled:<plugin>". limits: a
    :class:`JointLimits` (all four limit kinds) or a list of :mod:`rcmqp.limits` objects; default
    ``robot.limits`` (or, without a robot, the stack's limits or the robot the controller binds);
    torque_limit_scale multiplies tau_max of a :class:`JointLimits`. Other keywords go to the
    backend (mode, dt, eps_abs, max_iter, solver_options, ...; see :class:`~rcmqp.solvers.qp.formulation.QPSettings`).
    """
    return _make(name, solver, robot, limits, torque_limit_scale, options)


def _make(name: str, solver: str | None, robot, limits: JointLimits | None, torque_limit_scale: float | None,
          options: dict) -> Backend:
    key = name.lower().replace("_", "-")
    if key in _closed_forms():
        if solver is not None or options:
            raise InvalidInputError(f"the {key} backend takes no solver or options")
        return create_backend(key)
    if limits is None and robot is not None:
        limits = robot.limits
    if torque_limit_scale is not None:
        if not isinstance(limits, JointLimits):
            raise InvalidInputError("torque_limit_scale needs limits= (a JointLimits) or robot=")
        limits = limits.scaled_torque(torque_limit_scale)
    return create_backend(registry_name(key, solver), limits=limits, **options)


def registry_name(family: str, solver: str | None = None) -> str:
    """The registered name of a QP family and solver: ("qp", "daqp") -> "qp-daqp", ("qp",
    "casadi:qpoases") -> "qp-casadi-qpoases", ("qp", "compiled:daqp") -> "qp-compiled-daqp",
    ("qp", "proxsuite") -> "qp-proxsuite"; the families "proxsuite", "qpsolvers", "casadi" and
    "compiled-qp" with solver= likewise; a registered name passes through."""
    if family.startswith("qp-") or family in _closed_forms():
        return family
    families = {"proxsuite": "qp-proxsuite", "qpsolvers": "qp-{}", "casadi": "qp-casadi-{}",
                "compiled-qp": "qp-compiled-{}"}
    defaults = {"qpsolvers": "daqp", "casadi": "qpoases", "compiled-qp": "daqp"}
    if family in families:
        if family == "proxsuite" and solver not in (None, "proxsuite"):
            raise InvalidInputError(f"backend 'proxsuite' has no solver choice (got {solver!r})")
        return families[family].format(solver or defaults.get(family, ""))
    if family != "qp":
        raise InvalidInputError(f"unknown backend {family!r}; registered: {', '.join(registered_backends())}")
    if solver is None:
        raise InvalidInputError(f"backend 'qp' needs solver=; available: {_solver_list()}")
    solver = solver.lower()
    for prefix in ("compiled", "casadi"):
        if solver.startswith((f"{prefix}:", f"{prefix}-")):
            return f"qp-{prefix}-{solver[len(prefix) + 1:]}"
    return f"qp-{solver}"
