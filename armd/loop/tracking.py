"""Streamed joint targets followed as a reference trajectory, tick by tick.

Pure and tick-driven (no zenoh, no asyncio): the control loop feeds every
accepted stream message to :meth:`Timeline.add` and, once per tick, samples
:meth:`Timeline.sample` and hands the reference to :meth:`Tracker.step`.

:class:`Timeline` is a jitter buffer and the reference.  Targets are placed on
loop time by their stamps, kept sorted and bounded, and played back ``delay``
seconds behind (two input periods by default).  The reference is the
piecewise-linear path through the targets smoothed by a centred triangular
kernel of half-width ``w`` (one input period by default): that is zero-phase
(no lag beyond the buffer), its acceleration is continuous and its jerk
bounded, and for evenly spaced targets with ``w`` one period it is exactly the
uniform cubic B-spline of the targets.  It only looks ``w`` ahead of the
played time, so with the default delay one period of lateness is absorbed.
Past the newest target the path is extrapolated for one input period, then
returns to and holds the last target.

:class:`Tracker` turns the reference into the commanded state of the next
tick: feed-forward of the reference's jerk, acceleration and velocity, plus a
cascade of position → velocity → acceleration corrections (a triple pole at
``bandwidth`` while small; square-root shaped, like a braking curve, when
large, so a jump is followed at the limits without overshoot).  The wanted
jerk then goes through a guard that holds every limit by construction: the
next acceleration is clipped so that |jerk| <= J, |a| <= A, the velocity
reached after ramping the acceleration to zero at J stays within V, and the
time-optimal stop at (A, J) from the next state (see
:class:`armd.trajectory.AnalyticBrake`) stays inside the position limits
less a small margin.
"""

from __future__ import annotations

import bisect
import itertools
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Setpoint

#: Targets kept on the timeline.
CAPACITY = 64
#: Largest default playback delay [s].
MAX_DELAY = 0.1
#: Input period assumed until two targets have come [s].
DEFAULT_PERIOD = 0.02
#: Targets whose spacing estimates the input period.
PERIOD_WINDOW = 16
#: Fastest rate at which the automatic delay follows the period estimate [s per s].
DELAY_SLEW = 0.1
#: Distance the guard keeps from the position limits [rad].
POSITION_MARGIN = 1e-4
#: Offset [s] at which slopes are read, so that points on a target (up to rounding) all
#: read the segment after it.
_NUDGE = 1e-7
#: Share of the velocity limit the guard keeps clear (absorbs rounding) [-].
VELOCITY_MARGIN = 1e-5
#: Bisection steps of the position guard (resolution 2 J dt / 2**steps).
_BISECTIONS = 24


class Reference(NamedTuple):
    """The reference at one instant.

    Attributes:
        q: positions [rad].
        dq: velocities [rad/s].
        ddq: accelerations [rad/s^2].
        jerk: jerks [rad/s^3] (feed-forward for the tracker).
    """

    q: FloatArray
    dq: FloatArray
    ddq: FloatArray
    jerk: FloatArray


