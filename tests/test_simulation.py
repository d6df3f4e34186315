"""The MuJoCo scene equals the pinocchio model; tissue and trocar motion act as specified."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.trajectory import FixedPoint, SinusoidalPoint
from rcmqp.exceptions import SimulationUnstableError
from rcmqp.sim.simulation import Simulation
from rcmqp.sim.tissue import Tissue, TissueForce
from tests.conftest import random_state, tool_points


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_mujoco_dynamics_equal_pinocchio(robot, seed):
    """Same inertia matrix and same forward dynamics (commands exclude gravity in the simulator)."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng)
    sim = Simulation(robot, FixedPoint(np.zeros(3)))
    sim.reset(q, dq)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(sim.model, sim.data, M)
    data = robot.model.createData()
    np.testing.assert_allclose(M, pin.crba(robot.model, data, q), atol=1e-12)
    command = rng.standard_normal(7)
    sim.step(command)
    g = pin.computeGeneralizedGravity(robot.model, data, q)
    np.testing.assert_allclose(sim.qacc, pin.aba(robot.model, data, q, dq, command + g), rtol=1e-9, atol=1e-9)


def test_tissue_pushes_shaft_towards_trocar(robot):
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, z = tool_points(robot, q)
    lateral = np.cross(z, [0.0, 1.0, 0.0])
    lateral /= np.linalg.norm(lateral)
    trocar = p_t + 0.5 * (p_r - p_t) + 0.01 * lateral
    sim = Simulation(robot, FixedPoint(trocar), Tissue(stiffness=400.0, damping=0.0))
    sim.reset(q)
    sim.step(np.zeros(7))
    np.testing.assert_allclose(sim.tissue.force, 400.0 * 0.01 * lateral, atol=1e-9)
    free = Simulation(robot, FixedPoint(trocar))
    free.reset(q)
    free.step(np.zeros(7))
    assert np.linalg.norm(free.tissue.force) == 0.0
    assert not np.allclose(sim.qacc, free.qacc)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), where=st.sampled_from([-0.2, 0.3, 0.8, 1.3]))
