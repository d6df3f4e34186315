"""The three-arm platform: an endoscope and two instruments, each through its own trocar (see docs/experiments.md)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from rcmqp.app.demand import reference_demand
from rcmqp.app.kept import results_on_stop
from rcmqp.app.scenarios import Scenario, posture
from rcmqp.app.trajectory import FixedPoint, PointFormula, SinusoidalPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.catalog import default_tool
from rcmqp.model.platform import ArmSpec, Platform
from rcmqp.model.robot import RobotModel
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop_until_stopped
from rcmqp.runtime.metrics import summarize
from rcmqp.sim.scene import Abdomen
from rcmqp.sim.sensing import SensedRobot, Sensing
from rcmqp.sim.simulation import Simulation
from rcmqp.sim.tissue import Tissue
from rcmqp.solvers.base import Backend
from rcmqp.tasks import RCM, TipTracking
from rcmqp.tasks.clearance import InstrumentClearance

ABDOMEN = Abdomen(center=(0.0, 0.0, 0.0), radii=(0.22, 0.18, 0.12))
ENDOSCOPE, LEFT, RIGHT = "endoscope", "left", "right"
TROCARS = {ENDOSCOPE: (-0.10, 0.0, 0.107), LEFT: (0.0, 0.11, 0.095), RIGHT: (0.0, -0.11, 0.095)}
"""Trocar positions on the abdomen [m]."""
TIPS = {ENDOSCOPE: (-0.03, 0.0, -0.04), LEFT: (0.06, 0.05, -0.08), RIGHT: (0.06, -0.05, -0.08)}
"""Tool-tip start positions [m]."""
MEETING_POINT = (0.06, 0.0, -0.08)
"""Where both instrument references go [m]."""


@dataclass(frozen=True)
class Approach(PointFormula):
    """From ``start`` to ``target`` and back, ``cycles`` times in ``duration`` [s]:
    p = start + (target − start)·sin²(π cycles t / duration), at rest at both ends."""

    start: np.ndarray
    target: np.ndarray
    duration: float
    cycles: float = 2.0

    def expression(self, ops, t) -> tuple:
        """The 9 scalars p, ṗ, p̈ at t, in ``ops``' scalar functions (held at the end from ``duration`` on)."""
        w, d = math.pi * self.cycles / self.duration, (self.target - self.start).tolist()

        def at(x) -> tuple:
            s, ds, dds = ops.sin(x) ** 2, w * ops.sin(2 * x), 2 * w * w * ops.cos(2 * x)
            return (*(p + s * e for p, e in zip(self.start.tolist(), d, strict=True)), *(ds * e for e in d),
                    *(dds * e for e in d))

        return ops.piecewise(((t >= self.duration, at(w * self.duration)),), at(w * t))


