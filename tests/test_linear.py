"""Straight-line moves: on the line, within every joint limit, checked before they start."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest
import ruckig

from armd.client import Arm, ArmState
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.kinematics.ik import Mode
from armd.kinematics.linear import LinearPlan, PathError, plan_linear
from armd.robot import Robot, load_robot
from armd.trajectory import PathMotion

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)
SO101 = load_robot("so101")
KINEMATICS = {"desk6": KIN, "so101": Kinematics(SO101)}
#: Slack on the joint limits for finite-difference rates, as the planner allows.
SLACK = 1.05


def deviation(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Distance [m] of each point from the segment ``start``-``end``."""
    direction = end - start
    s = np.clip((points - start) @ direction / (direction @ direction), 0.0, 1.0)
    return np.linalg.norm(points - (start + np.outer(s, direction)), axis=1)  # type: ignore[no-any-return]


def plan(robot: Robot, q0: np.ndarray, step: np.ndarray, mode: Mode, speed: float
         ) -> tuple[LinearPlan, np.ndarray]:
    """Plan a line of the tool by ``step`` [m] from ``q0``, keeping its orientation (or axis)."""
    kinematics = KINEMATICS[robot.name]
    p0, r0 = kinematics.placement(q0, kinematics.tool_id)
    goal_p = p0 + step
    return plan_linear(kinematics, q0, goal_p, None if mode == "position" else r0, mode,
                       robot.cartesian, speed, robot.rate, robot.workspace), goal_p


def played(plan: LinearPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity, acceleration and jerk of the joint stream the loop plays, tick by tick."""
    motion = PathMotion(plan.q, 0.0, plan.dt)
    setpoints = [motion.sample(k * plan.dt) for k in range(len(plan.q))]
    dq = np.array([s.dq for s in setpoints])
    ddq = np.array([s.ddq for s in setpoints])
    return dq, ddq, np.diff(ddq, axis=0) / plan.dt


def peak_ratios(plan: LinearPlan, robot: Robot) -> tuple[float, float, float]:
    """Peak joint velocity, acceleration and jerk of the played stream, over the limits."""
    dq, ddq, jerk = played(plan)
    return (float(np.max(np.abs(dq) / robot.max_velocity)),
            float(np.max(np.abs(ddq) / robot.max_acceleration)),
            float(np.max(np.abs(jerk) / robot.max_jerk)))


def off_line(plan: LinearPlan, robot: Robot, goal_p: np.ndarray) -> float:
    """Largest distance [m] of the planned tool positions from the segment to ``goal_p``."""
    kinematics = KINEMATICS[robot.name]
    points = np.array([kinematics.placement(q, kinematics.tool_id)[0] for q in plan.q])
    return float(deviation(points, points[0], goal_p).max())


def cartesian_duration(robot: Robot, length: float) -> float:
    """Time [s] of a rest-to-rest line of ``length`` [m] at the robot's Cartesian limits."""
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [length]
    limits = robot.cartesian
    inp.max_velocity, inp.max_acceleration = [limits.speed], [limits.acceleration]
    inp.max_jerk = [limits.jerk]
    trajectory = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, trajectory)
    return float(trajectory.duration)


def random_lines(robot: Robot, rng: np.random.Generator, count: int
                 ) -> list[tuple[np.ndarray, np.ndarray, Mode, float]]:
    """Lines of 2-20 cm from around home at speed 0.2-1: desk6 keeps its orientation; the
    5-DOF SO-101 alternates position-only lines and tool-axis lines in its vertical plane."""
    kinematics = KINEMATICS[robot.name]
    lines: list[tuple[np.ndarray, np.ndarray, Mode, float]] = []
    for i in range(count):
        q0 = np.clip(np.array(robot.home) + rng.normal(0, 0.3, robot.dof), robot.lower,
                     robot.upper)
        step = rng.normal(size=3)
        mode: Mode = "pose"
        if robot.name == "so101":
            mode = ("position", "axis")[i % 2]
            if mode == "axis":  # the arm can keep its tool axis only in its own plane
                p0 = kinematics.placement(q0, kinematics.tool_id)[0]
                radial = np.array([p0[0], p0[1], 0.0]) / np.hypot(p0[0], p0[1])
                step = step[0] * radial + step[2] * np.array([0.0, 0.0, 1.0])
        step *= rng.uniform(0.02, 0.2) / np.linalg.norm(step)
        lines.append((q0, step, mode, float(rng.uniform(0.2, 1.0))))
    return lines


