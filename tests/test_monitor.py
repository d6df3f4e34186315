"""The task-space safety monitor: a run whose tool leaves the trocar is stopped like a NaN stop
(command ramped to zero, reason and step in the safety report, the log and metrics.json)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import run_and_write
from rcmqp.cli.main import SAFETY_STOP_EXIT, stop_exit_code
from rcmqp.exceptions import InvalidInputError
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.runtime.safety import DEFAULT_RCM_THRESHOLD, SafetyLayer, SafetyStop, TaskSpaceMonitor
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm

PUSH = np.array([3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # [N m] on joint 1, beyond what the law asks


class Diverging(Backend):
    """The closed form plus a growing push on joint 1 that drags the shaft off the trocar."""

    name = "closed-form+push"

    def __init__(self) -> None:
        self.inner = ClosedForm()

    def bind(self, robot, stack) -> None:
        self.inner.bind(robot, stack)

    def solve(self, problem):
        return self.inner.solve(problem) + problem.t * PUSH / 0.1  # 3 N m after 0.1 s


def _run(safety: SafetyLayer, steps: int = 1500):
    controller, simulation = SpiralScenario(duration=steps * 1e-3).build(Diverging())
    log = RunLog()
    return controller, log, lambda: run_loop(controller, SimulatedRobot(simulation), steps, log, False, safety)


def test_leaving_the_trocar_stops_the_loop_and_ramps_the_command_to_zero():
    safety = SafetyLayer(ramp_time=0.0)
    assert safety.monitor.rcm_threshold == DEFAULT_RCM_THRESHOLD == 5e-3  # on by default
    _, log, run = _run(safety)
    with pytest.raises(SafetyStop, match=r"RCM residual .* above the monitor threshold 5\.00 mm") as info:
        run()
    step = info.value.step
    residual = np.linalg.norm(log.rcm_residual[: step + 1], axis=1)
    assert residual[step] > 5e-3 and np.all(residual[:step] <= 5e-3)  # stopped at the first step over
    assert safety.stop_step == step and "RCM residual" in safety.report()["stop_reason"]
    arrays = log.arrays()
    assert int(arrays["stop_step"]) == step and "RCM residual" in str(arrays["stop_reason"])
    np.testing.assert_array_equal(safety.previous, 0.0)  # the stop sequence ended at zero command


def test_without_the_monitor_the_same_run_leaves_the_trocar():
    """The guarded code broken: with the monitor off nothing stops the run (the torque checks
    alone do not see it) and the residual grows far beyond the threshold."""
    _, log, run = _run(SafetyLayer(ramp_time=0.0, monitor=None))
    run()
    assert np.linalg.norm(log.rcm_residual, axis=1).max() > 0.02


def test_tip_box_stops_too():
    controller, simulation = SpiralScenario(duration=0.5).build()
    tip0 = controller.stack.levels[1][0].reference(0.0)[0]
    box = TaskSpaceMonitor(tip_lower=tuple(tip0 - 0.01), tip_upper=tuple(tip0 + 0.01))  # the spiral's radius is 2 cm
    log = RunLog()
    with pytest.raises(SafetyStop, match=r"tool tip .* outside the monitor box"):
        run_loop(controller, SimulatedRobot(simulation), 500, log, False, SafetyLayer(ramp_time=0.0, monitor=box))


def test_stopped_simulation_writes_metrics_with_the_reason_and_exits_non_zero(tmp_path):
    metrics = run_and_write(SpiralScenario(duration=1.5), tmp_path, Diverging(), progress=False)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert "RCM residual" in written["stop_reason"] and written["stop_step"] == metrics["stop_step"] > 0
    assert written["steps"] == written["stop_step"] + 1 < 1500
    assert stop_exit_code({"spiral": written}) == SAFETY_STOP_EXIT
    assert stop_exit_code({"spiral": {"stop_reason": None}}) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"rcm_threshold": 0.0}, "rcm_threshold"), ({"rcm_threshold": float("nan")}, "rcm_threshold"),
     ({"tip_lower": (0, 0, 0)}, "both"), ({"tip_lower": (0, 0, 0), "tip_upper": (1, 1)}, r"\(3,\)"),
     ({"tip_lower": (0, 0, 1), "tip_upper": (1, 1, 0)}, "below")],
)
def test_bad_monitor_settings(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        TaskSpaceMonitor(**kwargs)


def test_the_monitor_watches_every_tool_s_rcm():
    """On a platform the monitor takes the largest residual over every RCM task, not the first."""
    from rcmqp.app.platform import PlatformScenario

    controller, simulation = PlatformScenario(clearance=False, duration=8.0).build(ClosedForm())
    names = [task.name for task in controller.stack.row_tasks if task.name.startswith("rcm")]
    assert len(names) == 3
    log = RunLog()
    io = SimulatedRobot(simulation)
    q, dq, t = io.read()
    command = controller.command(q, dq, t)
    io.write(command)
    log.record(0, controller, command, 0.0, io)
    residuals = {name: log.task_errors[name][0] for name in names}
    worst = max(residuals.values(), key=lambda r: float(r.dot(r)))
    assert not np.array_equal(worst, log.rcm_residual[0])  # the first tool's is not the worst here
    residual, tip = log.monitored(tip=True)
    np.testing.assert_array_equal(residual, worst)
    np.testing.assert_array_equal(tip, log.p_tip[0])
