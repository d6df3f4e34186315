"""The pylibfranka adapter against a fake robot with pylibfranka's interface (Robot.read_once,
load_model, start_torque_control → an object with readOnce/writeOnce), backed by the MuJoCo
simulation. The fake checks every command it receives."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import RcmqpError
from rcmqp.limits.joint_limits import FR3_LIMITS
from rcmqp.runtime import franka
from rcmqp.runtime.franka import START_POSE_TOLERANCE, FrankaRobot, FrankaUnavailableError, check_start
from rcmqp.runtime.loop import run_loop, run_session
from rcmqp.runtime.safety import SafetyLayer, SafetyStop

try:
    import pylibfranka as LIBRARY
except ImportError:  # the fake's own Torques, with pylibfranka's fields

    class _Torques:
        def __init__(self, tau_J):
            self.tau_J = list(tau_J)
            self.motion_finished = False

    LIBRARY = SimpleNamespace(Torques=_Torques)

DT = 1e-3


class FakeDuration:
    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def to_sec(self) -> float:
        return self.seconds


class FakeModel:
    """gravity / coriolis of a state, as lists of 7 (pylibfranka.Model's signatures)."""

    def __init__(self, robot) -> None:
        self.robot = robot
        self.data = robot.model.createData()

    def gravity(self, state) -> list[float]:
        return list(pin.computeGeneralizedGravity(self.robot.model, self.data, np.array(state.q)))

    def coriolis(self, state) -> list[float]:
        q, dq = np.array(state.q), np.array(state.dq)
        return list(pin.computeCoriolisMatrix(self.robot.model, self.data, q, dq) @ dq)


class FakeControl:
    """ActiveControlBase: readOnce() -> (state, Duration), writeOnce(Torques); strict alternation."""

    def __init__(self, fake: FakeFrankaRobot) -> None:
        self.fake = fake
        self.expect_write = False

    def readOnce(self):
        fake = self.fake
        assert not fake.finished, "readOnce after motion_finished"
        assert not fake.aborted, "readOnce after the motion was aborted (libfranka waits for ever)"
        fake.reads += 1
        if fake.reflex_at is not None and fake.reads == fake.reflex_at + 1:
            fake.aborted = True
            raise RuntimeError('libfranka: motion aborted by reflex! ["joint_velocity_violation"]')
        if fake.interrupt_at is not None and fake.reads == fake.interrupt_at + 1:
            fake.interrupt_at = None
            raise KeyboardInterrupt
        assert not self.expect_write, "two readOnce without a writeOnce"
        self.expect_write = True
        q, dq, t = fake.simulation.state()
        state = SimpleNamespace(q=list(q), dq=list(dq), time=FakeDuration(fake.t_offset + t),
                                control_command_success_rate=1.0)
        return state, FakeDuration(DT)

    def writeOnce(self, torques) -> None:
        fake = self.fake
        assert isinstance(torques, LIBRARY.Torques)
        assert self.expect_write, "writeOnce without readOnce"
        assert not fake.finished
        self.expect_write = False
        tau = np.array(torques.tau_J, dtype=float)
        assert tau.shape == (7,) and np.all(np.isfinite(tau))
        fake.commands.append(tau)
        fake.full.append(tau + np.array(fake.model.gravity(fake.read_once())))
        if torques.motion_finished:
            fake.finished = True
        fake.simulation.step(tau)


class FakeFrankaRobot:
    """pylibfranka.Robot: read_once, load_model, start_torque_control, stop."""

    def __init__(self, simulation, robot, interrupt_at: int | None = None, reflex_at: int | None = None) -> None:
        self.simulation = simulation
        self.robot = robot
        self.interrupt_at = interrupt_at
        self.reflex_at = reflex_at  # readOnce raises as libfranka does when a reflex ended the motion
        self.aborted = False
        self.t_offset = 1234.5  # the robot's clock does not start at 0
        self.commands: list[np.ndarray] = []
        self.full: list[np.ndarray] = []  # command + the robot's gravity [N m]: what the motors give
        self.model = FakeModel(robot)
        self.reads = 0
        self.finished = False
        self.started = 0
        self.stopped = False

    def read_once(self):
        q, dq, t = self.simulation.state()
        return SimpleNamespace(q=list(q), dq=list(dq), time=FakeDuration(self.t_offset + t))

    def load_model(self) -> FakeModel:
        return FakeModel(self.robot)

    def start_torque_control(self) -> FakeControl:
        self.started += 1
        return FakeControl(self)

    def stop(self) -> None:
        self.stopped = True


class Disturbed:
    """A controller plus an extra torque per step (or NaN), to provoke the safety layer."""

    def __init__(self, controller, extra) -> None:
        self._controller = controller
        self.extra = extra
        self.k = 0

    def __getattr__(self, name):
        return getattr(self._controller, name)

    def command(self, q, dq, t, check=True):  # what run_loop calls, after its state check
        command = self._controller.command(q, dq, t, check) + self.extra(self.k)
        self.k += 1
        return command


def setup(duration: float = 0.3, extra=None, interrupt_at=None, reflex_at=None):
    scenario = SpiralScenario(duration=duration, tissue_stiffness=300.0, tissue_damping=5.0)
    controller, simulation = scenario.build()
    if extra is not None:
        controller = Disturbed(controller, extra)
    fake = FakeFrankaRobot(simulation, controller.robot, interrupt_at, reflex_at)
    io = FrankaRobot(robot=fake, library=LIBRARY)
    return scenario, controller, fake, io


def assert_commands_safe(fake: FakeFrankaRobot, io: FrankaRobot) -> None:
    commands = np.vstack([np.zeros(7), *fake.commands])
    assert np.all(np.abs(np.diff(commands, axis=0)) <= 1000.0 * DT + 1e-9), "rate limit"
    assert np.all(np.abs(np.array(fake.full)) <= FR3_LIMITS.tau_max + 1e-9), "bounds"
    assert fake.finished and np.all(fake.commands[-1] == 0.0), "ends with motion_finished at zero torque"


def test_normal_run_starts_from_zero_and_ends_at_zero(tmp_path):
    scenario, controller, fake, io = setup(duration=3.0)
    safety = SafetyLayer(ramp_time=0.05)
    arrays, metrics = run_session(controller, io, scenario.steps, safety, tmp_path, progress=False)
    assert fake.started == 1
    assert np.all(fake.commands[0] == 0.0)
    assert_commands_safe(fake, io)
    assert len(arrays["t"]) == scenario.steps + 50 == metrics["steps"]
    assert arrays["t"][0] == 0.0  # the robot's time, relative to the first state, held during the ramp
    assert metrics["safety"]["stop_reason"] is None
    np.testing.assert_allclose(io.gravity, fake.model.gravity(io.state))
    assert io.coriolis.shape == (7,)
    assert np.load(tmp_path / "log.npz")["tau"].shape == (scenario.steps + 50, 7)
    assert metrics["rcm_residual_max_abs_m"] < 1e-4
    assert metrics["tip_error_max_abs_m"] < 1e-3


def test_rate_limit_held_against_torque_jumps():
    jump = np.array([400.0, -400.0, 300.0, 0.0, 50.0, -50.0, 0.0])
    _, controller, fake, io = setup(extra=lambda k: jump * (k % 2))
    safety = SafetyLayer(ramp_time=0.0, monitor=None)  # wild torques drag the tool off the trocar on purpose
    run_loop(controller, io, 60, _log(controller, 60), progress=False, safety=safety)
    assert_commands_safe(fake, io)
    assert safety.rate_limited_steps > 0


def test_bounds_held_with_the_robots_gravity():
    push = np.array([500.0, 500.0, -500.0, 500.0, 100.0, -100.0, 100.0])
    _, controller, fake, io = setup(extra=lambda k: push)
    safety = SafetyLayer(ramp_time=0.0, monitor=None)  # wild torques drag the tool off the trocar on purpose
    run_loop(controller, io, 120, _log(controller, 120), progress=False, safety=safety)
    assert_commands_safe(fake, io)
    assert safety.clipped_steps > 0
    # the full torque (command + the robot's gravity) is what the bound holds, and it reaches it
    assert np.max(np.abs(np.array(fake.full)) - FR3_LIMITS.tau_max) > -1e-6


def test_nan_injection_stops_safely(tmp_path):
    k_nan = 40

    def extra(k):
        return np.full(7, np.nan) if k == k_nan else np.zeros(7)

    scenario, controller, fake, io = setup(extra=extra)
    safety = SafetyLayer(ramp_time=0.0)
    with pytest.raises(SafetyStop, match="non-finite command") as err:
        run_session(controller, io, scenario.steps, safety, tmp_path, progress=False)
    assert err.value.step == k_nan
    assert err.value.log_path == tmp_path / "log.npz"
    assert_commands_safe(fake, io)
    assert safety.report()["stop_reason"].startswith("non-finite command")
    assert len(np.load(tmp_path / "log.npz")["t"]) == k_nan
    assert (tmp_path / "metrics.json").exists()


def test_non_finite_state_stops_safely():
    scenario, controller, fake, io = setup()
    original = fake.simulation.state

    def broken_state():
        q, dq, t = original()
        if fake.reads == 21:
            dq = dq * np.nan
        return q, dq, t

    fake.simulation.state = broken_state
    with pytest.raises(SafetyStop, match="non-finite robot state"):
        run_loop(controller, io, scenario.steps, _log(controller, scenario.steps), False, SafetyLayer(ramp_time=0))
    assert_commands_safe(fake, io)


def test_ctrl_c_writes_the_log_so_far(tmp_path):
    k = 25
    scenario, controller, fake, io = setup(interrupt_at=k)
    safety = SafetyLayer(ramp_time=0.01)
    with pytest.raises(KeyboardInterrupt):
        run_session(controller, io, scenario.steps, safety, tmp_path, progress=False)
    with np.load(tmp_path / "log.npz") as log:
        assert log["tau"].shape == (k, 7)
        assert len(log["t"]) == len(log["status"]) == k
        np.testing.assert_array_equal(log["tau"], np.vstack(fake.commands[:k]))
    assert_commands_safe(fake, io)
    assert safety.report()["stop_reason"] == "interrupted (Ctrl-C)"
    assert not list(tmp_path.glob("*.tmp"))


def test_a_reflex_ends_the_motion_without_another_call_into_it(tmp_path):
    k = 30
    scenario, controller, fake, io = setup(reflex_at=k)
    safety = SafetyLayer(ramp_time=0.01)
    with pytest.raises(RuntimeError, match="joint_velocity_violation"):
        run_session(controller, io, scenario.steps, safety, tmp_path, progress=False)
    assert fake.reads == k + 1 and fake.started == 1  # no readOnce after it, no new torque control
    assert "joint_velocity_violation" in safety.report()["stop_reason"]
    assert len(np.load(tmp_path / "log.npz")["t"]) == k
    with pytest.raises(RcmqpError, match="libfranka ended the motion"):
        io.read()


def test_start_needs_the_arm_at_rest_at_the_start_pose():
    q0 = SpiralScenario().q0
    check_start(q0 + 0.9 * START_POSE_TOLERANCE, np.full(7, 0.04), q0)
    with pytest.raises(RcmqpError, match="moving"):
        check_start(q0, np.array([0, 0, 0.06, 0, 0, 0, 0]), q0)
    off = q0.copy()
    off[2] += 1.1 * START_POSE_TOLERANCE
    with pytest.raises(RcmqpError, match="at joint 3"):
        check_start(off, np.zeros(7), q0)


def test_lost_cycles_are_counted():
    _, controller, fake, io = setup()
    control = fake.start_torque_control()
    io.control = control
    read = control.readOnce

    def late_read():
        state, _ = read()
        return state, FakeDuration(3 * DT if fake.reads == 5 else DT)

    control.readOnce = late_read
    run_loop(controller, io, 10, _log(controller, 10), False, SafetyLayer(ramp_time=0))
    assert io.lost_cycles == 2
    report = io.report()
    assert report["missed_cycles"] == 2 and report["cycles"] >= 10
    assert report["robot_rate_hz"] == pytest.approx(1 / DT)  # the fake's clock: one state per ms


def test_missing_pylibfranka_gives_an_install_hint(monkeypatch):
    def no_module(name):
        raise ImportError(f"No module named {name!r}")

    monkeypatch.setattr(franka.importlib, "import_module", no_module)
    with pytest.raises(FrankaUnavailableError, match=r"rcmqp\[franka\]"):
        FrankaRobot("172.16.0.2")


def test_rcmqp_does_not_import_pylibfranka():
    code = "import sys, rcmqp, rcmqp.runtime.franka, rcmqp.cli.main; assert 'pylibfranka' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def _log(controller, steps):
    from rcmqp.runtime.log import RunLog

    return RunLog()


def test_cli_robot_command_runs_the_fake_robot(tmp_path, monkeypatch, capsys):
    """`rcmqp robot --ip ...` end to end, with pylibfranka's Robot replaced by the fake."""
    from rcmqp.cli.main import main

    _, _, fake, _ = setup()
    made = []

    def fake_franka_robot(ip, realtime=True, dt=1e-3):
        assert ip == "172.16.0.2" and realtime
        made.append(FrankaRobot(robot=fake, library=LIBRARY, dt=dt))
        return made[-1]

    monkeypatch.setattr(franka, "FrankaRobot", fake_franka_robot)
    argv = ["robot", "--ip", "172.16.0.2", "--yes", "--duration", "2", "--ramp-time", "0.1", "--out",
            str(tmp_path), "--no-progress", "--tissue-stiffness", "0", "--tissue-damping", "0"]
    assert main(argv) == 0
    assert_commands_safe(fake, made[0])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["steps"] == 2100 and metrics["safety"]["stop_reason"] is None
    assert metrics["missed_cycles"] == metrics["robot"]["missed_cycles"] == 0
    assert metrics["robot"]["robot_rate_hz"] == pytest.approx(1000.0)
    assert metrics["robot"]["command_success_rate_min"] == 1.0
    assert "FR3 at 172.16.0.2" in capsys.readouterr().out
