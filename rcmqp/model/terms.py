"""One per-step evaluation of the model, shared by every task of a stack."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rcmqp.model.robot import RobotModel

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(slots=True)
class FrameState:
    """A frame at the current state, all in world-aligned axes.

    rotation (3,3); position [m] (3,); jacobian (6,n) linear rows first; velocity (6,) [m/s, rad/s];
    drift (6,): classical acceleration at zero joint acceleration [m/s^2, rad/s^2]. From
    :meth:`ModelTerms.update`, rotation and position are views of its pinocchio Data (the next
    update overwrites them: copy what must outlive the step).
    """

    rotation: np.ndarray
    position: np.ndarray
    jacobian: np.ndarray
    velocity: np.ndarray
    drift: np.ndarray


class ModelTerms:
    """Computes M, M^-1, h, g and the registered frames' kinematics once per control step.

    Frames are registered once with :meth:`require` (by tasks, when a stack is bound). After
    :meth:`update`, M, Minv, h and g are views of this object's pinocchio Data (overwritten by the
    next update, as the compiled backends' views are), and so are the frames' rotation and position;
    their Jacobian, velocity and drift are new arrays each step. The views do not keep the Data
    alive: copy what must outlive this object or its next update.
    """

    def __init__(self, robot: RobotModel, dt: float = 1e-3) -> None:
        self.robot = robot
        self.dt = dt
        """Control period [s] (the look-ahead of position bounds)."""
        self.model = robot.model
        self.data = robot.model.createData()
        self.frame_states: dict[int, FrameState] = {}
        """The registered frames by id, evaluated at the last :meth:`update`."""
        self._placements: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        n = robot.n
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self.t = 0.0
        self.M = np.eye(n)
        self.Minv = np.eye(n)
        self.h = np.zeros(n)
        self.g = np.zeros(n)
        self._data_views = (self.data.M, self.data.Minv, self.data.nle, self.data.g)

    def require(self, frame: str) -> int:
        """Register a frame to evaluate each step; returns its id."""
        fid = self.robot.frame_id(frame)
        self.frame_states.setdefault(fid, None)
        placement = self.data.oMf[fid]
        self._placements[fid] = (placement.rotation, placement.translation)  # views of Data
        return fid

    def sibling(self) -> ModelTerms:
        """New terms of the same robot and period with the same frames registered and an own
        ``Data``: a second state evaluated without overwriting this one's views."""
        other = ModelTerms(self.robot, self.dt)
        for fid in self.frame_states:
            other.require(self.model.frames[fid].name)
        return other

    def frame(self, fid: int) -> FrameState:
        return self.frame_states[fid]

    def frames(self, fids: Sequence[int]) -> list[FrameState]:
        """The frames of ids ``fids``, in order."""
        frames = self.frame_states
        return [frames[i] for i in fids]

    def update(self, q: np.ndarray, dq: np.ndarray, t: float) -> None:
        """Evaluate everything at joint positions q [rad], velocities dq [rad/s], time t [s].

        One computeAllTerms pass gives M, h = C q̇ + g and g (pinocchio fills data.g in the same
        pass); M⁻¹ comes from the Cholesky factor of that M (both triangles). Only registered
        frames are read.
        """
        model, data = self.model, self.data
        self.q, self.dq, self.t = q, dq, t
        # computeAllTerms runs forward kinematics with zero acceleration, so the frames'
        # classical accelerations below are the drift terms J̇q̇ (checked in tests).
        pin.computeAllTerms(model, data, q, dq)
        self.M, self.Minv, self.h, self.g = self._data_views
        pin.updateFramePlacements(model, data)  # into data.oMf: the frames' rotation and position
        frames, placements = self.frame_states, self._placements
        for fid in frames:
            rotation, position = placements[fid]
            frames[fid] = FrameState(rotation, position, pin.getFrameJacobian(model, data, fid, LWA),
                                     pin.getFrameVelocity(model, data, fid, LWA).vector,
                                     pin.getFrameClassicalAcceleration(model, data, fid, LWA).vector)
        pin.cholesky.decompose(model, data)
        pin.cholesky.computeMinv(model, data)  # into data.Minv
