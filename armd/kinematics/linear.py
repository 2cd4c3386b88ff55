"""Straight-line tool moves, planned whole before they start.

The tool follows the segment from its present pose to the goal, orientation
slerped along, under a jerk-limited time law on the path parameter s in [0, 1]
(one Ruckig DoF; Cartesian and angular speed, acceleration and jerk limits
scaled by ``speed`` like joint goals).  The path is sampled at the control
rate and each sample is solved by differential IK from the previous one (a few
damped least-squares steps, no restarts: a restart could jump to another
branch).  The whole joint path is then checked: every sample solved, inside
the workspace, away from singularities, and no joint faster than its limit.
Only then does the loop play it back, one sample per tick, so a move that
cannot be done is refused before it starts rather than aborted half-way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import ruckig

from armd.kinematics.ik import IkOptions, IkSolver, IkTarget, Mode, rank_lost
from armd.kinematics.model import Kinematics
from armd.robot import CartesianLimits, FloatArray, Workspace

#: Smallest singular value of the Jacobian allowed along a path [m/rad, 1].
SINGULARITY_THRESHOLD = 0.02
#: Slack on joint velocity limits for finite-difference speeds [-].
VELOCITY_SLACK = 1.05
#: Longest straight-line move [s]: its samples are planned and held in memory.
MAX_DURATION = 60.0


@dataclass(frozen=True)
class LinearPlan:
    """A checked joint path, one sample per control period.

    Attributes:
        q: joint positions [rad], shape (samples, dof); the first is the start.
        dt: sample period [s].
        length: path length [m].
        angle: rotation along the path [rad].
    """

    q: FloatArray
    dt: float
    length: float
    angle: float

    @property
    def duration(self) -> float:
        """Time from the first to the last sample [s]."""
        return (len(self.q) - 1) * self.dt


class PathError(ValueError):
    """The straight line cannot be followed; the message says where and why."""


def plan_linear(
    kinematics: Kinematics, start_q: FloatArray, goal_p: FloatArray,
    goal_rotation: FloatArray | None, mode: Mode, limits: CartesianLimits, speed: float,
    rate: float, workspace: Workspace, frame_id: int | None = None,
) -> LinearPlan:
    """Plan a straight-line move of a frame (default the tool) from ``start_q`` [rad].

    Raises:
        PathError: a sample is unreachable, outside the workspace, near a
            singularity, or needs a joint faster than its limit.
    """
    frame = kinematics.tool_id if frame_id is None else frame_id
    p0, r0 = kinematics.placement(start_q, frame)
    delta = goal_p - p0
    turn = np.zeros(3) if goal_rotation is None else pin.log3(r0.T @ goal_rotation)
    length, angle = float(np.linalg.norm(delta)), float(np.linalg.norm(turn))
    dt = 1.0 / rate
    s = _time_law(length, angle, limits, speed, dt)
    solver = IkSolver(kinematics, options=IkOptions(max_iterations=30, max_restarts=0))
    solver.frame_id = frame
    robot = kinematics.robot
    path = np.empty((len(s), len(start_q)))
    path[0] = start_q
    for k in range(1, len(s)):
        where = f"at {100 * s[k]:.0f} % of the path"
        p = p0 + s[k] * delta
        outside = workspace.violation(p, "the path")
        if outside:
            raise PathError(f"{where}: {outside}")
        rotation = None if goal_rotation is None else r0 @ pin.exp3(s[k] * turn)
        result = solver.solve(IkTarget(p, rotation, mode), path[k - 1])
        if not result.success:
            raise PathError(f"{where}: the tool cannot follow the line ({result.reason})")
        path[k] = result.q
        speeds = np.abs(path[k] - path[k - 1]) / dt
        too_fast = np.flatnonzero(speeds > robot.max_velocity * VELOCITY_SLACK)
        if too_fast.size:
            i = int(too_fast[0])
            raise PathError(
                f"{where}: joint {robot.joint_names[i]} would need {speeds[i]:.2f} rad/s "
                f"(limit {robot.max_velocity[i]:g}); the line passes near a singularity or "
                f"is too fast: lower the speed"
            )
        jacobian = kinematics.jacobian(path[k], frame)
        rows = jacobian[:3] if mode == "position" else jacobian
        if rank_lost(rows, 3 if mode == "position" else 6, SINGULARITY_THRESHOLD):
            raise PathError(f"{where}: the arm passes through a singularity")
    return LinearPlan(path, dt, length, angle)


def _time_law(length: float, angle: float, limits: CartesianLimits, speed: float,
              dt: float) -> FloatArray:
    """Path parameter s in [0, 1] at every sample: jerk-limited, rest to rest."""
    if length < 1e-9 and angle < 1e-9:
        return np.array([0.0, 1.0])

    def bound(linear: float, angular: float, power: int) -> float:
        scale = speed**power
        options = [linear * scale / length if length > 1e-9 else math.inf,
                   angular * scale / angle if angle > 1e-9 else math.inf]
        return min(options)

    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity = [bound(limits.speed, limits.angular_speed, 1)]
    inp.max_acceleration = [bound(limits.acceleration, limits.angular_acceleration, 2)]
    inp.max_jerk = [bound(limits.jerk, limits.angular_jerk, 3)]
    trajectory = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, trajectory)
    if trajectory.duration > MAX_DURATION:
        raise PathError(f"the line would take {trajectory.duration:.0f} s at this speed; "
                        f"the limit is {MAX_DURATION:g} s: raise the speed")
    samples = max(2, math.ceil(trajectory.duration / dt) + 1)
    s = np.array([trajectory.at_time(min(k * dt, trajectory.duration))[0][0]
                  for k in range(samples)])
    s[-1] = 1.0
    return s
