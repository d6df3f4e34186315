"""Several arms in one model, any catalog arm: model and frames, closed-loop RCM exactness checked on
MuJoCo's own geometry, 6- and 7-joint robots, the null space left to the posture."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rcmqp import Controller
from rcmqp.app.platform import LEFT, RIGHT, PlatformScenario, simulate_platform
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import FrameNotFoundError, InvalidInputError
from rcmqp.model.catalog import ARMS, load_arm, ready_q
from rcmqp.model.platform import ArmSpec, Platform, placement
from rcmqp.model.terms import ModelTerms
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.sim.scene import build_scene
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.registry import make_backend


@pytest.fixture(scope="module")
def mixed() -> Platform:
    return Platform.build([ArmSpec("a", "panda", base=placement((0.0, -0.5, 0.1), (0.0, 0.0, 0.5))),
                           ArmSpec("b", "ur5", base=placement((0.6, 0.3, 0.0), (0.1, 0.0, 3.0)))])


def test_platform_model_frames_and_limits(mixed):
    a, b = mixed.arms
    assert mixed.n == 13 and (a.joints, b.joints) == (slice(0, 7), slice(7, 13))
    assert mixed.joint_names[0] == "a/panda_joint1" and mixed.joint_names[7] == "b/shoulder_pan_joint"
    np.testing.assert_array_equal(mixed.limits.tau_max, np.concatenate([a.robot.limits.tau_max,
                                                                        b.robot.limits.tau_max]))
    rng = np.random.default_rng(3)
    q, dq = mixed.q0 + 0.2 * rng.standard_normal(13), rng.standard_normal(13)
    data = mixed.model.createData()
    pin.computeAllTerms(mixed.model, data, q, dq)
    pin.updateFramePlacements(mixed.model, data)
    for arm in mixed.arms:  # each arm alone, moved by its base, is where the platform puts it
        alone = arm.robot.model.createData()
        pin.computeAllTerms(arm.robot.model, alone, q[arm.joints], dq[arm.joints])
        pin.updateFramePlacements(arm.robot.model, alone)
        for frame in ("tool_ref", "tool_tip"):
            expected = arm.base * alone.oMf[arm.robot.frame_id(frame)]
            got = data.oMf[mixed.frame_id(arm.frame(frame))]
            np.testing.assert_allclose(got.homogeneous, expected.homogeneous, atol=1e-12)
        np.testing.assert_allclose(data.M[arm.joints, arm.joints], alone.M, atol=1e-12)
    assert np.all(data.M[a.joints, b.joints] == 0.0)
    with pytest.raises(FrameNotFoundError, match="a/tool_tip"):
        mixed.frame_id("c/tool_tip")
    with pytest.raises(InvalidInputError, match="no arm named"):
        mixed.arm("c")
    with pytest.raises(InvalidInputError, match="unique"):
        Platform.build([ArmSpec("a"), ArmSpec("a")])
    with pytest.raises(InvalidInputError, match="catalog"):
        ArmSpec("x", "no_such_robot").build()


def test_platform_keeps_its_arms_joint_limit_margin():
    """The stacked limits keep the largest of the arms' margins (a QP keeps every arm that far inside q_min/q_max)."""
    from dataclasses import replace

    robot = load_arm("panda")
    kept = replace(robot, limits=replace(robot.limits, margin=0.05))
    platform = Platform.join([("a", robot, pin.SE3.Identity(), ready_q("panda")),
                              ("b", kept, placement((0.6, 0.0, 0.0), (0.0, 0.0, 0.0)), ready_q("panda"))])
    assert platform.limits.margin == 0.05


def test_platform_scene_matches_model(mixed):
    model = build_scene(mixed, visuals=False)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(4)
    data.qpos[:], data.qvel[:] = mixed.q0 + 0.2 * rng.standard_normal(13), rng.standard_normal(13)
    mujoco.mj_forward(model, data)
    mass = np.zeros((13, 13))
    mujoco.mj_fullM(model, data, mass)
    pdata = mixed.model.createData()
    pin.computeAllTerms(mixed.model, pdata, data.qpos.copy(), data.qvel.copy())
    pin.updateFramePlacements(mixed.model, pdata)
    np.testing.assert_allclose(mass, pdata.M, atol=1e-12)
    np.testing.assert_allclose(data.qfrc_bias, pdata.nle, atol=1e-12)
    assert [model.actuator(i).name for i in range(model.nu)] == list(mixed.joint_names)
    for arm in mixed.arms:
        np.testing.assert_allclose(data.site(arm.tip_frame).xpos, pdata.oMf[mixed.frame_id(arm.tip_frame)].translation,
                                   atol=1e-12)
        assert model.body(f"{arm.name}/trocar").mocapid[0] >= 0


