"""One per-step evaluation of the model, shared by every task of a stack."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rcmqp.model.robot import RobotModel

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(slots=True)
class FrameState:
    """A frame in world-aligned axes: rotation (3,3), position [m], jacobian (6,n) linear rows first,
    velocity (6,) [m/s, rad/s], drift (6,) the classical acceleration at q̈ = 0 [m/s², rad/s²]
    (rotation and position: views of pinocchio's Data, overwritten by the next update)."""

    rotation: np.ndarray
    position: np.ndarray
    jacobian: np.ndarray
    velocity: np.ndarray
    drift: np.ndarray


class ModelTerms:
    """M, M⁻¹, h, g and the kinematics of the frames registered with :meth:`require`, once per step
    (:meth:`update`); M, Minv, h, g are views of this object's pinocchio Data, overwritten by the next
    update (copy what must outlive it)."""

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

    def update(self, q: np.ndarray, dq: np.ndarray, t: float) -> None:
        """Evaluate everything at q [rad], q̇ [rad/s], t [s]: one computeAllTerms pass (M, h = C q̇ + g, g),
        M⁻¹ from the Cholesky factor of that M, the registered frames."""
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
