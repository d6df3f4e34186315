"""The drawn scene: meshes on every link, visual-only geometry, dynamics unchanged by drawing."""

from __future__ import annotations

import mujoco
import numpy as np

from rcmqp.app.experiments import FR3_JOINTS
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.model.description import link_visuals
from rcmqp.sim import meshes
from rcmqp.sim.meshes import mesh_parts
from rcmqp.sim.scene import REFERENCE_PATH, VISUAL_GROUP, add_environment, add_trocar, arm_spec, build_scene, world_spec
from rcmqp.sim.viewer import DrawnMirror


def test_scene_draws_every_link_shaft_trocar_and_path(robot):
    scenario = SpiralScenario(duration=1.0)
    model = build_scene(robot, reference=scenario.reference_points(robot))
    mesh_bodies = {model.body(int(model.geom_bodyid[g])).name for g in range(model.ngeom)
                   if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH}
    assert mesh_bodies == {f"panda_link{i}" for i in range(8)}
    names = [model.geom(g).name for g in range(model.ngeom)]
    assert sum(name.startswith(REFERENCE_PATH) for name in names) > 100
    tool = model.body("tool").id
    assert any(model.geom_bodyid[g] == tool and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
               for g in range(model.ngeom))
    assert np.count_nonzero(model.geom_bodyid == model.body("trocar").id) == 2
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
    assert np.all(model.geom_group == VISUAL_GROUP)
    assert build_scene(robot, visuals=False).ngeom == 0


def test_visuals_leave_inertia_and_trajectory_unchanged(robot):
    """Closed loop with friction, armature, tissue and a moving trocar on the bare simulated model;
    the drawn scene (what the viewer mirrors), stepped with the same commands and applied forces,
    gives the same mass matrix and the same trajectory, to round-off."""
    scenario = SpiralScenario(duration=0.3, realism=FR3_JOINTS, tissue_stiffness=300.0, tissue_damping=5.0,
                              trocar_amplitude=0.01, trocar_offset=0.002)
    controller, sim = scenario.build()
    drawn = sim.drawn_model()
    assert sim.model.ngeom == 0 and drawn.ngeom > 100
    data = mujoco.MjData(drawn)
    data.qpos[:] = sim.data.qpos
    mujoco.mj_forward(drawn, data)
    q_bare, q_drawn, m_bare, m_drawn = [], [], [], []
    for _ in range(scenario.steps):
        q, dq, t = sim.state()
        sim.step(controller.command(q, dq, t))
        data.ctrl[:] = sim.data.ctrl
        data.qfrc_applied[:] = sim.data.qfrc_applied  # the tissue force of this step
        mujoco.mj_step(drawn, data)
        for model, d, qs, masses in ((sim.model, sim.data, q_bare, m_bare), (drawn, data, q_drawn, m_drawn)):
            qs.append(d.qpos.copy())
            M = np.zeros((robot.n, robot.n))
            mujoco.mj_fullM(model, d, M)
            masses.append(M)
    q_bare = np.array(q_bare)
    assert np.ptp(q_bare[:, 0]) > 1e-4  # the arm moved
    assert np.linalg.norm(sim.tissue.force) > 0  # the tissue acted
    np.testing.assert_allclose(np.array(m_drawn), np.array(m_bare), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.array(q_drawn), q_bare, rtol=0, atol=1e-14)


def test_viewer_mirror_shows_the_simulated_state(robot):
    """The viewer draws a mirror of the bare simulated model: after a copy, the tool sites and the
    moving trocar body sit where the simulation has them."""
    scenario = SpiralScenario(duration=0.2, trocar_amplitude=0.01)
    controller, sim = scenario.build()
    mirror = DrawnMirror(sim)
    for _ in range(scenario.steps):
        q, dq, t = sim.state()
        sim.step(controller.command(q, dq, t))
    mujoco.mj_forward(sim.model, sim.data)
    before = mirror.data.site_xpos.copy()
    mirror.update()
    assert not np.allclose(before, sim.data.site_xpos)  # the arm moved since the mirror was made
    tip, trocar = mirror.model.site("tool_tip").id, mirror.model.body("trocar").id
    np.testing.assert_array_equal(mirror.data.site_xpos[tip], sim.data.site_xpos[sim.tip_site])
    np.testing.assert_array_equal(mirror.data.xpos[trocar], sim.data.xpos[sim.model.body("trocar").id])
    assert mirror.data.time == sim.data.time