def tool_pose(robot: RobotModel, base: pin.SE3, tip: np.ndarray, axis: np.ndarray, guess: np.ndarray,
              name: str) -> np.ndarray:
    """Joint angles [rad] putting the tool tip at ``tip`` with the shaft along ``axis`` for ``robot`` at ``base``
    (bounded least squares from ``guess``, joints 5 % inside their limits); raises on a miss > 0.1 mm / 1e-4 rad."""
    model, data = robot.model, robot.model.createData()
    fid = robot.frame_id(robot.tip_frame)
    local_tip, local_axis = base.actInv(pin.SE3(np.eye(3), tip)).translation, base.rotation.T @ axis
    lo, hi = robot.limits.q_min, robot.limits.q_max
    margin = 0.05 * (hi - lo)

    def residual(q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(model, data, q)
        frame = pin.updateFramePlacement(model, data, fid)
        return np.concatenate([frame.translation - local_tip, 0.3 * (frame.rotation[:, 2] - local_axis),
                               1e-3 * (q - guess)])

    fit = least_squares(residual, np.clip(guess, lo + margin, hi - margin), bounds=(lo + margin, hi - margin),
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    miss = residual(fit.x)[:6]
    if np.max(np.abs(miss[:3])) > 1e-4 or np.max(np.abs(miss[3:])) > 3e-5:
        raise InvalidInputError(f"arm {name}: no start pose puts its tool tip at {np.round(tip, 3).tolist()} along "
                                f"{np.round(axis, 3).tolist()} (miss {np.round(miss, 5).tolist()}); move its base")
    return fit.x


@dataclass
class PlatformScenario(Scenario):
    """Settings of the three-arm run (SI units; placements, references and fields in docs/experiments.md):
    the arms, duration, clearance bound d_min, endoscope pan, gains, tissue, base placement, mass scale, sensing."""

    robots: tuple[str, str, str] = ("panda", "panda", "panda")
    duration: float = 8.0
    clearance: bool = True
    d_min: float = 0.015
    pan: float = 0.0
    kp_rcm: float = 1500.0
    kp_tip: float = 1000.0
    kp_null: float = 5.0
    tissue_stiffness: float = 0.0
    tissue_damping: float = 0.0
    tool_mass: float = 0.2
    base_distance: float = 0.45
    base_height: float = 0.6
    mass_scale: float = 1.0
    sensing: Sensing | None = None
    dt: float = 1e-3
    names: tuple[str, str, str] = field(default=(ENDOSCOPE, LEFT, RIGHT), init=False)

    def __post_init__(self) -> None:
        if not self.duration > 0:
            raise InvalidInputError(f"duration must be positive [s], got {self.duration}")
        if not self.d_min > 0:
            raise InvalidInputError(f"d_min must be positive [m], got {self.d_min}")
        if len(self.robots) != 3:
            raise InvalidInputError(f"robots: one arm each for {self.names}, got {self.robots}")

    def platform(self) -> Platform:
        """The three arms, based and posed as docs/experiments.md says."""
        arms = []
        for name, robot_name in zip(self.names, self.robots, strict=True):
            robot, guess = ArmSpec(name, robot_name, tool=default_tool(robot_name, self.tool_mass)).build()
            trocar, tip = np.array(TROCARS[name]), np.array(TIPS[name])
            axis = (tip - trocar) / np.linalg.norm(tip - trocar)
            flange = tip - robot.tool.length * axis
            out = -np.array([axis[0], axis[1], 0.0]) / math.hypot(axis[0], axis[1])
            position = flange + self.base_distance * out - np.array([0.0, 0.0, self.base_height])
            yaw = math.atan2(-out[1], -out[0])
            base = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw), position)
            arms.append((name, robot, base, tool_pose(robot, base, tip, axis, guess, name)))
        return Platform.join(arms)

    def trajectories(self, platform: Platform) -> dict[str, tuple[FixedPoint, PointFormula | FixedPoint]]:
        """Per arm, (trocar, tip reference) from the start pose: the trocar the point of the shaft nearest to its
        nominal place (each RCM starts exactly held), the reference starting where the pose puts the tip."""
        data = platform.model.createData()
        pin.framesForwardKinematics(platform.model, data, platform.q0)
        out = {}
        for arm in platform.arms:
            tip = data.oMf[platform.frame_id(arm.tip_frame)].translation.copy()
            axis = data.oMf[platform.frame_id(arm.ref_frame)].rotation[:, 2]
            if arm.name != ENDOSCOPE:
                reference = Approach(tip, np.array(MEETING_POINT), self.duration)
            else:
                reference = SinusoidalPoint(tip, self.pan, 0.05, (1.0, 0.0, 0.0)) if self.pan > 0 else FixedPoint(tip)
            out[arm.name] = (FixedPoint(tip + axis * float(axis @ (np.array(TROCARS[arm.name]) - tip))), reference)
        return out

    def demand(self, platform: Platform, keeps_limits: bool) -> dict:
        """The torque and torque rate the tip references demand at the start pose (:mod:`rcmqp.app.demand`)."""
        paths = self.trajectories(platform)
        arms = [(a.ref_frame, a.tip_frame, *paths[a.name]) for a in platform.arms]
        return reference_demand(platform, platform.q0, arms, self.duration, self.dt, keeps_limits)

    def stack(self, platform: Platform) -> TaskStack:
        """Level 1: one RCM per tool (and the clearance); level 2: the tips; then the posture."""
        paths = self.trajectories(platform)
        shafts = ((f"{n}/tool_ref", f"{n}/tool_tip") for n in (LEFT, RIGHT))
        clearance = [InstrumentClearance(*shafts, self.d_min, name="clearance")]
        return platform_stack(platform, {n: p[0] for n, p in paths.items()}, {n: p[1] for n, p in paths.items()},
                              self.kp_rcm, self.kp_tip, posture(platform, platform.q0, self.kp_null, self.dt),
                              clearance if self.clearance else [])

    def build(self, backend: Backend | None = None) -> tuple[Controller, Simulation]:
        """Controller and simulation of the platform (the same model on both sides)."""
        platform = self.platform()
        model = platform if self.mass_scale == 1.0 else platform.with_scaled_masses(self.mass_scale, self.mass_scale)
        controller = Controller(model, self.stack(model), backend, self.dt)
        controller.reset(platform.q0)
        paths = self.trajectories(platform)
        drawn = [np.array([paths[a.name][1](t)[0] for t in np.linspace(0, self.duration, 120)]) for a in platform.arms]
        simulation = Simulation(platform, [paths[a.name][0] for a in platform.arms],
                                Tissue(self.tissue_stiffness, self.tissue_damping), self.dt, reference_path=drawn,
                                abdomen=ABDOMEN)
        simulation.reset(platform.q0)
        return controller, simulation


