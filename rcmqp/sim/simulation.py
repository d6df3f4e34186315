"""Closed-loop simulation of the arm in MuJoCo, at the robot boundary: state in, torque out."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from rcmqp.exceptions import InvalidInputError, SimulationUnstableError
from rcmqp.model.description import TOOL_LINK, TOOL_REF_FRAME, TOOL_TIP_FRAME
from rcmqp.model.robot import RobotModel
from rcmqp.sim.energy import EnergyAudit
from rcmqp.sim.scene import TROCAR_BODY, Abdomen, JointRealism, build_scene, scene_arms
from rcmqp.sim.tissue import Tissue, TissueForce
from rcmqp.tasks.base import PointSignal
from rcmqp.tasks.rcm import PointTrajectory

_BAD_STATE = {int(mujoco.mjtWarning.mjWARN_BADQPOS): "qpos", int(mujoco.mjtWarning.mjWARN_BADQVEL): "qvel",
              int(mujoco.mjtWarning.mjWARN_BADQACC): "qacc"}
"""MuJoCo's warnings of a non-finite or huge state (it then resets the data), by index."""

ExternalForce = Callable[[mujoco.MjModel, mujoco.MjData, float], None]
"""Adds a disturbance to ``data.qfrc_applied`` at time t [s] (e.g. a push on a link)."""


def _per_arm(value, arms: int, what: str) -> list:
    """``value`` for each of ``arms`` arms: a list of that length, or one value shared by all
    (a trocar trajectory is given per arm; a single one is allowed only for a single arm)."""
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != arms:
            raise InvalidInputError(f"simulation: {arms} arm(s) need {arms} {what}(s), got {len(value)}")
        return list(value)
    if what == "trocar" and arms > 1:
        raise InvalidInputError(f"simulation: {arms} arms need one trocar trajectory each, got one")
    return [value] * arms


