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

A stop cannot fail.  Ruckig's time-synchronised Velocity-interface plan is
tried first (every joint stops at the same instant); Ruckig 0.19 rejects it for
some reachable moving states (its synchronisation step fails, e.g. when two
joints with the same limits need the same stop time and start beyond the
acceleration limit), and a failed stop used to become a loop fault with an
abrupt hold.  So the planner falls back, in order, to:

1. the same plan without synchronisation: each joint stops as soon as it can
   (so far this alone has covered every failure of the first);
2. :class:`AnalyticBrake` for every joint: the same time-optimal one-joint
   stop in closed form, which exists from every finite state: ramp an
   acceleration beyond the limit back to it at full jerk, then bring
   acceleration and velocity to zero with at most the limit.  Planning the
   joints one by one with Ruckig would add nothing: an unsynchronised plan
   already is each joint's own plan, so a joint that fails it fails alone too.

Every step keeps jerk within the limit and brings an acceleration beyond the
limit back at full jerk; only the first keeps joints synchronised, which a stop
does not need (and an unsynchronised stop goes no further than braking needs,
while a synchronised one stretches the quicker joints' stops).  A plan Ruckig
returns that does not end at rest counts as a failure.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import ruckig

from armd.errors import ArmdError
from armd.robot import FloatArray, Robot

#: Numeric slack on position limits [rad] (Ruckig's own precision is ~1e-8).
POSITION_SLACK = 1e-6
#: Largest speed [rad/s] and acceleration [rad/s^2] a Ruckig stop may leave at its
#: end to be used (its own residuals are ~1e-14).
REST_TOLERANCE = 1e-9
#: Errors Ruckig raises for input it rejects; ValueError for result codes the
#: binding does not name (e.g. -101, trajectory duration too long).
_RUCKIG_ERRORS = (ruckig.RuckigError, RuntimeError, ValueError)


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
    trajectory: ruckig.Trajectory | JointwiseBrake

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


class Bound(NamedTuple):
    """Extreme positions of one joint over a profile, as Ruckig reports them.

    Attributes:
        min: lowest position [rad].
        max: highest position [rad].
    """

    min: float
    max: float


class AnalyticBrake:
    """The time-optimal jerk-limited stop of one joint, in closed form.

    From any state: an acceleration beyond ``a_max`` is first ramped back to it
    at full jerk; then acceleration and velocity are brought to zero at full
    jerk, through a braking peak of sqrt(J v + a^2 / 2) or a hold at
    ``a_max`` when that peak is beyond it.  The velocity limit plays no part:
    the fastest stop is also the one that strays least from the present speed
    (the peak speed is v + a|a| / 2J, reached while a is ramped to zero).

    Args:
        q: position [rad].
        v: velocity [rad/s].
        a: acceleration [rad/s^2].
        a_max: acceleration limit [rad/s^2], > 0.
        j_max: jerk limit [rad/s^3], > 0.
    """

    def __init__(self, q: float, v: float, a: float, a_max: float, j_max: float) -> None:
        self.phases = _brake_phases(v, a, a_max, j_max)
        self.knots = _knots(q, v, a, self.phases)
        self.times = list(np.cumsum([0.0] + [d for _, d in self.phases]))
        self.duration = float(self.times[-1])

    def at_time(self, t: float) -> tuple[float, float, float]:
        """Position [rad], velocity [rad/s], acceleration [rad/s^2] ``t`` [s] after the start."""
        if t >= self.duration:
            return self.knots[-1][0], 0.0, 0.0
        k = min(max(bisect.bisect_right(self.times, t) - 1, 0), len(self.phases) - 1)
        return _advance(self.knots[k], self.phases[k][0], max(t - self.times[k], 0.0))

    @property
    def extrema(self) -> Bound:
        """Lowest and highest position over the stop [rad]."""
        q = [knot[0] for knot in self.knots]
        for (jerk, duration), knot in zip(self.phases, self.knots, strict=False):
            turns = _zero_speed_times(knot, jerk, duration)
            q.extend(_advance(knot, jerk, tau)[0] for tau in turns)
        return Bound(min(q), max(q))


class JointwiseBrake:
    """A stop planned joint by joint, shaped like a Ruckig trajectory for :class:`Segment`.

    Each joint stops when its own brake ends and then stays at rest.

    Args:
        joints: one brake per joint.
    """

    def __init__(self, joints: Sequence[AnalyticBrake]) -> None:
        self.joints = tuple(joints)
        self.duration = max(joint.duration for joint in self.joints)

    def at_time(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """Positions [rad], speeds [rad/s], accelerations [rad/s^2] ``t`` [s] after the start."""
        q, dq, ddq = zip(*(joint.at_time(min(t, joint.duration)) for joint in self.joints),
                         strict=True)
        return list(q), list(dq), list(ddq)

    @property
    def position_extrema(self) -> list[Bound]:
        """Lowest and highest position of each joint over the stop [rad].

        Exact, unlike Ruckig 0.19's for its Velocity-interface plans, which can
        report 0.0 rad (seemingly from the unused phase of its brake profile).
        """
        return [joint.extrema for joint in self.joints]


def _brake_phases(v: float, a: float, a_max: float, j_max: float) -> list[tuple[float, float]]:
    """Constant-jerk phases (jerk [rad/s^3], duration [s]) of the fastest stop from (v, a)."""
    phases = []
    if abs(a) > a_max:  # back within the limit at full jerk first
        ramp = (abs(a) - a_max) / j_max
        jerk = -math.copysign(j_max, a)
        phases.append((jerk, ramp))
        v, a = v + a * ramp + jerk * ramp * ramp / 2.0, math.copysign(a_max, a)
    return [phase for phase in phases + _stop_phases(v, a, a_max, j_max) if phase[1] > 0.0]


def _stop_phases(v: float, a: float, a_max: float, j_max: float) -> list[tuple[float, float]]:
    """Phases that bring (v, a) with |a| <= a_max to rest soonest: brake, hold, release."""
    sign = 1.0 if v + a * abs(a) / (2.0 * j_max) >= 0.0 else -1.0
    v, a = sign * v, sign * a  # mirrored so that braking is a negative acceleration
    peak = math.sqrt(max(j_max * v + a * a / 2.0, 0.0))
    hold = 0.0
    if peak > a_max:
        hold = max((v + a * a / (2.0 * j_max) - a_max * a_max / j_max) / a_max, 0.0)
        peak = a_max
    return [(-sign * j_max, max(a + peak, 0.0) / j_max), (0.0, hold),
            (sign * j_max, peak / j_max)]


#: One joint's (position [rad], velocity [rad/s], acceleration [rad/s^2]).
_JointState = tuple[float, float, float]


def _advance(state: _JointState, jerk: float, tau: float) -> _JointState:
    """(q, v, a) after ``tau`` [s] at constant ``jerk`` [rad/s^3] from ``state``."""
    q, v, a = state
    return (q + tau * (v + tau * (a / 2.0 + tau * jerk / 6.0)),
            v + tau * (a + tau * jerk / 2.0), a + tau * jerk)


def _knots(q: float, v: float, a: float, phases: list[tuple[float, float]]) -> list[_JointState]:
    """The state at the start of each phase, then the end state (at rest up to rounding)."""
    knots = [(q, v, a)]
    for jerk, duration in phases:
        knots.append(_advance(knots[-1], jerk, duration))
    return knots


def _zero_speed_times(state: _JointState, jerk: float, duration: float) -> list[float]:
    """Times in (0, ``duration``) [s] at which the velocity crosses zero in one phase."""
    _, v, a = state
    if jerk == 0.0:
        roots = [-v / a] if a != 0.0 else []
    else:
        disc = a * a - 2.0 * jerk * v
        roots = [] if disc < 0.0 else [(-a + s * math.sqrt(disc)) / jerk for s in (-1.0, 1.0)]
    return [tau for tau in roots if 0.0 < tau < duration]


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
        #: Stops that needed a fallback, by kind: ``unsynchronized`` and ``analytic``.
        self.brake_fallbacks: Counter[str] = Counter()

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
        """A jerk-limited stop at full limits from ``start``, beginning at loop time ``t`` [s].

        It cannot fail for a finite ``start`` (see the module docstring for the
        fallbacks): jerk stays within the limit, an acceleration beyond the limit
        is ramped back at full jerk, and every joint ends at rest.

        Raises:
            PlanningError: ``start`` is not finite, or so far beyond the limits that
                the stop itself overflows floating point (speeds beyond ~1e154 rad/s or
                accelerations ~1e100 rad/s^2).
        """
        return Motion([Segment(t, self._plan_rest(start, self.limits))])

    def _plan(
        self, start: Setpoint, target: FloatArray, limits: KinematicLimits
    ) -> ruckig.Trajectory:
        """A rest-to-target plan, time-synchronised; each joint on its own if that fails.

        Ruckig's synchronisation step fails for a few states (joints with equal
        limits in mirrored states); the unsynchronised plan is as smooth and as
        limited, only the joints arrive one after the other.
        """
        inp = self._input(start, limits)
        inp.control_interface = ruckig.ControlInterface.Position
        inp.target_position = list(target)
        inp.target_velocity = [0.0] * self.dof
        inp.target_acceleration = [0.0] * self.dof
        try:
            return self._calculate(inp)
        except PlanningError:
            inp.synchronization = ruckig.Synchronization.No
            return self._calculate(inp)

    def _plan_rest(
        self, start: Setpoint, limits: KinematicLimits
    ) -> ruckig.Trajectory | JointwiseBrake:
        """A stop at ``limits`` that cannot fail: synchronised, else by the fallbacks.

        Raises:
            PlanningError: ``start`` is not finite, or the stop overflows.
        """
        synchronized = self._rest_trajectory(start, limits, ruckig.Synchronization.Time)
        if synchronized is not None:
            return synchronized
        _check_finite(start)  # only now: it costs more than the plan
        unsynchronized = self._rest_trajectory(start, limits, ruckig.Synchronization.No)
        if unsynchronized is not None:
            self.brake_fallbacks["unsynchronized"] += 1
            return unsynchronized
        self.brake_fallbacks["analytic"] += 1
        return _analytic_brake(start, limits)

    def _rest_trajectory(
        self, start: Setpoint, limits: KinematicLimits, synchronization: ruckig.Synchronization
    ) -> ruckig.Trajectory | None:
        """Ruckig's stop with ``synchronization``, or None when it fails or does not end at rest."""
        inp = self._input(start, limits)
        inp.synchronization = synchronization
        return _calculate_rest(self._ruckig, inp, self.dof)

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
        except _RUCKIG_ERRORS as exc:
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


def _calculate_rest(
    planner: ruckig.Ruckig, inp: ruckig.InputParameter, dof: int
) -> ruckig.Trajectory | None:
    """Ruckig's stop to zero velocity and acceleration from ``inp``'s state and limits.

    Returns:
        The trajectory, or None when Ruckig fails or its plan does not end at rest.
    """
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.target_velocity = [0.0] * dof
    inp.target_acceleration = [0.0] * dof
    trajectory = ruckig.Trajectory(dof)
    try:
        result = planner.calculate(inp, trajectory)
    except _RUCKIG_ERRORS:
        return None
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        return None
    duration = float(trajectory.duration)
    if not math.isfinite(duration):
        return None
    _, dq, ddq = trajectory.at_time(duration)
    at_rest = all(abs(x) <= REST_TOLERANCE for x in (*dq, *ddq))  # False for NaN
    return trajectory if at_rest else None


def _analytic_brake(start: Setpoint, limits: KinematicLimits) -> JointwiseBrake:
    """Every joint's time-optimal stop from ``start``, in closed form.

    Raises:
        PlanningError: the stop overflows floating point.
    """
    brake = JointwiseBrake([
        AnalyticBrake(float(q), float(v), float(a), float(a_max), float(j_max))
        for q, v, a, a_max, j_max in zip(start.q, start.dq, start.ddq, limits.acceleration,
                                         limits.jerk, strict=True)])
    if not np.all(np.isfinite(_end_state(brake).q)) or not math.isfinite(brake.duration):
        raise PlanningError("the stop from this state overflows floating point")
    return brake


def _check_finite(state: Setpoint) -> None:
    """Raise PlanningError naming the first joint of ``state`` that is not finite."""
    for name, values in zip(("q", "dq", "ddq"), state, strict=True):
        bad = ~np.isfinite(values)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise PlanningError(f"start {name}[{i}] = {values[i]} is not finite")


def _end_state(trajectory: ruckig.Trajectory | JointwiseBrake) -> Setpoint:
    q, dq, ddq = trajectory.at_time(float(trajectory.duration))
    return Setpoint(np.array(q), np.array(dq), np.array(ddq))
