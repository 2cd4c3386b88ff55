"""Pure metrics of how a commanded joint motion tracks a reference, and offline baselines.

Used by ``armd bench stream``; nothing here talks to a daemon.  Every signal is an
array of shape ``(n, joints)`` sampled on a uniform time grid of spacing ``dt``:

- :func:`lag_by_xcorr`: the delay of a commanded motion behind its reference, from
  the peak of their normalised cross-correlation, refined below one sample by a
  parabola through the peak and its two neighbours;
- :func:`tracking_error`, :func:`error_stats`: how far the command is from the
  reference, with and without the lag removed;
- :func:`position_peaks`, :func:`peak_ratios`, :func:`peak_jerk_near`,
  :func:`peak_near`: peak velocity, acceleration and jerk against the joint limits,
  from finite differences, over a run or near given instants (chunk switches);
- :func:`hold`: the naive pass-through (the latest target at each control tick:
  what writing raw goals to servos does);
- :class:`Chunk`, :func:`aggregate`, :func:`play_chunks`: action chunks played the
  way LeRobot's asynchronous-inference client does (overlapping chunks merged per
  timestep by ``(1 - w) old + w new``; ``w = 1`` is the naive switch).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "LEROBOT_NEW_WEIGHT", "NAIVE_NEW_WEIGHT", "Chunk", "Errors", "Peaks", "Played", "aggregate",
    "error_stats", "hold", "lag_by_xcorr", "peak_jerk_near", "peak_near", "peak_ratios",
    "play_chunks", "position_peaks", "tracking_error",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: LeRobot's default ``weighted_average``: ``0.3 * old + 0.7 * new`` [-].
LEROBOT_NEW_WEIGHT = 0.7
#: A naive switch takes the new chunk as it is [-].
NAIVE_NEW_WEIGHT = 1.0


# -- lag and tracking error ---------------------------------------------------------


def lag_by_xcorr(commanded: FloatArray, reference: FloatArray, dt: float,
                 max_lag: float) -> float:
    """The delay [s] of ``commanded`` behind ``reference``, by cross-correlation.

    For each whole-sample lag ``k`` in ``[-K, K]`` (``K = round(max_lag / dt)``), the
    samples ``commanded[K:n-K]`` are correlated (Pearson, all joints together, each
    joint's mean removed) with ``reference[K-k:n-K-k]``; the best ``k`` is refined by
    a parabola through its correlation and its neighbours'.  Positive: the command
    lags behind.

    Args:
        commanded: the commanded positions, ``(n, joints)`` [rad].
        reference: the reference on the same grid, ``(n, joints)`` [rad].
        dt: the grid spacing [s].
        max_lag: the largest |lag| searched [s].

    Returns:
        The lag [s]; NaN if the signals are too short (``n <= 2 K + 2``) or flat.
    """
    x, r = _columns(commanded), _columns(reference)
    lags = round(max_lag / dt)
    n = len(x)
    if n <= 2 * lags + 2 or len(r) != n:
        return math.nan
    scores = np.array([_pearson(x[lags:n - lags], r[lags - k:n - lags - k])
                       for k in range(-lags, lags + 1)])
    if not np.isfinite(scores).any():
        return math.nan
    best = int(np.nanargmax(scores))
    offset = 0.0
    if 0 < best < len(scores) - 1:
        offset = _parabola_vertex(scores[best - 1], scores[best], scores[best + 1])
    return (best - lags + offset) * dt


def _columns(signal: FloatArray) -> FloatArray:
    array: FloatArray = np.asarray(signal, dtype=float)
    return array[:, None] if array.ndim == 1 else array


def _pearson(x: FloatArray, r: FloatArray) -> float:
    """Correlation of two ``(m, joints)`` windows, each joint's mean removed [-]."""
    xc, rc = x - x.mean(axis=0), r - r.mean(axis=0)
    norm = math.sqrt(float((xc * xc).sum()) * float((rc * rc).sum()))
    return float((xc * rc).sum()) / norm if norm > 0 else math.nan


def _parabola_vertex(left: float, mid: float, right: float) -> float:
    """Offset in samples, within (-1/2, 1/2), of the vertex through three equidistant points."""
    curvature = left - 2.0 * mid + right
    if curvature >= 0 or not math.isfinite(curvature):
        return 0.0
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))


