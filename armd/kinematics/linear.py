"""Straight-line tool moves, planned whole before they start.

The tool follows the segment from its present pose to the goal, orientation
slerped along, under a jerk-limited time law on the path parameter s in [0, 1]
(one Ruckig DoF; Cartesian and angular speed, acceleration and jerk limits
scaled by ``speed`` like joint goals).  The path is sampled at the control
rate and each sample is solved by differential IK from the previous one (a few
damped least-squares steps, no restarts: a restart could jump to another
branch), to far tighter tolerances than a single IK query: the loop plays the
samples back one per tick and takes the joint velocity and acceleration from
their differences, which would otherwise be IK noise divided by dt².

The whole joint path is then checked: every sample solved, inside the
workspace, away from singularities, and every joint's velocity, acceleration
and jerk (differenced as :class:`armd.trajectory.PathMotion` plays them)
within its limits.  A line merely too fast for a joint is not refused but
re-timed: the path is geometric, so running the time law at ``speed / k``
divides joint velocities by k, accelerations by k² and jerks by k³ (a
re-sampled path differs a little, so the re-timed path is checked again: it
fits at the second pass, rarely the third).  Demands that do not fall so
with the speed (a joint stopping dead on a position limit) are refused.
Only then does the loop play it back, so a move that cannot be done is
refused before it starts rather than aborted half-way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import ruckig

from armd.kinematics.ik import IkOptions, IkSolver, IkTarget, Mode, rank_lost
from armd.kinematics.model import Kinematics
from armd.robot import CartesianLimits, FloatArray, Robot, Workspace

#: Smallest singular value of the Jacobian allowed along a path [m/rad, 1].
SINGULARITY_THRESHOLD = 0.02
#: Position and orientation tolerances of each sample's solve [m], [rad].  Tight
#: so that the third differences of the samples (jerk, noise / dt³) are clean;
#: LM from the previous sample converges quadratically, so this costs about one
#: more iteration per sample than a single IK query's 1e-5 m / 1e-4 rad.
SAMPLE_POSITION_TOLERANCE = 1e-10
SAMPLE_ORIENTATION_TOLERANCE = 1e-9
#: Slack on the joint limits for finite-difference velocities, accelerations
#: and jerks of a re-timed path (re-sampling moves the peaks a little) [-].
VELOCITY_SLACK = 1.05
ACCELERATION_SLACK = 1.05
JERK_SLACK = 1.05
#: Re-timings tried before a line still too fast for a joint is refused.
MAX_RETIMINGS = 3
#: Extra slow-down of each re-timing, so that it lands inside the limits [-].
RETIMING_MARGIN = 1.01
#: A re-timed path still this far over the limits (as a slow-down factor) has
#: demands that do not scale with the speed (a joint stopping dead on a
#: limit, a near-singularity): it is refused rather than slowed again [-].
UNSCALED = 1.5
#: Distance from a position limit at which a joint counts as on it [rad].
LIMIT_MARGIN = 1e-6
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
        slowed: how many times slower than asked the line runs, to keep every
            joint within its velocity, acceleration and jerk limits (1.0: not
            slowed) [-].  The time law ran at ``speed / slowed``.
    """

    q: FloatArray
    dt: float
    length: float
    angle: float
    slowed: float = 1.0

    @property
    def duration(self) -> float:
        """Time from the first to the last sample [s]."""
        return (len(self.q) - 1) * self.dt


class PathError(ValueError):
    """The straight line cannot be followed; the message says where and why."""


class _Excess(NamedTuple):
    """The joint path's worst demand relative to the joint limits.

    Attributes:
        factor: slow-down that brings it within the limits: the largest of the
            velocity ratio, the square root of the acceleration ratio and the
            cube root of the jerk ratio (<= 1: within the limits) [-].
        ratios: peak velocity, acceleration and jerk, each over its limit [-].
        quantity: which one sets ``factor`` (``velocity``, ``acceleration``, ``jerk``).
        joint: index of the joint at that peak.
        sample: index of the sample at that peak.
        value: the peak [rad/s, rad/s², rad/s³].
        limit: that joint's limit [same unit].
    """

    factor: float
    ratios: tuple[float, ...]
    quantity: str
    joint: int
    sample: int
    value: float
    limit: float


_UNITS = {"velocity": "rad/s", "acceleration": "rad/s^2", "jerk": "rad/s^3"}


