"""Arms from model files: an MJCF written by MuJoCo from a model built here and a modified Panda URDF,
each read with its own limits (a missing one is a named error) and run on the spiral in MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rcmqp import FR3_LIMITS, RobotModel, ToolSpec
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import PANDA_FLANGE, TOOL_LINK
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.sim.scene import MUJOCO_COMPILER, build_scene
from rcmqp.solvers import ClosedForm
from tests.conftest import random_state

TOOL = ToolSpec(length=0.45, mass=0.3)


def _panda_spec() -> mujoco.MjSpec:
    """The Panda (FR3 limits) as a MuJoCo spec without the tool rcmqp adds."""
    urdf = RobotModel.panda(ToolSpec()).urdf
    start = urdf.index(">", urdf.index("<robot")) + 1
    spec = mujoco.MjSpec.from_string(urdf[:start] + MUJOCO_COMPILER + urdf[start:])
    spec.delete(spec.body(TOOL_LINK))
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_AUTO  # a body without one: its geoms'
    return spec


def _write_mjcf(tmp_path, effort_from_actuators: bool = False):
    """A Panda-like arm built with MjSpec and written by MuJoCo: a payload body whose inertia comes from
    its geom, position actuators, joint damping and armature, and a gripper past the flange (all of
    which rcmqp must strip or cut)."""
    spec = _panda_spec()
    payload = spec.body("panda_link5").add_body(name="payload", pos=[0.0, 0.03, -0.1])  # no inertial of its own
    payload.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.04, 0.05, 0.08], pos=[0.01, 0.0, 0.02], mass=3.1)
    hand = spec.body(PANDA_FLANGE).add_body(name="hand", pos=[0, 0, 0.05])
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.1, 0.02], mass=0.7)
    finger = hand.add_body(name="finger", pos=[0, 0.02, 0.05])
    finger.add_joint(name="finger_joint", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], range=[0, 0.04])
    finger.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.01, 0.02], mass=0.1)
    for i, joint in enumerate(spec.joints[:7]):
        joint.damping = [0.5, 0.0, 0.0]
        joint.armature = 0.1
        actuator = spec.add_actuator(name=f"a{i}", target=joint.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=100.0)
        if effort_from_actuators:
            joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
            actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            actuator.forcerange = [-FR3_LIMITS.tau_max[i], FR3_LIMITS.tau_max[i]]
    path = tmp_path / "arm.xml"
    path.write_text(spec.to_xml())
    return path


@pytest.mark.parametrize("effort_from_actuators", [False, True])
def test_mjcf_arm_takes_the_files_limits_and_names_a_missing_one(tmp_path, effort_from_actuators):
    path = _write_mjcf(tmp_path, effort_from_actuators)
    with pytest.raises(InvalidInputError, match=r"gives no velocity limit .* panda_joint1, .*'dq_max'"):
        RobotModel.from_mjcf(path, PANDA_FLANGE, TOOL)
    robot = RobotModel.from_mjcf(path, PANDA_FLANGE, TOOL, limits={"dq_max": FR3_LIMITS.dq_max})
    assert robot.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))  # the finger is cut
    for key in ("q_min", "q_max", "tau_max", "dq_max"):
        np.testing.assert_allclose(getattr(robot.limits, key), getattr(FR3_LIMITS, key), rtol=1e-6, err_msg=key)
    assert robot.source.startswith(str(path.resolve())) and "sha256" in robot.source
    with pytest.raises(InvalidInputError, match="unknown limit key"):
        RobotModel.from_mjcf(path, PANDA_FLANGE, TOOL, limits={"velocity": 1.0})
    with pytest.raises(InvalidInputError, match="flange body"):
        RobotModel.from_mjcf(path, "panda_link99", TOOL, limits={"dq_max": 2.0})


def test_mjcf_arm_has_the_same_dynamics_in_pinocchio_and_mujoco(tmp_path):
    """The controller's model and the simulated arm are read from one text: M, h and the tool tip agree
    to round-off on random states; the geom-derived payload inertia and the tool are in both."""
    robot = RobotModel.from_mjcf(_write_mjcf(tmp_path), PANDA_FLANGE, TOOL, limits={"dq_max": FR3_LIMITS.dq_max})
    model = build_scene(robot, visuals=False)
    data = mujoco.MjData(model)
    pdata = robot.model.createData()
    rng = np.random.default_rng(3)
    assert model.nv == robot.n == 7 and model.dof_damping.max() == 0.0 and model.dof_armature.max() == 0.0
    tip = model.site("tool_tip").id
    for _ in range(5):
        q, dq = random_state(robot, rng)
        data.qpos[:], data.qvel[:] = q, dq
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        np.testing.assert_allclose(full, pin.crba(robot.model, pdata, q), atol=1e-10)
        np.testing.assert_allclose(data.qfrc_bias,
                                   pin.nonLinearEffects(robot.model, pdata, q, dq), atol=1e-9)
        pin.framesForwardKinematics(robot.model, pdata, q)
        np.testing.assert_allclose(data.site_xpos[tip], pdata.oMf[robot.frame_id(robot.tip_frame)].translation,
                                   atol=1e-12)
    assert model.body_mass[model.body("payload").id] == pytest.approx(3.1)  # kept, from its geom
    assert robot.model.inertias[5].mass == pytest.approx(3.1 + model.body_mass[model.body("panda_link5").id])


def _spiral_errors(robot: RobotModel, q0: np.ndarray) -> tuple[float, float]:
    """Largest RCM residual and tip error [m] of the 4 s spiral in MuJoCo (closed form, perfect model)."""
    from rcmqp.app.scenarios import SpiralScenario

    scenario = SpiralScenario(duration=4.0, q0=q0)
    scenario.robot = lambda: robot
    controller, simulation = scenario.build(ClosedForm())
    log = RunLog()
    run_loop(controller, SimulatedRobot(simulation), scenario.steps, log, progress=False)
    return float(np.abs(log.rcm_residual).max()), float(np.abs(log.tip_error).max())


def test_mjcf_and_modified_urdf_arms_run_the_spiral_as_the_catalog_panda(tmp_path):
    """An MJCF arm and a Panda URDF with the tool mounted 3 cm off the flange axis, tilted 10°: RCM
    residual and tip error of the spiral within 2x of the catalog Panda's (which the same zero-order
    hold sets: a few µm and tens of µm)."""
    reference = _spiral_errors(RobotModel.panda(TOOL), PANDA_READY_Q)
    mjcf = RobotModel.from_mjcf(_write_mjcf(tmp_path), PANDA_FLANGE, TOOL, limits={"dq_max": FR3_LIMITS.dq_max})
    urdf = tmp_path / "panda_offset.urdf"
    urdf.write_text(RobotModel.panda(ToolSpec()).urdf.replace('<link name="tool">', '<link name="old_tool">')
                    .replace('<child link="tool"', '<child link="old_tool"'))
    mounted = RobotModel.from_urdf(urdf, PANDA_FLANGE, TOOL, limits={"tau_rate_max": 1000.0},
                                   mount=((0.03, 0.0, 0.0), (0.0, np.deg2rad(10.0), 0.0)))
    assert "old_tool" not in mounted.urdf  # everything past the flange was replaced
    for robot in (mjcf, mounted):
        rcm, tip = _spiral_errors(robot, PANDA_READY_Q)
        assert rcm < 2.0 * reference[0] + 1e-7 and tip < 2.0 * reference[1] + 1e-6, (rcm, tip, reference)


def test_run_spiral_on_an_mjcf_arm_from_the_command_line(tmp_path):
    """`rcmqp run spiral --mjcf FILE --flange F --start-q ... --velocity-limit ...` runs and records the file and
    its hash; without the velocity limit (MJCF has none) or the start pose it stops with a named error."""
    import json

    from rcmqp.cli.main import main

    path = _write_mjcf(tmp_path)
    q0 = ",".join(f"{v:.6f}" for v in PANDA_READY_Q)
    base = ["run", "spiral", "--mjcf", str(path), "--flange", PANDA_FLANGE, "--duration", "4", "--no-progress"]
    assert main([*base, "--start-q", q0, "--out", str(tmp_path / "no_limit")]) == 2
    assert main([*base, "--out", str(tmp_path / "no_q0")]) == 2
    velocity = ",".join(str(v) for v in FR3_LIMITS.dq_max)
    assert main([*base, "--start-q", q0, "--velocity-limit", velocity, "--out", str(tmp_path / "ok")]) == 0
    metrics = json.loads((tmp_path / "ok" / "metrics.json").read_text())
    assert max(metrics["rcm_residual_mean_abs_m"]) < 1e-5 and max(metrics["tip_error_mean_abs_m"]) < 1e-3
