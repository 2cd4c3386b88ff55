"""Robots defined by a URDF: the SO-101, and a user's URDF with package:// meshes."""

from __future__ import annotations

import asyncio
import struct
import time
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from armd.backends.model import compile_model
from armd.backends.sim import SimBackend
from armd.errors import RequestError
from armd.kinematics import IkSolver, IkTarget, Kinematics
from armd.robot import REPO_ROBOTS, load_robot
from tests.conftest import start_daemon

SO101 = load_robot("so101")
KIN = Kinematics(SO101)


def test_so101_limits_come_from_its_urdf() -> None:
    assert SO101.joint_names == ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex",
                                 "wrist_roll", "gripper")
    np.testing.assert_allclose(SO101.lower, [-1.91986, -1.74533, -1.69, -1.65806, -2.74385,
                                             -0.1745])
    np.testing.assert_allclose(SO101.upper, [1.91986, 1.74533, 1.69, 1.65806, 2.84121, 1.7453])


def test_mujoco_compiles_the_urdf_with_servos_and_agrees_with_pinocchio() -> None:
    model = compile_model(SO101)
    assert model.nu == SO101.dof  # one position actuator per joint, added by armd
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
    rng = np.random.default_rng(8)
    for _ in range(200):
        q = rng.uniform(SO101.lower, SO101.upper)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pose = KIN.fk(q)
        np.testing.assert_allclose(data.site_xpos[site], pose.p, atol=1e-9)
        rotation = pin.Quaternion(pose.quat_xyzw).matrix()
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), rotation, atol=1e-9)


def test_the_gripper_does_not_move_the_tool_frame() -> None:
    q = np.array(SO101.home)
    jacobian = KIN.jacobian(q, KIN.tool_id)
    np.testing.assert_array_equal(jacobian[:, SO101.joint_names.index("gripper")], 0.0)


def test_so101_five_d_ik_reaches_position_and_tool_axis() -> None:
    solver = IkSolver(Kinematics(SO101))
    rng = np.random.default_rng(21)
    solved = 0
    for _ in range(100):
        goal = rng.uniform(SO101.lower, SO101.upper)
        p, rotation = KIN.placement(goal, KIN.tool_id)
        seed = rng.uniform(SO101.lower, SO101.upper)
        result = solver.solve(IkTarget(p, rotation, "axis"), seed)
        assert result.q[5] == seed[5]  # IK never moves the gripper, even when it restarts
        if not result.success:
            continue
        solved += 1
        p_out, r_out = KIN.placement(result.q, KIN.tool_id)
        assert np.linalg.norm(p_out - p) <= 1e-5
        assert np.arccos(np.clip(r_out[:, 2] @ rotation[:, 2], -1, 1)) <= 1e-4
    assert solved >= 97


def test_so101_servos_hold_it_in_the_simulation() -> None:
    async def run() -> np.ndarray:
        sim = SimBackend(SO101)
        await sim.connect()
        for k in range(500):
            state = await sim.read(0.004 * k)
        return state.q

    q = asyncio.run(run())
    assert np.max(np.abs(q - np.array(SO101.home))) < SO101.goal_tolerance


def binary_stl(triangles: list[tuple[tuple[float, float, float], ...]]) -> bytes:
    """A binary STL (what MuJoCo reads) of the given triangles [m]."""
    data = b"armd test mesh".ljust(80, b" ") + struct.pack("<I", len(triangles))
    for triangle in triangles:
        data += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v) for v in triangle)
        data += b"\0\0"
    return data


TETRAHEDRON = binary_stl([
    ((0, 0, 0), (0, 0.01, 0), (0.01, 0, 0)), ((0, 0, 0), (0, 0, 0.01), (0, 0.01, 0)),
    ((0, 0, 0), (0.01, 0, 0), (0, 0, 0.01)), ((0.01, 0, 0), (0, 0.01, 0), (0, 0, 0.01)),
])