def platform_stack(platform: Platform, trocars: dict, references: dict, kp_rcm: float = 1500.0,
                   kp_tip: float = 1000.0, posture_task=None, constraints: list | None = None) -> TaskStack:
    """Level 1: ``rcm_<arm>`` per arm (``trocars``: arm name → trajectory) and ``constraints``; level 2: ``tip_<arm>``
    (``references``: arm name → trajectory); then the posture."""
    rcms = [RCM(trocars[a.name], kp=kp_rcm, frame=a.ref_frame, name=f"rcm_{a.name}") for a in platform.arms]
    tips = [TipTracking(references[a.name], kp=kp_tip, frame=a.tip_frame, name=f"tip_{a.name}") for a in platform.arms]
    return TaskStack([rcms + list(constraints or []), tips] + ([posture_task] if posture_task is not None else []))


def simulate_platform(scenario: PlatformScenario, backend: Backend | None = None, progress: bool = True,
                      steps: int | None = None) -> tuple[dict, dict, Simulation]:
    """(log arrays, metrics, simulation) of the scenario's first ``steps`` (default all) or up to a safety stop; the log
    adds MuJoCo's trocar-to-shaft (``sim_lateral:<arm>``) and shaft-to-shaft (``sim_distance``) distances [m]; a
    Ctrl-C or error after the first step goes on with them as its ``ran`` (as in ``session.run_simulation``)."""
    controller, simulation = scenario.build(backend)
    platform: Platform = controller.robot
    steps = scenario.steps if steps is None else min(steps, scenario.steps)
    log = RunLog()
    io = SimulatedRobot(simulation)
    witness = ShaftWitness(io if scenario.sensing is None else SensedRobot(io, scenario.sensing), platform, steps)
    start = time.perf_counter()

    def results() -> tuple[dict, dict, Simulation]:
        wall = time.perf_counter() - start
        arrays = log.arrays() | witness.arrays(log.count)
        return arrays, platform_metrics(arrays, scenario, platform, controller, wall), simulation

    with results_on_stop(lambda: results() if log.count else None):  # the per-arm metrics need a step
        run_loop_until_stopped(controller, witness, steps, log, progress)
    return results()


