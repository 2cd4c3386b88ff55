"""A joint stream followed as a reference trajectory: the motion the loop samples.

:class:`TrackingMotion` is to a joint (or chunk) stream what a planned motion
is to a goal: the loop samples it once per tick.  Each accepted stream message
puts its target(s) on a :class:`~armd.loop.tracking.Timeline` (at its stamp,
or its arrival), and each tick the :class:`~armd.loop.tracking.Tracker`
follows the timeline's smooth reference, within every joint limit whatever
arrives.  A gap between the arm and the reference (a stream that starts while
its targets move, a step) is closed by a planned offset rather than by the
tracker's slow correction; once the targets stop, a planned motion brings the
arm to rest on the last one.

Chunks (``{"type": "chunk", "q": rows, "dt", "t0"?}``): row k is meant to be
reached at ``t0 + k dt`` (default ``t0``: its arrival plus the delay), so it is
placed on the timeline at ``t0 + k dt - delay``.  Rows for times already
played are dropped (and counted), rows the reference already reads (up to the
played time plus the smoothing) are skipped: the path there stays as it was.
A chunk's last row is where its path ends: no extrapolation past it.  Where
the rest overlap targets already waiting, the two are cross-faded from the
first of them, the old one's weight falling from 1 to 0 along a quintic
smoothstep (zero slope and curvature at both ends) over the shortest fade that
keeps its acceleration and jerk within half the limits (at least 0.1 s, at
most the overlap), and the old targets after it are replaced: the reference
then has continuous position, velocity and acceleration across the switch,
and the tracker holds the limits in any case.
"""

from __future__ import annotations

import math

import numpy as np

from armd.loop.stream import StreamCommand
from armd.loop.tracking import ArrivalClock, Reference, Timeline, Tracker
from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Motion, PlanningError, Setpoint, TrajectoryPlanner

#: Peak second and third derivatives of the quintic smoothstep on [0, 1] [-].
SMOOTHSTEP_PEAK, SMOOTHSTEP_JERK = 10.0 / math.sqrt(3.0), 60.0
#: Share of the acceleration limit a chunk's cross-fade may ask for [-].
FADE_SHARE = 0.5
#: Furthest a target's stamp (a chunk's t0) may be ahead of its arrival [s]: beyond,
#: the sender's clock is wrong, and the target is refused (counted).
MAX_AHEAD = 1.0
#: Shortest cross-fade between chunks [s].
MIN_FADE = 0.1
#: Gap between the commanded state and the reference beyond which it is closed by a
#: planned offset rather than by the tracker's correction: position [rad], velocity [rad/s].
OFFSET_GAP = (0.005, 0.1)
#: Share of the limits an offset is planned with, at most and at least: what the
#: reference has left of them recently [-].
OFFSET_SHARE = (0.8, 0.2)
#: How fast the reference's remembered peak demand (|v|/V, |a|/A) decays [1/s].
DEMAND_DECAY = 2.0
#: How long after the reference last asked beyond the limits no offset is planned [s].
CALM = 0.1
#: An offset is planned again when the reference leaves this many times the share of
#: the limits it was planned with [-].
REPLAN_GAIN = 1.5


def smoothstep(x: FloatArray) -> FloatArray:
    """The quintic smoothstep 6x^5 - 15x^4 + 10x^3 on [0, 1] (clipped outside)."""
    s = np.clip(x, 0.0, 1.0)
    result: FloatArray = s * s * s * (s * (6.0 * s - 15.0) + 10.0)
    return result


