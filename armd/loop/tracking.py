"""Streamed joint targets followed as a reference trajectory, tick by tick.

Pure and tick-driven (no zenoh, no asyncio): the control loop feeds every
accepted stream message to :meth:`Timeline.add` and, once per tick, samples
:meth:`Timeline.sample` and hands the reference to :meth:`Tracker.step`
(:class:`armd.loop.follow.TrackingMotion` does both, and closes large gaps).

:class:`Timeline` is a jitter buffer and the reference.  Targets are placed on
loop time by their stamps (:class:`ArrivalClock` stamps the ones sent without),
kept sorted and bounded, and played back ``delay`` seconds behind: by default
just enough for the smoothing to read only targets that have come (two input
periods for prompt, clean targets).  The reference is the piecewise-linear
path through the targets smoothed by a centred kernel of two boxes, one input
period wide each by default (the uniform cubic B-spline of the targets):
zero-phase, so no lag beyond the buffer, with its acceleration about the
targets' own.  Noisy targets widen the boxes (and the delay) until the noise
takes at most half the acceleration limit.  Past the newest target the path
is extrapolated for one input period, then returns to and holds the last
target.  The smoothing is computed in closed form (:class:`Polyline`).

:class:`Tracker` turns the reference into the commanded state of the next
tick: feed-forward of the reference's acceleration and velocity, plus linear
position → velocity → acceleration corrections with nested saturations (a
triple pole at ``bandwidth``).  The wanted jerk then goes through a guard that
holds every limit by construction: the next acceleration is clipped so that
|jerk| <= J, |a| <= A, the velocity reached after ramping the acceleration to
zero at J stays within V, and the time-optimal stop at (A, J) from the next
state (see :class:`armd.trajectory.AnalyticBrake`) stays inside the position
limits less a small margin.
"""

from __future__ import annotations

import bisect
import itertools
from collections import deque

import numpy as np
import numpy.typing as npt

from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Setpoint

#: Targets kept on the timeline.
CAPACITY = 256
#: Largest automatic playback delay [s].
MAX_DELAY = 0.25
#: Input period assumed until two targets have come [s].
DEFAULT_PERIOD = 0.02
#: Targets whose spacing estimates the input period (and whose roughness, the noise).
PERIOD_WINDOW = 24
#: Fastest rate at which the delay moves towards what it should be [s per s].
DELAY_SLEW = 0.1
#: Shortest smoothing half-width, as a share of the input period [-].
MIN_SMOOTHING = 0.5
#: Share of the acceleration limit that the target noise may take in the reference [-].
NOISE_SHARE = 0.5
#: Share of the way an arrival pulls the smoothed arrival clock [-].
CLOCK_GAIN = 0.1
#: Input periods an arrival may be off its predicted stamp before the clock follows it.
CLOCK_RESYNC = 2.0
#: Least share of the acceleration limit left to the tracker's correction [-].
CORRECTION_FLOOR = 0.25
#: Share of that correction the velocity correction may ask for within the velocity
#: loop's time constant [-].
NESTED = 0.5
#: Distance the guard keeps from the position limits [rad].
POSITION_MARGIN = 1e-4
#: Share of the velocity limit the guard keeps clear (absorbs rounding) [-].
VELOCITY_MARGIN = 1e-5
#: Bisection steps of the position guard (resolution 2 J dt / 2**steps).
_BISECTIONS = 14
#: Targets between two noise estimates [-].
NOISE_EVERY = 4
#: How long a noise estimate holds the smoothing wide [s].
NOISE_MEMORY = 2.0
#: The third difference of white noise of standard deviation s has a 75th percentile
#: of its absolute value of about this times s (1.15 sqrt(20); a step in the targets
#: touches fewer than a quarter of them, and a still stretch is not remembered).
_THIRD_DIFFERENCE_P75 = 1.15 * float(np.sqrt(20.0))


#: The reference at one instant: positions [rad], velocities [rad/s] and
#: accelerations [rad/s^2], the same triple as a commanded state.
Reference = Setpoint


