"""Scenarios: what a simulated run builds (:class:`Scenario`), and the paper's spiral (:class:`SpiralScenario`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from rcmqp.app.gains import DepthScheduledGains, GainSchedule, GainSet
from rcmqp.app.trajectory import PROFILES, FixedPoint, SinusoidalPoint, Spiral
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.catalog import arm_type, default_tool, load_arm, ready_q
from rcmqp.model.robot import RobotFile, RobotModel
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.tank import EnergyTank, TankSettings
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking

if TYPE_CHECKING:  # the simulation (the sim extra) is imported where a scenario builds one
    from rcmqp.sim.scene import JointRealism
    from rcmqp.sim.simulation import Simulation


@runtime_checkable
class Scenario(Protocol):
    """A simulated setting: control period dt [s], duration [s], its steps, and the controller and simulation it builds
    (a subclass inherits ``steps``)."""

    dt: float
    duration: float

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)

    def build(self, backend: Backend | None = None) -> tuple[Controller, Simulation]: ...


REFERENCE_SAMPLES = 160
"""Points of the drawn tip reference path (4 turns: 40 segments per turn)."""


def posture(robot: RobotModel, q0: np.ndarray, kp: float, dt: float, zeta: float = 1.0) -> NullSpaceImpedance:
    """Null-space impedance, stiffness ``kp`` [N m/rad], damping 2ζ·sqrt(kp); on a joint where kd·dt > 2 M_ii(q0)
    (sampled-loop unstable) kd = M_ii/dt and kp ≤ (kd/2ζ)² (see docs/experiments.md)."""
    terms = ModelTerms(robot, dt)
    terms.update(np.asarray(q0, dtype=float), np.zeros(robot.n), 0.0)
    kd = np.full(robot.n, 2.0 * zeta * np.sqrt(kp))
    light = kd * dt >= 2.0 * np.diag(terms.M)
    kd[light] = np.diag(terms.M)[light] / dt
    kp_joint = np.where(light, np.minimum(kp, (kd / (2.0 * zeta)) ** 2), kp)
    return NullSpaceImpedance(kp=kp_joint, kd=kd)


@dataclass
class SpiralScenario(Scenario):
    """Settings of a spiral run (SI units; each field is explained in docs/experiments.md): the trocar α·L from the
    tip, the helix, gains kp_* with kd = 2ζ·sqrt(kp) (or a gain schedule), tissue, trocar motion, the arm."""

    alpha: float = 0.5
    duration: float = 20.0
    turns: float = 4.0
    radius: float = 0.02
    pitch: float = 0.015
    kp_rcm: float = 1500.0
    kp_tip: float = 1000.0
    kp_null: float = 5.0
    zeta_rcm: float = 1.0
    zeta_tip: float = 1.0
    zeta_null: float = 1.0
    gain_schedule: GainSchedule | None = None
    tissue_stiffness: float = 0.0
    tissue_damping: float = 0.0
    trocar_amplitude: float = 0.0
    trocar_frequency: float = 0.2
    trocar_feed_forward: bool = True
    trocar_offset: float = 0.0
    tool_mass: float = 0.2
    residual: str = "2d"
    dt: float = 1e-3
    q0: np.ndarray | None = None
    realism: JointRealism | None = None
    robot_name: str = "panda"
    robot_file: RobotFile | None = None
    """An arm from a URDF or MJCF file instead of the catalog's ``robot_name`` (q0 must then be given)."""
    timing: str = "trapezoid"
    """The reference's timing: the paper's "trapezoid" or its jerk-bounded variant "smooth"."""
    tank: TankSettings | None = None
    """An energy tank for the null-space compliance (None: the plain compliance; docs/energy.md)."""

    def __post_init__(self) -> None:
        arm_type(self.robot_name)  # an unknown robot raises, naming the arms
        if self.timing not in PROFILES:
            raise InvalidInputError(f"unknown timing {self.timing!r}; available: {', '.join(PROFILES)}")
        if self.q0 is None and self.robot_file is not None:
            raise InvalidInputError(f"an arm from {self.robot_file.path} needs its start pose (q0, --start-q)")
        if self.q0 is None:
            self.q0 = ready_q(self.robot_name)
        if not 0.0 < self.alpha < 1.0:
            raise InvalidInputError(f"alpha must be in (0, 1) (insertion depth α·L), got {self.alpha}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise InvalidInputError(f"dt must be a positive, finite control period [s], got {self.dt}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise InvalidInputError(f"duration must be positive and finite [s], got {self.duration}")
        if round(self.duration / self.dt) < 1:
            raise InvalidInputError(f"duration {self.duration} s is shorter than one control period dt = {self.dt} s")

    def robot(self) -> RobotModel:
        if self.robot_file is not None:
            return self.robot_file.load(self.tool_mass)
        return load_arm(self.robot_name, default_tool(self.robot_name, self.tool_mass))

    def arm(self) -> dict:
        """JSON-ready: the catalog arm's name or the model file, start pose [rad] and tool mass [kg]."""
        robot = self.robot_file.describe() if self.robot_file is not None else self.robot_name
        return {"robot": robot, "start_q": [float(v) for v in self.q0], "tool_mass_kg": self.tool_mass}

    def gain_record(self) -> dict:
        """JSON-ready: the gains at the start (:meth:`gains`) and a gain schedule's knots under ``schedule``."""
        schedule = {"schedule": asdict(self.gain_schedule)} if self.gain_schedule is not None else {}
        return self.gains().scenario_fields() | schedule

    def initial_points(self, robot: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tool reference and tip positions [m] and the tool reference frame's rotation at q0."""
        terms = ModelTerms(robot)
        ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
        terms.update(self.q0, np.zeros(robot.n), 0.0)
        # copies: the frames are views of this local Data, which goes with it
        return terms.frame(ref).position.copy(), terms.frame(tip).position.copy(), terms.frame(ref).rotation.copy()

    def trocar_center(self, robot: RobotModel) -> np.ndarray:
        p_r, p_t, rotation = self.initial_points(robot)
        return p_t + self.alpha * (p_r - p_t) + self.trocar_offset * rotation[:, 0]

    def trocar(self, robot: RobotModel):
        center = self.trocar_center(robot)
        if self.trocar_amplitude == 0:
            return FixedPoint(center)
        return SinusoidalPoint(center, self.trocar_amplitude, self.trocar_frequency)

    def reference(self, robot: RobotModel) -> Spiral:
        _, p_t, _ = self.initial_points(robot)
        return Spiral(p_t, self.radius, self.pitch, self.turns, profile=PROFILES[self.timing](self.duration))

    def reference_points(self, robot: RobotModel, samples: int = REFERENCE_SAMPLES) -> np.ndarray:
        """The tip reference path sampled evenly in time [m], shape (samples, 3), for drawing."""
        reference = self.reference(robot)
        return np.array([reference(t)[0] for t in np.linspace(0.0, self.duration, samples)])

    def gains(self) -> GainSet:
        """The gains at the start: the schedule's at α, else the kp_*/zeta_* fields."""
        if self.gain_schedule is not None:
            return self.gain_schedule.at(self.alpha)
        return GainSet(self.kp_rcm, self.zeta_rcm, self.kp_tip, self.zeta_tip, self.kp_null, self.zeta_null)

    def stack(self, robot: RobotModel) -> TaskStack:
        trocar = self.trocar(robot)
        g = self.gains()
        return TaskStack([
            RCM(trocar, kp=g.kp_rcm, kd=2.0 * g.zeta_rcm * np.sqrt(g.kp_rcm), residual=self.residual,
                feed_forward=self.trocar_feed_forward),
            TipTracking(self.reference(robot), kp=g.kp_tip, kd=2.0 * g.zeta_tip * np.sqrt(g.kp_tip)),
            posture(robot, self.q0, g.kp_null, self.dt, g.zeta_null),
        ])

    def controller(self, backend: Backend | None = None, robot: RobotModel | None = None) -> Controller:
        """The controller on ``robot`` (default the true model), reset at q0; with a gain schedule, ``backend`` is
        wrapped in :class:`~rcmqp.app.gains.DepthScheduledGains` (no simulation: what the robot runs)."""
        model = robot or self.robot()
        if self.tank is not None:
            backend = EnergyTank(backend or ClosedForm(), self.tank)
        if self.gain_schedule is not None:
            backend = DepthScheduledGains(backend or ClosedForm(), self.gain_schedule)
        controller = Controller(model, self.stack(model), backend)
        controller.reset(self.q0)  # refuses a trocar off the shaft at q0
        return controller

    def build(
        self, backend: Backend | None = None, controller_robot: RobotModel | None = None
    ) -> tuple[Controller, Simulation]:
        """:meth:`controller` (on ``controller_robot``, default the true model) and its simulation."""
        from rcmqp.sim.simulation import Simulation
        from rcmqp.sim.tissue import Tissue

        robot = self.robot()
        controller = self.controller(backend, controller_robot or robot)
        tissue = Tissue(self.tissue_stiffness, self.tissue_damping)
        simulation = Simulation(robot, self.trocar(robot), tissue, self.dt, self.realism,
                                reference_path=self.reference_points(robot))
        simulation.reset(self.q0)
        return controller, simulation
