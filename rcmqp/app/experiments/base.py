"""What an experiment is: a name, what it is given (:class:`Setup`) and what it returns (:class:`Outcome`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from rcmqp.app.experiments.common import CaseResult, Realism, mm_list
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.watch import Watch
from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend
from rcmqp.solvers.observer import DEFAULT_GAIN
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.registry import entry, make_backend


def check_holds_gravity(robot: RobotModel, tau_max: np.ndarray, q0: np.ndarray, what: str = "torque limits") -> None:
    """Raise unless ±``tau_max`` [N m] holds the arm against gravity at ``q0`` [rad], naming the short joints."""
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), robot.check_configuration(q0, "q0"))
    short = np.flatnonzero(np.abs(g) > tau_max)
    if short.size:
        joints = "; ".join(f"joint {i + 1} needs {abs(g[i]):.2f} N m, limit {tau_max[i]:.2f} N m" for i in short)
        raise InvalidInputError(f"{what} cannot hold the arm against gravity at q0: {joints}")


BACKEND_OPTIONS = ("controller", "backend", "solver", "torque_limit_scale")
"""The options of the backend choice, refused by an experiment that runs the closed form."""


@dataclass(frozen=True)
class BackendChoice:
    """A backend by table spelling (:func:`~rcmqp.solvers.registry.backend_name`) and the torque
    limit scale, applied here once: the backend, the metrics and the gravity check share its limits."""

    name: str = "closed-form"
    solver: str | None = None
    torque_limit_scale: float | None = None
    budget: Budget | None = None
    """How a QP's stages are bounded (None: the work cap)."""

    @property
    def residual(self) -> str:
        """The RCM residual ("2d" or "3d") the backend's law needs."""
        return entry(self.name, self.solver).residual

    @property
    def qp(self) -> bool:
        return entry(self.name, self.solver).qp

    def limits(self, robot: RobotModel) -> JointLimits | None:
        """``robot``'s limits with the scaled torque box (None without a scale)."""
        return None if self.torque_limit_scale is None else robot.limits.scaled_torque(self.torque_limit_scale)

    def build(self, robot: RobotModel, **qp_options) -> Backend:
        """The backend for ``robot`` (QP options are ignored by a closed form)."""
        if self.qp and self.budget is not None:
            qp_options.setdefault("budget", self.budget)
        return make_backend(self.name, self.solver, robot=robot, limits=self.limits(robot),
                            **(qp_options if self.qp else {}))


@dataclass(frozen=True)
class Setup:
    """What a run is given: the base spiral, output folder, realism, backend, and the options the user set."""

    base: SpiralScenario
    out: Path
    realism: Realism = field(default_factory=Realism)
    backend: BackendChoice = field(default_factory=BackendChoice)
    compensation: float | None = None
    """Observer gain K_O [1/s] compensating in every case (None: none)."""
    observer_gain: float = DEFAULT_GAIN
    """K_O [1/s] of an experiment's "with observer" case."""
    push_force: float | None = None
    """Peak push [N] (None: the experiment's default)."""
    given: dict[str, float] = field(default_factory=dict)
    """Scenario options the user set (alpha, trocar_amplitude, trocar_frequency)."""
    options: dict = field(default_factory=dict)
    """Settings only one experiment reads (e.g. the platform's clearance), by name."""
    progress: bool = True
    watch: Watch | None = None


@dataclass
class Outcome:
    """Metrics per run name (a stop is read from them) and the report the command prints."""

    runs: dict[str, dict]
    report: str


@dataclass(frozen=True)
class Experiment:
    """A named experiment: ``run(setup) -> Outcome``; ``refuses`` names the scenario options it cannot use,
    ``uses_backend`` whether it runs the chosen backend (else the closed form); ``tune_case``: the Table I case
    whose spiral ``rcmqp tune`` runs for it (None: not tunable), at ``tune_alphas``."""

    name: str
    help: str
    run: Callable[[Setup], Outcome]
    refuses: tuple[str, ...] = ()
    uses_backend: bool = False
    tune_case: str | None = None
    tune_alphas: tuple[float, ...] = ()

    def check_given(self, given: dict) -> None:
        """Refuse the options (by name) this experiment cannot use."""
        backend = () if self.uses_backend else BACKEND_OPTIONS
        refused = [f"--{n.replace('_', '-')}" for n in (*self.refuses, *backend) if n in given]
        if refused:
            raise InvalidInputError(f"{self.name} ({self.help}) does not take {', '.join(refused)}")

    def __call__(self, setup: Setup) -> Outcome:
        self.check_given(setup.given)
        return self.run(setup)


def case_report(results: dict[str, CaseResult], out: Path) -> Outcome:
    """The Outcome of a several-case experiment: per run the tip and RCM errors [mm] and what was written."""
    summary = {k: {"tip_error_mean_abs_mm": mm_list(r.metrics["tip_error_mean_abs_m"]),
                   "rcm_residual_mean_abs_mm": mm_list(r.metrics["rcm_residual_mean_abs_m"]),
                   "rcm_residual_max_abs_mm": round(r.metrics["rcm_residual_max_abs_m"] * 1e3, 4)}
               for k, r in results.items()}
    return Outcome({k: r.metrics for k, r in results.items()}, json.dumps(summary, indent=1)
                   + f"\nwrote {out}/summary.md, summary.json, comparison.png and one directory per run")