class ArrivalClock:
    """Stamps for targets sent without one: their arrival times, jitter smoothed out.

    A periodic sender's messages arrive with jitter (scheduling, the network,
    the ingestion's polling); placed at their raw arrival times, the path
    through them would wiggle in time, and so in velocity.  Each arrival is
    stamped instead on the sender's grid as predicted (the previous stamp plus
    a whole number of median arrival spacings, more than one after a gap),
    moved :data:`CLOCK_GAIN` of the way towards the arrival.  An arrival more
    than :data:`CLOCK_RESYNC` periods off its stamp (a new rate, a long
    stall) is stamped as it is.
    """

    def __init__(self) -> None:
        self._last: float | None = None
        self._arrivals: deque[float] = deque(maxlen=PERIOD_WINDOW)

    def stamp(self, arrival: float) -> float:
        """The stamp [s] of a target that arrived at loop time ``arrival`` [s]."""
        self._arrivals.append(arrival)
        last = self._last
        gaps = np.diff(np.asarray(self._arrivals))
        gaps = gaps[gaps > 0]
        stamp = arrival
        if last is not None and gaps.size:
            period = float(np.median(gaps))
            predicted = last + period * max(round((arrival - last) / period), 1)
            if abs(arrival - predicted) <= CLOCK_RESYNC * period:
                stamp = predicted + CLOCK_GAIN * (arrival - predicted)
            stamp = max(stamp, last + 1e-6)
        self._last = stamp
        return stamp