def test_tissue_force_equals_the_spring_damper_computed_with_pinocchio(robot, seed, where):
    """The force and its generalized force equal f = −(I − z zᵀ)(k (p − p_c) + c (v − v_c)) at the
    shaft point p nearest to the trocar p_c (clamped to the shaft) and Jᵀ f, with the point's
    position, velocity v and jacobian J from pinocchio (the trocar is placed before the shaft's
    start, on it and past its end: ``where`` is its position along the shaft in tool lengths)."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng, speed=0.1)  # the damping (≲ 2 N) cannot cancel the spring (≈ 4.3 N)
    tissue = Tissue(stiffness=400.0, damping=7.0)
    length = robot.tool.length
    data = robot.model.createData()
    ref = robot.model.getFrameId(robot.ref_frame)
    pin.framesForwardKinematics(robot.model, data, q)
    p_r, rotation = data.oMf[ref].translation.copy(), data.oMf[ref].rotation.copy()
    z = rotation[:, 2]
    p_c = p_r + where * length * z + 0.01 * rotation[:, 0] - 0.004 * rotation[:, 1]
    v_c = rng.standard_normal(3) * 0.05
    along = min(max(where * length, 0.0), length)
    point = p_r + along * z
    frame_jacobian = pin.computeFrameJacobian(robot.model, data, q, ref, pin.LOCAL_WORLD_ALIGNED)
    arm = along * z  # from the frame origin to the point
    jacobian = frame_jacobian[:3] - np.cross(arm, frame_jacobian[3:].T).T  # v + ω × arm
    lateral = np.eye(3) - np.outer(z, z)
    expected = -lateral @ (tissue.stiffness * (point - p_c) + tissue.damping * (jacobian @ dq - v_c))

    sim = Simulation(robot, FixedPoint(p_c), tissue)
    sim.reset(q, dq)
    sim.data.qfrc_applied[:] = 0.0
    mujoco.mj_step1(sim.model, sim.data)
    sim.tissue.apply(p_c, v_c)
    np.testing.assert_allclose(sim.tissue.force, expected, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sim.data.qfrc_applied, jacobian.T @ expected, rtol=1e-9, atol=1e-10)
    assert np.linalg.norm(expected) > 1.0  # the spring acts


def test_tissue_between_mj_step1_and_mj_step2_equals_a_force_applied_before_mj_step(robot):
    """The tissue force is computed from the kinematics mj_step1 leaves and applied in the same
    step: the same trajectory as computing the kinematics first and then calling mj_step."""
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, z = tool_points(robot, q)
    trocar = p_t + 0.5 * (p_r - p_t) + 0.01 * np.cross(z, [0.0, 1.0, 0.0])
    sim = Simulation(robot, FixedPoint(trocar), Tissue(stiffness=400.0, damping=5.0))
    sim.reset(q)
    model, data = sim.model, mujoco.MjData(sim.model)
    data.qpos[:] = q
    force = TissueForce(model, data, Tissue(stiffness=400.0, damping=5.0), sim.tissue.body, sim.ref_site,
                        robot.tool.length)
    command = np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.05, 0.0])
    for _ in range(50):
        sim.step(command)
        data.ctrl[:] = command
        data.qfrc_applied[:] = 0.0
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        force.apply(trocar, np.zeros(3))
        mujoco.mj_step(model, data)
    assert np.linalg.norm(sim.tissue.force) > 0.1  # the tissue acts
    np.testing.assert_array_equal(sim.data.qpos, data.qpos)
    np.testing.assert_array_equal(sim.data.qvel, data.qvel)


def test_trocar_body_follows_its_trajectory(robot):
    motion = SinusoidalPoint(np.array([0.3, 0.0, 0.3]), amplitude=0.04, frequency=0.2)
    sim = Simulation(robot, motion)
    sim.reset(np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5]))
    for _ in range(1250):
        sim.step(np.zeros(7))
    body = sim.model.body("trocar").id
    mujoco.mj_forward(sim.model, sim.data)
    # the trocar is placed at the start of each step: after 1250 steps it sits at t = 1.249 s
    np.testing.assert_allclose(sim.data.xpos[body], motion(1.249)[0], atol=1e-12)


@pytest.mark.parametrize("with_forces", [False, True])
def test_an_unstable_simulation_stops_with_the_step_instead_of_resetting(robot, with_forces):
    """A state MuJoCo finds non-finite raises at the step it happened, before anything reads the
    state MuJoCo reset itself to (q = 0)."""
    q0 = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.8])
    blow_up_at = 7  # steps before the push turns NaN

    def push(model, data, t):
        if t >= (blow_up_at - 0.5) * 1e-3:
            data.qfrc_applied[3] = np.nan

    sim = Simulation(robot, FixedPoint([0.4, 0.0, 0.3]), external=[push] if with_forces else None)
    sim.reset(q0)
    for _ in range(blow_up_at):
        sim.step(np.zeros(robot.n))
    if not with_forces:
        sim.data.qvel[2] = np.inf  # a state gone bad by other means (e.g. a huge tissue stiffness)
    with pytest.raises(SimulationUnstableError, match=f"simulation unstable at step {blow_up_at}") as err:
        sim.step(np.zeros(robot.n))
    assert err.value.step == blow_up_at
    assert ("qacc" if with_forces else "qvel") in err.value.reason
    sim.reset(q0)  # a reset starts afresh: the warning counters are cleared
    sim.step(np.zeros(robot.n))


def test_an_unstable_simulation_ends_the_loop_with_its_reason_and_keeps_the_log(tmp_path):
    """In the closed loop: a safety stop naming the step (not a residual of the state MuJoCo reset to),
    the log kept up to it."""
    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.runtime.log import RunLog
    from rcmqp.runtime.loop import SimulatedRobot, run_loop
    from rcmqp.runtime.safety import SafetyStop
    from rcmqp.solvers import ClosedForm

    scenario = SpiralScenario(duration=1.0)
    controller, simulation = scenario.build(ClosedForm())

    def blow_up(model, data, t):
        if t >= 0.1995:
            data.qfrc_applied[1] = np.inf

    simulation.external.append(blow_up)
    log = RunLog()
    with pytest.raises(SafetyStop, match=r"simulation unstable at step 200") as stop:
        run_loop(controller, SimulatedRobot(simulation), scenario.steps, log, progress=False,
                 log_path=tmp_path / "log.npz")
    assert stop.value.step == 200
    arrays = np.load(tmp_path / "log.npz")
    assert len(arrays["t"]) >= 200 and np.all(np.isfinite(arrays["q"][:200]))
