"""The control loop with its safety layer: unchanged closed-loop results when no limit is hit, the
Ctrl-C path in simulation, and the dry run (paced to the wall clock) reproducing the simulation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.main import main
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import PacedRobot, SimulatedRobot, run_loop, run_session
from rcmqp.runtime.safety import SafetyLayer

TIMING = {"wall_time_s", "control_step_median_us", "control_step_p99_us", "control_step_max_us"}


def _log(controller, steps: int) -> RunLog:
    return RunLog()


def test_default_loop_reproduces_the_loop_without_safety_layer():
    """Where no limit is hit the safety layer changes nothing, bit for bit."""
    scenario = SpiralScenario(duration=3.0, tissue_stiffness=300.0, tissue_damping=5.0)
    steps = 400
    controller, simulation = scenario.build()
    plain = []
    for _ in range(steps):  # the loop as it was before the safety layer
        q, dq, t = simulation.state()
        command = controller.command(q, dq, t)
        simulation.step(command)
        plain.append(command)
    controller, simulation = scenario.build()
    safety = SafetyLayer(ramp_time=0.0)
    log = run_loop(controller, SimulatedRobot(simulation), steps, _log(controller, steps), False, safety)
    np.testing.assert_array_equal(log.arrays()["tau"], np.array(plain))
    assert safety.rate_limited_steps == 0 and safety.clipped_steps == 0
    assert safety.report()["steps"] == steps


class Interrupting:
    """A simulated robot whose k-th read raises KeyboardInterrupt (Ctrl-C), once."""

    def __init__(self, io, k: int) -> None:
        self.io, self.k, self.dt, self.reads = io, k, io.dt, 0
        self.simulation = io.simulation
        self.written: list[np.ndarray] = []

    def read(self):
        self.reads += 1
        if self.reads == self.k + 1:
            raise KeyboardInterrupt
        return self.io.read()

    def write(self, command):
        self.written.append(command)
        self.io.write(command)


def test_ctrl_c_in_simulation_saves_the_log_so_far(tmp_path):
    scenario = SpiralScenario(duration=3.0)
    controller, simulation = scenario.build()
    io = Interrupting(SimulatedRobot(simulation), 37)
    safety = SafetyLayer(ramp_time=0.0)
    with pytest.raises(KeyboardInterrupt):
        run_loop(controller, io, scenario.steps, _log(controller, scenario.steps), False, safety, tmp_path / "log.npz")
    with np.load(tmp_path / "log.npz") as log:
        assert len(log["t"]) == 37
    assert np.all(io.written[-1] == 0.0)
    assert safety.stop_reason == "interrupted (Ctrl-C)"


def _metrics(path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def test_dry_run_gives_the_simulation_metrics(tmp_path, capsys):
    """`rcmqp robot --dry-run --ramp-time 0` (paced to 1 kHz) = `rcmqp run spiral`, timing aside."""
    common = ["--duration", "1", "--turns", "1", "--no-progress"]  # 4 turns in 1 s leave the trocar (monitor stop)
    assert main(["run", "spiral", "--out", str(tmp_path / "sim"), *common]) == 0
    assert main(["robot", "--dry-run", "--ramp-time", "0", "--out", str(tmp_path / "dry"), *common]) == 0
    sim, dry = _metrics(tmp_path / "sim"), _metrics(tmp_path / "dry")
    shared = (set(sim) & set(dry)) - TIMING - {"run"}  # run: how each was made (its own command line)
    assert {"tip_error_mean_abs_m", "rcm_residual_mean_abs_m", "torque_peak_nm"} <= shared
    assert {k: sim[k] for k in shared} == {k: dry[k] for k in shared}
    np.testing.assert_array_equal(np.load(tmp_path / "sim" / "log.npz")["tau"],
                                  np.load(tmp_path / "dry" / "log.npz")["tau"])
    report = dry["safety"]
    assert report["steps"] == 1000 and report["period"]["median_us"] is not None
    out = capsys.readouterr().out
    assert "step period [µs]" in out and "watchdog overruns" in out


def test_pacing_changes_timing_only():
    """With the ramp-in on (as on the robot) the paced and the free-running loop agree exactly."""
    scenario = SpiralScenario(duration=0.5, turns=0.5)
    results = []
    for paced in (False, True):
        controller, simulation = scenario.build()
        io = SimulatedRobot(simulation)
        io = PacedRobot(io) if paced else io
        arrays, metrics = run_session(controller, io, scenario.steps, SafetyLayer(ramp_time=0.2), progress=False)
        results.append((arrays, metrics))
    (a, m_free), (b, m_paced) = results
    for name in ("tau", "q", "tip_error", "rcm_residual"):
        np.testing.assert_array_equal(a[name], b[name])
    assert len(a["t"]) == scenario.steps + 200
    assert np.all(a["t"][:200] == 0.0)  # references held during the ramp-in
    assert m_paced["safety"]["ramp_time_s"] == 0.2
    assert "missed_cycles" in m_paced and "missed_cycles" not in m_free


def test_every_sent_command_reaches_a_backend_hook_set_on_the_instance():
    """The loop skips only the base hook that does nothing: a hook assigned to the backend (or a
    controller subclass's) is told each command as sent, after the safety layer."""
    scenario, steps = SpiralScenario(duration=0.5, turns=0.5), 50
    controller, simulation = scenario.build()
    told: list[np.ndarray] = []
    controller.backend.command_sent = lambda command: told.append(command.copy())
    log = run_loop(controller, SimulatedRobot(simulation), steps, _log(controller, steps), False)
    assert len(told) == steps
    np.testing.assert_array_equal(np.array(told), log.arrays()["tau"])

    class Telling(type(controller)):
        def command_sent(self, command):
            told.append(command.copy())

    controller, simulation = scenario.build()
    controller.__class__ = Telling
    told.clear()
    run_loop(controller, SimulatedRobot(simulation), 5, _log(controller, 5), False)
    assert len(told) == 5


def test_a_subclass_s_command_is_the_command():
    """The loop sends what the controller's command method returns (a subclass's own too)."""
    scenario, steps = SpiralScenario(duration=0.5, turns=0.5), 20
    controller, simulation = scenario.build()
    plain = run_loop(controller, SimulatedRobot(simulation), steps, _log(controller, steps), False).arrays()["tau"]

    class Offset(type(controller)):
        def command(self, q, dq, t, check=True):
            return super().command(q, dq, t, check) + 1e-3

    controller, simulation = scenario.build()
    controller.__class__ = Offset
    offset = run_loop(controller, SimulatedRobot(simulation), steps, _log(controller, steps), False).arrays()["tau"]
    np.testing.assert_allclose(offset[0], plain[0] + 1e-3, rtol=0, atol=1e-12)


def test_a_safety_layer_for_another_number_of_joints_is_refused_before_any_command():
    """Limits for 6 joints on the 7-joint arm: refused naming both counts, nothing sent (the first filter used
    to stop the run and send the layer's six zeros to the arm)."""
    from rcmqp.exceptions import InvalidInputError

    controller, simulation = SpiralScenario(duration=0.1).build()
    sent = []

    class Recording(SimulatedRobot):
        def write(self, command):
            sent.append(command)
            super().write(command)

    with pytest.raises(InvalidInputError, match="safety layer: limits for 6 joints, the robot has 7"):
        run_loop(controller, Recording(simulation), 10, RunLog(), False, SafetyLayer(np.full(6, 10.0), np.full(6, 1e3)))
    assert sent == []