def tracking_error(commanded: FloatArray, reference: FloatArray) -> FloatArray:
    """Max over joints of ``|commanded - reference|`` at each sample [rad]."""
    error: FloatArray = np.abs(_columns(commanded) - _columns(reference)).max(axis=1)
    return error


@dataclass(frozen=True)
class Errors:
    """Tracking error percentiles (of :func:`tracking_error`).

    Attributes:
        p50, p99: with the lag removed (the reference delayed by it) [rad].
        raw_p50, raw_p99: against the reference as it is [rad].
    """

    p50: float = math.nan
    p99: float = math.nan
    raw_p50: float = math.nan
    raw_p99: float = math.nan


def error_stats(aligned: FloatArray, raw: FloatArray) -> Errors:
    """Percentiles of the errors with the lag removed (``aligned``) and without (``raw``) [rad]."""
    def pct(values: FloatArray, q: float) -> float:
        return float(np.percentile(values, q)) if len(values) else math.nan

    return Errors(pct(aligned, 50), pct(aligned, 99), pct(raw, 50), pct(raw, 99))


# -- peaks against the limits -------------------------------------------------------


@dataclass(frozen=True)
class Peaks:
    """Peak |value| / limit over a motion, the largest over the joints [-].

    Attributes:
        velocity, acceleration, jerk: each against the joint's limit.
    """

    velocity: float = math.nan
    acceleration: float = math.nan
    jerk: float = math.nan

    @property
    def worst(self) -> float:
        """The largest of the three ratios (NaN if any is unknown) [-]."""
        return max(self.velocity, self.acceleration, self.jerk)


def peak_ratios(velocity: FloatArray, acceleration: FloatArray, jerk: FloatArray,
                limits: Sequence[FloatArray]) -> Peaks:
    """Peak |value| / limit of given derivatives.

    Args:
        velocity: ``(n, joints)`` [rad/s].
        acceleration: ``(n, joints)`` [rad/s²].
        jerk: ``(n, joints)`` [rad/s³].
        limits: the joints' velocity, acceleration and jerk limits, in that order.
    """
    def peak(values: FloatArray, limit: FloatArray) -> float:
        values = _columns(values)
        return float((np.abs(values) / limit).max()) if len(values) else math.nan

    v_max, a_max, j_max = limits
    return Peaks(peak(velocity, v_max), peak(acceleration, a_max), peak(jerk, j_max))


def position_peaks(q: FloatArray, dt: float, limits: Sequence[FloatArray]) -> Peaks:
    """Peaks of the finite differences of positions ``q`` ``(n, joints)`` [rad] on a ``dt`` grid.

    Args:
        q: positions [rad].
        dt: the grid spacing [s].
        limits: velocity [rad/s], acceleration [rad/s²] and jerk [rad/s³] limits.
    """
    q = _columns(q)
    return peak_ratios(np.diff(q, 1, axis=0) / dt, np.diff(q, 2, axis=0) / dt**2,
                       np.diff(q, 3, axis=0) / dt**3, limits)


def peak_jerk_near(q: FloatArray, t: FloatArray, events: FloatArray, jerk_limit: FloatArray,
                   half_width: float) -> float:
    """Peak |jerk| / limit within ``half_width`` of any of ``events``.

    The jerk is the third finite difference of ``q`` on the uniform grid ``t``; each
    value is placed at the middle of its four samples.

    Args:
        q: positions ``(n, joints)`` [rad].
        t: the grid [s], uniform.
        events: times of interest (chunk switches) [s].
        jerk_limit: per joint [rad/s³].
        half_width: how far from an event a jerk value counts [s].

    Returns:
        The ratio [-]; NaN when no jerk value lies near an event.
    """
    q = _columns(q)
    if len(t) < 4 or len(events) == 0:
        return math.nan
    dt = float(t[1] - t[0])
    jerk = np.diff(q, 3, axis=0) / dt**3
    return peak_near(jerk / jerk_limit, t[:-3] + 1.5 * dt, events, half_width)