class Timeline:
    """Jitter buffer of streamed targets and the smooth reference through them.

    The reference at loop time t is the path through the targets (straight
    between them) at ``tau = t - delay``, smoothed by a centred kernel: two
    boxes in a row, of widths b1 >= b2, which reaches ``w = (b1 + b2) / 2``
    either side.  With b1 the input period P the smoothed path is the
    quadratic B-spline of the targets smoothed once more: its acceleration
    stays within about the targets' own (b1 = b2 = P is the cubic B-spline).
    To be a function of targets that have arrived, the reach ``tau + w`` must
    lie before the stamp of a target that has come: with lateness L (how long
    after its stamp a target arrives, the 90th percentile of the recent
    ones), that takes ``delay >= P + w + L``.  The automatic delay is exactly
    that, with ``w`` the larger of ``P - L`` (two periods in all) and what the
    targets' noise needs to stay within :data:`NOISE_SHARE` of the
    acceleration limit (then b1 = b2 = w); a delay given by the sender sets
    ``w`` to what fits in it (b2 shrinks first, then b1: with less than half
    a period to spare the acceleration comes in pulses).

    Args:
        delay: playback delay [s]; None: automatic (see above), at most ``max_delay``.
        max_step: largest distance [rad] (any joint) a target may be from the
            current reference to be accepted; None: accept it (the tracker then
            follows it at the limits).
        limits: the joint limits, whose acceleration limits the targets' noise
            may take a share of; None: no noise allowance.
        capacity: targets kept.
        max_delay: cap of the automatic delay [s].
    """

    def __init__(self, delay: float | None = None, max_step: float | None = None,
                 limits: KinematicLimits | None = None, capacity: int = CAPACITY,
                 max_delay: float = MAX_DELAY) -> None:
        self.fixed_delay = delay
        self.max_step = max_step
        self.limits = limits
        self.extrapolate = True  # off for chunks: a chunk's last row is where it ends
        self.capacity = capacity
        self.max_delay = max_delay
        self._stamps: list[float] = []
        self._targets: list[FloatArray] = []
        self._line: Polyline | None = None  # the path, built when first needed
        self._recent: deque[tuple[float, FloatArray]] = deque(maxlen=PERIOD_WINDOW)
        self._lateness: deque[float] = deque(maxlen=PERIOD_WINDOW)
        self._period = DEFAULT_PERIOD
        self._noise_needs: deque[tuple[float, float]] = deque()  # (stamp, width needed [s])
        self._noise_width = 0.0  # the widest of them [s]
        self._noted = 0  # targets noted
        self._wanted_delay = self._smoothing = 0.0
        self._boxes = (0.0, 0.0)  # widths of the two boxes whose convolution is the kernel [s]
        self._late = 0.0
        self._delay = delay if delay is not None else 2.0 * DEFAULT_PERIOD
        self._played = -np.inf  # latest reference time played [s]
        self._clock = -np.inf  # loop time of the latest sample [s]
        self._last: FloatArray | None = None  # latest reference position [rad]
        self._widths()

    @property
    def period(self) -> float:
        """Estimated input period [s]: the median spacing of recent stamps."""
        return self._period

    @property
    def delay(self) -> float:
        """Playback delay in use [s]."""
        return self._delay


    @property
    def lateness(self) -> float:
        """How late after their stamps targets arrive [s] (90th percentile, at least 0)."""
        return self._late

    @property
    def smoothing(self) -> float:
        """Half-width of the smoothing kernel in use [s]."""
        return self._smoothing

    @property
    def wanted_delay(self) -> float:
        """The automatic delay the timeline moves towards [s] (see the class)."""
        return self._wanted_delay

    @property
    def played(self) -> float:
        """Latest reference time played back [s] (targets at or before it are refused)."""
        return self._played

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp: float, q: FloatArray, arrival: float | None = None) -> bool:
        """Place target ``q`` [rad] at loop time ``stamp`` [s].

        Args:
            stamp: when the target is for [s, loop time].
            q: the target [rad].
            arrival: when it arrived [s, loop time], for the lateness; None: not counted.

        Returns:
            Whether it was accepted: False when not finite, already played (or a
            repeated stamp), or beyond ``max_step`` from the current reference.
        """
        target = np.array(q, dtype=float)
        if not (np.isfinite(stamp) and np.all(np.isfinite(target))) or stamp <= self._played:
            return False
        if self._targets and target.shape != self._targets[0].shape:
            return False
        i = bisect.bisect_left(self._stamps, stamp)
        if i < len(self._stamps) and self._stamps[i] == stamp:
            return False
        if self.max_step is not None and self._too_far(target):
            return False
        self._stamps.insert(i, stamp)
        self._targets.insert(i, target)
        self._line = None
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._targets[0]
        self._note(stamp, target, arrival)
        return True

    @property
    def last_stamp(self) -> float | None:
        """Stamp of the newest target [s], or None when there is none."""
        return self._stamps[-1] if self._stamps else None

    @property
    def last_target(self) -> FloatArray | None:
        """The newest target [rad], or None when there is none."""
        return self._targets[-1] if self._targets else None

    @property
    def ran_out(self) -> bool:
        """Whether the reference has used up the path (and its extrapolation).

        True once the kernel's reach ``played + w`` passes the newest target by
        one input period (right away when :attr:`extrapolate` is off): no
        target came to continue the path, so the arm should come to rest on
        the newest one.
        """
        if not self._stamps or not np.isfinite(self._played):
            return False
        beyond = self._period if self.extrapolate else 0.0
        return self._played + self.smoothing >= self._stamps[-1] + beyond

    def expect_period(self, period: float) -> None:
        """Take ``period`` [s] as the input period until targets say otherwise.

        A chunk knows its spacing: with it from the first row the automatic
        delay is right from the start, and the rows land where they are meant.
        """
        if not self._stamps:
            self._period = period
            self._widths()
            if self.fixed_delay is None:
                self._delay = self._wanted_delay

    def position_at(self, x: float) -> FloatArray:
        """The (unsmoothed) path through the targets at time ``x`` [s]; needs a target."""
        q: FloatArray = self._path(np.array([x]))[0]
        return q

    def discard_from(self, stamp: float) -> None:
        """Forget the targets at or after ``stamp`` [s] (a newer chunk replaces them)."""
        k = bisect.bisect_left(self._stamps, stamp)
        del self._stamps[k:], self._targets[k:]
        self._line = None

    def clear(self) -> None:
        """Forget every target (a new stream starts afresh)."""
        self.__init__(self.fixed_delay, self.max_step,  # type: ignore[misc]
                      self.limits, self.capacity, self.max_delay)

    def sample(self, t: float) -> Reference | None:
        """The reference at loop time ``t`` [s], played ``delay`` behind; None before any target.

        Played time never goes back; the automatic delay moves towards what it
        needs at a rate of at most :data:`DELAY_SLEW` (played time then runs a
        little slower or faster, and the reference's derivatives with it).
        """
        if not self._stamps:
            return None
        self._update_delay(t)
        before, then = self._played, self._clock
        tau = max(t - self._delay, before)
        self._played, self._clock = tau, t
        self._prune(tau - self.smoothing)
        path = self._smoothed(tau)
        self._last = path.q
        # the path's derivatives are per unit of played time: per unit of loop time they
        # scale with the playback rate (0 while a longer delay waits, ~1 +- DELAY_SLEW)
        rate = (tau - before) / (t - then) if np.isfinite(before) and t > then else 1.0
        return Reference(path.q, rate * path.dq, rate * rate * path.ddq)

    def _note(self, stamp: float, target: FloatArray, arrival: float | None) -> None:
        """Update the period, lateness and noise estimates with an accepted target."""
        self._recent.append((stamp, target))
        if arrival is not None:
            self._lateness.append(arrival - stamp)
            late = sorted(self._lateness)
            self._late = max(late[int(0.9 * (len(late) - 1))], 0.0)
        stamps = sorted(s for s, _ in self._recent)
        gaps = sorted(b - a for a, b in itertools.pairwise(stamps) if b > a)
        if gaps:
            self._period = gaps[len(gaps) // 2]
        self._noted += 1
        if len(stamps) >= 8 and self.limits is not None and self._noted % NOISE_EVERY == 0:
            recent = sorted(self._recent, key=lambda item: item[0])
            self._note_noise(stamp, np.array([q for _, q in recent]), self.limits.acceleration)
        self._widths()
        if len(self._stamps) == 2 and self.fixed_delay is None:
            self._delay = self._wanted_delay  # the path was still: no jump

    def _note_noise(self, stamp: float, targets: FloatArray, acceleration: FloatArray) -> None:
        """Remember the smoothing half-width the recent targets' noise needs [s]."""
        third = np.diff(targets, n=3, axis=0)
        noise = np.percentile(np.abs(third), 75, axis=0) / _THIRD_DIFFERENCE_P75
        # the kernel's acceleration of noise s peaks near 3 sqrt(6) s / w^2
        need = np.sqrt(3.0 * np.sqrt(6.0) * noise / (NOISE_SHARE * acceleration))
        needs = self._noise_needs
        needs.append((stamp, float(np.max(need))))
        while needs and needs[0][0] < stamp - NOISE_MEMORY:
            needs.popleft()
        self._noise_width = max(need for _, need in needs)

    def _widths(self) -> None:
        """The automatic delay and the smoothing from the estimates (see the class)."""
        period, late, noise = self._period, self._late, self._noise_width
        least = MIN_SMOOTHING * period
        self._wanted_delay = min(period + max(period - late, least, noise) + late,
                                 self.max_delay)
        if self.fixed_delay is None:
            fits = max(self._wanted_delay - period - late, noise)
        else:
            fits = self.fixed_delay - period - late
        reach = max(fits, least, 1e-4)
        longer = max(period, noise)
        if 2.0 * reach < 1.1 * longer:
            longer = 2.0 * reach / 1.1
        shorter = min(max(2.0 * reach - longer, 0.1 * longer), longer)
        self._boxes = (longer, shorter)
        self._smoothing = 0.5 * (longer + shorter)

    def _too_far(self, target: FloatArray) -> bool:
        reference = self._last if self._last is not None else (
            self._targets[-1] if self._targets else None)
        return reference is not None and bool(np.max(np.abs(target - reference)) > self.max_step)

    def _update_delay(self, t: float) -> None:
        if self.fixed_delay is not None or len(self._stamps) < 2:
            return
        step = DELAY_SLEW * max(t - self._clock, 0.0) if np.isfinite(self._clock) else 0.0
        self._delay += float(np.clip(self.wanted_delay - self._delay, -step, step))

    def _prune(self, earliest: float) -> None:
        """Drop targets no longer needed before ``earliest`` [s], keeping one before it."""
        k = bisect.bisect_right(self._stamps, earliest) - 1
        if k > 0:
            del self._stamps[:k], self._targets[:k]
            self._line = None

    def _polyline(self) -> Polyline:
        """The path through the targets (rebuilt when they change), extrapolation included.

        Held before the first target; past the last, out along the last slope
        for one period, back to the last target in another, then held there
        (held right away when :attr:`extrapolate` is off).
        """
        if self._line is None:
            stamps, targets = np.array(self._stamps), np.array(self._targets)
            if len(stamps) >= 2 and self.extrapolate:
                slope = (targets[-1] - targets[-2]) / (stamps[-1] - stamps[-2])
                period = self._period
                stamps = np.append(stamps, stamps[-1] + period * np.array([1.0, 2.0]))
                targets = np.vstack([targets, targets[-1] + slope * period, targets[-1]])
            self._line = Polyline(stamps, targets)
        return self._line

    def _path(self, x: FloatArray) -> FloatArray:
        """The path through the targets at times ``x`` [s], (len(x), dof)."""
        q, _, _ = self._polyline().at(x)
        return q

    def _smoothed(self, tau: float) -> Reference:
        """The path at ``tau`` [s] smoothed by two boxes (widths b1, b2) in a row.

        Averaging over a box of width b is a difference of the integral at
        spacing b (divided by b); two in a row are a double difference of the
        path's second integral, its velocity that of the first integral, its
        acceleration that of the path itself: exact, from four evaluations.
        """
        b1, b2 = self._boxes
        reach = 0.5 * (b1 + b2)
        q, first, second = self._polyline().at(
            np.array([tau + reach, tau + reach - b1, tau + reach - b2, tau - reach]))
        scale = 1.0 / (b1 * b2)
        return Reference((second[0] - second[1] - second[2] + second[3]) * scale,
                         (first[0] - first[1] - first[2] + first[3]) * scale,
                         (q[0] - q[1] - q[2] + q[3]) * scale)


class Polyline:
    """A piecewise-linear path through knots, held before the first and after the last.

    With its first and second integrals from the first knot, in closed form
    (quadratic and cubic on each piece), for the kernel smoothing.

    Args:
        knots: increasing times [s], (n,).
        values: positions at the knots [rad], (n, dof).
    """

    def __init__(self, knots: FloatArray, values: FloatArray) -> None:
        spans = np.diff(knots)[:, None]
        slopes = np.diff(values, axis=0) / spans
        first = np.cumsum(0.5 * (values[:-1] + values[1:]) * spans, axis=0)
        self.knots = knots
        self.values = values
        self.slopes = np.vstack([slopes, np.zeros((1, values.shape[1]))])  # held after
        self.first = np.vstack([np.zeros((1, values.shape[1])), first])
        integrand = (self.first[:-1] * spans + values[:-1] * spans**2 / 2.0
                     + slopes * spans**3 / 6.0)
        self.second = np.vstack([np.zeros((1, values.shape[1])),
                                 np.cumsum(integrand, axis=0)])

    def at(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The path, its first and its second integral at times ``x`` [s], each (len(x), dof)."""
        k = np.maximum(np.searchsorted(self.knots, x, side="right") - 1, 0)
        u = (x - self.knots[k])[:, None]
        m = np.where(u < 0.0, 0.0, self.slopes[k])  # held before the first knot
        y, c1 = self.values[k], self.first[k]
        path: FloatArray = y + m * u
        first: FloatArray = c1 + (y + m * u / 2.0) * u
        second: FloatArray = self.second[k] + (c1 + (y / 2.0 + m * u / 6.0) * u) * u
        return path, first, second


class Tracker:
    """Follows a reference tick by tick, always within the joint limits.

    Args:
        limits: the joint limits the reference is followed within.
        dt: the tick [s].
        bandwidth: the correction's triple pole [Hz].
        margin: distance kept from the position limits [rad].
        hard: the limits the guard holds whatever the reference and the state
            (a state beyond ``limits``, from a faster motion before, is brought
            back within them using these); None: ``limits``.
    """

    def __init__(self, limits: KinematicLimits, dt: float, bandwidth: float = 4.0,
                 margin: float = POSITION_MARGIN, hard: KinematicLimits | None = None) -> None:
        self.limits = limits
        self.hard = limits if hard is None else hard
        self.dt = dt
        omega = 2.0 * np.pi * bandwidth
        self.gains = (omega / 3.0, omega, 3.0 * omega)  # position, velocity, acceleration
        self.lower = self.hard.lower + margin
        self.upper = self.hard.upper - margin

    def step(self, state: Setpoint, reference: Setpoint) -> Setpoint:
        """The commanded state one tick after ``state``, following ``reference``.

        Args:
            state: the commanded state now.
            reference: the reference at the time of the next tick.

        Returns:
            The next commanded state: within every limit whatever the reference.
        """
        jerk = _clip(self.wanted_jerk(state, reference), -self.limits.jerk, self.limits.jerk)
        return self.advance(state, self.guard(state, state.ddq + jerk * self.dt))

    def wanted_jerk(self, state: Setpoint, reference: Setpoint) -> FloatArray:
        """Feed-forward plus cascaded correction [rad/s^3], before the guard.

        The reference is taken back to this tick's time along its acceleration.
        The corrections are linear and saturated, nested (position into
        velocity into acceleration): the acceleration correction at most the
        acceleration the reference leaves free (at least
        :data:`CORRECTION_FLOOR` of the limit), the velocity correction at most
        :data:`NESTED` of what that can change within the velocity loop's time
        constant.  Each inner loop then has room to follow the one outside it
        whatever the errors, so large errors are closed slowly but never
        overshoot into a limit cycle (large gaps are the follower's job: see
        :class:`armd.loop.follow.TrackingMotion`).
        """
        lim, dt = self.limits, self.dt
        kp, kv, ka = self.gains
        ddq = np.nan_to_num(reference.ddq)
        v_ref = reference.dq - ddq * dt
        q_ref = reference.q - reference.dq * dt + ddq * dt * dt / 2.0
        a_ref = _clip(ddq, -lim.acceleration, lim.acceleration)
        free = np.maximum(lim.acceleration - np.abs(a_ref), CORRECTION_FLOOR * lim.acceleration)
        top = NESTED * free / kv
        v_want = _clip(v_ref + _clip(kp * (q_ref - state.q), -top, top),
                       -lim.velocity, lim.velocity)
        a_want = _clip(a_ref + _clip(kv * (v_want - state.dq), -free, free),
                       -lim.acceleration, lim.acceleration)
        wanted: FloatArray = ka * (a_want - state.ddq)
        return wanted

    def guard(self, state: Setpoint, wanted: FloatArray) -> FloatArray:
        """The acceleration [rad/s^2] nearest ``wanted`` that the next tick may have.

        Bounds, by priority when they conflict: jerk and acceleration limits;
        the stop inside the position limits; the velocity after ramping the
        acceleration to zero within V.
        """
        low, high = self._rate_bounds(state)
        v_low, v_high = self._velocity_bounds(state)
        p_low, p_high = self._position_bounds(state, low, high)
        floor, ceiling = np.maximum(low, p_low), np.minimum(high, p_high)
        chosen = _clip(_clip(wanted, v_low, v_high), floor, ceiling)
        chosen = np.where(floor > ceiling, p_high, chosen)  # no room either way: brake up
        clipped: FloatArray = _clip(chosen, low, high)
        return clipped

    def advance(self, state: Setpoint, acceleration: FloatArray) -> Setpoint:
        """The state one tick on, reaching ``acceleration`` [rad/s^2] at constant jerk."""
        dt = self.dt
        a0, a1 = state.ddq, acceleration
        dq = state.dq + 0.5 * (a0 + a1) * dt
        q = state.q + state.dq * dt + (a0 / 3.0 + a1 / 6.0) * dt * dt
        return Setpoint(q, dq, a1.copy())

    def _rate_bounds(self, state: Setpoint) -> tuple[FloatArray, FloatArray]:
        """Next accelerations allowed by the jerk and acceleration limits [rad/s^2]."""
        lim, dt = self.hard, self.dt
        step = lim.jerk * dt
        low = np.maximum(state.ddq - step, -lim.acceleration)
        high = np.minimum(state.ddq + step, lim.acceleration)
        return np.minimum(low, high), np.maximum(low, high)

    def _velocity_bounds(self, state: Setpoint) -> tuple[FloatArray, FloatArray]:
        """Next accelerations keeping |v + a|a| / 2J| <= V after the tick [rad/s^2].

        With a1 the next acceleration, v1 = v + (a + a1) dt / 2; the bound is
        the root of v1 + a1 |a1| / 2J = V (closed form on each sign of a1).
        """
        lim, dt = self.hard, self.dt
        j = lim.jerk

        def largest(room: FloatArray) -> FloatArray:
            root: FloatArray = np.sign(room) * j * (
                -dt / 2.0 + np.sqrt(dt * dt / 4.0 + 2.0 * np.abs(room) / j))
            return root

        drift = state.dq + state.ddq * dt / 2.0
        v_max = lim.velocity * (1.0 - VELOCITY_MARGIN)
        return -largest(v_max + drift), largest(v_max - drift)

    def _position_bounds(self, state: Setpoint, low: FloatArray,
                         high: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Next accelerations in [low, high] whose stop stays inside the limits [rad/s^2].

        The stop's extent grows with the next acceleration, so each bound is
        found by bisection (only where it lies inside [low, high]).
        """
        if self._far_from_limits(state):
            return low, high
        extremes = self.advance(state, np.stack([high, low]))  # the widest stops
        low_q, high_q = self._stop_extent(extremes)
        p_high = high if np.all(high_q[0] <= self.upper) else self._bisect(
            state, low, high, upper=True)
        p_low = low if np.all(low_q[1] >= self.lower) else self._bisect(
            state, low, high, upper=False)
        return p_low, p_high

    def _far_from_limits(self, state: Setpoint) -> bool:
        """Whether every stop from the next tick surely ends inside the position limits.

        A cheap bound: after the tick the acceleration is at most
        ``a1 = |a| + J dt`` and the speed ``v1 = |v| + (|a| + a1) dt / 2``;
        ramping ``a1`` down adds at most ``a1^2 / 2J``, to ``u``; the stop
        from there covers less than ``u^2 / 2A + u (A + a1) / J``, plus the
        tick itself.
        """
        lim, dt = self.hard, self.dt
        a_max, j_max = lim.acceleration, lim.jerk
        a1 = np.minimum(np.abs(state.ddq) + j_max * dt, a_max)
        v1 = np.abs(state.dq) + (np.abs(state.ddq) + a1) * dt / 2.0
        u = v1 + a1 * a1 / (2.0 * j_max)
        reach = u * u / (2.0 * a_max) + u * (a_max + a1) / j_max + v1 * dt
        return bool(np.all(state.q + reach < self.upper) and np.all(state.q - reach > self.lower))

    def _bisect(self, state: Setpoint, low: FloatArray, high: FloatArray,
                upper: bool) -> FloatArray:
        def ok(a1: FloatArray) -> npt.NDArray[np.bool_]:
            low_q, high_q = self._stop_extent(self.advance(state, a1))
            inside: npt.NDArray[np.bool_] = high_q <= self.upper if upper else low_q >= self.lower
            return inside

        good, bad = (low, high) if upper else (high, low)
        ok_good, ok_bad = ok(good), ok(bad)
        if np.all(ok_bad):
            return bad.copy()
        search = ok_good & ~ok_bad
        for _ in range(_BISECTIONS):
            if not np.any(search):
                break
            middle = 0.5 * (good + bad)
            fine = ok(middle)
            good = np.where(search & fine, middle, good)
            bad = np.where(search & ~fine, middle, bad)
        return np.where(ok_bad, bad, good)  # where even ``good`` fails: brake hardest

    def _stop_extent(self, state: Setpoint) -> tuple[FloatArray, FloatArray]:
        """Lowest and highest positions [rad] over the time-optimal stop at (A, J).

        The closed form of :class:`armd.trajectory.AnalyticBrake` for |a| <= A,
        vectorised over joints.
        """
        a_max, j_max = self.hard.acceleration, self.hard.jerk
        sign = np.where(state.dq + state.ddq * np.abs(state.ddq) / (2.0 * j_max) >= 0, 1.0, -1.0)
        v, a = sign * state.dq, _clip(sign * state.ddq, -a_max, a_max)
        peak = np.sqrt(np.maximum(j_max * v + a * a / 2.0, 0.0))
        hold = np.maximum((v + a * a / (2.0 * j_max) - a_max * a_max / j_max) / a_max, 0.0)
        hold = np.where(peak > a_max, hold, 0.0)
        peak = np.minimum(peak, a_max)
        t1 = np.maximum(a + peak, 0.0) / j_max
        d1 = t1 * (v + t1 * (a / 2.0 - t1 * j_max / 6.0))
        v1 = v + t1 * (a - t1 * j_max / 2.0)
        d2 = hold * (v1 - hold * peak / 2.0)
        v2 = v1 - peak * hold
        t3 = peak / j_max
        d3 = t3 * (v2 + t3 * (-peak / 2.0 + t3 * j_max / 6.0))
        # backwards dip: v < 0 turned around by a > 0 in the first phase
        disc = np.maximum(a * a + 2.0 * j_max * v, 0.0)
        turn = _clip((a - np.sqrt(disc)) / j_max, 0.0, t1)
        dip = np.minimum(turn * (v + turn * (a / 2.0 - turn * j_max / 6.0)), 0.0)
        far, near = sign * (d1 + d2 + d3), sign * dip
        return state.q + np.minimum(far, near), state.q + np.maximum(far, near)


def _clip(x: FloatArray, low: FloatArray | float, high: FloatArray | float) -> FloatArray:
    """np.clip without its dispatch overhead (a few microseconds a call on small arrays)."""
    clipped: FloatArray = np.minimum(np.maximum(x, low), high)
    return clipped