@pytest.mark.parametrize("robot", [ROBOT, SO101], ids=["desk6", "so101"])
def test_accepted_lines_stay_on_the_line_and_within_every_joint_limit(robot: Robot) -> None:
    rng = np.random.default_rng({"desk6": 21, "so101": 22}[robot.name])
    accepted = slowed = 0
    for q0, step, mode, speed in random_lines(robot, rng, 30):
        try:
            line, goal_p = plan(robot, q0, step, mode, speed)
        except PathError:
            continue  # refusals: see the tests below
        accepted += 1
        slowed += line.slowed > 1.0
        velocity, acceleration, jerk = peak_ratios(line, robot)
        assert velocity <= SLACK and acceleration <= SLACK and jerk <= SLACK, (
            f"{mode} line {step} at speed {speed:.2f}: peak velocity, acceleration and jerk "
            f"at {velocity:.2f}, {acceleration:.2f} and {jerk:.2f} times the limits")
        assert off_line(line, robot, goal_p) < 1e-6
        assert line.slowed >= 1.0
    assert accepted >= 12  # not a test of refusals
    if robot.name == "desk6":
        assert slowed >= 1  # some lines are too fast for a joint at the speed asked


@pytest.mark.parametrize(("robot", "step", "mode"), [
    (ROBOT, [0.1, 0.0, 0.0], "pose"),  # at speed 1 the elbow (j3) would need 2.1 rad/s
    (SO101, [0.1, 0.0, 0.1], "axis"),  # within the velocity limits but not the acceleration's
], ids=["desk6-velocity", "so101-acceleration"])
def test_a_line_too_fast_for_a_joint_is_slowed_rather_than_refused(
        robot: Robot, step: list[float], mode: Mode) -> None:
    q0 = np.array(robot.home)
    line, goal_p = plan(robot, q0, np.array(step), mode, 1.0)
    assert 1.1 < line.slowed < 2.0
    # the time law ran at speed 1 / slowed: the line takes longer than its Cartesian limits ask
    assert line.duration > 1.1 * cartesian_duration(robot, float(np.linalg.norm(step)))
    assert max(peak_ratios(line, robot)) <= SLACK
    assert max(peak_ratios(line, robot)) > 0.9  # slowed just enough, not more
    assert off_line(line, robot, goal_p) < 1e-6
    end = KINEMATICS[robot.name].placement(line.q[-1], KINEMATICS[robot.name].tool_id)[0]
    assert np.linalg.norm(end - goal_p) < 1e-9


def test_a_line_within_the_limits_keeps_the_speed_asked() -> None:
    line, _ = plan(ROBOT, np.array(ROBOT.home), np.array([0.0, 0.1, 0.0]), "pose", 1.0)
    assert line.slowed == 1.0 and max(peak_ratios(line, ROBOT)) <= 1.0
    assert line.duration == pytest.approx(cartesian_duration(ROBOT, 0.1), abs=line.dt)


def test_a_joint_that_stops_dead_on_its_limit_is_refused_by_name() -> None:
    # position-only SO-101 line on which shoulder_lift runs into its lower limit: it would
    # stop within one tick however slow the line, so slowing down cannot help
    q0 = np.array([-0.8, -1.18, 0.9, 0.62, 0.11, -0.05])
    with pytest.raises(PathError) as refused:
        plan(SO101, q0, np.array([-0.089, -0.066, 0.011]), "position", 0.7)
    message = str(refused.value)
    assert "joint shoulder_lift would need" in message and "rad/s^" in message
    assert "position limit" in message and "% of the path" in message