def test_three_arm_rcm_exact_in_mujoco():
    """Perfect model, closed form, 2 s of the three-arm run: each simulated shaft passes its trocar.

    Measured from MuJoCo's sites (not the controller's rows): lateral trocar-to-shaft distance. What
    is left is the 1 kHz zero-order hold (the static endoscope is exact to round-off)."""
    scenario = PlatformScenario(clearance=False, duration=8.0)
    arrays, metrics, _ = simulate_platform(scenario, ClosedForm(), progress=False, steps=2000)
    assert metrics["endoscope/sim_trocar_to_shaft_max_m"] < 1e-12
    for arm in (LEFT, RIGHT):
        assert metrics[f"{arm}/sim_trocar_to_shaft_max_m"] < 2e-6
        assert metrics[f"{arm}/tip_error_max_abs_m"] < 2e-5
    # without the clearance the references make the shafts meet (at t = 2 s)
    assert metrics["shaft_distance_min_m"] < 1e-4
    assert {"error:rcm_left", "error:tip_right", "sim_lateral:endoscope"} <= set(arrays)


def test_compiled_closed_form_on_the_platform_equals_numpy():
    """The compiled closed form traces the three-arm stack: same torques as the numpy closed form."""
    scenario = PlatformScenario(clearance=False, duration=8.0)
    runs = [simulate_platform(scenario, backend, progress=False, steps=200)[0] for backend in
            (ClosedForm(), CompiledClosedForm(jit=False))]
    np.testing.assert_allclose(runs[1]["tau"], runs[0]["tau"], atol=1e-9)


@pytest.mark.parametrize("name", ["ur5", "xarm7"])
def test_six_and_seven_joint_arms_hold_the_rcm_in_mujoco(name):
    """The spiral on a 6-joint (UR5) and a 7-joint (xarm7) arm, perfect model: the safety layer takes
    the arm's own limits (no shape stop) and the simulated shaft stays on the trocar. What is left
    is the 1 kHz zero-order hold on this fast (4 s) spiral: measured 1.9 µm (UR5), 2.4 µm (xarm7), tip 64 µm;
    it halves with dt."""
    scenario = SpiralScenario(robot_name=name, duration=4.0)
    controller, simulation = scenario.build(ClosedForm())
    steps = 1500
    log = RunLog()
    lateral = []

    class Watched(SimulatedRobot):
        def write(self, command):
            super().write(command)
            p_r, p_t = simulation.data.site_xpos[simulation.ref_site], simulation.data.site_xpos[simulation.tip_site]
            axis = (p_t - p_r) / np.linalg.norm(p_t - p_r)
            d = simulation.trocar(0.0)[0] - p_r
            lateral.append(np.linalg.norm(d - (axis @ d) * axis))

    run_loop(controller, Watched(simulation), steps, log, progress=False)
    assert controller.robot.n == len(ready_q(name))
    assert max(lateral) < 5e-6
    assert np.abs(log.tip_error).max() < 1e-4


def test_every_catalog_arm_starts_tool_down_inside_its_limits():
    for name in ARMS:
        robot = load_arm(name)
        q = ready_q(name)
        assert robot.n >= 6 and np.all(q > robot.limits.q_min) and np.all(q < robot.limits.q_max), name
        terms = ModelTerms(robot)
        ref = terms.require(robot.ref_frame)
        terms.update(q, np.zeros(robot.n), 0.0)
        np.testing.assert_allclose(terms.frame(ref).rotation[:, 2], [0.0, 0.0, -1.0], atol=5e-3, err_msg=name)


def test_six_joint_null_space_is_the_shaft_roll():
    """UR5: RCM (2 rows) + tip (3 rows) leave one joint direction free, and it turns the tool about
    its own shaft (its reference and tip points do not move): all the posture can act on."""
    scenario = SpiralScenario(robot_name="ur5")
    robot = scenario.robot()
    stack = scenario.stack(robot)
    terms = ModelTerms(robot)
    stack.bind(terms)
    terms.update(scenario.q0, np.zeros(robot.n), 0.0)
    problem = stack.evaluate(terms)
    jac, _ = problem.stacked()
    _, sv, vt = np.linalg.svd(jac)
    assert jac.shape == (5, 6) and sv[-1] > 1e-3
    free = vt[-1]
    ref, tip = terms.frame(terms.require(robot.ref_frame)), terms.frame(terms.require(robot.tip_frame))
    np.testing.assert_allclose(ref.jacobian[:3] @ free, 0.0, atol=1e-9)
    np.testing.assert_allclose(tip.jacobian[:3] @ free, 0.0, atol=1e-9)
    omega = ref.jacobian[3:] @ free
    np.testing.assert_allclose(np.cross(omega, ref.rotation[:, 2]), 0.0, atol=1e-9)
    assert np.linalg.norm(omega) > 0.5