def test_a_users_urdf_with_package_meshes_works_as_it_comes(tmp_path: Path) -> None:
    # a ROS-style package holding the URDF and a mesh it names as package://
    package = tmp_path / "ws" / "my_arm_description"
    (package / "meshes").mkdir(parents=True)
    (package / "meshes" / "tip.stl").write_bytes(TETRAHEDRON)
    urdf = (REPO_ROBOTS / "so101" / "so101.urdf").read_text().replace(
        '<link name="gripper_frame_link"/>',
        '<link name="gripper_frame_link"><visual><geometry>'
        '<mesh filename="package://my_arm_description/meshes/tip.stl"/></geometry></visual>'
        '</link>')
    (package / "arm.urdf").write_text(urdf)
    # robot.toml elsewhere, pointing at the URDF where it lies: nothing copied
    config = tmp_path / "config"
    config.mkdir()
    toml = (REPO_ROBOTS / "so101" / "robot.toml").read_text()
    toml = toml.replace('model = "so101.urdf"',
                        'model = "../ws/my_arm_description/arm.urdf"\npackage_dirs = ["../ws"]')
    (config / "robot.toml").write_text(toml)
    robot = load_robot(str(config / "robot.toml"))
    model = compile_model(robot)
    assert model.nmesh == 1 and model.nu == robot.dof
    np.testing.assert_allclose(Kinematics(robot).fk(np.array(robot.home)).p,
                               KIN.fk(np.array(SO101.home)).p, atol=1e-12)


def test_so101_daemon_takes_pose_and_linear_goals() -> None:
    daemon = start_daemon("--robot", "so101", name="so101")
    try:
        with daemon.arm(timeout=10) as arm:
            assert arm.info()["robot"] == "so101"
            start = KIN.fk(arm.state().q_cmd)
            goal_p = start.p + np.array([0.03, 0.0, -0.02])  # in the arm's vertical plane
            gripper_before = arm.state().q_cmd[5]
            assert arm.move_pose(goal_p, start.quat_xyzw, mode="axis").status == "succeeded"
            assert arm.state().q_cmd[5] == gripper_before  # a pose goal leaves the gripper
            reached = KIN.fk(arm.state().q_cmd)
            assert np.linalg.norm(reached.p - goal_p) < 1e-5
            axis_error = np.arccos(np.clip(
                pin.Quaternion(reached.quat_xyzw).matrix()[:, 2]
                @ pin.Quaternion(start.quat_xyzw).matrix()[:, 2], -1, 1))
            assert axis_error < 1e-4
            arm_q = arm.state().q_cmd[:5].copy()
            assert arm.gripper("open").status == "succeeded"
            state = arm.state()
            assert abs(state.q[5] - SO101.gripper.open) < SO101.goal_tolerance  # type: ignore[union-attr]
            np.testing.assert_array_equal(state.q_cmd[:5], arm_q)  # the arm did not move
            with pytest.raises(RequestError, match=r"outside the limits of the gripper"):
                arm.gripper(2.5)
            line = arm.move_linear([0.0, 0.0, 0.03], relative=True, mode="position")
            assert line.status == "succeeded"
            np.testing.assert_allclose(KIN.fk(arm.state().q_cmd).p, goal_p + np.array([0, 0, 0.03]),
                                       atol=1e-4)
            # (+0.3 rad on every joint would put the gripper into the table: refused)
            away = np.array([0.3, -0.3, 0.3, 0.3, 0.3, 0.3])
            moving = arm.move_joints(np.array(SO101.home) + away, speed=0.3, wait=False)
            time.sleep(0.2)
            assert arm.gripper("close").status == "succeeded"  # while the arm moves
            assert arm.state().mode == "moving"  # and the arm's goal went on
            assert moving.wait(timeout=20) == "succeeded"
            assert arm.state().gripper_goal["status"] == "succeeded"  # type: ignore[index]
    finally:
        assert daemon.stop()[0] == 0


