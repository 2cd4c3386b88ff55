"""A user's URDF as it comes: servos from its effort limits, all joints listed, mimic joints."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from armd.backends.sim import SimBackend
from armd.errors import ConfigError
from armd.kinematics import Kinematics
from armd.kinematics.ik import IkOptions, IkSolver, IkTarget
from armd.robot import Robot, load_robot

#: A two-link arm with UR5-like masses: 0.4 m links of 8 and 3 kg hang ~40 N.m on the shoulder.
LINK = """
  <link name="{name}">
    <inertial><origin xyz="0 0 0.2"/><mass value="{mass}"/>
      <inertia ixx="0.1" iyy="0.1" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>"""
JOINT = """
  <joint name="{name}" type="{kind}">
    <parent link="{parent}"/><child link="{child}"/><origin xyz="0 0 {z}"/><axis xyz="{axis}"/>
    <limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="3"/>{extra}
  </joint>"""


def arm_urdf(effort: float = 150.0, reach: float = 3.0) -> str:
    """Shoulder and elbow hinges, a tool link, and two fingers (the second mimics the first).

    The hinges turn within ±``reach`` [rad] (a UR arm's are ±2π).
    """
    links = "".join(LINK.format(name=n, mass=m) for n, m in
                    (("base", 4.0), ("upper", 8.0), ("fore", 3.0), ("tool", 0.5), ("finger_a", 0.1),
                     ("finger_b", 0.1)))
    joints = [
        ("shoulder", "revolute", "base", "upper", 0.1, "0 1 0", -reach, reach, effort, ""),
        ("elbow", "revolute", "upper", "fore", 0.4, "0 1 0", -reach, reach, effort, ""),
        ("wrist", "fixed", "fore", "tool", 0.4, "0 0 1", 0, 0, 0, ""),
        ("finger_a", "prismatic", "tool", "finger_a", 0.0, "1 0 0", 0, 0.04, 20, ""),
        ("finger_b", "prismatic", "tool", "finger_b", 0.0, "-1 0 0", 0, 0.04, 20,
         '\n    <mimic joint="finger_a"/>'),
    ]
    text = "".join(JOINT.format(name=n, kind=k, parent=p, child=c, z=z, axis=a, lower=lo,
                                upper=hi, effort=e, extra=x)
                   for n, k, p, c, z, a, lo, hi, e, x in joints)
    return f'<?xml version="1.0"?>\n<robot name="arm">{links}{text}\n</robot>\n'


def joint_table(name: str) -> str:
    return f'[[joints]]\nname = "{name}"\nvelocity = 2.0\nacceleration = 8.0\njerk = 80.0\n'


def write_robot(tmp_path: Path, urdf: str, joints: tuple[str, ...] = ("shoulder", "elbow",
                "finger_a"), extra: str = "", home: str = "[1.2, -0.6, 0.02]") -> Path:
    """A robot.toml without [servo] beside the URDF, as a user writes one."""
    (tmp_path / "arm.urdf").write_text(urdf)
    toml = (f'name = "arm"\nmodel = "arm.urdf"\ntool_frame = "tool"\nrate = 250.0\n'
            f"home = {home}\n{extra}\n" + "".join(joint_table(j) for j in joints))
    (tmp_path / "robot.toml").write_text(toml)
    return tmp_path / "robot.toml"


def hold(robot: Robot, seconds: float = 3.0) -> np.ndarray:
    """The simulated joints after ``seconds`` of holding home [rad]."""
    async def run() -> np.ndarray:
        sim = SimBackend(robot)
        state = await sim.connect()
        for k in range(int(seconds / 0.004)):
            state = await sim.read(0.004 * k)
        return state.q

    return asyncio.run(run())


def test_without_a_servo_table_the_servos_are_as_strong_as_the_urdf_says(tmp_path: Path) -> None:
    robot = load_robot(str(write_robot(tmp_path, arm_urdf(effort=150.0))))
    assert [robot.servo_of(i).torque for i in range(robot.dof)] == [150.0, 150.0, 20.0]
    q = hold(robot)  # shoulder 1.2 rad from upright: the links hang far out
    assert np.max(np.abs(q - np.array(robot.home))) < robot.goal_tolerance / 2


def test_a_servo_table_still_sets_every_servo(tmp_path: Path) -> None:
    weak = "[servo]\ntorque = 2.9\n"
    robot = load_robot(str(write_robot(tmp_path, arm_urdf(effort=150.0), extra=weak)))
    assert all(robot.servo_of(i).torque == 2.9 for i in range(robot.dof))
    assert abs(hold(robot, 1.0)[0] - robot.home[0]) > 0.5  # too weak: the arm falls


def test_a_urdf_without_effort_limits_needs_a_servo_table(tmp_path: Path) -> None:
    path = write_robot(tmp_path, arm_urdf(effort=0.0))
    with pytest.raises(ConfigError, match=r"no effort limit .* for shoulder, elbow: add a \[servo"):
        load_robot(str(path))


def test_a_robot_toml_that_leaves_moving_joints_out_is_refused(tmp_path: Path) -> None:
    path = write_robot(tmp_path, arm_urdf(), joints=("shoulder",), home="[0.0]")
    with pytest.raises(ConfigError, match=r"does not list: elbow, finger_a;"):
        load_robot(str(path))


def test_a_mimic_joint_needs_no_entry_and_follows_its_leader(tmp_path: Path) -> None:
    robot = load_robot(str(write_robot(tmp_path, arm_urdf())))
    assert "finger_b" not in robot.joint_names

    async def run() -> tuple[float, float]:
        sim = SimBackend(robot)
        await sim.connect()
        for k in range(250):
            await sim.read(0.004 * k)
        data, model = sim.data, sim.model
        return (float(data.qpos[model.joint("finger_a").qposadr[0]]),
                float(data.qpos[model.joint("finger_b").qposadr[0]]))

    leader, follower = asyncio.run(run())
    assert leader == pytest.approx(0.02, abs=1e-3) and follower == pytest.approx(leader, abs=1e-3)


def test_every_missing_or_wrong_key_is_reported_at_once(tmp_path: Path) -> None:
    (tmp_path / "arm.urdf").write_text(arm_urdf())
    toml = ('model = "arm.urdf"\nrate = -5\nhome = [0.0, 0.0, 0.0]\nspeed = 3\n'
            '[cartesian]\nspeed = "fast"\n'
            + joint_table("shoulder")
            + '[[joints]]\nname = "elbow"\nvelocity = 0\nacceleration = 8.0\n'
            + joint_table("finger_a"))
    (tmp_path / "robot.toml").write_text(toml)
    with pytest.raises(ConfigError) as caught:
        load_robot(str(tmp_path / "robot.toml"))
    message = str(caught.value)
    for expected in ("missing key 'name'", "missing key 'tool_frame'", "'rate' must be",
                     "unknown key(s) 'speed'", "[cartesian]: 'speed' must be",
                     "joints[1]: 'velocity' must be", "joints[1]: missing key 'jerk'"):
        assert expected in message, (expected, message)
    assert message.startswith(f"{tmp_path / 'robot.toml'}: 7 problems:")


def test_every_problem_inside_a_table_is_reported_at_once(tmp_path: Path) -> None:
    tables = ('[workspace]\nbox_min = [0, 0]\nfloor = "low"\ncolour = 1\n'
              '[cartesian]\nspeed = -1\njerk = "x"\n'
              '[servo]\nkp = 0\ntorque = -2\n'
              '[policies]\non_fault = "explode"\npark_speed = 2\n'
              '[bus]\nprotocol = "can"\nids = [1, 1, 2]\nbaud = -9\nread_ahead = "soon"\n')
    with pytest.raises(ConfigError) as caught:
        load_robot(str(write_robot(tmp_path, arm_urdf(), extra=tables)))
    message = str(caught.value)
    expected = ["[workspace] box_min must be 3 numbers", "[workspace]: floor must be a number",
                "[workspace]: unknown key(s) 'colour'", "[cartesian]: 'speed' must be",
                "[cartesian]: 'jerk' must be", "[servo]: 'kp' must be", "[servo]: 'torque' must be",
                "[policies]: on_fault must be one of", "[policies]: park_speed must be in",
                "[bus]: protocol must be one of", "[bus]: ids must be 3 distinct",
                "[bus]: baud must be a number >= 0",
                "[bus]: read_ahead must be one of lead, tick, off, got 'soon'"]
    for text in expected:
        assert text in message, (text, message)
    assert message.startswith(f"{tmp_path / 'robot.toml'}: {len(expected)} problems:")


@pytest.mark.parametrize(("value", "mode"), [(None, "lead"), ('"off"', "off"), ("true", "tick"),
                                             ("false", "off")])
def test_bus_read_ahead_is_a_mode_or_as_it_began_a_flag(tmp_path: Path, value: str | None,
                                                        mode: str) -> None:
    line = "" if value is None else f"read_ahead = {value}\n"
    robot = load_robot(str(write_robot(
        tmp_path, arm_urdf(), extra=f'[bus]\nprotocol = "sts"\nids = [1, 2, 3]\n{line}')))
    assert robot.bus is not None and robot.bus.read_ahead == mode


def test_ik_turns_a_full_turn_joint_round_instead_of_stopping_at_its_limit(
        tmp_path: Path) -> None:
    # ±2π hinges, as on a UR arm: from 6.0 rad, the target's shoulder angle is 0.5 rad,
    # which is 0.78 rad further up (past the limit at 2π) or 5.5 rad down the range
    robot = load_robot(str(write_robot(tmp_path, arm_urdf(reach=2 * np.pi),
                                       home="[0.0, 0.0, 0.0]")))
    kinematics = Kinematics(robot)
    solver = IkSolver(Kinematics(robot), options=IkOptions(max_restarts=0))
    wanted = np.array([0.5, 0.9, 0.0])
    p, _ = kinematics.placement(wanted, kinematics.tool_id)
    result = solver.solve(IkTarget(p, None, "position"), np.array([6.0, 0.9, 0.0]))
    assert result.success and result.attempts == 1  # no restart needed
    np.testing.assert_allclose(result.q, wanted, atol=1e-4)  # the pose's only angles in range


def test_ik_answers_a_full_turn_joint_a_whole_turn_nearer_the_seed(tmp_path: Path) -> None:
    robot = load_robot(str(write_robot(tmp_path, arm_urdf(reach=2 * np.pi),
                                       home="[0.0, 0.0, 0.0]")))
    kinematics = Kinematics(robot)
    solver = IkSolver(Kinematics(robot))
    rng = np.random.default_rng(5)
    for _ in range(50):
        wanted = rng.uniform(robot.lower, robot.upper)
        seed = rng.uniform(robot.lower, robot.upper)
        p, _ = kinematics.placement(wanted, kinematics.tool_id)
        result = solver.solve(IkTarget(p, None, "position"), seed)
        assert result.success
        for turns in (-1, 1):  # the same pose a turn away, where in range, is no nearer
            other = result.q[:2] + 2 * np.pi * turns
            in_range = (other >= robot.lower[:2]) & (other <= robot.upper[:2])
            nearer = np.abs(other - seed[:2]) < np.abs(result.q[:2] - seed[:2]) - 1e-9
            assert not np.any(in_range & nearer), (result.q, seed)


def test_a_model_path_may_name_environment_variables(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    models = tmp_path / "description"
    models.mkdir()
    (models / "arm.urdf").write_text(arm_urdf())
    toml = write_robot(tmp_path, arm_urdf())
    toml.write_text(toml.read_text().replace('model = "arm.urdf"',
                                             'model = "${MY_MODELS}/arm.urdf"'))
    monkeypatch.delenv("MY_MODELS", raising=False)
    with pytest.raises(ConfigError, match=r"environment variable.* not set: MY_MODELS"):
        load_robot(str(toml))
    monkeypatch.setenv("MY_MODELS", str(models))
    assert load_robot(str(toml)).model_path == models / "arm.urdf"


def _example_robot_data() -> Path | None:
    """example-robot-data's robots folder, if that (large, optional) package is installed."""
    import sysconfig

    folder = (Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share"
              / "example-robot-data" / "robots")
    return folder if folder.is_dir() else None


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_the_example_robots_load_and_solve(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = _example_robot_data()
    if folder is None:
        pytest.skip("example-robot-data is not installed (pip install example-robot-data)")
    monkeypatch.setenv("EXAMPLE_ROBOT_DATA", str(folder))
    robot = load_robot(str(Path(__file__).parent.parent / "docs" / "robots" / name))
    kinematics = Kinematics(robot)
    solver = IkSolver(Kinematics(robot))
    rng = np.random.default_rng(11)
    for _ in range(20):
        p, rotation = kinematics.placement(rng.uniform(robot.lower, robot.upper),
                                           kinematics.tool_id)
        assert solver.solve(IkTarget(p, rotation, "pose"), np.array(robot.home)).success
