"""Closed-loop simulation of the arm in MuJoCo, at the robot boundary: state in, torque out."""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import TOOL_LINK, TOOL_REF_FRAME, TOOL_TIP_FRAME
from rcmqp.model.robot import RobotModel
from rcmqp.sim.scene import TROCAR_BODY, JointRealism, build_scene
from rcmqp.sim.tissue import Tissue, TissueForce
from rcmqp.tasks.rcm import PointTrajectory

ExternalForce = Callable[[mujoco.MjModel, mujoco.MjData, float], None]
"""Adds a disturbance to ``data.qfrc_applied`` at time t [s] (e.g. a push on a link)."""


def _finite(x: np.ndarray) -> bool:
    """Whether every element of x is finite (x·x first: one call instead of two in the usual case)."""
    return math.isfinite(x.dot(x)) or bool(np.isfinite(x).all())


class Simulation:
    """The simulated arm. Commands exclude gravity (the simulated arm compensates its own, as the
    FR3 does); :meth:`step` applies a command for one timestep dt [s].

    trocar: callable t -> (p, v, a) moving the trocar body; tissue: lateral trocar tissue;
    realism: joint friction and armature; external: extra disturbance callbacks; reference_path:
    tip reference points [m], shape (N, 3), drawn in the scene; visuals: draw the arm and the
    scene at all (the dynamics are the same either way).
    """

    def __init__(
        self,
        robot: RobotModel,
        trocar: PointTrajectory,
        tissue: Tissue | None = None,
        dt: float = 1e-3,
        realism: JointRealism | None = None,
        external: list[ExternalForce] | None = None,
        reference_path: np.ndarray | None = None,
        visuals: bool = True,
    ) -> None:
        self.robot = robot
        self.model = build_scene(robot, dt, realism, visuals=visuals, reference=reference_path)
        self.data = mujoco.MjData(self.model)
        self.dt = dt
        self.trocar = trocar
        self.external = list(external or [])
        self._mocap = self.model.body(TROCAR_BODY).mocapid[0]
        self.ref_site = self.model.site(TOOL_REF_FRAME).id
        self.tip_site = self.model.site(TOOL_TIP_FRAME).id
        self.tissue = TissueForce(self.model, tissue or Tissue(), self.model.body(TOOL_LINK).id, self.ref_site,
                                  robot.tool.length)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, q0: np.ndarray, dq0: np.ndarray | None = None) -> None:
        """Start at q0 [rad] (and dq0 [rad/s], default zero) at time 0."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.robot.check_configuration(q0, "q0")
        if dq0 is not None:
            self.data.qvel[:] = self.robot.check_configuration(dq0, "dq0")
        self._place_trocar(0.0)
        mujoco.mj_forward(self.model, self.data)

    def state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Joint positions [rad], velocities [rad/s] (copies) and time [s]."""
        return self.data.qpos.copy(), self.data.qvel.copy(), self.time

    def _place_trocar(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        p, v, _ = self.trocar(t)
        self.data.mocap_pos[self._mocap] = p
        return p, v

    def step(self, command: np.ndarray) -> None:
        """Apply joint torque ``command`` [N m] (gravity excluded) for one timestep."""
        if command.shape != (self.robot.n,) or not _finite(command):
            raise InvalidInputError(f"simulation command must be a finite ({self.robot.n},) array, got {command!r}")
        data = self.data
        p_c, v_c = self._place_trocar(self.time)
        data.ctrl[:] = command
        data.qfrc_applied[:] = 0.0
        if self.tissue.tissue.active or self.external:
            # the tissue and disturbances read the current kinematics (mj_step recomputes them
            # itself, so without those this pass would change nothing)
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            self.tissue.apply(data, p_c, v_c)
            for disturbance in self.external:
                disturbance(self.model, data, self.time)
        mujoco.mj_step(self.model, data)

    @property
    def qacc(self) -> np.ndarray:
        """Joint acceleration [rad/s^2] used by the last step."""
        return self.data.qacc.copy()

    def site_position(self, site: int) -> np.ndarray:
        return self.data.site_xpos[site].copy()