class Simulation:
    """The simulated arm(s) in MuJoCo: commands [N m] exclude gravity (the arms compensate their own, as the
    FR3 does); :meth:`step` applies one for a timestep dt [s] (options: docs/simulation.md)."""

    def __init__(
        self,
        robot: RobotModel,
        trocar: PointTrajectory | Sequence[PointTrajectory],
        tissue: Tissue | Sequence[Tissue] | None = None,
        dt: float = 1e-3,
        realism: JointRealism | None = None,
        external: list[ExternalForce] | None = None,
        reference_path: np.ndarray | Sequence[np.ndarray] | None = None,
        abdomen: Abdomen | None = None,
        energy_audit: bool = False,
    ) -> None:
        self.robot = robot
        self.realism = realism
        self.reference_path = reference_path
        self.abdomen = abdomen
        self.model = build_scene(robot, dt, realism, visuals=False)
        self.data = mujoco.MjData(self.model)
        self.dt = dt
        arms = scene_arms(robot)
        self.trocars = _per_arm(trocar, len(arms), "trocar")
        tissues = _per_arm(tissue or Tissue(), len(arms), "tissue")
        self.external = list(external or [])
        model, data = self.model, self.data
        mocap = [model.body(prefix + TROCAR_BODY).mocapid[0] for prefix, _, _ in arms]
        self.ref_sites = [model.site(prefix + TOOL_REF_FRAME).id for prefix, _, _ in arms]
        self.tip_sites = [model.site(prefix + TOOL_TIP_FRAME).id for prefix, _, _ in arms]
        self.tissues = [TissueForce(model, data, tissues[i], model.body(prefix + TOOL_LINK).id, self.ref_sites[i],
                                    arm.tool.length) for i, (prefix, arm, _) in enumerate(arms)]
        self.trocar = self.trocars[0]
        self.ref_site, self.tip_site, self.tissue = self.ref_sites[0], self.tip_sites[0], self.tissues[0]
        self._tissue_active = any(t.tissue.active for t in self.tissues)
        for (prefix, _, _), trajectory in zip(arms, self.trocars, strict=True):  # three finite 3-vectors, or raise
            PointSignal("simulation", f"trocar of arm {prefix[:-1]}" if prefix else "trocar", trajectory)(0.0)
        # per-step views, made once (MjData's arrays keep their memory for the data's lifetime):
        # (arm index, trajectory, mocap row) of every trocar, and of those that move (one whose
        # trajectory says ``at_rest`` stays where reset placed it: MuJoCo never moves a mocap body)
        self._placements = [(i, trajectory, data.mocap_pos[body])
                            for i, (trajectory, body) in enumerate(zip(self.trocars, mocap, strict=True))]
        self._moving = [entry for entry in self._placements if not getattr(entry[1], "at_rest", False)]
        self._trocar_states: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(3), np.zeros(3))] * len(mocap)
        self._place_trocars(0.0, self._placements)
        self._qpos, self._qvel, self._ctrl, self._qfrc = data.qpos, data.qvel, data.ctrl, data.qfrc_applied
        self._shape = (robot.n,)
        self._forces_added = True  # qfrc_applied may hold forces (zeroed before the next step)
        self._warnings = data.warning.number  # a view: MuJoCo counts its warnings there
        self._bad_q, self._bad_v, self._bad_a = _BAD_STATE
        self._steps = 0
        self.energy: EnergyAudit | None = EnergyAudit(model, data) if energy_audit else None
        """The energy balance of the run (with ``energy_audit``), else None."""

    @property
    def time(self) -> float:
        return float(self.data.time)

    def drawn_model(self) -> mujoco.MjModel:
        """The drawn scene for the viewer: the same joints, mocap bodies and dynamics as ``model``."""
        model = build_scene(self.robot, self.dt, self.realism, reference=self.reference_path, abdomen=self.abdomen)
        if (model.nq, model.nv, model.nmocap) != (self.model.nq, self.model.nv, self.model.nmocap):
            raise RuntimeError("the drawn scene does not match the simulated model")  # a bug in build_scene
        return model

    def reset(self, q0: np.ndarray, dq0: np.ndarray | None = None) -> None:
        """Start at q0 [rad] (and dq0 [rad/s], default zero) at time 0."""
        mujoco.mj_resetData(self.model, self.data)
        self._steps = 0
        if self.energy is not None:
            self.energy.reset()
        self._qpos[:] = self.robot.check_configuration(q0, "q0")
        if dq0 is not None:
            self._qvel[:] = self.robot.check_configuration(dq0, "dq0")
        self._place_trocars(0.0, self._placements)
        mujoco.mj_forward(self.model, self.data)

    def state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Joint positions [rad], velocities [rad/s] (copies) and time [s]."""
        return self._qpos.copy(), self._qvel.copy(), self.data.time  # MjData.time is a Python float

    def _place_trocars(self, t: float, trocars: list) -> None:
        """Move the trocar bodies of ``trocars`` (entries of ``_placements``) to their trajectories
        at t [s]; keeps (p, v) of each in ``_trocar_states`` for the tissue."""
        states = self._trocar_states
        for i, trajectory, row in trocars:
            p, v, _ = trajectory(t)
            row[...] = p  # (an Ellipsis index is the cheapest whole-array assignment)
            states[i] = (p, v)

    def step(self, command: np.ndarray) -> None:
        """Apply joint torque ``command`` [N m] (gravity excluded) for one timestep."""
        # finite: the sum is iff every element is (NaN and ±inf propagate), unless finite values overflow it
        if command.shape != self._shape or not (math.isfinite(sum(command.tolist()))
                                                or bool(np.isfinite(command).all())):
            raise InvalidInputError(f"simulation command must be a finite ({self.robot.n},) array, got {command!r}")
        model, data = self.model, self.data
        self._ctrl[...] = command
        if self._moving:
            self._place_trocars(data.time, self._moving)
        energy = self.energy
        if energy is not None:
            energy.before_step()
        if not (self._tissue_active or self.external):  # nothing adds to qfrc_applied: zero it once
            if self._forces_added:
                self._qfrc.fill(0.0)
                self._forces_added = False
            mujoco.mj_step(model, data)
        else:
            self._step_with_forces(model, data)
        if energy is not None:
            energy.after_step(self.dt)
        warnings = self._warnings
        if warnings[self._bad_q] or warnings[self._bad_v] or warnings[self._bad_a]:
            bad = [name for i, name in _BAD_STATE.items() if warnings[i]]
            raise SimulationUnstableError(self._steps, f"MuJoCo found NaN, inf or huge values in {', '.join(bad)} "
                                          f"at t = {self._steps * self.dt:.3f} s")
        self._steps += 1

    def _step_with_forces(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """One step with the tissue and disturbances at the current kinematics (mj_step1, forces, mj_step2)."""
        self._qfrc.fill(0.0)
        self._forces_added = True
        mujoco.mj_step1(model, data)
        for tissue, (p_c, v_c) in zip(self.tissues, self._trocar_states, strict=True):
            tissue.apply(p_c, v_c)
        for disturbance in self.external:
            disturbance(model, data, float(data.time))
        mujoco.mj_step2(model, data)

    @property
    def qacc(self) -> np.ndarray:
        """Joint acceleration [rad/s^2] used by the last step."""
        return self.data.qacc.copy()