def plan_linear(
    kinematics: Kinematics, start_q: FloatArray, goal_p: FloatArray,
    goal_rotation: FloatArray | None, mode: Mode, limits: CartesianLimits, speed: float,
    rate: float, workspace: Workspace, frame_id: int | None = None,
    abandoned: Callable[[], bool] = lambda: False,
) -> LinearPlan:
    """Plan a straight-line move of a frame (default the tool) from ``start_q`` [rad].

    A line too fast for a joint's velocity, acceleration or jerk limit is
    slowed down until it fits (see :attr:`LinearPlan.slowed`).  ``abandoned``
    is asked before each sample's IK: True when the plan is no longer wanted
    (its goal was canceled), and planning ends there.

    Raises:
        PathError: a sample is unreachable, outside the workspace or near a
            singularity, the line slowed down to fit the joint limits would
            take longer than :data:`MAX_DURATION`, or the plan was abandoned.
    """
    frame = kinematics.tool_id if frame_id is None else frame_id
    p0, r0 = kinematics.placement(start_q, frame)
    delta = goal_p - p0
    turn = np.zeros(3) if goal_rotation is None else pin.log3(r0.T @ goal_rotation)
    length, angle = float(np.linalg.norm(delta)), float(np.linalg.norm(turn))
    dt = 1.0 / rate
    law = _time_law(length, angle, limits, speed)
    if _duration(law) > MAX_DURATION:
        raise PathError(f"the line would take {_duration(law):.0f} s at this speed; "
                        f"the limit is {MAX_DURATION:g} s: raise the speed")
    solver = IkSolver(kinematics, options=IkOptions(
        position_tolerance=SAMPLE_POSITION_TOLERANCE,
        orientation_tolerance=SAMPLE_ORIENTATION_TOLERANCE, max_iterations=30,
        max_restarts=0))
    solver.frame_id = frame

    def target(s: float) -> IkTarget:
        rotation = None if goal_rotation is None else r0 @ pin.exp3(s * turn)
        return IkTarget(p0 + s * delta, rotation, mode)

    robot = kinematics.robot
    slowed = 1.0
    for retimings in range(MAX_RETIMINGS + 1):
        s = _samples(law, dt)
        path = _follow(kinematics, solver, start_q, s, target, workspace, abandoned)
        excess = _joint_excess(path, dt, robot)
        if excess.factor <= 1.0 or (slowed > 1.0 and _within_slack(excess)):
            return LinearPlan(path, dt, length, angle, slowed)
        if (slowed > 1.0 and excess.factor > UNSCALED) or retimings == MAX_RETIMINGS:
            raise PathError(f"{_demand(excess, s, robot)} even with the line slowed "
                            f"{slowed:.1f} times: {_cause(excess, path, robot)}")
        slowed *= excess.factor * RETIMING_MARGIN
        law = _time_law(length, angle, limits, speed / slowed)
        if _duration(law) > MAX_DURATION:
            raise PathError(
                f"{_demand(excess, s, robot)}; slowed down to fit, the line would take "
                f"{_duration(law):.0f} s, the limit is {MAX_DURATION:g} s: "
                f"{_cause(excess, path, robot, too_long=True)}")
    raise AssertionError("unreachable")  # the last pass returns or raises


def _joint_excess(q: FloatArray, dt: float, robot: Robot) -> _Excess:
    """How far the joint path ``q`` [rad], played one sample per ``dt`` [s], exceeds the limits.

    Velocity and acceleration are differenced exactly as
    :class:`armd.trajectory.PathMotion` plays them (central differences, a
    forward difference and no acceleration at the first sample, rest at the
    last); jerk is the difference of consecutive accelerations over ``dt``.
    """
    velocity, acceleration = np.zeros_like(q), np.zeros_like(q)
    velocity[0] = (q[1] - q[0]) / dt
    velocity[1:-1] = (q[2:] - q[:-2]) / (2 * dt)
    acceleration[1:-1] = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    jerk = np.diff(acceleration, axis=0) / dt
    worst = _Excess(0.0, (), "velocity", 0, 0, 0.0, 1.0)
    ratios = []
    for quantity, values, limits, power in (
        ("velocity", velocity, robot.max_velocity, 1),
        ("acceleration", acceleration, robot.max_acceleration, 2),
        ("jerk", jerk, robot.max_jerk, 3),
    ):
        ratio = np.abs(values) / limits
        sample, joint = (int(i) for i in np.unravel_index(np.argmax(ratio), ratio.shape))
        ratios.append(float(ratio[sample, joint]))
        factor = ratios[-1] ** (1.0 / power)
        if factor > worst.factor:
            worst = _Excess(factor, (), quantity, joint, sample,
                            float(abs(values[sample, joint])), float(limits[joint]))
    return worst._replace(ratios=tuple(ratios))


