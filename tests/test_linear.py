"""Straight-line moves through the daemon: on the line, checked before they start."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from armd.client import Arm, ArmState
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.robot import load_robot

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)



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


def deviation(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    direction = end - start
    s = np.clip((points - start) @ direction / (direction @ direction), 0.0, 1.0)
    return np.linalg.norm(points - (start + np.outer(s, direction)), axis=1)  # type: ignore[no-any-return]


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