class Timeline:
    """Jitter buffer of streamed targets and the smooth reference through them.

    Args:
        delay: playback delay [s]; None: two input periods (estimated from the
            stamps), at most ``max_delay``.
        smoothing: half-width of the smoothing kernel [s]; None: the delay less
            one input period (one period with the default delay), at least half
            the delay.
        max_step: largest distance [rad] (any joint) a target may be from the
            current reference to be accepted; None: accept it (the tracker then
            follows it at the limits).
        capacity: targets kept.
        max_delay: cap of the automatic delay [s].
    """

    def __init__(self, delay: float | None = None, smoothing: float | None = None,
                 max_step: float | None = None, capacity: int = CAPACITY,
                 max_delay: float = MAX_DELAY) -> None:
        self.fixed_delay = delay
        self.fixed_smoothing = smoothing
        self.max_step = max_step
        self.capacity = capacity
        self.max_delay = max_delay
        self._stamps: list[float] = []
        self._targets: list[FloatArray] = []
        self._recent: list[float] = []  # stamps of the latest accepted targets, in order
        self._delay = delay if delay is not None else max_delay
        self._played = -np.inf  # latest reference time played [s]
        self._clock = -np.inf  # loop time of the latest sample [s]
        self._last: FloatArray | None = None  # latest reference position [rad]

    @property
    def period(self) -> float:
        """Estimated input period [s]: the median spacing of recent stamps."""
        gaps = np.diff(sorted(self._recent))
        gaps = gaps[gaps > 0]
        return float(np.median(gaps)) if gaps.size else DEFAULT_PERIOD

    @property
    def delay(self) -> float:
        """Playback delay in use [s]."""
        return self._delay

    @property
    def smoothing(self) -> float:
        """Half-width of the smoothing kernel in use [s]."""
        if self.fixed_smoothing is not None:
            return max(self.fixed_smoothing, 1e-4)
        return max(self._delay - self.period, 0.5 * self._delay, 1e-4)

    @property
    def played(self) -> float:
        """Latest reference time played back [s] (targets at or before it are refused)."""
        return self._played

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp: float, q: FloatArray) -> bool:
        """Place target ``q`` [rad] at loop time ``stamp`` [s].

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
        self._recent = [*self._recent[-(PERIOD_WINDOW - 1):], stamp]
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._targets[0]
        if len(self._stamps) == 2 and self.fixed_delay is None:
            self._delay = min(2.0 * self.period, self.max_delay)  # path was still: no jump
        return True

    @property
    def last_stamp(self) -> float | None:
        """Stamp of the newest target [s], or None when there is none."""
        return self._stamps[-1] if self._stamps else None

    def position_at(self, x: float) -> FloatArray:
        """The (unsmoothed) path through the targets at time ``x`` [s]; needs a target."""
        return self._path(x)

    def discard_from(self, stamp: float) -> None:
        """Forget the targets at or after ``stamp`` [s] (a newer chunk replaces them)."""
        k = bisect.bisect_left(self._stamps, stamp)
        del self._stamps[k:], self._targets[k:]

    def clear(self) -> None:
        """Forget every target (a new stream starts afresh)."""
        self.__init__(self.fixed_delay, self.fixed_smoothing, self.max_step,  # type: ignore[misc]
                      self.capacity, self.max_delay)

    def sample(self, t: float) -> Reference | None:
        """The reference at loop time ``t`` [s], played ``delay`` behind; None before any target.

        Played time never goes back; the automatic delay follows the period
        estimate at a rate of at most :data:`DELAY_SLEW`.
        """
        if not self._stamps:
            return None
        self._update_delay(t)
        tau = max(t - self._delay, self._played)
        self._played, self._clock = tau, t
        w = self.smoothing
        self._prune(tau - w)
        reference = Reference(self._smoothed(tau, w), self._velocity(tau, w),
                              self._second_difference(self._path, tau, w),
                              self._second_difference(self._slope, tau + _NUDGE, w))
        self._last = reference.q
        return reference

    def _too_far(self, target: FloatArray) -> bool:
        reference = self._last if self._last is not None else (
            self._targets[-1] if self._targets else None)
        return reference is not None and bool(np.max(np.abs(target - reference)) > self.max_step)

    def _update_delay(self, t: float) -> None:
        if self.fixed_delay is not None or len(self._stamps) < 2:
            return
        wanted = min(2.0 * self.period, self.max_delay)
        step = DELAY_SLEW * max(t - self._clock, 0.0) if np.isfinite(self._clock) else 0.0
        self._delay += float(np.clip(wanted - self._delay, -step, step))

    def _prune(self, earliest: float) -> None:
        """Drop targets no longer needed before ``earliest`` [s], keeping one before it."""
        k = bisect.bisect_right(self._stamps, earliest) - 1
        if k > 0:
            del self._stamps[:k], self._targets[:k]

    def _last_slope(self) -> FloatArray:
        if len(self._stamps) < 2:
            return np.zeros_like(self._targets[-1])
        span = self._stamps[-1] - self._stamps[-2]
        slope: FloatArray = (self._targets[-1] - self._targets[-2]) / span
        return slope

    def _path(self, x: float) -> FloatArray:
        """The piecewise-linear path through the targets at time ``x`` [s].

        Held before the first target; past the last, extrapolated for one
        period, then back to the last target in another and held there.
        """
        stamps, targets = self._stamps, self._targets
        if x <= stamps[0]:
            return targets[0]
        if x >= stamps[-1]:
            period = self.period
            d = x - stamps[-1]
            reach = d if d <= period else max(2.0 * period - d, 0.0)
            q: FloatArray = targets[-1] + self._last_slope() * reach
            return q
        k = bisect.bisect_right(stamps, x) - 1
        f = (x - stamps[k]) / (stamps[k + 1] - stamps[k])
        q = targets[k] + f * (targets[k + 1] - targets[k])
        return q

    def _slope(self, x: float) -> FloatArray:
        """Time derivative of :meth:`_path` at ``x`` [s] (right-hand) [rad/s]."""
        stamps, targets = self._stamps, self._targets
        if x < stamps[0] or len(stamps) < 2:
            return np.zeros_like(targets[0])
        if x >= stamps[-1]:
            d, period = x - stamps[-1], self.period
            sign = 1.0 if d < period else (-1.0 if d < 2.0 * period else 0.0)
            slope: FloatArray = sign * self._last_slope()
            return slope
        k = bisect.bisect_right(stamps, x) - 1
        slope = (targets[k + 1] - targets[k]) / (stamps[k + 1] - stamps[k])
        return slope

    def _pieces(self, tau: float, w: float) -> list[float]:
        """Breakpoints of the path and of the kernel in [tau - w, tau + w] [s]."""
        low, high = tau - w, tau + w
        points = {low, tau, high}
        points.update(s for s in self._stamps if low < s < high)
        if len(self._stamps) >= 2:
            period = self.period
            end = self._stamps[-1]
            points.update(p for p in (end + period, end + 2.0 * period) if low < p < high)
        return sorted(points)

    @staticmethod
    def _kernel(s: float, w: float) -> float:
        """Triangular kernel of half-width ``w`` [s] (unit area) at offset ``s`` [s]."""
        return max(w - abs(s), 0.0) / (w * w)

    def _smoothed(self, tau: float, w: float) -> FloatArray:
        """Kernel-weighted mean of the path around ``tau`` [rad] (Simpson, exact)."""
        points = self._pieces(tau, w)
        total = np.zeros_like(self._targets[0])
        for x0, x1 in itertools.pairwise(points):
            xm = 0.5 * (x0 + x1)
            total += (x1 - x0) / 6.0 * (
                self._path(x0) * self._kernel(x0 - tau, w)
                + 4.0 * self._path(xm) * self._kernel(xm - tau, w)
                + self._path(x1) * self._kernel(x1 - tau, w))
        return total

    def _velocity(self, tau: float, w: float) -> FloatArray:
        """Kernel-weighted mean of the path's slope around ``tau`` [rad/s]."""
        points = self._pieces(tau, w)
        total = np.zeros_like(self._targets[0])
        for x0, x1 in itertools.pairwise(points):
            weight = (x1 - x0) * 0.5 * (self._kernel(x0 - tau, w) + self._kernel(x1 - tau, w))
            total += self._slope(0.5 * (x0 + x1)) * weight
        return total

    @staticmethod
    def _second_difference(f: object, tau: float, w: float) -> FloatArray:
        """(f(tau + w) - 2 f(tau) + f(tau - w)) / w^2: the derivative of a kernel mean."""
        assert callable(f)
        value: FloatArray = (f(tau + w) - 2.0 * f(tau) + f(tau - w)) / (w * w)
        return value


