"""Streamed targets: what teleoperation and policies send at 10–100 Hz.

Three kinds of stream message, each with a session (one per stream: a stop
ends the session for good), a sequence number (older or repeated numbers are
ignored and counted) and the sender's timeout (the watchdog brings the arm to
rest when no message came for that long):

- joint position targets: each new target is planned by Ruckig from the
  commanded state, jerk-limited, so a 30 Hz stream becomes smooth motion at
  the loop rate (servo mode);
- joint velocities, and
- a Cartesian twist of the tool in the base or tool frame, turned into joint
  velocities every tick by damped least squares (damping grows near a
  singularity; a 5-DOF arm gets the nearest twist it can do, and the rest is
  reported as dropped).

Velocities are followed by :class:`VelocityTracker`: every tick Ruckig plans
from the commanded state to the wanted velocity under the joint limits and the
loop takes the first tick of that plan, so the motion stays jerk-limited however
the wanted velocity jumps.  A joint heading for a position limit is slowed in
time to stop at it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import ruckig

from armd.kinematics import Kinematics
from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Motion, PlanningError, Setpoint

if TYPE_CHECKING:
    from armd.loop.follow import TrackingMotion

#: Default and largest watchdog timeout a sender may ask for [s].
DEFAULT_TIMEOUT, MAX_TIMEOUT = 0.2, 2.0
#: Smallest singular value below which the twist solver adds damping [m/rad, 1].
SINGULAR_VALUE = 0.04
#: Largest damping, reached at a singularity [-].
MAX_DAMPING = 0.04
#: Share of the distance to a position limit a streamed velocity may plan to use [-],
#: and the distance kept clear of it [rad].
SAFETY, LIMIT_MARGIN = 0.9, 1e-3


#: ``follow`` modes of a joint stream.
FOLLOW_MODES = ("track", "rest")


@dataclass(frozen=True)
class TrackOptions:
    """How a joint or chunk stream message is followed (its own fields).

    Attributes:
        follow: ``track`` (the default, and always for chunks): the targets are
            a reference trajectory, placed on a timeline, buffered, interpolated
            and tracked within the limits; ``rest``: each target is planned to
            rest, one braking distance behind a moving stream.
        stamp: when the target is meant for [s, the daemon's loop clock], or
            None: its arrival (with the jitter smoothed out).
        delay: the jitter buffer [s], or None: automatic (two input periods for
            prompt, clean targets; more for late or noisy ones; at most 0.25 s).
        max_step: a target further than this from the reference is dropped [rad],
            or None: it is followed at the limits (clamped).
        dt: spacing of a chunk's rows [s] (0 for a single target).
        t0: when a chunk's first row is meant for [s, daemon clock], or None.
    """

    follow: str = "track"
    stamp: float | None = None
    delay: float | None = None
    max_step: float | None = None
    dt: float = 0.0
    t0: float | None = None


@dataclass(frozen=True)
class StreamCommand:
    """One validated stream message.

    Attributes:
        session: the stream it belongs to.
        seq: its sequence number (increasing within a session).
        timeout: the sender's watchdog timeout [s].
        type: ``joint``, ``velocity`` or ``twist``.
        values: joint positions [rad] (joint), joint velocities [rad/s]
            (velocity), or the twist (vx, vy, vz [m/s], wx, wy, wz [rad/s]).
        frame: ``base`` or ``tool``: the frame of a twist.
        speed: fraction of the joint limits used to follow, in (0, 1].
        sender: who sent it (its zenoh session's id, or "" when it did not say):
            a session belongs to its sender, so another sender's messages,
            whatever their ``seq``, never lock it out.
        track: how joint targets and chunks are followed.
        received: when it arrived [s, loop clock], or None (then: the tick
            that applies it).
    """

    session: str
    seq: int
    timeout: float
    type: str
    values: FloatArray = field(repr=False)
    frame: str = "base"
    speed: float = 1.0
    sender: str = ""
    track: TrackOptions = TrackOptions()
    received: float | None = None

    @property
    def key(self) -> tuple[str, str]:
        """The stream it belongs to: (sender, session)."""
        return (self.sender, self.session)

    @property
    def tracked(self) -> bool:
        """Whether it goes on a timeline (a chunk, or joint targets tracked): every one counts."""
        return self.type == "chunk" or (self.type == "joint" and self.track.follow == "track")


class VelocityTracker:
    """Follows a wanted joint velocity, jerk-limited, replanned every tick.

    Args:
        limits: the joint limits to follow with (positions and rates, scaled by speed).
        start: the commanded state to start from.
        t: loop time of ``start`` [s].
        wanted: gives the wanted joint velocity [rad/s] at a commanded state.
        full_limits: the robot's own limits, to brake a state beyond ``limits``.
    """

    def __init__(self, limits: KinematicLimits, start: Setpoint, t: float,
                 wanted: Callable[[Setpoint], FloatArray],
                 full_limits: KinematicLimits | None = None) -> None:
        self.limits = limits
        self.full_limits = full_limits or limits
        self.wanted = wanted
        #: share of the wanted velocity followed, in (0, 1]: the collision guard's slowdown
        self.scale = 1.0
        self.target = start.q.copy()  # where it is; a stream has no end
        self._state = start
        self._t = t
        self._dof = len(start.q)
        self._ruckig = ruckig.Ruckig(self._dof)
        self._trajectory = ruckig.Trajectory(self._dof)
        self._brake = ruckig.Trajectory(self._dof)

    @property
    def duration(self) -> float:
        """A stream goes on until it is stopped."""
        return math.inf

    def done(self, t: float) -> bool:
        """Never: a stream ends by a stop, a goal or the watchdog."""
        return False

    def sample(self, t: float) -> Setpoint:
        """The commanded state at loop time ``t`` [s] (each tick advances from the last).

        The tick is planned toward the wanted velocity (capped near the limits);
        a joint that could then no longer stop before its limit, braking from
        the next tick on at the full limits, brakes from this tick instead.
        """
        step = t - self._t
        if step <= 0:
            return self._copy()
        state = self._state
        velocity = self._capped(self.wanted(state) * self.scale, state)
        after = self._advance(state, velocity, step)
        end = self._brake_end(after) + after.dq * step
        lim = self.limits
        late = ((after.dq > 0) & (velocity > 0) & (end >= lim.upper - LIMIT_MARGIN)) | \
               ((after.dq < 0) & (velocity < 0) & (end <= lim.lower + LIMIT_MARGIN))
        if np.any(late):
            velocity[late] = 0.0
            after = self._advance(state, velocity, step)
        self._state, self._t = after, t
        self.target = after.q.copy()
        return self._copy()

    def _advance(self, state: Setpoint, velocity: FloatArray, step: float) -> Setpoint:
        """The state ``step`` [s] along a plan from ``state`` to ``velocity`` [rad/s]."""
        inp = ruckig.InputParameter(self._dof)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = ruckig.Synchronization.No  # each joint on its own: no stretching
        inp.current_position = list(state.q)
        inp.current_velocity = list(state.dq)
        inp.current_acceleration = list(state.ddq)
        inp.target_velocity = list(velocity)
        inp.target_acceleration = [0.0] * self._dof
        self._plan(inp)
        duration = float(self._trajectory.duration)
        q, dq, ddq = (np.array(x) for x in self._trajectory.at_time(min(step, duration)))
        if step > duration:  # reached the velocity: cruise the rest of the step
            q = q + dq * (step - duration)
        return Setpoint(q, dq, ddq)

    def _plan(self, inp: ruckig.InputParameter) -> None:
        """Plan into ``self._trajectory``; a state beyond slowed limits brakes at the full ones.

        Raises:
            PlanningError: Ruckig cannot plan even at the full limits.
        """
        for limits in (self.limits, self.full_limits):
            inp.max_velocity = list(limits.velocity)
            inp.max_acceleration = list(limits.acceleration)
            inp.max_jerk = list(limits.jerk)
            try:
                result = self._ruckig.calculate(inp, self._trajectory)
            except (ruckig.RuckigError, RuntimeError, ValueError):
                continue
            if result in (ruckig.Result.Working, ruckig.Result.Finished):
                return
        raise PlanningError("Ruckig cannot follow the streamed velocity from this state")

    def _copy(self) -> Setpoint:
        s = self._state
        return Setpoint(s.q.copy(), s.dq.copy(), s.ddq.copy())

    def _capped(self, velocity: FloatArray, state: Setpoint) -> FloatArray:
        """Cap the wanted velocity by the distance left to each position limit.

        Braking from v at acceleration A and jerk J takes about v²/2A + v·A/J;
        the largest v that stops within the distance d left (less a margin) is
        the positive root of v² + 2(A²/J)v − 2Ad = 0.  The cap shrinks smoothly
        as a joint nears its limit; the exact check in :meth:`sample` covers
        what it ignores (the present acceleration).
        """
        lim = self.limits
        a_max, j_max = lim.acceleration, lim.jerk
        ramp = a_max * a_max / j_max

        def allowed(distance: FloatArray) -> FloatArray:
            d = np.maximum(SAFETY * distance - LIMIT_MARGIN, 0.0)
            cap: FloatArray = -ramp + np.sqrt(ramp * ramp + 2.0 * a_max * d)
            return cap

        upper = np.minimum(lim.velocity, allowed(lim.upper - state.q))
        lower = np.minimum(lim.velocity, allowed(state.q - lim.lower))
        bound: FloatArray = np.clip(velocity, -lower, upper)
        return bound

    def _brake_end(self, state: Setpoint) -> FloatArray:
        """Where each joint would come to rest braking now at the full limits [rad]."""
        inp = ruckig.InputParameter(self._dof)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = ruckig.Synchronization.No
        inp.current_position = list(state.q)
        inp.current_velocity = list(state.dq)
        inp.current_acceleration = list(state.ddq)
        inp.target_velocity = [0.0] * self._dof
        inp.target_acceleration = [0.0] * self._dof
        limits = self.full_limits
        inp.max_velocity = list(limits.velocity)
        inp.max_acceleration = list(limits.acceleration)
        inp.max_jerk = list(limits.jerk)
        try:
            self._ruckig.calculate(inp, self._brake)
        except (ruckig.RuckigError, RuntimeError, ValueError):
            return state.q + np.sign(state.dq) * np.inf  # cannot tell: brake
        return np.array(self._brake.at_time(float(self._brake.duration))[0])


class TwistSolver:
    """Joint velocities that give the tool a twist, by damped least squares.

    Args:
        kinematics: the robot's kinematics (the loop's own instance).
        limits: the joint velocity limits [rad/s] the answer is scaled into.
        idle: joints that must not move (a gripper).
    """

    def __init__(self, kinematics: Kinematics, limits: FloatArray, idle: FloatArray) -> None:
        self.kinematics = kinematics
        self.limits = limits
        self.moving = ~np.asarray(idle, dtype=bool)
        self.dropped = np.zeros(6)  # the part of the last twist the arm could not do

    def __call__(self, twist: FloatArray, frame: str, q: FloatArray) -> FloatArray:
        """Joint velocities [rad/s] for ``twist`` (v [m/s], w [rad/s]) in ``frame`` at ``q``."""
        _, rotation, jacobian = self.kinematics.placement_and_jacobian(q, self.kinematics.tool_id)
        wanted = twist.copy()
        if frame == "tool":
            wanted[:3] = rotation @ twist[:3]
            wanted[3:] = rotation @ twist[3:]
        jac = jacobian[:, self.moving]
        u, sigma, vt = np.linalg.svd(jac, full_matrices=False)
        smallest = sigma[-1] if sigma.size else 0.0
        damping = 0.0
        if smallest < SINGULAR_VALUE:
            damping = MAX_DAMPING**2 * (1.0 - (smallest / SINGULAR_VALUE) ** 2)
        gains = sigma / (sigma**2 + damping)
        dq_moving = vt.T @ (gains * (u.T @ wanted))
        dq = np.zeros(len(q))
        dq[self.moving] = dq_moving
        ratio = float(np.max(np.abs(dq) / self.limits))
        if ratio > 1.0:
            dq /= ratio  # same direction, within every joint's speed
        self.dropped = wanted - jacobian @ dq if ratio <= 1.0 else wanted - jacobian @ (dq * ratio)
        return dq


class StreamSession:
    """The stream being followed (or the last one), as state reports it.

    Attributes:
        session: its id.
        type: kind of its latest message.
        seq: sequence number of the latest message followed.
        timeout: the sender's watchdog timeout [s].
        last_at: loop time the latest message was followed [s].
        received: messages followed.
        ignored: messages ignored (out of order, repeated, after the session ended).
        active: still being followed.
        reason: why it ended, once it has.
        delay: the jitter buffer in use [s] (tracked streams), or None.
        covered_until: loop time the latest chunk's last row is meant for [s]: the
            watchdog counts from it when it is later than the latest message.
        held: why the collision guard holds the stream ("" when it does not): the
            arm brakes, and the stream's messages are tried, not followed.
        trial: while held, the follower the latest messages feed, tried on its
            first tick: followed if it moves the arm away, else dropped.
        trial_at: loop time that follower starts at [s].
    """

    __slots__ = ("active", "covered_until", "delay", "dropped_targets", "held", "ignored", "key",
                 "last_at", "reason", "received", "reported_at", "seq", "session", "timeout",
                 "trial", "trial_at", "type")

    def __init__(self, command: StreamCommand, t: float) -> None:
        self.session = command.session
        self.key = command.key
        self.type = command.type
        self.seq = command.seq - 1
        self.timeout = command.timeout
        self.last_at = t
        self.received = 0
        self.ignored = 0
        self.active = True
        self.reason = ""
        self.dropped_targets = 0  # joint targets the step governor (or lateness) refused
        self.reported_at = -math.inf  # loop time of the last target_dropped event [s]
        self.delay: float | None = None
        self.covered_until = -math.inf
        self.held = ""
        self.trial: Motion | VelocityTracker | TrackingMotion | None = None
        self.trial_at = -math.inf

    def to_wire(self, t: float, dropped: FloatArray | None) -> dict[str, object]:
        """The ``stream`` map of state at loop time ``t`` [s]."""
        wire: dict[str, object] = {
            "session": self.session, "type": self.type, "active": self.active,
            "seq": self.seq, "received": self.received, "ignored": self.ignored,
            "dropped_targets": self.dropped_targets,
            "age": round(t - self.last_at, 6), "timeout": self.timeout, "reason": self.reason}
        if self.delay is not None:
            wire["delay"] = round(self.delay, 6)
        if self.held:
            wire["held"] = self.held
        if dropped is not None and self.type == "twist":
            wire["dropped"] = [round(float(x), 6) for x in dropped]
        return wire
