"""Jerk-limited joint trajectories with one Ruckig instance.

Ruckig is used offline: each goal is planned once into a whole time-optimal,
time-synchronised trajectory, anchored at the tick that planned it, and every
tick samples it at the tick's grid time.  Sampling by time (rather than
stepping Ruckig once per tick) is what lets trajectory time follow the wall
clock: a missed tick is simply a larger step in time, never a lag.

Preemption plans from the commanded state sampled at the preempting tick, so
position, velocity and acceleration stay continuous.  The community edition of
Ruckig does not enforce position limits, so every plan is checked against
them; when braking into the new target would overshoot a limit (only possible
when moving fast toward it), the motion becomes two segments: a jerk-limited
stop, then a rest-to-rest move, both planned up front.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import ruckig

from armd.errors import ArmdError
from armd.robot import FloatArray, Robot

#: Numeric slack on position limits [rad] (Ruckig's own precision is ~1e-8).
POSITION_SLACK = 1e-6


class PlanningError(ArmdError, ValueError):
    """Ruckig could not plan a motion inside the limits."""


class Setpoint(NamedTuple):
    """Commanded joint state at one instant.

    Attributes:
        q: positions [rad].
        dq: velocities [rad/s].
        ddq: accelerations [rad/s^2].
    """

    q: FloatArray
    dq: FloatArray
    ddq: FloatArray

    @classmethod
    def at_rest(cls, q: Sequence[float] | FloatArray) -> Setpoint:
        """A setpoint standing still at ``q`` [rad]."""
        position = np.array(q, dtype=float)
        return cls(position, np.zeros_like(position), np.zeros_like(position))

    def is_at_rest(self, tolerance: float = 1e-9) -> bool:
        """True when velocity and acceleration are (numerically) zero."""
        return bool(np.all(np.abs(self.dq) <= tolerance) and np.all(np.abs(self.ddq) <= tolerance))


@dataclass(frozen=True)
class Segment:
    """One Ruckig trajectory anchored in time.

    Attributes:
        start: loop time at which the segment begins [s].
        trajectory: the Ruckig trajectory.
    """

    start: float
    trajectory: ruckig.Trajectory

    @property
    def end(self) -> float:
        """Loop time at which the segment ends [s]."""
        return self.start + float(self.trajectory.duration)


class Motion:
    """A planned motion: one or more segments played back to back, then rest.

    Args:
        segments: consecutive segments; each starts where the previous ends.
    """

    def __init__(self, segments: Sequence[Segment]) -> None:
        if not segments:
            raise ValueError("a motion needs at least one segment")
        self.segments = tuple(segments)
        self.target = _end_state(self.segments[-1].trajectory).q

    @property
    def start(self) -> float:
        """Loop time at which the motion begins [s]."""
        return self.segments[0].start

    @property
    def end(self) -> float:
        """Loop time at which the motion reaches its target at rest [s]."""
        return self.segments[-1].end

    @property
    def duration(self) -> float:
        """Total duration [s]."""
        return self.end - self.start

    def done(self, t: float) -> bool:
        """True once loop time ``t`` [s] is at or past the end."""
        return t >= self.end

    def sample(self, t: float) -> Setpoint:
        """Commanded state at loop time ``t`` [s] (clamped to the motion's span)."""
        for segment in self.segments:
            if t < segment.end or segment is self.segments[-1]:
                local = min(max(t - segment.start, 0.0), float(segment.trajectory.duration))
                q, dq, ddq = np.array(segment.trajectory.at_time(local))
                return Setpoint(q, dq, ddq)
        raise AssertionError("unreachable")  # pragma: no cover


class PathMotion:
    """A joint path sampled once per control period, played back on the tick grid.

    Velocity and acceleration come from central differences of the samples,
    so a stop or a preemption mid-path starts from the path's real motion.

    Args:
        q: joint positions [rad], shape (samples, dof), at ``start + k * dt``.
        start: loop time of the first sample [s].
        dt: sample period [s] (the control period).
    """

    def __init__(self, q: FloatArray, start: float, dt: float) -> None:
        self.q = np.asarray(q, dtype=float)
        self.start = start
        self.dt = dt
        self.target = self.q[-1].copy()

    @property
    def end(self) -> float:
        """Loop time of the last sample [s]."""
        return self.start + (len(self.q) - 1) * self.dt

    @property
    def duration(self) -> float:
        """Total duration [s]."""
        return self.end - self.start

    def done(self, t: float) -> bool:
        """True once loop time ``t`` [s] is at or past the end."""
        return t >= self.end - 1e-9

    def sample(self, t: float) -> Setpoint:
        """Commanded state at loop time ``t`` [s] (the nearest sample; ticks lie on its grid)."""
        last = len(self.q) - 1
        k = min(max(round((t - self.start) / self.dt), 0), last)
        if k == last:
            return Setpoint.at_rest(self.q[last])
        before, after = self.q[max(k - 1, 0)], self.q[k + 1]
        dq = (after - before) / (2 * self.dt) if k > 0 else (after - self.q[k]) / self.dt
        ddq = (after - 2 * self.q[k] + before) / self.dt**2 if k > 0 else np.zeros_like(dq)
        return Setpoint(self.q[k].copy(), dq, ddq)


@dataclass(frozen=True)
class KinematicLimits:
    """Per-joint limits a trajectory must respect.

    Attributes:
        lower: min positions [rad].
        upper: max positions [rad].
        velocity: max speeds [rad/s].
        acceleration: max accelerations [rad/s^2].
        jerk: max jerks [rad/s^3].
    """

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray

    @classmethod
    def of(cls, robot: Robot) -> KinematicLimits:
        """The limits of a robot definition."""
        return cls(robot.lower, robot.upper, robot.max_velocity, robot.max_acceleration,
                   robot.max_jerk)

    def scaled(self, speed: float) -> KinematicLimits:
        """Limits slowed down by ``speed`` in (0, 1].

        Scaling velocity by s, acceleration by s^2 and jerk by s^3 is the same
        as playing the full-speed motion 1/s times slower: the path's shape is
        kept, only time stretches.
        """
        return KinematicLimits(self.lower, self.upper, self.velocity * speed,
                               self.acceleration * speed**2, self.jerk * speed**3)


class TrajectoryPlanner:
    """Plans motions with a single Ruckig instance.

    Args:
        limits: the joint limits every plan respects.
    """

    def __init__(self, limits: KinematicLimits) -> None:
        self.limits = limits
        self.dof = len(limits.lower)
        self._ruckig = ruckig.Ruckig(self.dof)

    def to_position(
        self, start: Setpoint, target: FloatArray, t: float, speed: float = 1.0
    ) -> Motion:
        """A motion from ``start`` to ``target`` [rad] at rest, beginning at loop time ``t`` [s].

        Raises:
            PlanningError: the target is outside the position limits, or Ruckig fails.
        """
        self._check_inside(target, "target")
        limits = self.limits.scaled(speed)
        if _within(start, limits):
            direct = self._plan(start, target, limits)
            if self._inside_limits(direct):
                return Motion([Segment(t, direct)])
        brake = self._plan_rest(start, self.limits)  # brake at full limits, then go
        rest = _end_state(brake)
        onward = self._plan(rest, target, limits)
        return Motion([Segment(t, brake), Segment(t + float(brake.duration), onward)])

    def to_rest(self, start: Setpoint, t: float) -> Motion:
        """A jerk-limited stop at full limits from ``start``, beginning at loop time ``t`` [s]."""
        return Motion([Segment(t, self._plan_rest(start, self.limits))])

    def _plan(
        self, start: Setpoint, target: FloatArray, limits: KinematicLimits
    ) -> ruckig.Trajectory:
        inp = self._input(start, limits)
        inp.control_interface = ruckig.ControlInterface.Position
        inp.target_position = list(target)
        inp.target_velocity = [0.0] * self.dof
        inp.target_acceleration = [0.0] * self.dof
        return self._calculate(inp)

    def _plan_rest(self, start: Setpoint, limits: KinematicLimits) -> ruckig.Trajectory:
        inp = self._input(start, limits)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.target_velocity = [0.0] * self.dof
        inp.target_acceleration = [0.0] * self.dof
        return self._calculate(inp)

    def _input(self, start: Setpoint, limits: KinematicLimits) -> ruckig.InputParameter:
        inp = ruckig.InputParameter(self.dof)
        inp.current_position = list(start.q)
        inp.current_velocity = list(start.dq)
        inp.current_acceleration = list(start.ddq)
        inp.max_velocity = list(limits.velocity)
        inp.max_acceleration = list(limits.acceleration)
        inp.max_jerk = list(limits.jerk)
        inp.synchronization = ruckig.Synchronization.Time
        return inp

    def _calculate(self, inp: ruckig.InputParameter) -> ruckig.Trajectory:
        trajectory = ruckig.Trajectory(self.dof)
        try:
            result = self._ruckig.calculate(inp, trajectory)
        except (ruckig.RuckigError, RuntimeError, ValueError) as exc:
            # RuckigError on invalid input; ValueError for result codes the binding
            # does not name (e.g. -101, trajectory duration too long).
            raise PlanningError(f"Ruckig rejected the motion: {exc}") from exc
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise PlanningError(f"Ruckig could not plan the motion: {result}")
        return trajectory

    def _inside_limits(self, trajectory: ruckig.Trajectory) -> bool:
        for extrema, low, high in zip(trajectory.position_extrema, self.limits.lower,
                                      self.limits.upper, strict=True):
            if extrema.min < low - POSITION_SLACK or extrema.max > high + POSITION_SLACK:
                return False
        return True

    def _check_inside(self, q: FloatArray, what: str) -> None:
        low, high = self.limits.lower - POSITION_SLACK, self.limits.upper + POSITION_SLACK
        outside = ~np.isfinite(q) | (q < low) | (q > high)
        if np.any(outside):
            i = int(np.argmax(outside))
            raise PlanningError(
                f"{what}[{i}] = {q[i]:.6g} rad is outside "
                f"[{self.limits.lower[i]:.6g}, {self.limits.upper[i]:.6g}] rad"
            )


def _within(state: Setpoint, limits: KinematicLimits) -> bool:
    """Tell whether ``state`` is inside ``limits``, so that Ruckig needs no brake phase.

    A state faster than the limits (a preemption at a lower speed) would make
    Ruckig brake at the slowed-down jerk: far past the robot's own velocity and
    position limits, or no plan at all.  Such a state brakes at full limits first.
    """
    slack = 1.0 + 1e-9
    dq_at_zero_ddq = state.dq + state.ddq * np.abs(state.ddq) / (2.0 * limits.jerk)
    return bool(
        np.all(np.abs(state.ddq) <= limits.acceleration * slack)
        and np.all(np.abs(state.dq) <= limits.velocity * slack)
        and np.all(np.abs(dq_at_zero_ddq) <= limits.velocity * slack)
    )


def _end_state(trajectory: ruckig.Trajectory) -> Setpoint:
    q, dq, ddq = trajectory.at_time(float(trajectory.duration))
    return Setpoint(np.array(q), np.array(dq), np.array(ddq))