class TrackingMotion:
    """Follows a joint stream's targets as a reference, one tick at a time.

    Args:
        key: the stream it follows: (sender, session).
        limits: the joint limits: the stream is followed within them scaled by
            ``speed``, and a state beyond those (from the motion before) is
            brought back within the limits themselves.
        dt: the control period [s].
        start: the commanded state to start from.
        t: loop time of ``start`` [s].
        delay: the jitter buffer [s], or None: automatic (see
            :class:`~armd.loop.tracking.Timeline`).
        max_step: targets further than this from the reference are dropped [rad].
        speed: fraction of the limits used to follow, in (0, 1].
    """

    def __init__(self, key: tuple[str, str], limits: KinematicLimits, dt: float,
                 start: Setpoint, t: float, delay: float | None,
                 max_step: float | None, speed: float = 1.0) -> None:
        self.key = key
        following = limits.scaled(speed)
        self.timeline = Timeline(delay, max_step=max_step, limits=following)
        self.clock = ArrivalClock()  # stamps for joint targets sent without one
        self.tracker = Tracker(following, dt, hard=limits)
        self.planner = TrajectoryPlanner(limits)
        self.speed = speed
        self._settle: tuple[float | None, Motion] | None = None  # (newest stamp, rest motion)
        self._offset: Motion | None = None  # the planned gap to the reference, closing
        self._demand = np.zeros_like(following.lower)  # the reference's recent peak demand
        self._unfollowable = -math.inf  # when the reference last asked beyond the limits [s]
        self._share = np.ones_like(following.lower)  # of the limits, the last plan tried
        self.dt = dt
        self.dropped = 0  # targets refused: beyond max_step, late, repeated
        self._state = start
        self._t = t
        self.target = start.q.copy()  # where it is: a stream has no end
        self.covered_until = -math.inf  # loop time the latest chunk row is meant for [s]

    @property
    def duration(self) -> float:
        """A stream goes on until it is stopped."""
        return math.inf

    def done(self, t: float) -> bool:
        """Never: a stream ends by a stop, a goal or the watchdog."""
        return False

    def add(self, command: StreamCommand, arrival: float) -> int:
        """Put a message's target(s) on the timeline; returns how many were refused.

        Refused: a target (or a whole chunk) meant for more than
        :data:`MAX_AHEAD` after its arrival, one for a time already played, a
        repeated stamp, one beyond ``max_step``.

        Args:
            command: a ``joint`` or ``chunk`` message of this stream.
            arrival: loop time it reached the loop [s].
        """
        options = command.track
        arrival = arrival if command.received is None else command.received
        meant = options.t0 if command.type == "chunk" else options.stamp
        if meant is not None and meant - arrival > MAX_AHEAD:  # a wrong clock, not a plan
            refused = len(command.values) if command.type == "chunk" else 1
        elif command.type != "chunk":
            stamp = self.clock.stamp(arrival) if options.stamp is None else options.stamp
            refused = 0 if self.timeline.add(stamp, command.values, arrival) else 1
        else:
            refused = self._add_chunk(command.values, options.dt, options.t0, arrival)
        self.dropped += refused
        return refused

    def _add_chunk(self, rows: FloatArray, spacing: float, t0: float | None,
                   arrival: float) -> int:
        """Place a chunk's rows; returns how many were for times already played."""
        timeline = self.timeline
        timeline.extrapolate = False  # the last row is where the chunk ends
        timeline.expect_period(spacing)
        delay = timeline.delay
        start = (arrival + delay if t0 is None else t0) - delay
        stamps: FloatArray = start + spacing * np.arange(len(rows), dtype=float)
        self.covered_until = max(self.covered_until, float(stamps[-1]) + delay)
        late = int(np.count_nonzero(stamps <= timeline.played))
        # the reference already reads the path up to played + w: rows before stay as they are
        keep = stamps > timeline.played + timeline.smoothing
        stamps, rows = stamps[keep], rows[keep]
        if not len(stamps):
            return late
        blended = self._cross_fade(stamps, rows)
        timeline.discard_from(float(stamps[0]))
        return late + sum(not timeline.add(float(s), q)
                          for s, q in zip(stamps, blended, strict=True))

    def _cross_fade(self, stamps: FloatArray, rows: FloatArray) -> FloatArray:
        """The chunk's rows blended into the path waiting on the timeline where they overlap.

        The fade lasts as long as the overlap, but no longer than it takes for
        the smoothstep's peak acceleration (5.77 gap / T^2) and jerk (60 gap /
        T^3) to stay within :data:`FADE_SHARE` of the limits, and at least
        :data:`MIN_FADE`: the newer chunk takes over as soon as the limits allow.
        """
        old_end = self.timeline.last_stamp
        if old_end is None or old_end <= stamps[0]:
            return rows
        old = np.array([self.timeline.position_at(float(s)) for s in stamps])
        lim = self.tracker.limits
        gap = np.abs(rows[0] - old[0]) / FADE_SHARE
        fade = max(math.sqrt(float(np.max(SMOOTHSTEP_PEAK * gap / lim.acceleration))),
                   math.cbrt(float(np.max(SMOOTHSTEP_JERK * gap / lim.jerk))), MIN_FADE)
        weight = smoothstep((stamps - stamps[0]) / min(fade, old_end - stamps[0]))[:, None]
        blended: FloatArray = (1.0 - weight) * old + weight * rows
        return blended

    def sample(self, t: float) -> Setpoint:
        """The commanded state at loop time ``t`` [s]: the tracker advanced tick by tick."""
        while self._t + 0.5 * self.dt < t:  # a missed tick is stepped through, not skipped
            self._t += self.dt
            self._state = self._next(self._t)
        state = self._state
        self.target = state.q.copy()
        return Setpoint(state.q.copy(), state.dq.copy(), state.ddq.copy())

    def _next(self, t: float) -> Setpoint:
        """The commanded state at tick time ``t`` [s], one tick after the last.

        The tracker follows the reference; once the reference has run out (no
        target came for a period past the newest), a time-optimal jerk-limited
        motion brings the arm to rest on the newest target, until a new one comes.
        """
        reference = self.timeline.sample(t)
        if reference is None:
            return self.tracker.step(self._state, Setpoint.at_rest(self._state.q))
        last, target = self.timeline.last_stamp, self.timeline.last_target
        if not self.timeline.ran_out or target is None:
            self._settle = None
            return self.tracker.step(self._state, self._with_offset(reference, t))
        if self._settle is None or self._settle[0] != last:
            motion = self._rest_on(target, t - self.dt)
            if motion is None:
                return self.tracker.step(self._state, reference)
            self._settle = (last, motion)
        return self._settle[1].sample(t)

    def _rest_on(self, target: FloatArray, t: float) -> Motion | None:
        """A direct time-optimal motion from now to rest on ``target``, or None.

        None (the tracker goes on, and this is tried again next tick) when the
        commanded state is beyond the following limits or the direct plan would
        leave the position limits: the planner would then brake first,
        synchronised, which is not the shortest stop for every joint.
        """
        try:
            motion = self.planner.to_position(self._state, target, t, self.speed)
        except PlanningError:
            return None
        return motion if len(motion.segments) == 1 else None

    def _with_offset(self, reference: Reference, t: float) -> Reference:
        """The reference plus the offset closing the gap from the commanded state to it.

        A gap larger than :data:`OFFSET_GAP` (a stream that starts or resumes
        while the reference moves, a step just followed at the limits) is not
        left to the tracker's saturated correction, which closes it slowly: it
        becomes an offset added to the reference, taken to zero by a
        time-optimal jerk-limited plan within the share of the limits the
        reference has left recently (:data:`OFFSET_SHARE`), planned again only
        when the tracker falls behind it (a plan from a state on it is its own
        remainder) or when the reference leaves much more room.  The tracker
        then follows a reference that starts where the arm is.  Only once the
        reference has kept within the limits for :data:`CALM`, and for a gap
        whose rates are within the plan's limits: a step is first followed by
        the tracker, then closed by an offset once it has settled; a path
        faster than the limits, or a gap opening faster than an offset could
        brake it, is left to the tracker.
        """
        share = self._room_left(reference, t)
        combined = reference
        if self._offset is not None:
            combined = _shifted(reference, self._offset.sample(t))
            if self._offset.done(t):
                self._offset = None
        coasting = self.tracker.advance(self._state, self._state.ddq)  # no jerk this tick
        gap_q = np.max(np.abs(combined.q - coasting.q))
        gap_v = np.max(np.abs(combined.dq - coasting.dq))
        roomier = self._offset is not None and bool(np.any(share >= REPLAN_GAIN * self._share))
        if (gap_q <= OFFSET_GAP[0] and gap_v <= OFFSET_GAP[1] and not roomier) \
                or t - self._unfollowable < CALM:
            return combined
        gap = Setpoint(coasting.q - reference.q, coasting.dq - reference.dq,
                       coasting.ddq - reference.ddq)
        self._share = share  # tried with it: more room is judged against this
        offset = self._plan_offset(gap, share, t)
        if offset is None:
            return combined
        self._offset = offset
        return _shifted(reference, offset.sample(t))

    def _room_left(self, reference: Reference, t: float) -> FloatArray:
        """The share of the limits the reference has left recently, per joint [-].

        Remembers its peak demand (|v| / V, |a| / A, decaying at
        :data:`DEMAND_DECAY`), and when it last asked beyond the limits.
        """
        lim = self.tracker.limits
        demand = np.maximum(np.abs(reference.dq) / lim.velocity,
                            np.abs(reference.ddq) / lim.acceleration)
        fading = self._demand - DEMAND_DECAY * self.dt
        if np.all(demand < 1.0):
            self._demand = np.maximum(demand, fading)
        else:  # a step, or a path faster than the limits: the tracker's, for a while
            self._demand, self._unfollowable = fading, t
        most, least = OFFSET_SHARE
        share: FloatArray = np.clip(1.0 - self._demand, least, most)
        return share

    def _plan_offset(self, gap: Setpoint, share: FloatArray, t: float) -> Motion | None:
        """The offset from ``gap`` to zero within ``share`` of the limits, or None.

        None when the gap's velocity or acceleration is beyond those limits
        (the plan would brake first, far off) or Ruckig fails.
        """
        lim = self.tracker.limits
        anywhere = np.full_like(share, np.inf)  # an offset has no position limits
        room = KinematicLimits(-anywhere, anywhere, lim.velocity * share,
                               lim.acceleration * share, lim.jerk * share)
        if np.any(np.abs(gap.dq) > room.velocity) or np.any(np.abs(gap.ddq) > room.acceleration):
            return None
        try:
            return TrajectoryPlanner(room).to_position(gap, np.zeros_like(share), t)
        except PlanningError:
            return None


def _shifted(reference: Reference, offset: Setpoint) -> Reference:
    """``reference`` moved by ``offset`` (positions, velocities, accelerations)."""
    return Reference(reference.q + offset.q, reference.dq + offset.dq,
                     reference.ddq + offset.ddq)
