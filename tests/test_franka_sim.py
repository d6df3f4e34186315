"""``rcmqp robot`` on libfranka's own protocol: pylibfranka against a franka-sim server that
simulates rcmqp's arm and tool (tests/franka_server.py), the spiral end to end and faults injected.

The server's joints have friction, damping and armature the controller does not model, so its
runs are compared with rcmqp's own simulation carrying the same joint effects, not with the
perfect-model dry run (docs/rehearse.md has both). Rates are reported, not asserted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.loop import SimulatedRobot, run_session
from rcmqp.runtime.safety import DEFAULT_RAMP_TIME, SafetyLayer
from rcmqp.sim.export import FR3_SIM_JOINTS
from rcmqp.solvers import ClosedForm
from tests.franka_server import REPO, SUMMARY, SimServer, start_server

DURATION = 5.0
SCENARIO = SpiralScenario(duration=DURATION)
FAULTS = Path(__file__).with_name("robot_with_faults.py")
RUN_TIMEOUT = 120.0
"""[s] for one ``rcmqp robot`` process (its start, a 5 s spiral and the ramps, on a loaded machine)."""
AGREEMENT = 0.3
"""Relative agreement of the server run's mean tip error and RCM residual with rcmqp's simulation
carrying the server's joint effects (measured: within 4 %; the rest is the server's timing on a
shared machine: its physics falls behind the wall clock and a lost command cycle holds the torque)."""
END_AFTER_KILL = 10.0
"""[s]: a run whose server died ends within this (libfranka's state timeout is 1 s)."""


@pytest.fixture
def server(request, tmp_path):
    """A server at the spiral's start pose; ``request.param`` holds start_server's keywords."""
    options = dict(getattr(request, "param", {}))
    q0 = options.pop("q0", SCENARIO.q0)
    started = start_server(SCENARIO.robot(), q0, tmp_path / "server", **options)
    yield started
    started.stop()


def robot_command(server: SimServer, out: Path, *options: str, faults: tuple[str, ...] = (),
                  duration: float = DURATION) -> list[str]:
    runner = [str(FAULTS), *faults, "--"] if faults else ["-m", "rcmqp"]
    return [sys.executable, *runner, "robot", "--ip", server.host, "--realtime-ignore", "--yes",
            "--duration", str(duration), "--out", str(out), "--no-progress", *options]


def run_robot(server: SimServer, out: Path, *options: str, faults: tuple[str, ...] = (),
              duration: float = DURATION) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(robot_command(server, out, *options, faults=faults, duration=duration), env=env,
                          capture_output=True, text=True, timeout=RUN_TIMEOUT)


def logged(out: Path) -> dict[str, np.ndarray]:
    """The run's log (log.npz, else the streamed log.h5)."""
    if (out / "log.npz").exists():
        with np.load(out / "log.npz") as log:
            return {k: log[k] for k in log.files}
    from rcmqp.runtime.logfile import read_log

    return read_log(out / "log.h5")


def errors_from_q(log: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Tip error and RCM residual [m] per step, from the joint positions the robot reported: the
    tip's distance from the spiral (started where the arm stood) and the
    logged trocar's distance from the shaft line."""
    robot = SCENARIO.robot()
    reference = replace(SCENARIO, q0=log["q"][0]).reference(robot)
    terms = ModelTerms(robot)
    ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    tip_error, residual = np.empty(len(log["q"])), np.empty(len(log["q"]))
    for k, (q, t) in enumerate(zip(log["q"], log["t"], strict=True)):
        terms.update(q, np.zeros(robot.n), 0.0)
        p_r, p_t = terms.frame(ref).position, terms.frame(tip).position
        axis = (p_t - p_r) / np.linalg.norm(p_t - p_r)
        offset = log["trocar"][k] - p_r
        tip_error[k] = np.linalg.norm(p_t - reference(t)[0])  # t: the controller's clock, 0 in the ramp-in
        residual[k] = np.linalg.norm(offset - (offset @ axis) * axis)
    return tip_error, residual


@pytest.fixture(scope="module")
def reference() -> tuple[float, float]:
    """Mean tip error and RCM residual [m] of the P-law in rcmqp's simulation with the server's joints."""
    scenario = SpiralScenario(duration=DURATION, realism=FR3_SIM_JOINTS)
    controller, simulation = scenario.build(ClosedForm())
    safety = SafetyLayer.from_limits(scenario.robot().limits, ramp_time=DEFAULT_RAMP_TIME)
    arrays, _ = run_session(controller, SimulatedRobot(simulation), scenario.steps, safety, None, False)
    return (float(np.mean(np.linalg.norm(arrays["tip_error"], axis=1))),
            float(np.mean(np.linalg.norm(arrays["rcm_residual"], axis=1))))


def summarize(name: str, metrics: dict, tip: float, rcm: float) -> None:
    robot, compute = metrics["robot"], metrics["safety"]["compute"]
    SUMMARY.append(f"{name:12s} tip error mean {tip * 1e3:6.2f} mm, RCM residual mean {rcm * 1e3:6.3f} mm, "
                   f"rate {robot['rate_hz']:5.0f} Hz (robot clock {robot['robot_rate_hz']:5.0f} Hz), "
                   f"missed cycles {robot['missed_cycles']}, command success >= "
                   f"{robot['command_success_rate_min']:.2f}, controller {compute['median_us']:.0f} µs median, "
                   f"{compute['p99_us']:.0f} µs p99")


P_LAW = {"closed form": (), "compiled": ("--backend", "compiled"), "QP": ("--backend", "qp")}


@pytest.mark.parametrize("name", list(P_LAW))
def test_spiral_on_the_server_agrees_with_the_simulation_of_its_joints(server, tmp_path, reference, name):
    out = tmp_path / "run"
    result = run_robot(server, out, *P_LAW[name])
    assert result.returncode == 0, result.stdout + result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    log = logged(out)
    assert len(log["q"]) == metrics["steps"] == round((DURATION + 0.5) * 1e3) <= metrics["robot"]["cycles"]
    tip_error, residual = errors_from_q(log)
    # the log's task errors are the controller's at the states libfranka reported
    np.testing.assert_allclose(tip_error, np.linalg.norm(log["tip_error"], axis=1), atol=1e-7)
    np.testing.assert_allclose(residual, np.linalg.norm(log["rcm_residual"], axis=1), atol=1e-9)
    tip, rcm = float(np.mean(tip_error)), float(np.mean(residual))
    summarize(name, metrics, tip, rcm)
    assert tip == pytest.approx(reference[0], rel=AGREEMENT)
    assert rcm == pytest.approx(reference[1], rel=AGREEMENT)
    # every ms of robot time brought one state, or is a cycle the controller missed (a loaded machine)
    robot = metrics["robot"]
    read = robot["cycles"] - 1
    assert robot["robot_rate_hz"] == pytest.approx(1000.0 * read / (read + robot["missed_cycles"]), rel=1e-9)
    assert metrics["safety"]["compute"]["median_us"] > 0


def test_observer_on_the_server_ends_cleanly(server, tmp_path):
    """The observer's compensation (no ramp-in: its estimate needs the controller's clock to run)
    completes or is stopped by the task-space monitor; either way with its log and reason."""
    out = tmp_path / "run"
    result = run_robot(server, out, "--observer-gain", "200", "--ramp-time", "0")
    assert result.returncode in (0, 3), result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    log = logged(out)
    assert len(log["q"]) == metrics["steps"] > 0
    if result.returncode == 3:
        assert "RCM residual" in metrics["safety"]["stop_reason"] and "safety stop" in result.stderr
    tip_error, residual = errors_from_q(log)
    summarize("observer", metrics, float(np.mean(tip_error)), float(np.mean(residual)))


def assert_stopped_with_log(result: subprocess.CompletedProcess, out: Path, reason: str, steps: int | None = None):
    """The run ended with ``reason`` named in its message and metrics, no traceback, its log kept."""
    assert reason in result.stderr, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert reason in metrics["safety"]["stop_reason"]
    log = logged(out)
    assert len(log["q"]) == metrics["steps"] == metrics["safety"]["stop_step"]
    if steps is not None:
        assert metrics["steps"] == steps
    return metrics


@pytest.mark.parametrize("server", [{"enforce_comm_constraints": True}], indirect=True)
def test_controller_late_past_the_limit_ends_in_the_violation_reflex(server, tmp_path):
    out = tmp_path / "run"
    result = run_robot(server, out, faults=("--delay", "1500:0.05"), duration=2.0)  # 50 lost cycles in a row
    assert result.returncode == 3
    assert_stopped_with_log(result, out, "communication_constraints_violation", steps=1500)
    assert "communication_constraints_violation" in server.log()


@pytest.mark.parametrize("server", [{"enforce_comm_constraints": True}], indirect=True)
def test_controller_late_within_the_limit_rides_it_out(server, tmp_path):
    out = tmp_path / "run"
    result = run_robot(server, out, faults=("--delay", "1000:0.004", "--delay", "1800:0.006"), duration=2.0)
    assert result.returncode == 0, result.stdout + result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["safety"]["stop_reason"] is None and metrics["steps"] == 2500
    assert metrics["robot"]["command_success_rate_min"] <= 0.97  # the robot lost (at least) the late commands
    assert "communication_constraints_violation" not in server.log()


@pytest.mark.parametrize("server", [{"enforce_motion_limits": True}], indirect=True)
def test_torque_discontinuity_ends_in_the_reflex(server, tmp_path):
    out = tmp_path / "run"
    result = run_robot(server, out, faults=("--torque-step", "1200:5"), duration=2.0)  # 5 N m in 1 ms
    assert result.returncode == 3
    assert_stopped_with_log(result, out, "controller_torque_discontinuity", steps=1200)


def test_server_killed_mid_run_ends_the_run_in_bounded_time(server, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = subprocess.Popen(robot_command(server, out), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while "Switching control mode to: torque" not in server.log():
            assert run.poll() is None and time.monotonic() < deadline, "the run did not start"
            time.sleep(0.05)
        time.sleep(1.0)
        server.signal(9)
        killed = time.monotonic()
        stdout, stderr = run.communicate(timeout=END_AFTER_KILL)
        ended = time.monotonic() - killed
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    SUMMARY.append(f"server killed mid-run: the run ended {ended:.1f} s later")
    assert run.returncode == 4
    metrics = assert_stopped_with_log(subprocess.CompletedProcess(run.args, 4, stdout, stderr), out,
                                      "NetworkException")
    assert 0 < metrics["steps"] < round((DURATION + 0.5) * 1e3)  # stopped mid-run


@pytest.mark.parametrize("server", [{"realism": None}], indirect=True)
def test_start_refused_while_the_arm_moves(server, tmp_path):
    """Without armature the server's position hold cannot hold the wrist still (an explicit 200
    N m s/rad servo on ~1e-4 kg m²): the arm is moving when the run would start."""
    result = run_robot(server, tmp_path / "run")
    assert result.returncode == 2
    assert "the robot is moving" in result.stderr and "start at rest" in result.stderr
    assert "Switching control mode to: torque" not in server.log()


@pytest.mark.parametrize("server", [{"q0": np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])}], indirect=True)
def test_start_refused_far_from_the_start_pose(server, tmp_path):
    result = run_robot(server, tmp_path / "run")
    assert result.returncode == 2
    assert "from the start pose at joint 4" in result.stderr and "move it to q0" in result.stderr
    assert "Switching control mode to: torque" not in server.log()


def test_exported_models_have_rcmqps_dynamics(tmp_path):
    """The MJCF's mass matrix is pinocchio's plus the armature (to the digits MuJoCo writes), the
    URDF's model is rcmqp's, with
    the flange and the joint elements libfranka needs (no server needed)."""
    import mujoco
    import pinocchio as pin

    from rcmqp.sim.export import FR3_VELOCITY_LIMITS, LIBFRANKA_FLANGE, write_mjcf, write_urdf

    robot = SCENARIO.robot()
    model = mujoco.MjModel.from_xml_path(str(write_mjcf(robot, tmp_path / "arm.xml")))
    urdf = write_urdf(robot, tmp_path / "arm.urdf").read_text()
    served = pin.buildModelFromXML(urdf)
    assert served.existFrame(LIBFRANKA_FLANGE) and not served.existFrame("panda_link8")
    assert urdf.count("<position_based_velocity_limits") == len(FR3_VELOCITY_LIMITS) == robot.n
    data, mass = mujoco.MjData(model), np.zeros((robot.n, robot.n))
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = robot.limits.q_min + (robot.limits.q_max - robot.limits.q_min) * rng.uniform(0.1, 0.9, robot.n)
        expected = pin.crba(robot.model, robot.model.createData(), q)
        expected = np.triu(expected) + np.triu(expected, 1).T
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, mass)
        # MjSpec.to_xml writes six significant digits: up to 1.5e-6 of the largest entry here
        expected += np.diag(np.full(robot.n, FR3_SIM_JOINTS.armature))
        assert np.abs(mass - expected).max() <= 1e-5 * np.abs(expected).max()
        np.testing.assert_allclose(pin.crba(served, served.createData(), q),
                                   pin.crba(robot.model, robot.model.createData(), q), atol=1e-12)
        np.testing.assert_allclose(pin.computeGeneralizedGravity(served, served.createData(), q),
                                   pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q), atol=1e-12)
    np.testing.assert_allclose(model.dof_frictionloss, FR3_SIM_JOINTS.coulomb)
    np.testing.assert_allclose(model.dof_damping, FR3_SIM_JOINTS.viscous)


def test_export_command_writes_the_rehearsal_files(tmp_path, capsys):
    from rcmqp.sim.export import main

    main([str(tmp_path / "sim")])
    assert {p.name for p in (tmp_path / "sim").iterdir()} == {"arm.xml", "arm.urdf", "q0.txt"}
    np.testing.assert_array_equal(np.array((tmp_path / "sim" / "q0.txt").read_text().split(), dtype=float), SCENARIO.q0)
    assert "arm.urdf" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "says"), [(["--tool-mass", "-1"], "--tool-mass"),
                                            (["--tool-mass", "nan"], "--tool-mass"), ([], "not a writable directory")])
def test_export_command_names_bad_input(tmp_path, capsys, argv, says):
    from rcmqp.sim.export import main

    (tmp_path / "a_file").write_text("x")
    out = str(tmp_path / ("a_file" if not argv else "sim"))
    with pytest.raises(SystemExit) as stop:
        main([out, *argv])
    assert stop.value.code == 2 and says in capsys.readouterr().err
