"""The tool-equipped robot model, its limits, a user URDF, and the model-mismatch copy."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rcmqp import FR3_LIMITS, RobotModel, ToolSpec
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import PANDA_FLANGE, panda_urdf_path
from rcmqp.model.robot import PANDA_READY_Q
from tests.conftest import tool_points


def test_panda_with_tool_has_seven_joints_and_tool_frames(robot):
    assert robot.n == 7
    assert not any("finger" in name for name in robot.joint_names)
    p_r, p_t, z = tool_points(robot, PANDA_READY_Q)
    np.testing.assert_allclose(p_t - p_r, robot.tool.length * z, atol=1e-12)
    # ready pose: flange (and shaft) pointing down
    np.testing.assert_allclose(z, [0, 0, -1], atol=1e-12)


def test_fr3_limits_applied(robot):
    np.testing.assert_array_equal(robot.model.lowerPositionLimit, FR3_LIMITS.q_min)
    np.testing.assert_array_equal(robot.model.upperPositionLimit, FR3_LIMITS.q_max)
    np.testing.assert_array_equal(robot.model.effortLimit, FR3_LIMITS.tau_max)
    assert robot.limits is FR3_LIMITS


def test_tool_mass_is_carried_by_last_joint():
    light = RobotModel.panda(ToolSpec(mass=0.0))
    heavy = RobotModel.panda(ToolSpec(mass=0.5))
    assert heavy.model.inertias[7].mass - light.model.inertias[7].mass == pytest.approx(0.5, abs=1e-8)
    # gravity torque of joint 2 grows with the tool mass at a pose where the tool is horizontal-ish
    q = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.0, 0.0])
    g_light = pin.computeGeneralizedGravity(light.model, light.model.createData(), q)
    g_heavy = pin.computeGeneralizedGravity(heavy.model, heavy.model.createData(), q)
    assert abs(g_heavy[1]) > abs(g_light[1])


@pytest.mark.parametrize("spec", [{"length": float("inf")}, {"mass": float("inf")}, {"radius": float("nan")},
                                  {"length": 0.0}])
def test_a_tool_needs_finite_positive_dimensions(spec):
    """An infinite tool length or mass made the tool's inertia NaN (the model then gave NaN torques)."""
    with pytest.raises(InvalidInputError, match=f"ToolSpec.{next(iter(spec))} must be"):
        ToolSpec(**spec)


@pytest.mark.parametrize("scales", [(float("nan"), 1.0), (1.0, float("inf")), (0.0, 1.0)])
def test_mass_scales_must_be_positive_and_finite(robot, scales):
    with pytest.raises(InvalidInputError, match="mass scales must be positive and finite"):
        robot.with_scaled_masses(*scales)


def test_user_urdf_with_own_limits(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(panda_urdf_path().read_text())
    robot = RobotModel.from_urdf(path, PANDA_FLANGE, ToolSpec(length=0.3), limits=None)
    assert robot.n == 7
    assert robot.limits.tau_max[0] == pytest.approx(87.0)
    p_r, p_t, z = tool_points(robot, PANDA_READY_Q)
    np.testing.assert_allclose(p_t - p_r, 0.3 * z, atol=1e-12)


def test_scaled_masses_scale_links_and_tool(robot):
    scaled = robot.with_scaled_masses(1.1, 0.9)
    q = np.array([0.2, -0.4, 0.1, -2.0, 0.3, 1.5, 0.2])
    M = pin.crba(robot.model, robot.model.createData(), q)
    M_scaled = pin.crba(scaled.model, scaled.model.createData(), q)
    assert not np.allclose(M, M_scaled)
    total = sum(robot.model.inertias[j].mass for j in range(1, 8))
    total_scaled = sum(scaled.model.inertias[j].mass for j in range(1, 8))
    tool = robot.tool.mass
    assert total_scaled == pytest.approx(1.1 * (total - tool) + 0.9 * tool, rel=1e-9)
    assert scaled.tool.mass == pytest.approx(0.9 * tool)
    identity = robot.with_scaled_masses(1.0, 1.0)
    np.testing.assert_allclose(pin.crba(identity.model, identity.model.createData(), q), M, atol=1e-12)


def test_the_robot_checks_the_reference_s_demand_before_the_session(tmp_path, capsys):
    """A 0.3 s spiral of 0.3 turns demands about 12× the torque-rate limit: ``rcmqp robot`` warns (stderr) and keeps
    the check in metrics.json; at 0.01 turns, or the default 20 s spiral, nothing binds and nothing is warned of."""
    import json

    from rcmqp.app.demand import spiral_demand
    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.cli.main import main

    for turns, warned in (("0.3", True), ("0.01", False)):
        out = tmp_path / turns
        assert main(["robot", "--dry-run", "--no-pace", "--duration", "0.3", "--turns", turns, "--ramp-time", "0",
                     "--out", str(out), "--no-progress"]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        demand = metrics["reference_demand"]
        assert metrics["arm"]["robot"] == "panda"
        assert not (out / "config.toml").exists()  # a replayed file must not carry --ip and --yes to the robot
        err = capsys.readouterr().err
        assert demand["steps"] == 300 and (demand["rate_to_limit_max"] > 10) == warned
        assert (demand["warning"] is not None) == warned == (f"rcmqp: warning: {demand['warning']}" in err)
        if warned:  # the figures docs/robot.md quotes
            assert (round(demand["rate_to_limit_max"]), demand["rate_limited_steps"]) == (12, 22)
    assert spiral_demand(SpiralScenario(), False)["rate_to_limit_max"] < 0.02  # the default 20 s spiral


def test_a_robot_session_keeps_no_per_step_observer_history(tmp_path, monkeypatch):
    """``rcmqp robot --observer-gain``: the observer keeps no record per step (memory bounded however long)."""
    from rcmqp.cli.main import main
    from rcmqp.solvers.observer import ObservedBackend

    made, init = [], ObservedBackend.__init__
    monkeypatch.setattr(ObservedBackend, "__init__", lambda self, *a, **k: (init(self, *a, **k), made.append(self))[0])
    assert main(["robot", "--dry-run", "--no-pace", "--duration", "0.3", "--turns", "0.01", "--ramp-time", "0",
                 "--observer-gain", "200", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert len(made) == 1 and made[0].observer is not None and made[0].history["t"] == []