class Tracker:
    """Follows a reference tick by tick, always within the joint limits.

    Args:
        limits: the joint limits (positions, velocity, acceleration, jerk).
        dt: the tick [s].
        bandwidth: the correction's triple pole [Hz].
        margin: distance kept from the position limits [rad].
    """

    def __init__(self, limits: KinematicLimits, dt: float, bandwidth: float = 4.0,
                 margin: float = POSITION_MARGIN) -> None:
        self.limits = limits
        self.dt = dt
        omega = 2.0 * np.pi * bandwidth
        self.gains = (omega / 3.0, omega, 3.0 * omega)  # position, velocity, acceleration
        self.lower = limits.lower + margin
        self.upper = limits.upper - margin

    def step(self, state: Setpoint, reference: Setpoint | Reference) -> Setpoint:
        """The commanded state one tick after ``state``, following ``reference``.

        Args:
            state: the commanded state now.
            reference: the reference at the time of the next tick; its jerk, when
                it has one (:class:`Reference`), is fed forward.

        Returns:
            The next commanded state: within every limit whatever the reference.
        """
        jerk = self.wanted_jerk(state, reference)
        return self.advance(state, self.guard(state, state.ddq + jerk * self.dt))

    def wanted_jerk(self, state: Setpoint, reference: Setpoint | Reference) -> FloatArray:
        """Feed-forward plus cascaded correction [rad/s^3], before the guard.

        The reference is taken back to this tick's time along its own jerk, so a
        state on a reference of piecewise-constant jerk stays on it exactly.
        """
        lim, dt = self.limits, self.dt
        kp, kv, ka = self.gains
        j_ref = reference.jerk if isinstance(reference, Reference) else np.zeros_like(state.q)
        j_ref = np.clip(np.nan_to_num(j_ref), -lim.jerk, lim.jerk)  # what can be fed forward
        a_ref = np.clip(reference.ddq - j_ref * dt, -lim.acceleration, lim.acceleration)
        v_ref = reference.dq - reference.ddq * dt + j_ref * dt * dt / 2.0
        q_ref = reference.q - reference.dq * dt + reference.ddq * dt * dt / 2.0 \
            - j_ref * dt**3 / 6.0
        v_want = np.clip(v_ref + _sqrt_control(q_ref - state.q, kp, 0.5 * lim.acceleration),
                         -lim.velocity, lim.velocity)
        a_want = np.clip(a_ref + _sqrt_control(v_want - state.dq, kv, 0.5 * lim.jerk),
                         -lim.acceleration, lim.acceleration)
        wanted: FloatArray = j_ref + ka * (a_want - state.ddq)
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
        chosen = np.clip(np.clip(wanted, v_low, v_high), floor, ceiling)
        chosen = np.where(floor > ceiling, p_high, chosen)  # no room either way: brake up
        clipped: FloatArray = np.clip(chosen, low, high)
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
        lim, dt = self.limits, self.dt
        step = lim.jerk * dt
        low = np.maximum(state.ddq - step, -lim.acceleration)
        high = np.minimum(state.ddq + step, lim.acceleration)
        return np.minimum(low, high), np.maximum(low, high)

    def _velocity_bounds(self, state: Setpoint) -> tuple[FloatArray, FloatArray]:
        """Next accelerations keeping |v + a|a| / 2J| <= V after the tick [rad/s^2].

        With a1 the next acceleration, v1 = v + (a + a1) dt / 2; the bound is
        the root of v1 + a1 |a1| / 2J = V (closed form on each sign of a1).
        """
        lim, dt = self.limits, self.dt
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
        p_high = self._bisect(state, low, high, upper=True)
        p_low = self._bisect(state, low, high, upper=False)
        return p_low, p_high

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
        a_max, j_max = self.limits.acceleration, self.limits.jerk
        sign = np.where(state.dq + state.ddq * np.abs(state.ddq) / (2.0 * j_max) >= 0, 1.0, -1.0)
        v, a = sign * state.dq, np.clip(sign * state.ddq, -a_max, a_max)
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
        turn = np.clip((a - np.sqrt(disc)) / j_max, 0.0, t1)
        dip = np.minimum(turn * (v + turn * (a / 2.0 - turn * j_max / 6.0)), 0.0)
        far, near = sign * (d1 + d2 + d3), sign * dip
        return state.q + np.minimum(far, near), state.q + np.maximum(far, near)


def _sqrt_control(error: FloatArray, gain: float, limit: FloatArray) -> FloatArray:
    """Linear correction ``gain * error`` near zero, a braking curve beyond.

    Beyond ``limit / gain**2`` the correction is sqrt(2 limit (|e| - limit / 2 gain^2)):
    what decelerating at ``limit`` from it would cover exactly (continuous in
    value and slope where the two meet).
    """
    linear = limit / (gain * gain)
    magnitude = np.abs(error)
    far = np.sqrt(2.0 * limit * np.maximum(magnitude - linear / 2.0, 0.0))
    shaped: FloatArray = np.where(magnitude <= linear, gain * magnitude, far)
    return np.sign(error) * shaped