class ShaftWitness:
    """A RobotIO ``io`` recording from MuJoCo after each write each shaft's trocar distance and the shafts' distance."""

    def __init__(self, io, platform: Platform, steps: int) -> None:
        self.io, self.dt, self.simulation, self.read = io, io.dt, io.simulation, io.read
        self.names = [a.name for a in platform.arms]
        self.lateral = np.zeros((steps, len(self.names)))
        self.distance = np.zeros(steps)
        self.k = 0

    def write(self, command: np.ndarray) -> None:
        self.io.write(command)
        if self.k >= len(self.distance):
            return
        data, sim = self.simulation.data, self.simulation
        shafts = []
        for i in range(len(self.names)):
            p_r, p_t = data.site_xpos[sim.ref_sites[i]], data.site_xpos[sim.tip_sites[i]]
            axis = (p_t - p_r) / np.linalg.norm(p_t - p_r)
            d = sim.trocars[i].position - p_r
            self.lateral[self.k, i] = np.linalg.norm(d - (axis @ d) * axis)
            shafts.append((p_r.copy(), p_t.copy()))
        (a0, a1), (b0, b1) = shafts[self.names.index(LEFT)], shafts[self.names.index(RIGHT)]
        self.distance[self.k] = _segment_distance_sampled(a0, a1, b0, b1)
        self.k += 1

    def arrays(self, count: int) -> dict:
        lateral = {f"sim_lateral:{name}": self.lateral[:count, i] for i, name in enumerate(self.names)}
        return lateral | {"sim_distance": self.distance[:count]}


def _segment_distance_sampled(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray,
                              samples: int = 201) -> float:
    """Minimum distance of two segments by dense sampling of A and the exact point–segment distance
    to B (an independent check, not the controller's closed form); error ≤ |A| / (2·(samples−1))."""
    s = np.linspace(0.0, 1.0, samples)[:, None]
    points = a0 + s * (a1 - a0)
    e = b1 - b0
    u = np.clip((points - b0) @ e / (e @ e), 0.0, 1.0)[:, None]
    return float(np.min(np.linalg.norm(points - (b0 + u * e), axis=1)))


def platform_metrics(arrays: dict, scenario: PlatformScenario, platform: Platform, controller: Controller,
                     wall: float) -> dict:
    """Whole-run metrics plus, per arm (keys prefixed ``<arm>/``), its RCM residual and tip error
    [m], the simulated trocar-to-shaft distance [m] and its torques [N m]; and the clearance."""
    metrics = summarize(arrays, scenario.dt, wall, controller.backend.name, float("nan"), platform.limits)
    for arm in platform.arms:
        n = arm.name
        rcm, tip = arrays[f"error:rcm_{n}"], arrays[f"error:tip_{n}"]
        tau = arrays["tau"][:, arm.joints]
        metrics |= {
            f"{n}/robot": scenario.robots[scenario.names.index(n)],
            f"{n}/rcm_residual_mean_abs_m": np.abs(rcm).mean(axis=0).tolist(),
            f"{n}/rcm_residual_max_abs_m": float(np.abs(rcm).max()),
            f"{n}/tip_error_mean_abs_m": np.abs(tip).mean(axis=0).tolist(),
            f"{n}/tip_error_max_abs_m": float(np.linalg.norm(tip, axis=1).max()),
            f"{n}/sim_trocar_to_shaft_max_m": float(arrays[f"sim_lateral:{n}"].max()),
            f"{n}/torque_peak_nm": float(np.abs(tau).max()),
            f"{n}/torque_mean_abs_nm": float(np.abs(tau).mean()),
        }
    metrics |= {"clearance_task": scenario.clearance, "d_min_m": scenario.d_min,
                "shaft_distance_min_m": float(arrays["sim_distance"].min())}
    if "bound:clearance" in arrays:
        metrics["clearance_row_distance_min_m"] = float(np.nanmin(arrays["bound:clearance"]))
    return metrics
