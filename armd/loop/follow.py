"""A joint stream followed as a reference trajectory: the motion the loop samples.

:class:`TrackingMotion` is to a joint (or chunk) stream what a planned motion
is to a goal: the loop samples it once per tick.  Each accepted stream message
puts its target(s) on a :class:`~armd.loop.tracking.Timeline` (at its stamp,
or its arrival), and each tick the :class:`~armd.loop.tracking.Tracker`
follows the timeline's smooth reference, within every joint limit whatever
arrives.

Chunks (``{"type": "chunk", "q": rows, "dt", "t0"?}``): row k is meant to be
reached at ``t0 + k dt`` (default ``t0``: its arrival plus the delay), so it is
placed on the timeline at ``t0 + k dt - delay``.  Where a chunk overlaps targets
already waiting, the two are cross-faded over the overlap, the old one's weight
falling from 1 to 0 along a quintic smoothstep (zero slope and curvature at both
ends), and the old targets are replaced: the reference then has continuous
position, velocity and acceleration across the switch, and the tracker holds
the limits in any case.
"""

from __future__ import annotations

import math

import numpy as np

from armd.loop.stream import StreamCommand
from armd.loop.tracking import Timeline, Tracker
from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Setpoint


def smoothstep(x: FloatArray) -> FloatArray:
    """The quintic smoothstep 6x^5 - 15x^4 + 10x^3 on [0, 1] (clipped outside)."""
    s = np.clip(x, 0.0, 1.0)
    result: FloatArray = s * s * s * (s * (6.0 * s - 15.0) + 10.0)
    return result


class TrackingMotion:
    """Follows a joint stream's targets as a reference, one tick at a time.

    Args:
        key: the stream it follows: (sender, session).
        limits: the joint limits (scaled by the stream's speed).
        dt: the control period [s].
        start: the commanded state to start from.
        t: loop time of ``start`` [s].
        delay: the jitter buffer [s], or None: two input periods.
        max_step: targets further than this from the reference are dropped [rad].
    """

    def __init__(self, key: tuple[str, str], limits: KinematicLimits, dt: float,
                 start: Setpoint, t: float, delay: float | None,
                 max_step: float | None) -> None:
        self.key = key
        self.timeline = Timeline(delay, max_step=max_step)
        self.tracker = Tracker(limits, dt)
        self.dt = dt
        self.dropped = 0  # targets refused: beyond max_step, late, repeated
        self._state = start
        self._t = t
        self.target = start.q.copy()  # where it is: a stream has no end

    @property
    def duration(self) -> float:
        """A stream goes on until it is stopped."""
        return math.inf

    def done(self, t: float) -> bool:
        """Never: a stream ends by a stop, a goal or the watchdog."""
        return False

    def add(self, command: StreamCommand, arrival: float) -> int:
        """Put a message's target(s) on the timeline; returns how many were refused.

        Args:
            command: a ``joint`` or ``chunk`` message of this stream.
            arrival: loop time it reached the loop [s].
        """
        options = command.track
        arrival = arrival if command.received is None else command.received
        if command.type != "chunk":
            stamp = arrival if options.stamp is None else options.stamp
            refused = 0 if self.timeline.add(stamp, command.values) else 1
        else:
            refused = self._add_chunk(command.values, options.dt, options.t0, arrival)
        self.dropped += refused
        return refused

    def _add_chunk(self, rows: FloatArray, spacing: float, t0: float | None,
                   arrival: float) -> int:
        delay = self.timeline.delay
        start = (arrival + delay if t0 is None else t0) - delay
        stamps: FloatArray = start + spacing * np.arange(len(rows), dtype=float)
        blended = self._cross_fade(stamps, rows)
        self.timeline.discard_from(float(stamps[0]))
        return sum(not self.timeline.add(float(s), q) for s, q in zip(stamps, blended,
                                                                        strict=True))

    def _cross_fade(self, stamps: FloatArray, rows: FloatArray) -> FloatArray:
        """The chunk's rows blended with what waits on the timeline where they overlap."""
        old_end = self.timeline.last_stamp
        if old_end is None or old_end <= stamps[0]:
            return rows
        old = np.array([self.timeline.position_at(float(s)) for s in stamps])
        weight = smoothstep((stamps - stamps[0]) / (old_end - stamps[0]))
        overlap = stamps <= old_end
        blended = rows.copy()
        blended[overlap] = ((1.0 - weight[overlap, None]) * old[overlap]
                            + weight[overlap, None] * rows[overlap])
        return blended

    def sample(self, t: float) -> Setpoint:
        """The commanded state at loop time ``t`` [s]: the tracker advanced tick by tick."""
        while self._t + 0.5 * self.dt < t:  # a missed tick is stepped through, not skipped
            self._t += self.dt
            reference = self.timeline.sample(self._t)
            self._state = self.tracker.step(
                self._state, reference if reference is not None
                else Setpoint.at_rest(self._state.q))
        state = self._state
        self.target = state.q.copy()
        return Setpoint(state.q.copy(), state.dq.copy(), state.ddq.copy())
