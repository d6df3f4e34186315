"""Arms from model files: an MJCF written by MuJoCo from a model built here and a modified Panda URDF,
each read with its own limits (a missing one is a named error) and run on the spiral in MuJoCo."""

from __future__ import annotations

import hashlib

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rcmqp import FR3_LIMITS, RobotModel, ToolSpec
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import PANDA_FLANGE, TOOL_LINK
from rcmqp.model.robot import PANDA_READY_Q, RobotFile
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
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert metrics["arm"]["robot"]["file"] == f"{path.resolve()} (sha256 {digest})"


def _file_options(path) -> list[str]:
    """--mjcf PATH with its flange, start pose and the velocity limit an MJCF does not give."""
    return ["--mjcf", str(path), "--flange", PANDA_FLANGE, "--start-q", ",".join(f"{v:.6f}" for v in PANDA_READY_Q),
            "--velocity-limit", ",".join(str(v) for v in FR3_LIMITS.dq_max)]


def test_robustness_cells_run_on_an_arm_from_a_file_in_their_worker_processes(tmp_path):
    """`rcmqp robustness --mjcf ...`: the cell's worker process rebuilds the MJCF arm (its 3.1 kg payload on
    link 5 changes the torque command τ − g from the catalog Panda's; the worker's is the one computed here),
    robustness.json records the file and its hash, and the run's config.toml reruns it."""
    import json

    from rcmqp.app.robustness import grid, run_cell
    from rcmqp.cli.main import main

    path = _write_mjcf(tmp_path)
    grid_options = ["--duration", "0.5", "--jobs", "1", "--delays", "1", "--observer", "on", "--noises", "0",
                    "--mass-errors", "0", "--cases", "a", "--no-progress"]
    assert main(["robustness", *_file_options(path), *grid_options, "--out", str(tmp_path / "rob")]) == 0
    data = json.loads((tmp_path / "rob" / "robustness.json").read_text())
    (cell,) = data["cells"]
    assert data["arm"]["robot"]["file"].startswith(str(path.resolve())) and "sha256" in data["arm"]["robot"]["file"]
    assert data["arm"]["start_q"] == pytest.approx(PANDA_READY_Q, abs=1e-6)
    assert cell["stable"] and cell["steps"] == 500 and cell["rcm_residual_max_abs_m"] < 1e-4
    (here,) = grid(["a"], [1], ["on"], [0.0], [0.0])
    arm = {"robot_file": RobotFile(str(path), PANDA_FLANGE, limits=(("dq_max", tuple(FR3_LIMITS.dq_max)),)),
           "q0": np.round(PANDA_READY_Q, 6)}
    assert run_cell(here, 0.5, arm)["torque_peak_nm"] == cell["torque_peak_nm"]  # deterministic: the same arm
    catalog = run_cell(here, 0.5)["torque_peak_nm"]  # the catalog Panda's: 0.40 N m of τ − g against 0.54
    assert abs(catalog - cell["torque_peak_nm"]) > 0.1 * cell["torque_peak_nm"]
    config = str(tmp_path / "rob" / "config.toml")
    assert main(["robustness", "--config", config, "--out", str(tmp_path / "again")]) == 0
    (again,) = json.loads((tmp_path / "again" / "robustness.json").read_text())["cells"]
    assert {**again, "wall_time_s": 0} == {**cell, "wall_time_s": 0}


def test_tune_runs_trials_on_an_arm_from_a_file_and_its_spawned_workers_rebuild_it(tmp_path):
    """`rcmqp tune spiral --mjcf ...` records the file and its hash in best_gains.json; config.toml resumes the
    study, a file edited since (its hash) is refused; a spawned worker's trial runs on the file's arm (its torque
    peak is the one this process computes for the same gains, not the catalog Panda's)."""
    import json
    import multiprocessing
    import os
    from dataclasses import replace

    from rcmqp.app.gains import GainSet
    from rcmqp.app.tuning import TuneSettings, evaluate, open_study, reference, run_worker
    from rcmqp.cli.main import main

    path = _write_mjcf(tmp_path)
    out = tmp_path / "tune"
    assert main(["tune", "spiral", *_file_options(path), "--trials", "2", "--duration", "0.3", "--no-observer",
                 "--no-progress", "--out", str(out)]) == 0
    summary = json.loads((out / "best_gains.json").read_text())["tuning"]
    assert summary["arm"]["robot"]["file"].startswith(str(path.resolve())) and summary["trials_finished"] == 2
    assert main(["tune", "--config", str(out / "config.toml"), "--out", str(out)]) == 0  # the same study: resumed
    path.write_text(path.read_text() + "<!-- edited -->\n")
    assert main(["tune", "--config", str(out / "config.toml"), "--out", str(out)]) == 2  # another file: refused

    arm = {"robot_file": RobotFile(str(path), PANDA_FLANGE, limits=(("dq_max", tuple(FR3_LIMITS.dq_max)),)),
           "q0": PANDA_READY_Q, "tool_mass": 0.2}
    settings = TuneSettings("spiral", 0.5, "spawned", f"sqlite:///{tmp_path / 'spawned.db'}", duration=0.3,
                            observer=False, trials=1, arm=arm)
    reference(settings, open_study(settings))
    worker = multiprocessing.get_context("spawn").Process(target=run_worker, args=(settings, 1))
    worker.start()
    worker.join(timeout=300)
    assert worker.exitcode == 0
    (trial,) = open_study(settings).trials
    assert not trial.user_attrs["worker"].endswith(f":{os.getpid()}")
    _, here = evaluate(settings, GainSet(**trial.params))
    _, catalog = evaluate(replace(settings, arm={}), GainSet(**trial.params))
    assert trial.user_attrs["torque_peak_nm"] == here["torque_peak_nm"]
    assert abs(catalog["torque_peak_nm"] - here["torque_peak_nm"]) > 0.1 * here["torque_peak_nm"]