def collada(unit_meter: float, size: float) -> str:
    """A COLLADA 1.4.1 document of one tetrahedron with edges ``size`` file units long."""
    s = size
    points = f"0 0 0 {s} 0 0 0 {s} 0 0 0 {s}"
    return f"""<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit name="test" meter="{unit_meter}"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries><geometry id="tet" name="tet"><mesh>
    <source id="tet-pos"><float_array id="tet-pos-array" count="12">{points}</float_array>
      <technique_common><accessor source="#tet-pos-array" count="4" stride="3">
        <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
      </accessor></technique_common></source>
    <vertices id="tet-vtx"><input semantic="POSITION" source="#tet-pos"/></vertices>
    <triangles count="4"><input semantic="VERTEX" source="#tet-vtx" offset="0"/>
      <p>0 2 1 0 1 3 0 3 2 1 2 3</p></triangles>
  </mesh></geometry></library_geometries>
  <library_visual_scenes><visual_scene id="scene"><node id="tet-node">
    <instance_geometry url="#tet"/></node></visual_scene></library_visual_scenes>
  <scene><instance_visual_scene url="#scene"/></scene>
</COLLADA>
"""


def urdf_robot_with_meshes(tmp_path: Path, dae: str) -> Path:
    """so101 with a ``.dae`` visual and an STL collision mesh on its tool link, as ROS has them."""
    meshes = tmp_path / "my_arm_description" / "meshes"
    (meshes / "visual").mkdir(parents=True)
    (meshes / "collision").mkdir()
    (meshes / "visual" / "tip.dae").write_text(dae)
    (meshes / "collision" / "tip.stl").write_bytes(TETRAHEDRON)
    urdf = (REPO_ROBOTS / "so101" / "so101.urdf").read_text().replace(
        '<link name="gripper_frame_link"/>',
        '<link name="gripper_frame_link">'
        '<visual><geometry><mesh filename="package://my_arm_description/meshes/visual/tip.dae"/>'
        '</geometry></visual>'
        '<collision><geometry>'
        '<mesh filename="package://my_arm_description/meshes/collision/tip.stl"/>'
        '</geometry></collision></link>')
    (tmp_path / "my_arm_description" / "arm.urdf").write_text(urdf)
    toml = (REPO_ROBOTS / "so101" / "robot.toml").read_text().replace(
        'model = "so101.urdf"', 'model = "my_arm_description/arm.urdf"\npackage_dirs = ["."]')
    (tmp_path / "robot.toml").write_text(toml)
    return tmp_path / "robot.toml"


def test_collada_visual_meshes_are_converted_in_metres(tmp_path: Path) -> None:
    # 10 mm edges in a file whose unit is the millimetre: 0.01 m in the model
    robot = load_robot(str(urdf_robot_with_meshes(tmp_path, collada(0.001, 10.0))))
    sim = SimBackend(robot)  # what `armd --backend sim` builds
    model = sim.model
    assert model.nmesh == 2 and model.nu == robot.dof
    visual = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, "tip")
    assert visual >= 0 and model.mesh_vertnum[visual] == 4
    start = model.mesh_vertadr[visual]
    vertices = model.mesh_vert[start:start + 4]
    # MuJoCo moves a mesh to its inertia frame: compare the edge lengths, which stay
    edges = sorted(np.linalg.norm(a - b) for i, a in enumerate(vertices) for b in vertices[i + 1:])
    np.testing.assert_allclose(edges, [0.01] * 3 + [0.01 * np.sqrt(2)] * 3, rtol=1e-5)


def test_an_unreadable_collada_mesh_falls_back_to_the_collision_mesh(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    robot = load_robot(str(urdf_robot_with_meshes(tmp_path, "<COLLADA>broken")))
    with caplog.at_level("WARNING"):
        model = SimBackend(robot).model
    assert model.nmesh == 1  # the collision STL
    lines = [r.getMessage() for r in caplog.records if "COLLADA" in r.getMessage()]
    assert len(lines) == 1 and "tip.dae" in lines[0] and "collision meshes" in lines[0]
