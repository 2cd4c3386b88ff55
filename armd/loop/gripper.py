"""The gripper's own trajectory, beside the arm's.

One Ruckig plan moves all of a robot's joints together, so a gripper moved by
that plan could only move when the arm does not.  The gripper channel plans
the gripper joint alone (one jerk-limited DoF) and, while it drives the joint,
its setpoint replaces the arm motion's for that joint: the gripper opens or
closes while the arm moves, and neither interrupts the other.

The channel drives the joint from a gripper goal until a goal that names every
joint (``joint``, ``home``) takes the joint back; pose and straight-line goals
leave the gripper to the channel.
"""

from __future__ import annotations

import numpy as np

from armd.robot import Robot
from armd.trajectory import KinematicLimits, Motion, Setpoint, TrajectoryPlanner


class GripperChannel:
    """Plans and samples the gripper joint on its own.

    Args:
        robot: a robot with a ``[gripper]`` table.
    """

    def __init__(self, robot: Robot) -> None:
        assert robot.gripper is not None
        self.index = robot.joint_names.index(robot.gripper.joint)
        limits = KinematicLimits.of(robot)
        one = slice(self.index, self.index + 1)
        self.planner = TrajectoryPlanner(KinematicLimits(
            limits.lower[one], limits.upper[one], limits.velocity[one],
            limits.acceleration[one], limits.jerk[one]))
        self.driving = False  # the channel's setpoint is the gripper joint's
        self.motion: Motion | None = None
        self.rest = Setpoint.at_rest([0.0])  # where it stands when not moving

    def sample(self, t: float) -> Setpoint:
        """The gripper's commanded state at loop time ``t`` [s], as a 1-DoF setpoint."""
        return self.motion.sample(t) if self.motion is not None else self.rest

    def apply(self, setpoint: Setpoint, t: float) -> None:
        """Write the gripper's command into ``setpoint`` (all joints), when driving."""
        if self.driving:
            own = self.sample(t)
            i = self.index
            setpoint.q[i], setpoint.dq[i], setpoint.ddq[i] = own.q[0], own.dq[0], own.ddq[0]

    def move(self, arm: Setpoint, position: float, t: float, speed: float) -> Motion:
        """Take the joint and move it to ``position`` [rad] from its command in ``arm``.

        Raises:
            PlanningError: Ruckig could not plan it.
        """
        i = self.index
        start = Setpoint(arm.q[i:i + 1].copy(), arm.dq[i:i + 1].copy(), arm.ddq[i:i + 1].copy())
        self.motion = self.planner.to_position(start, np.array([position]), t, speed)
        self.driving = True
        return self.motion

    def stop(self, t: float) -> None:
        """Decelerate to rest, jerk-limited, if moving."""
        if self.motion is not None:
            self.motion = self.planner.to_rest(self.sample(t), t)

    def advance(self, t: float) -> bool:
        """Finish a motion that has ended at ``t`` [s]; True when one just did."""
        if self.motion is None or not self.motion.done(t):
            return False
        self.rest = Setpoint.at_rest(self.motion.target)
        self.motion = None
        return True

    def hold_at(self, position: float) -> None:
        """Stop where the gripper is measured (``position`` [rad]), without a trajectory.

        Used when an object stopped it: commanding it where it stands ends the
        push, and it is already at rest there.
        """
        self.motion = None
        self.rest = Setpoint.at_rest([float(position)])

    def release(self) -> None:
        """Give the joint back to the arm's motion (a joint goal, a fault)."""
        self.driving = False
        self.motion = None