def follow(arm: Arm, **move: object) -> list[ArmState]:
    """Run a linear move and return every state sample published during it."""
    states: list[ArmState] = []
    off = arm.subscribe(states.append)
    try:
        goal = arm.move_linear(**move)  # type: ignore[arg-type]
        assert goal.status == "succeeded"
        time.sleep(0.2)
    finally:
        off()
    return states


def test_linear_move_stays_within_a_millimetre_of_the_line(arm: Arm) -> None:
    start = KIN.fk(arm.state().q_cmd)  # lines start from the commanded pose
    goal_p = start.p + np.array([0.05, 0.08, -0.06])
    states = follow(arm, p=goal_p, speed=0.8)
    measured = np.array([s.ee_p for s in states])
    commanded = np.array([KIN.fk(s.q_cmd).p for s in states])
    assert deviation(commanded, start.p, goal_p).max() < 1e-4  # the plan is on the line
    assert deviation(measured, start.p, goal_p).max() < 1e-3  # and so is the arm
    assert np.linalg.norm(measured[-1] - goal_p) < 2e-3
    # orientation kept (no quat given), and the joint stream inside the velocity limits
    quats = np.array([KIN.fk(s.q_cmd).quat_xyzw for s in states])
    assert np.all(np.abs(np.abs(quats @ start.quat_xyzw) - 1.0) < 1e-6)
    assert np.all(np.abs([s.dq_cmd for s in states]) <= ROBOT.max_velocity * 1.05)


def test_relative_move_in_the_tool_frame_with_a_rotation(arm: Arm) -> None:
    start = KIN.fk(arm.state().q_cmd)
    start_rotation = pin.Quaternion(start.quat_xyzw).matrix()
    turn = pin.Quaternion(pin.exp3(np.array([0.0, 0.0, 0.5])))  # 0.5 rad about the tool z
    states = follow(arm, p=[0.0, 0.0, 0.03], quat_xyzw=turn.coeffs(), relative=True,
                    reference="tool", speed=0.8)
    goal_p = start.p + start_rotation @ np.array([0.0, 0.0, 0.03])  # 3 cm along the tool
    end = KIN.fk(states[-1].q_cmd)
    assert np.linalg.norm(end.p - goal_p) < 1e-5
    end_rotation = pin.Quaternion(end.quat_xyzw).matrix()
    np.testing.assert_allclose(pin.log3(start_rotation.T @ end_rotation), [0, 0, 0.5], atol=1e-4)


def test_lines_that_cannot_be_followed_are_refused_before_they_start(arm: Arm) -> None:
    start = arm.state()
    with pytest.raises(RequestError) as through_floor:
        arm.move_linear([0.0, 0.0, -0.2], relative=True)  # down through the table
    assert through_floor.value.code == "unreachable"
    assert "% of the path" in through_floor.value.message
    with pytest.raises(RequestError) as below:
        arm.move_linear([0.25, -0.15, 0.0])
    assert below.value.code == "out_of_range" and "below the floor" in below.value.message
    with pytest.raises(RequestError, match=r"too fast|singularity|cannot follow"):
        arm.move_linear([0.3, -0.15, 0.55], speed=1.0)  # up and out, toward full stretch
    assert arm.state().mode == "idle"
    np.testing.assert_array_equal(arm.state().q_cmd, start.q_cmd)  # nothing moved


def test_a_linear_move_starts_from_rest(arm: Arm) -> None:
    arm.move_joints(np.array(ROBOT.home) + 0.3, speed=0.3, wait=False)
    time.sleep(0.2)
    with pytest.raises(RequestError) as moving:
        arm.move_linear([0.0, 0.02, 0.0], relative=True)
    assert moving.value.code == "unavailable" and "from rest" in moving.value.message
    arm.stop(wait=True)
