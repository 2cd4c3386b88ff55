"""The collision model: shapes where the simulator has them, pairs left out for a reason, contacts.

Distances are checked against Coal called directly on the shapes placed by
MuJoCo's own kinematics, not through the model's Pinocchio placement.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import coal
import mujoco
import numpy as np
import pinocchio as pin
import pytest

from armd.backends.model import compile_model
from armd.collision.model import FLOOR, CollisionModel
from armd.collision.pairs import CACHE_NAME, collision_model, excluded_pairs
from armd.errors import ConfigError, RequestError
from armd.robot import Robot, load_robot
from tests.conftest import REPO, Recorder, free_port, start_daemon, wait_for_state

ROBOTS = ["desk6", "so101"]


def _mujoco_placements(robot: Robot, model: CollisionModel, q: np.ndarray) -> list[pin.SE3]:
    """Each of the model's robot shapes placed by MuJoCo's kinematics (in the model's order)."""
    mj = compile_model(robot)
    data = mujoco.MjData(mj)
    for name, value in zip(robot.joint_names, q, strict=True):
        data.qpos[mj.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(mj, data)
    placements = []
    for shape in model.shapes:
        if shape.body == FLOOR:
            continue
        body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, shape.body)
        body_pose = pin.SE3(data.xmat[body].reshape(3, 3).copy(), data.xpos[body].copy())
        placements.append(body_pose * shape.placement)
    return placements


@pytest.mark.parametrize("name", ROBOTS)
def test_shapes_ride_where_the_simulator_has_its_geoms(name: str) -> None:
    robot = load_robot(name)
    model = CollisionModel(robot)
    rng = np.random.default_rng(1)
    data = model.kinematics.model.createData()
    geometry_data = pin.GeometryData(model.geometry)
    for _ in range(5):
        q = rng.uniform(robot.lower, robot.upper)
        pin.updateGeometryPlacements(model.kinematics.model, data, model.geometry, geometry_data,
                                     model.kinematics.configuration(q))
        theirs_all = _mujoco_placements(robot, model, q)  # the floor (last) is not MuJoCo's
        for ours, theirs in zip(list(geometry_data.oMg)[:len(theirs_all)], theirs_all,
                                strict=True):
            np.testing.assert_allclose(ours.translation, theirs.translation, atol=1e-9)
            np.testing.assert_allclose(ours.rotation, theirs.rotation, atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_distances_are_coals_on_the_simulators_placements(name: str) -> None:
    robot = load_robot(name)
    model = collision_model(robot)
    rng = np.random.default_rng(2)
    by_name = {shape.name: shape for shape in model.shapes}
    for _ in range(10):
        q = rng.uniform(robot.lower, robot.upper)
        placed = dict(zip((s.name for s in model.shapes if s.body != FLOOR),
                          _mujoco_placements(robot, model, q), strict=True))
        expected = {}
        for pair in model.geometry.collisionPairs:
            a = model.shapes[pair.first]
            b = model.shapes[pair.second]
            result = coal.DistanceResult()
            coal.distance(by_name[a.name].geometry, _transform(placed.get(a.name)),
                          by_name[b.name].geometry, _transform(placed.get(b.name)),
                          coal.DistanceRequest(), result)
            key = frozenset((a.body, b.body))
            expected[key] = min(result.min_distance, expected.get(key, np.inf))
        ours = model.distances(q)
        assert ours.keys() == expected.keys()
        for key, distance in expected.items():
            assert ours[key] == pytest.approx(distance, abs=1e-5), sorted(key)  # GJK: 1e-6
        nearest = model.nearest(q)
        assert nearest is not None
        assert nearest.distance == pytest.approx(min(expected.values()), abs=1e-5)


def _transform(placement: pin.SE3 | None) -> coal.Transform3s:
    if placement is None:  # the floor: fixed at the origin
        return coal.Transform3s()
    return coal.Transform3s(placement.rotation, placement.translation)


def test_pairs_left_out_are_joined_touching_or_never_near() -> None:
    robot = load_robot("desk6")
    left_out = excluded_pairs(robot, cache=False)
    for a, b in (("link1", "link2"), ("link2", "link3"), ("link5", "link6"), ("world", "link1")):
        assert left_out[frozenset((a, b))] == "adjacent"
    assert left_out[frozenset((FLOOR, "link1"))] == "always"  # the turret stands on the floor
    model = collision_model(robot)
    for pair in (("link2", "link6"), (FLOOR, "link6"), ("world", "link6")):
        assert frozenset(pair) in model.pairs  # the forearm and the tool can hit the base
    assert not set(model.pairs) & set(left_out)


def test_pairs_are_cached_beside_the_robot_and_found_again_when_it_changes(
        tmp_path: Path) -> None:
    folder = tmp_path / "desk6"
    shutil.copytree(REPO / "robots" / "desk6", folder)
    robot = load_robot(str(folder))
    first = excluded_pairs(robot)
    cache = folder / CACHE_NAME
    stored = json.loads(cache.read_text())
    assert stored["robot"] == "desk6" and len(stored["excluded"]) == len(first)
    stored["excluded"] = [["link1", "link3", "never"]]  # the cache, not the sampling, answers
    cache.write_text(json.dumps(stored))
    assert excluded_pairs(robot) == {frozenset(("link1", "link3")): "never"}
    toml = folder / "robot.toml"
    toml.write_text(toml.read_text().replace("floor = 0.02", "floor = 0.03"))
    assert excluded_pairs(load_robot(str(folder))) == first  # a new digest: sampled again


def test_allow_and_check_move_pairs_and_unknown_bodies_are_named(tmp_path: Path) -> None:
    folder = tmp_path / "desk6"
    shutil.copytree(REPO / "robots" / "desk6", folder)
    toml = folder / "robot.toml"
    toml.write_text(toml.read_text() + '\n[collision]\nmargin = 0.02\n'
                    'allow = [["link2", "link6"]]\ncheck = [["link1", "link5"]]\n')
    robot = load_robot(str(folder))
    assert robot.collision.margin == 0.02
    model = collision_model(robot)
    assert frozenset(("link2", "link6")) not in model.pairs
    assert frozenset(("link1", "link5")) in model.pairs  # "never" near, checked all the same
    toml.write_text(toml.read_text().replace('"link5"]]', '"wrist"]]'))
    with pytest.raises(ConfigError, match=r"\[collision\] names bod\(ies\) wrist"):
        excluded_pairs(load_robot(str(folder)))
    toml.write_text(toml.read_text().replace("margin = 0.02", "margin = -1"))
    with pytest.raises(ConfigError, match=r"\[collision\].*margin"):
        load_robot(str(folder))


def test_a_path_into_the_floor_stops_at_the_margin_and_one_out_of_contact_goes_on() -> None:
    robot = load_robot("so101")
    model = collision_model(robot)
    home = np.array(robot.home)
    down = home.copy()
    down[1] = robot.upper[1]  # the shoulder tips the arm forward, down to the table
    contact = model.first_contact(np.linspace(home, down, 20))
    assert contact is not None and FLOOR in contact.nearest.bodies
    assert 0 < contact.nearest.distance < model.margin
    near = model.nearest(contact.q)
    assert near is not None and near.distance == pytest.approx(contact.nearest.distance)
    # from there, back up: allowed although it starts inside the margin
    assert model.first_contact(np.linspace(contact.q, home, 20)) is None


# -- through the daemon ----------------------------------------------------------------------

def test_a_goal_into_the_table_is_refused_naming_the_bodies_and_the_arm_stays() -> None:
    daemon = start_daemon("--robot", "so101", "--backend", "mock", "--name", "so101-collide",
                          name="so101-collide")
    try:
        with daemon.arm() as arm:
            before = arm.state()
            down = np.array(arm.info()["home"]) + 0.3  # the gripper would go into the table
            with pytest.raises(RequestError) as refused:
                arm.move_joints(down)
            error = refused.value
            assert error.code == "collision"
            assert FLOOR in error.details["bodies"] and "gripper_link" in error.details["bodies"]
            assert error.details["distance"] < error.details["margin"] == 0.01
            assert 0 < error.details["fraction"] <= 1 and error.details["time"] > 0
            assert "gripper_link" in error.message and "floor" in error.message
            after = arm.state()
            np.testing.assert_array_equal(after.q_cmd, before.q_cmd)  # nothing moved
            clear = np.array(arm.info()["home"]) + np.array([0.3, -0.3, 0.3, 0.3, 0.0, 0.0])
            assert arm.move_joints(clear).status == "succeeded"
    finally:
        daemon.stop()


@pytest.mark.parametrize("name", ROBOTS)
def test_seeded_random_goals_never_end_in_collision(name: str) -> None:
    """Every goal the daemon plays keeps the margin, by Coal on MuJoCo's placements."""
    robot = load_robot(name)
    model = CollisionModel(robot)  # every pair, as an independent referee would check them
    checked = collision_model(robot)
    daemon = start_daemon("--robot", name, "--backend", "mock", "--name", f"{name}-random",
                          name=f"{name}-random")
    rng = np.random.default_rng(7)
    played = refused = 0
    try:
        with daemon.arm() as arm:
            recorder = Recorder(arm)
            while played + refused < 12:
                goal = rng.uniform(robot.lower, robot.upper)
                try:
                    arm.move_joints(goal, timeout=30)
                    played += 1
                except RequestError as exc:
                    assert exc.code == "collision", exc
                    refused += 1
            states, _ = recorder.snapshot()
            recorder.close()
    finally:
        daemon.stop()
    assert played >= 3 and refused >= 1  # both kinds happen among random goals
    for state in states[::5]:
        distances = model.distances(state.q_cmd)
        for pair in checked.pairs:  # checked every half margin of motion: never nearer
            assert distances[pair] >= checked.margin / 2, (sorted(pair), distances[pair])


def test_the_scene_takes_objects_refuses_goals_through_them_and_survives_a_restart(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARMD_SCENE_DIR", str(tmp_path))  # where the daemon keeps its scene
    port = free_port()
    daemon = start_daemon("--backend", "mock", "--name", "desk6-scene", name="desk6-scene",
                          port=port)
    try:
        with daemon.arm() as arm:
            home = np.array(arm.info()["home"])
            turned = home.copy()
            turned[0] = 1.5  # the base turns the whole arm
            halfway = home.copy()
            halfway[0] = 0.75
            tool = arm.fk(halfway)["p"]  # the tool passes here on the way
            assert arm.scene() == []
            nearest = arm.state().collision
            assert nearest is not None and "scene/box" not in nearest["bodies"]
            here = arm.state().ee_p + np.array([0.0, 0.0, 0.05])  # 5 cm above the tool
            arm.add_object("lamp", "sphere", [0.02], here)
            nearest = wait_for_state(arm, lambda s: s.collision is not None
                                     and "scene/lamp" in s.collision["bodies"]).collision
            assert nearest is not None and nearest["distance"] < 0.05  # in state at once
            arm.remove_object("lamp")
            objects = arm.add_object("box", "box", [0.06, 0.06, 0.06], tool)
            assert objects == [{"id": "box", "shape": "box", "size": [0.06, 0.06, 0.06],
                                "p": tool, "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}]
            with pytest.raises(RequestError) as refused:
                arm.move_joints(turned)
            assert refused.value.code == "collision"
            assert "scene/box" in refused.value.details["bodies"]
            assert 0.2 < refused.value.details["fraction"] < 0.8
            with pytest.raises(RequestError) as into:  # IK tries other seeds, then refuses
                arm.move_pose(tool, arm.fk(halfway)["quat_xyzw"])
            assert into.value.code == "collision" and "scene/box" in into.value.details["bodies"]
            for bad, message in (
                    ({"id": "x", "shape": "cone", "size": [1.0], "p": [0, 0, 0]}, "shape must"),
                    ({"id": "x", "shape": "box", "size": [0.1, float("nan"), 0.1],
                      "p": [0, 0, 0]}, "not finite"),
                    ({"id": "x", "shape": "sphere", "size": [0.1, 0.2], "p": [0, 0, 0]},
                     "size must be a list of 1"),
                    ({"id": "x", "shape": "box", "size": [0.1] * 3, "p": [0, 0, 99]},
                     "within ±10 m"),
                    ({"id": "x", "shape": "mesh", "size": [1.0], "p": [0, 0, 0],
                      "path": str(tmp_path / "none.stl")}, "not a mesh file")):
                with pytest.raises(RequestError, match=message):
                    arm._change_scene({"add": bad})
            with pytest.raises(RequestError, match="no object 'ghost'"):
                arm.remove_object("ghost")
        daemon.stop()
        daemon = start_daemon("--backend", "mock", "--name", "desk6-scene", name="desk6-scene",
                              port=port)
        with daemon.arm() as arm:
            assert [found["id"] for found in arm.scene()] == ["box"]  # kept across the restart
            with pytest.raises(RequestError, match="scene/box"):
                arm.move_joints(turned)
            assert arm.clear_scene() == []
            assert arm.move_joints(turned).status == "succeeded"
    finally:
        daemon.stop()


def test_a_twist_into_the_table_slows_is_held_at_the_margin_and_one_away_is_followed(
) -> None:
    daemon = start_daemon("--backend", "sim", "--name", "desk6-guard", name="desk6-guard")
    try:
        with daemon.arm() as arm:
            arm.home(timeout=20)
            recorder = Recorder(arm)
            with arm.stream(timeout=1.0) as stream:  # a busy VM's gaps: no watchdog stop
                for k in stream.ticks(50):
                    if k >= 200:  # 4 s down at 0.1 m/s: 0.4 m, far below the table
                        break
                    stream.twist([0.0, 0.0, -0.1])
                for k in stream.ticks(50):  # then back up
                    if k >= 50:
                        break
                    stream.twist([0.0, 0.0, 0.1])
                time.sleep(0.3)
            states, events = recorder.snapshot()
            recorder.close()
    finally:
        daemon.stop()
    distances = [s.collision["distance"] for s in states if s.collision is not None]
    margin = states[-1].collision["margin"] if states[-1].collision else 0.01
    assert min(distances) >= 0.8 * margin, min(distances)  # stopped at the margin, not in it
    streamed = [e for e in events if e["kind"] == "stream"]
    held = [e for e in streamed if e["status"] == "held"]
    assert held and all(e["reason"].startswith("collision guard: ") for e in held), streamed
    # held, not ended: the stream stays active while its sender pushes on, then turns
    ended = [e["reason"] for e in streamed if e["status"] == "ended"]
    assert len(ended) <= 1, ended  # (its close)
    assert len(held) <= 10, len(held)  # it comes to rest at the margin, not stop and go
    assert streamed[-2]["status"] == "resumed" or streamed[-1]["status"] == "resumed", streamed
    assert any(s.stream is not None and s.stream.get("held") for s in states)
    # slowed on the way in: full speed well above the table, a crawl just before the hold
    def speed(until: float, span: float) -> float:
        window = [s for s in states if until - span <= s.t <= until]
        return abs(window[-1].ee_p[2] - window[0].ee_p[2]) / (window[-1].t - window[0].t)

    moving = next(s.t for s in states if s.ee_p[2] < states[0].ee_p[2] - 0.01)
    assert speed(moving + 0.5, 0.3) > 0.08  # [m/s] of the 0.1 asked
    assert speed(held[0]["t"], 0.2) < 0.04
    lowest = min(range(len(states)), key=lambda i: states[i].ee_p[2])
    assert states[lowest].ee_p[2] > 0.0  # above the table
    assert states[-1].ee_p[2] > states[lowest].ee_p[2] + 0.02  # and it went back up


def test_a_joint_stream_folding_the_arm_into_itself_is_held_and_one_unfolding_it_resumes(
) -> None:
    # so101's wrist flexed toward its limit from home brings the gripper to the upper arm
    robot = load_robot("so101")
    wrist = robot.joint_names.index("wrist_flex")
    daemon = start_daemon("--robot", "so101", "--backend", "sim", "--name", "so101-fold",
                          name="so101-fold")
    try:
        with daemon.arm() as arm:
            arm.home(timeout=20)
            q = np.array(arm.state(timeout=5).q_cmd)
            recorder = Recorder(arm)
            with arm.stream(timeout=1.0) as stream:  # a busy VM's gaps: no watchdog stop
                for k in stream.ticks(50):  # 1 rad/s toward the limit, past the contact
                    if k >= 100:
                        break
                    q[wrist] = min(q[wrist] + 0.02, robot.upper[wrist])
                    stream.joints(q)
                for k in stream.ticks(50):  # then back
                    if k >= 50:
                        break
                    q[wrist] -= 0.02
                    stream.joints(q)
                time.sleep(0.3)
            states, events = recorder.snapshot()
            recorder.close()
    finally:
        daemon.stop()
    margin = robot.collision.margin
    nearest = min((s.collision for s in states if s.collision is not None),
                  key=lambda c: c["distance"])
    assert nearest["distance"] >= 0.8 * margin, nearest
    assert set(nearest["bodies"]) == {"upper_arm_link", "gripper_link"}, nearest
    streamed = [e["status"] for e in events if e["kind"] == "stream"]
    held = [e for e in events if e["kind"] == "stream" and e["status"] == "held"]
    assert held and "gripper_link" in held[0]["reason"], streamed
    assert streamed.count("held") <= 3 and "resumed" in streamed, streamed
    assert states[-1].q_cmd[wrist] < max(s.q_cmd[wrist] for s in states) - 0.2  # it came back
