"""The stream followers on their own: velocity tracking at limits, the twist solver."""

from __future__ import annotations

import numpy as np
import pytest

from armd.kinematics import Kinematics
from armd.loop.stream import TwistSolver, VelocityTracker
from armd.robot import Robot, load_robot
from armd.trajectory import KinematicLimits, Setpoint

DESK6 = load_robot("desk6")
SO101 = load_robot("so101")
DT = 0.002


def run(tracker: VelocityTracker, seconds: float) -> list[Setpoint]:
    return [tracker.sample(k * DT) for k in range(1, int(seconds / DT) + 1)]


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
def test_velocity_tracking_is_jerk_limited_and_stops_at_the_position_limits(
        robot: Robot) -> None:
    limits = KinematicLimits.of(robot)
    rng = np.random.default_rng(21)
    for _ in range(12):  # random starts, random wanted velocities up to the limits
        wanted = robot.max_velocity * rng.uniform(-1, 1, robot.dof)
        start = rng.uniform(robot.lower, robot.upper)
        tracker = VelocityTracker(limits, Setpoint.at_rest(start), 0.0,
                                  lambda state, w=wanted: w)
        samples = run(tracker, 4.0)
        q = np.array([s.q for s in samples])
        dq = np.array([s.dq for s in samples])
        ddq = np.array([s.ddq for s in samples])
        assert np.all(q >= robot.lower) and np.all(q <= robot.upper)  # never past a limit
        assert np.all(np.abs(dq) <= robot.max_velocity * (1 + 1e-9))
        assert np.all(np.abs(ddq) <= robot.max_acceleration * (1 + 1e-9))
        assert np.all(np.abs(np.diff(ddq, axis=0)) / DT <= robot.max_jerk * (1 + 1e-6))
        gap = np.where(wanted > 0, robot.upper - q[-1], q[-1] - robot.lower)
        arrived = gap < 0.01  # it creeps the last cm: the cap shrinks with the distance left
        assert np.all(np.abs(dq[-1][arrived]) < 0.1)


def test_the_twist_solver_gives_the_twist_and_reports_what_a_5_dof_arm_drops() -> None:
    solver = TwistSolver(Kinematics(DESK6), DESK6.max_velocity, np.zeros(DESK6.dof, bool))
    q = np.array(DESK6.home)
    twist = np.array([0.0, 0.05, -0.03, 0.0, 0.0, 0.2])
    dq = solver(twist, "base", q)
    jacobian = solver.kinematics.jacobian(q, solver.kinematics.tool_id)
    np.testing.assert_allclose(jacobian @ dq, twist, atol=1e-6)  # 6 joints: the whole twist
    assert np.linalg.norm(solver.dropped) < 1e-6

    gripper = np.arange(SO101.dof) == SO101.joint_names.index("gripper")
    five = TwistSolver(Kinematics(SO101), SO101.max_velocity, gripper)
    q5 = np.array(SO101.home)
    sideways = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # a turn the 5 joints only partly give
    dq5 = five(sideways, "tool", q5)
    assert dq5[gripper][0] == 0.0  # the gripper never moves for a twist
    assert np.linalg.norm(five.dropped) > 1e-3  # what it could not do is reported
    jac5 = five.kinematics.jacobian(q5, five.kinematics.tool_id)
    achieved = jac5 @ dq5
    _, rotation = five.kinematics.placement(q5, five.kinematics.tool_id)
    wanted = np.concatenate([rotation @ sideways[:3], rotation @ sideways[3:]])
    np.testing.assert_allclose(achieved + five.dropped, wanted, atol=1e-9)


def test_a_twist_too_fast_for_a_joint_is_scaled_down_in_the_same_direction() -> None:
    solver = TwistSolver(Kinematics(DESK6), DESK6.max_velocity, np.zeros(DESK6.dof, bool))
    q = np.array(DESK6.home)
    slow = solver(np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0]), "base", q)
    fast = solver(np.array([20.0, 0.0, 0.0, 0.0, 0.0, 0.0]), "base", q)
    assert np.max(np.abs(fast) / DESK6.max_velocity) <= 1.0 + 1e-9
    np.testing.assert_allclose(fast / np.linalg.norm(fast), slow / np.linalg.norm(slow),
                               atol=1e-9)