def test_arm_from_a_urdf_path_and_the_per_task_log():
    """An arm given by URDF path and flange equals the catalog arm; the run log keeps every task's
    error and every bound's value under its name."""
    from rcmqp.model.catalog import robots_dir

    by_path, _ = ArmSpec("p", robots_dir() / ARMS["panda"].urdf, flange="panda_link8", limits="fr3").build()
    np.testing.assert_array_equal(by_path.limits.tau_max, load_arm("panda").limits.tau_max)
    scenario = PlatformScenario(clearance=True)
    platform = scenario.platform()
    stack = scenario.stack(platform)
    controller = Controller(platform, stack, make_backend("qp", solver="proxsuite", robot=platform))  # a bound task
    controller.reset(platform.q0)
    controller.step(platform.q0, np.zeros(platform.n), 0.0)
    log = RunLog()
    log.record(1, controller, np.zeros(platform.n), 0.0, None)
    assert set(log.task_errors) == {f"{kind}_{arm}" for kind in ("rcm", "tip") for arm in ("endoscope", LEFT, RIGHT)}
    distance = stack.task("clearance").distance(controller.terms)
    assert log.bound_values["clearance"][1, 0] == distance and distance > scenario.d_min
    assert np.isnan(log.bound_values["clearance"][0, 0])


def test_approach_formula_is_the_sin2_bump_held_at_the_end():
    """p = start + (target − start)·sin²(πct/T) with its two derivatives, held from T on, on floats and arrays."""
    from rcmqp.app.demand import _sample
    from rcmqp.app.platform import Approach

    start, target, T, c = np.array([0.1, 0.2, 0.3]), np.array([0.15, 0.1, 0.25]), 2.0, 2.0
    approach = Approach(start, target, T, c)
    t = np.array([0.0, 0.3, 1.0, 1.999, 2.0, 3.0])
    w, d = np.pi * c / T, target - start
    x = w * np.minimum(t, T)[:, None]
    expected = np.hstack([start + np.sin(x) ** 2 * d, w * np.sin(2 * x) * d, 2 * w * w * np.cos(2 * x) * d])
    np.testing.assert_allclose(np.array([np.concatenate(approach(s)) for s in t]), expected, rtol=0, atol=1e-14)
    np.testing.assert_allclose(_sample(approach, t), expected, rtol=0, atol=1e-14)


def test_a_platform_run_that_stops_exits_3_and_keeps_what_it_logged(tmp_path, capsys):
    """At 1 s the instruments' approach is too fast: warned before, stopped by the RCM monitor, and the log up to
    the stop, its metrics, plots and the summary naming the stop are written."""
    import json

    from rcmqp.cli.main import main

    out = tmp_path / "platform"
    assert main(["run", "platform", "--duration", "1", "--no-compare", "--out", str(out), "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert "rcmqp: warning: at the start pose" in err and "safety stop in without_clearance at step" in err
    metrics = json.loads((out / "without_clearance" / "metrics.json").read_text(), parse_constant=pytest.fail)
    assert metrics["alpha"] is None  # strict JSON: the platform's arms have no one α
    assert metrics["stop_reason"].startswith("RCM residual") and metrics["stop_step"] > 0
    assert metrics["reference_demand"]["rate_limited_steps"] > 0
    log = np.load(out / "without_clearance" / "log.npz")
    assert len(log["t"]) == metrics["stop_step"] + 1 == len(log["sim_lateral:left"])
    for name in ("left.png", "right.png", "endoscope.png", "shaft_distance.png"):
        assert (out / "without_clearance" / name).stat().st_size > 0
    summary = (out / "summary.md").read_text()
    assert "- without_clearance: warning: at the start pose" in summary
    assert f"without_clearance: safety stop at step {metrics['stop_step']}: RCM residual" in summary
    assert json.loads((out / "summary.json").read_text())["without_clearance"]["stop_step"] == metrics["stop_step"]


@pytest.mark.parametrize("error", [None, InvalidInputError("the arm broke")])
def test_a_platform_run_that_ctrl_c_or_an_error_ends_keeps_what_ran(tmp_path, monkeypatch, capsys, error):
    """As in the other experiments: Ctrl-C (exit 130) or an error (noted, exit 2) in the middle of the run writes its
    log and metrics up to it, the stop naming it."""
    import json

    from rcmqp.cli.main import main
    from tests.test_cli import _ctrl_c_at_step

    _ctrl_c_at_step(monkeypatch, 200, error)
    argv = ["run", "platform", "--no-compare", "--out", str(tmp_path), "--no-progress"]  # 20 s: no stop by step 200
    assert main(argv) == (130 if error is None else 2)
    metrics = json.loads((tmp_path / "without_clearance" / "metrics.json").read_text())
    reason = "interrupted (Ctrl-C)" if error is None else "InvalidInputError: the arm broke"
    assert (metrics["steps"], metrics["stop_reason"]) == (199, reason) and "run" in metrics
    log = np.load(tmp_path / "without_clearance" / "log.npz")
    assert len(log["t"]) == len(log["sim_lateral:left"]) == 199
    assert (tmp_path / "without_clearance" / "left.png").is_file()
    assert (tmp_path / "summary.md").is_file() == (error is not None)
