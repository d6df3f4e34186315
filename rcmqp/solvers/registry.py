"""Backends by name: ``make_backend("qp", solver="daqp")`` and friends."""

from __future__ import annotations

from collections.abc import Sequence

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.base import Limit
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm

BACKENDS = ("closed-form", "proxsuite", "qpsolvers", "casadi", "compiled-qp", "qp")


def available_solvers() -> dict[str, list[str]]:
    """Solvers usable on this machine, per backend family."""
    from rcmqp.solvers.qp.casadi_backend import installed_plugins
    from rcmqp.solvers.qp.qpsolvers_backend import installed_solvers

    return {"proxsuite": ["proxsuite"], "qpsolvers": installed_solvers(), "casadi": installed_plugins()}


def _solver_list() -> str:
    s = available_solvers()
    return ", ".join(["proxsuite"] + s["qpsolvers"] + [f"casadi:{p}" for p in s["casadi"]])


def make_backend(
    name: str = "qp",
    solver: str | None = None,
    robot=None,
    limits: JointLimits | Sequence[Limit] | None = None,
    torque_limit_scale: float | None = None,
    **options,
) -> Backend:
    """A backend by name.

    name: "closed-form", "proxsuite" (persistent dense proxsuite), "qpsolvers" (solver= a
    qpsolvers name, default daqp), "casadi" (solver= a conic plugin, default qpoases),
    "compiled-qp" (solver= daqp or qpoases: :class:`~rcmqp.solvers.compiled.qp.CompiledQP`, the
    QP data from one compiled casadi Function, fused step; the paper's stack only) or "qp"
    with solver= "proxsuite", a qpsolvers name, "casadi:<plugin>" or "compiled:<plugin>". limits: a
    :class:`JointLimits` (all four limit kinds) or a list of :mod:`rcmqp.limits` objects; default
    ``robot.limits`` (or, without a robot, the stack's limits or the robot the controller binds);
    torque_limit_scale multiplies tau_max of a :class:`JointLimits`. Other keywords go to the
    backend (mode, dt, eps_abs, max_iter, solver_options, ...; see :class:`~rcmqp.solvers.qp.formulation.QPSettings`).
    """
    try:
        return _make(name, solver, robot, limits, torque_limit_scale, options)
    except TypeError as err:  # a keyword the backend's constructor does not take
        raise InvalidInputError(f"backend {name!r}: unsupported option(s) {sorted(options)} ({err})") from None


def _make(name: str, solver: str | None, robot, limits: JointLimits | None, torque_limit_scale: float | None,
          options: dict) -> Backend:
    key = name.lower().replace("_", "-")
    if key == "closed-form":
        if solver is not None or options:
            raise InvalidInputError("the closed-form backend takes no solver or options")
        return ClosedForm()
    if limits is None and robot is not None:
        limits = robot.limits
    if torque_limit_scale is not None:
        if not isinstance(limits, JointLimits):
            raise InvalidInputError("torque_limit_scale needs limits= (a JointLimits) or robot=")
        limits = limits.scaled_torque(torque_limit_scale)
    if key == "qp":
        if solver is None:
            raise InvalidInputError(f"backend 'qp' needs solver=; available: {_solver_list()}")
        if solver.lower() in ("proxsuite", "proxsuite-dense"):
            key, solver = "proxsuite", None
        elif solver.lower().startswith(("compiled:", "compiled-")):
            key, solver = "compiled-qp", solver[len("compiled:") :]
        elif solver.lower().startswith(("casadi:", "casadi-")):
            key, solver = "casadi", solver[len("casadi:") :]
        else:
            key = "qpsolvers"
    if key == "proxsuite":
        from rcmqp.solvers.qp.proxsuite_backend import ProxsuiteBackend

        if solver not in (None, "proxsuite"):
            raise InvalidInputError(f"backend 'proxsuite' has no solver choice (got {solver!r})")
        return ProxsuiteBackend(limits=limits, **options)
    if key == "qpsolvers":
        from rcmqp.solvers.qp.qpsolvers_backend import QpsolversBackend, installed_solvers

        solver = solver or "daqp"
        if solver not in installed_solvers():
            raise InvalidInputError(f"unknown QP solver {solver!r}; available: {_solver_list()}")
        return QpsolversBackend(solver, limits=limits, **options)
    if key == "compiled-qp":
        # compiled QP data + casadi conic, fused step (rcmqp.solvers.compiled.qp); solver= daqp | qpoases
        from rcmqp.solvers.compiled.qp import CompiledQP

        return CompiledQP(solver or "daqp", limits=limits, **options)
    if key == "casadi":
        from rcmqp.solvers.qp.casadi_backend import CasadiBackend, installed_plugins

        solver = solver or "qpoases"
        if solver not in installed_plugins():
            raise InvalidInputError(f"unknown casadi conic plugin {solver!r}; available: {installed_plugins()}")
        return CasadiBackend(solver, limits=limits, **options)
    raise InvalidInputError(f"unknown backend {name!r}; backends: {', '.join(BACKENDS)}; QP solvers: {_solver_list()}")