def test_link_visuals_resolve_package_relative_and_missing_meshes(tmp_path):
    (tmp_path / "pkg" / "meshes").mkdir(parents=True)
    (tmp_path / "pkg" / "urdf").mkdir()
    (tmp_path / "pkg" / "meshes" / "a.stl").write_bytes(b"solid")
    (tmp_path / "pkg" / "urdf" / "b.obj").write_text("v 0 0 0")
    urdf = """<robot name="r"><material name="red"><color rgba="1 0 0 1"/></material>
      <link name="l0"><visual><origin xyz="0 0 0.1" rpy="0 0 1.5"/>
        <geometry><mesh filename="package://pkg/meshes/a.stl" scale="2 2 2"/></geometry>
        <material name="red"/></visual></link>
      <link name="l1"><visual><geometry><mesh filename="b.obj"/></geometry></visual>
        <visual><geometry><mesh filename="package://other/missing.stl"/></geometry></visual></link>
      <link name="l2"><visual><geometry><mesh filename="b.obj"/></geometry></visual></link></robot>"""
    visuals = link_visuals(urdf, {"l0", "l1"}, tmp_path / "pkg" / "urdf")
    assert [(v.link, v.mesh.name) for v in visuals] == [("l0", "a.stl"), ("l1", "b.obj")]
    assert visuals[0].xyz == (0.0, 0.0, 0.1) and visuals[0].rpy == (0.0, 0.0, 1.5)
    assert visuals[0].scale == (2.0, 2.0, 2.0) and visuals[0].rgba == (1.0, 0.0, 0.0, 1.0)
    assert visuals[1].rgba is None
    assert link_visuals(urdf, {"l0"}, None) == ()


def test_collada_mesh_converted_once_into_coloured_stl_parts(robot, tmp_path, monkeypatch):
    monkeypatch.setenv("RCMQP_CACHE_DIR", str(tmp_path))
    dae = next(v.mesh for v in robot.visuals if v.link == "panda_link3")
    parts = mesh_parts(dae)
    assert len(parts) == 2 and {p.rgba[0] for p in parts} == {1.0, 64 / 255}
    spec = mujoco.MjSpec()
    for k, part in enumerate(parts):
        spec.add_mesh(name=f"m{k}", file=str(part.path)).inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    model = spec.compile()
    assert model.nmesh == 2 and model.mesh_vertnum.sum() > 1000

    def fail(*_):
        raise AssertionError("converted again")

    monkeypatch.setattr(meshes, "_convert", fail)
    assert mesh_parts(dae) == parts


def test_two_attached_arms_each_have_the_single_arm_inertia(robot):
    """The building blocks for several arms: each arm's block of the mass matrix is the one-arm
    scene's, and the arms are not coupled."""
    spec = world_spec()
    add_environment(spec, pedestals=[(0.0, 0.0), (0.0, 0.8)])
    for i, y in enumerate((0.0, 0.8)):
        spec.attach(arm_spec(robot), prefix=f"arm{i}_", frame=spec.worldbody.add_frame(pos=[0.0, y, 0.0]))
        add_trocar(spec, f"arm{i}_trocar")
    model = spec.compile()
    assert model.nu == 14 and model.actuator(7).name == "arm1_panda_joint1" and model.site("arm1_tool_tip").id >= 0
    single = build_scene(robot)
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.1, 1.5, 0.3])
    data, data1 = mujoco.MjData(model), mujoco.MjData(single)
    data.qpos[:] = np.concatenate([q, q + 0.1])
    data1.qpos[:] = q + 0.1
    mujoco.mj_forward(model, data)
    mujoco.mj_forward(single, data1)
    M, M1 = np.zeros((14, 14)), np.zeros((7, 7))
    mujoco.mj_fullM(model, data, M)
    mujoco.mj_fullM(single, data1, M1)
    np.testing.assert_allclose(M[7:, 7:], M1, rtol=0, atol=1e-14)
    assert np.all(M[:7, 7:] == 0)