def peak_near(ratios: FloatArray, times: FloatArray, events: FloatArray,
              half_width: float) -> float:
    """Peak |value| (max over joints) of the samples within ``half_width`` of any event.

    Args:
        ratios: ``(n, joints)`` values, already divided by their limits [-].
        times: when each sample is [s].
        events: times of interest (chunk switches) [s].
        half_width: how far from an event a sample counts [s].

    Returns:
        The peak [-]; NaN when no sample lies near an event.
    """
    values = np.abs(_columns(ratios))
    if len(values) == 0 or len(events) == 0:
        return math.nan
    near = (np.abs(np.asarray(times)[:, None] - np.asarray(events)[None, :])
            <= half_width).any(axis=1)
    return float(values[near].max()) if near.any() else math.nan


# -- naive pass-through -------------------------------------------------------------


def hold(times: FloatArray, values: FloatArray, grid: FloatArray) -> FloatArray:
    """The latest of ``values`` at each ``grid`` time (zero-order hold).

    Args:
        times: when each value becomes the setpoint [s], increasing.
        values: ``(m, joints)`` setpoints [rad].
        grid: the control ticks [s]; ticks before ``times[0]`` get the first value.

    Returns:
        ``(len(grid), joints)`` setpoints [rad].
    """
    index = np.searchsorted(times, grid, side="right") - 1
    held: FloatArray = _columns(values)[np.clip(index, 0, len(times) - 1)]
    return held


# -- action chunks ------------------------------------------------------------------


@dataclass(frozen=True)
class Chunk:
    """A policy's chunk of actions, one per control step.

    Attributes:
        start: the step of its first action (the step of the observation it was
            computed from) [steps].
        arrival: the first step that can use it (``start`` + the inference time) [steps].
        actions: ``(size, joints)`` [rad]; action ``i`` is for step ``start + i``.
    """

    start: int
    arrival: int
    actions: FloatArray


def aggregate(queue: dict[int, FloatArray], chunk: Chunk, latest: int,
              new_weight: float) -> dict[int, FloatArray]:
    """Merge ``chunk`` into the action queue as LeRobot's async client does.

    Actions for steps already executed (``<= latest``) are dropped; a step the queue
    already holds gets ``(1 - new_weight) * old + new_weight * new``; other steps take
    the new action.  Queued steps the chunk does not cover are dropped.

    Args:
        queue: step -> queued action [rad].
        chunk: the chunk that arrived.
        latest: the last step executed.
        new_weight: the new action's weight (0.7 in LeRobot, 1 for a naive switch) [-].

    Returns:
        The new queue.
    """
    merged: dict[int, FloatArray] = {}
    for i, action in enumerate(chunk.actions):
        step = chunk.start + i
        if step <= latest:
            continue
        old = queue.get(step)
        merged[step] = action if old is None else (1 - new_weight) * old + new_weight * action
    return merged


@dataclass(frozen=True)
class Played:
    """Actions executed at each control step of a chunk run.

    Attributes:
        actions: ``(steps, joints)`` [rad]: the queue's action for each step, or the
            previous one held while the queue has none.
        switches: steps at which an action from a newer chunk than the step before's
            is executed [steps].
        first: the first step that executed an action (-1: none).
    """

    actions: FloatArray
    switches: IntArray
    first: int


def play_chunks(chunks: Sequence[Chunk], steps: int, new_weight: float,
                initial: FloatArray) -> Played:
    """Execute ``chunks`` on a clock of ``steps`` control steps.

    At each step, the chunks that have arrived are merged (:func:`aggregate`) in
    arrival order, then the queued action for this step, if any, is executed.

    Args:
        chunks: the chunks, sorted by arrival.
        steps: how many control steps to run.
        new_weight: see :func:`aggregate` [-].
        initial: the position held before the first action [rad].
    """
    queue: dict[int, FloatArray] = {}
    owner: dict[int, int] = {}
    actions = np.tile(np.asarray(initial, dtype=float), (steps, 1))
    latest, current, source, pending, first = -1, actions[0], -1, 0, -1
    switches: list[int] = []
    for step in range(steps):
        while pending < len(chunks) and chunks[pending].arrival <= step:
            queue = aggregate(queue, chunks[pending], latest, new_weight)
            owner = {s: pending for s in queue}
            pending += 1
        if step in queue:
            current = queue.pop(step)
            latest = step
            first = step if first < 0 else first
            if source >= 0 and owner[step] != source:
                switches.append(step)
            source = owner[step]
        actions[step] = current
    return Played(actions, np.array(switches, dtype=np.int64), first)
