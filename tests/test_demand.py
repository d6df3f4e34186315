"""The pre-run demand check: the feed-forward torque it predicts, and its warning before a run the limits bind."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.demand import feed_forward, reference_demand, spiral_demand
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.main import main
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop


def _arms(scenario: SpiralScenario, robot):
    return [(robot.ref_frame, robot.tip_frame, scenario.trocar(robot), scenario.reference(robot))]


def test_feed_forward_is_the_closed_form_command_near_the_start_pose():
    """The smooth spiral starts at rest on its reference: over the first steps the closed form's command (ideal
    simulation, no limit binding) is the feed-forward at q0, 0.34 % off at step 1, 0.85 % at step 2 (q drifts);
    the minimum-norm inverse instead of the dynamically consistent one is 9 % off."""
    scenario = SpiralScenario(duration=1.0, timing="smooth")
    controller, simulation = scenario.build()
    steps = 3
    arrays = run_loop(controller, SimulatedRobot(simulation), steps, RunLog(), progress=False).arrays()
    robot = scenario.robot()
    torque, g = feed_forward(robot, scenario.q0, _arms(scenario, robot))
    tau = torque(arrays["t"])
    np.testing.assert_allclose(g, controller.problem.g, atol=1e-6)  # the same arm (q moved by < 1e-6 rad)
    error = np.linalg.norm(tau - arrays["tau"], axis=1) / np.linalg.norm(arrays["tau"], axis=1)
    assert error[1] < 5e-3 and error[2] < 1e-2, error


def test_a_fast_spiral_warns_and_the_default_does_not(capsys):
    fast = SpiralScenario(duration=1.0)
    robot = fast.robot()
    figures = reference_demand(robot, fast.q0, _arms(fast, robot), fast.duration, fast.dt, False, name="fast")
    assert figures["steps"] == 1000 and figures["clipped_steps"] > 50 and figures["rate_limited_steps"] > 500
    assert figures["torque_to_limit_max"] > 1 and figures["rate_to_limit_max"] > 1
    assert capsys.readouterr().err == f"rcmqp: warning (fast): {figures['warning']}\n"
    assert "--backend qp" in figures["warning"] and "the QP will hold them" in spiral_demand(fast, True)["warning"]
    capsys.readouterr()
    figures = spiral_demand(SpiralScenario(), keeps_limits=False)
    assert figures["warning"] is None and figures["clipped_steps"] == figures["rate_limited_steps"] == 0
    assert figures["torque_to_limit_max"] < 0.3 and capsys.readouterr().err == ""


@pytest.mark.parametrize("timing", ["trapezoid", "smooth"])
def test_the_figures_do_not_depend_on_the_chunks(timing, monkeypatch):
    """Evaluated in chunks of 7 steps (the rate across each boundary, the smooth spiral's filter starting mid-run)
    or all at once."""
    import rcmqp.app.demand as demand

    scenario = SpiralScenario(duration=1.0, timing=timing)
    whole = spiral_demand(scenario, False)
    monkeypatch.setattr(demand, "CHUNK", 7)
    assert spiral_demand(scenario, False) == whole and whole["rate_limited_steps"] > 0


def test_spiral_run_warns_first_and_its_stop_counts_the_changes(tmp_path, capsys):
    """The 1 s spiral: a warning before the run; its safety stop counts the changed steps and suggests the QP."""
    out = tmp_path / "run"
    assert main(["run", "spiral", "--duration", "1", "--out", str(out), "--no-progress"]) == 3
    err = capsys.readouterr().err.splitlines()
    metrics = json.loads((out / "metrics.json").read_text())
    assert err[0].startswith("rcmqp: warning (spiral): at the start pose the reference demands")
    assert metrics["reference_demand"]["warning"] in err[0] and metrics["reference_demand"]["rate_limited_steps"] > 0
    stop = next(line for line in err if "safety stop" in line)
    assert f"in spiral at step {metrics['stop_step']}: RCM residual" in stop and stop.endswith("try --backend qp")
    assert (f"of {metrics['stop_step'] + 1} steps ({metrics['safety_clipped_steps']} clipped, "
            f"{metrics['safety_rate_limited_steps']} rate-limited)") in stop
    assert metrics["safety_rate_limited_steps"] > 500  # the stop reason in the metrics says the same
    assert metrics["stop_reason"] in stop and "changed the command on" in metrics["stop_reason"]