def _follow(kinematics: Kinematics, solver: IkSolver, start_q: FloatArray, s: FloatArray,
            target: Callable[[float], IkTarget], workspace: Workspace,
            abandoned: Callable[[], bool]) -> FloatArray:
    """The joint path through the line's samples ``s``, each solved from the previous one."""
    path = np.empty((len(s), len(start_q)))
    path[0] = start_q
    for k in range(1, len(s)):
        where = f"at {100 * s[k]:.0f} % of the path"
        if abandoned():
            raise PathError(f"{where}: planning was abandoned (the goal is no longer wanted)")
        goal = target(float(s[k]))
        outside = workspace.violation(goal.p, "the path")
        if outside:
            raise PathError(f"{where}: {outside}")
        result = solver.solve(goal, path[k - 1])
        if not result.success:
            raise PathError(f"{where}: the tool cannot follow the line ({result.reason})")
        path[k] = result.q
        jacobian = kinematics.jacobian(path[k], solver.frame_id)
        rows = jacobian[:3] if goal.mode == "position" else jacobian
        if rank_lost(rows, 3 if goal.mode == "position" else 6, SINGULARITY_THRESHOLD):
            raise PathError(f"{where}: the arm passes through a singularity")
    return path


def _within_slack(excess: _Excess) -> bool:
    velocity, acceleration, jerk = excess.ratios
    return velocity <= VELOCITY_SLACK and acceleration <= ACCELERATION_SLACK and jerk <= JERK_SLACK


def _demand(excess: _Excess, s: FloatArray, robot: Robot) -> str:
    """Where and what the worst joint demand is, e.g. ``at 40 % of the path: joint j5 ...``."""
    where = 100 * s[min(excess.sample, len(s) - 1)]
    unit = _UNITS[excess.quantity]
    return (f"at {where:.0f} % of the path: joint {robot.joint_names[excess.joint]} would need "
            f"{excess.value:.3g} {unit} ({excess.quantity} limit {excess.limit:g} {unit})")


def _cause(excess: _Excess, path: FloatArray, robot: Robot, too_long: bool = False) -> str:
    """Why slowing down does not help: the joint stops dead on a position limit, or a singularity.

    A joint that runs into its limit stops within one sample whatever the
    speed, so its acceleration and jerk there fall only as 1/k, not 1/k² and 1/k³.
    """
    joint = excess.joint
    near = path[max(excess.sample - 2, 0):excess.sample + 3, joint]
    lower, upper = robot.lower[joint], robot.upper[joint]
    if np.any(near <= lower + LIMIT_MARGIN) or np.any(near >= upper - LIMIT_MARGIN):
        return (f"{robot.joint_names[joint]} runs into its position limit there and stops "
                f"within one sample")
    if too_long:
        return "the line passes near a singularity or is too long for that joint"
    return "the line passes near a singularity"


def _time_law(length: float, angle: float, limits: CartesianLimits,
              speed: float) -> ruckig.Trajectory | None:
    """Jerk-limited, rest-to-rest time law of s from 0 to 1; None when nothing moves."""
    if length < 1e-9 and angle < 1e-9:
        return None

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
    try:
        result = ruckig.Ruckig(1).calculate(inp, trajectory)
    except (ruckig.RuckigError, RuntimeError, ValueError) as exc:
        raise PathError(f"no time law fits this line at this speed ({exc})") from exc
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise PathError(f"no time law fits this line at this speed ({result})")
    return trajectory


def _duration(law: ruckig.Trajectory | None) -> float:
    return 0.0 if law is None else float(law.duration)


def _samples(law: ruckig.Trajectory | None, dt: float) -> FloatArray:
    """Path parameter s in [0, 1] at every sample, one per ``dt`` [s]."""
    if law is None:
        return np.array([0.0, 1.0])
    samples = max(2, math.ceil(law.duration / dt) + 1)
    s = np.array([law.at_time(min(k * dt, law.duration))[0][0] for k in range(samples)])
    s[-1] = 1.0
    return s
