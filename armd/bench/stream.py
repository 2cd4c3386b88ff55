"""``armd bench stream``: how fast and how smoothly a joint stream is followed.

A real daemon (``python -m armd.cli --backend sim``, its own process, on a
free ``tcp/127.0.0.1`` port) is driven by the real client (:class:`Arm`) over
zenoh on loopback TCP.  At each input rate the client sends joint targets of a
smooth motion (a sine on every joint around home, each joint at its own
frequency) on a fixed time grid, each send delayed by a seeded random fraction
of a control period (so every phase of the loop's tick grid is sampled, even
when the input period is a multiple of the control period), for
``--duration`` seconds, and records every state sample the daemon publishes
(one per tick).

Rows, at each input rate:

- one per daemon follow mode (``--modes``; see :data:`FOLLOW_MODES`): the
  targets streamed, measured from state (``q_cmd``, ``dq_cmd``, ``ddq_cmd`` at
  the loop rate).  A mode whose messages the daemon refuses (state's
  ``intake.stream_rejected`` rises, or no state ever follows the stream) is
  printed as *not supported by this daemon*;
- ``goals``: the naive way without streaming, one ordinary joint goal (a
  ``goal`` query, ``move_joints(wait=False)``) per target, each preempting the
  previous one, measured from state;
- ``passthru``, computed offline on the targets the first mode sent: the latest
  target at each control tick (what writing raw goals to servos does).

And at ``--chunk-rate`` (30 Hz): a policy produces chunks of ``--chunk-size``
actions of the sine every ``--chunk-every`` steps, each computed from an
observation at its first step and usable ``--inference`` seconds later (so the
first actions of every chunk are already past when it arrives, and are
dropped, as LeRobot's async client does).  The policy extrapolates the sine
with a relative frequency error ``--chunk-drift``, so overlapping chunks
disagree a little, as real ones do.  The same chunks go through

- ``chunk-sw`` (offline): a naive switch, the new chunk taken as soon as it
  arrives, each action held until the next (raw goals at the chunk rate);
- ``chunk-avg`` (offline): LeRobot's ``weighted_average``, ``0.3 old + 0.7 new``
  on the overlap, held likewise;
- ``chunk-armd`` (the daemon, measured from state): each chunk streamed at its
  arrival as one ``{"type": "chunk"}`` message (:meth:`Streamer.chunk`, a
  ``follow="track"``, ``stamped`` stream) holding its rows still to come, with
  ``t0`` the time its first row is meant for: armd places the rows on its
  timeline, cross-fades them with the old chunk over the overlap and tracks the
  result within the limits.

The ``track`` mode and ``chunk-armd`` use ``--delay`` (``auto``: no ``delay``
field, so the daemon picks two input periods; the delay in use is read from
state when state reports it, else the expected ``2 / rate``, capped as the
daemon caps it, is shown and marked as expected).

Measured per row (pure functions in :mod:`armd.bench.tracking_metrics`):

- *planned latency* (daemon rows): from the client's ``time.monotonic()`` just
  before a target is sent to the ``t`` of the first state that follows it
  (stream ``seq`` >= the message's, or goal ``id`` >= the goal's), on the same
  clock; *seen latency*: up to when the client received that state; *send*:
  how long the client's call took (a put for a stream, a query round trip for a
  goal); and from state, the stream's ``ignored`` messages and ``dropped``
  targets (late, repeated or beyond ``max_step``), and the control ticks the
  daemon *missed* during the run (``loop.missed``);
- *lag*: the delay of the commanded positions behind the reference (the
  continuous sine the targets were sampled from, at the commanded times), from
  their cross-correlation, to a fraction of a tick;
- *tracking error*: p50/p99 over the ticks (from :data:`STREAM_SETTLE` after
  the start, as the lag; chunk rows from :data:`CHUNK_SETTLE` after the first
  chunk's arrival)
  of the max over joints of |commanded - reference|, with the lag removed (the
  reference delayed by it) and without;
- peak |velocity|, |acceleration|, |jerk| / limit: for daemon rows from
  ``dq_cmd``, ``ddq_cmd`` and the finite differences of ``ddq_cmd``; for
  offline rows from finite differences of the positions on the control grid;
  for chunk rows also the peak jerk / limit within half a chunk period of a
  chunk switch (offline: the step at which a newer chunk's first action is
  played; ``chunk-armd``: the first tick whose state shows the newer chunk),
  over the switches from :data:`CHUNK_SETTLE` after the first chunk's arrival.

Timing on these 2-core shared VMs is noisy: the tables are distributions, the
goals are informational, and the command exits 0 whatever the numbers say.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TextIO

import numpy as np
import numpy.typing as npt

from armd.api.validate import MAX_DELAY as STREAM_MAX_DELAY
from armd.bench.process import (
    Limits,
    daemon_process,
    non_negative_float,
    positive_float,
    positive_int,
)
from armd.bench.tracking_metrics import (
    LEROBOT_NEW_WEIGHT,
    NAIVE_NEW_WEIGHT,
    Chunk,
    Errors,
    Peaks,
    error_stats,
    hold,
    lag_by_xcorr,
    peak_jerk_near,
    peak_near,
    peak_ratios,
    play_chunks,
    position_peaks,
    tracking_error,
)
from armd.client import Arm, ArmState, Streamer
from armd.errors import RequestError
from armd.loop.stream import MAX_TIMEOUT
from armd.loop.tracking import MAX_DELAY as AUTO_DELAY_CAP

__all__ = [
    "CHUNK_ARMD", "CHUNK_BASELINES", "FOLLOW_MODES", "RunResult", "SineMotion",
    "StreamBenchOptions", "add_stream_arguments", "expected_delay", "format_report",
    "run_stream_bench",
]

#: Margin kept from the position limits by the sine [rad].
LIMIT_MARGIN = 0.05
#: Frequency of joint j is ``frequency * (1 + FREQUENCY_STEP * j)`` [-].
FREQUENCY_STEP = 0.15
#: Wait after the last send before the stop, so the last target is planned first [s].
SETTLE = 0.05
#: Time left for the last state samples (and state's intake counters) to arrive after a run [s].
DRAIN = 0.3
#: Largest |lag| of the commanded motion behind the reference searched for [s].
MAX_LAG = 0.5
#: Seed of the send-time jitter (the same in every run) [-].
JITTER_SEED = 7
#: The daemon's arm name (key prefix ``armd/<name>/``).
ARM_NAME = "bench"
#: The goal: planned-latency median below one control period plus this [s].
GOAL_MARGIN = 1e-3
#: The lag goal at 30 Hz: at most the configured delay plus this [s].
LAG_MARGIN_30 = 0.010
#: The lag goal at 100 Hz [s].
LAG_GOAL_100 = 0.030
#: The tracking goal: error p50 with the lag removed at most this [rad].
ERROR_GOAL = 0.005
#: Jerk values this close to a chunk switch count as the switch's, in chunk periods [-].
SWITCH_WINDOW = 0.5
#: The stream rows' lag and errors count from this long after the sine's start [s]: it
#: starts at full speed while the arm waits at rest, and a follower that keeps the
#: limits needs about a second to catch up (``rest`` never does).
STREAM_SETTLE = 1.5
#: The chunk rows' errors and switches count from this long after the first chunk's
#: arrival [s]: the arm waits at rest for it, and it arrives mid-motion, so a player
#: that keeps the limits needs about half a second to catch up.
CHUNK_SETTLE = 1.0
#: Slack on the limit ratios of the goals (rounding of the daemon's guard) [-].
LIMIT_SLACK = 1e-3

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: The daemon's follow modes: name -> the fields its stream messages add, given the
#: target's stamp (when it is for, on the daemon's clock) [s] and the configured delay
#: [s] (None: none sent, the daemon's default).  ``rest``: each target planned to rest;
#: ``track``: the tracking mode (``armd bench stream --modes rest track``).  A daemon
#: that does not know the ``follow`` field (it refuses unknown fields; see
#: :func:`_knows_follow`) follows every target planned to rest: ``rest`` then sends
#: nothing extra, and ``track``'s messages are refused (reported as not supported).
FOLLOW_MODES: dict[str, Callable[[float, float | None], dict[str, Any]]] = {
    "rest": lambda stamp, delay: {"follow": "rest"},
    "track": lambda stamp, delay: {"follow": "track", "stamp": stamp,
                                   **({} if delay is None else {"delay": delay})},
}

#: Offline chunk players: row name -> the new chunk's weight on the overlap [-].
CHUNK_BASELINES: dict[str, float] = {"chunk-sw": NAIVE_NEW_WEIGHT,
                                     "chunk-avg": LEROBOT_NEW_WEIGHT}
#: The row of the same chunks streamed through the daemon (armd's blending).
CHUNK_ARMD = "chunk-armd"
#: Rows whose messages ask for a delay (``--delay``).
DELAYED = ("track", CHUNK_ARMD)


@dataclass(frozen=True)
class StreamBenchOptions:
    """What ``armd bench stream`` runs.

    Attributes:
        duration: streaming time per run [s].
        rates: input rates of the streams (and goal baselines) [Hz].
        loop_rate: the daemon's control-loop rate [Hz].
        amplitude: amplitude of the sine on every joint [rad].
        frequency: frequency of the first joint's sine [Hz].
        robot: robot name under ``robots/`` or a ``robot.toml`` path.
        baseline: also run the goal-per-target baseline.
        modes: the daemon follow modes streamed (keys of :data:`FOLLOW_MODES`).
        delay: the delay the ``track`` mode and the chunk stream are configured with
            (and the 30 Hz lag goal's) [s]; None (``auto``): none sent, the daemon's
            default of two input periods.
        chunk_rate: the chunk baselines' control rate [Hz].
        chunk_size: actions per chunk [-].
        chunk_every: steps between two chunks' observations [-].
        inference: from a chunk's observation to its arrival [s].
        chunk_drift: the policy's relative frequency error extrapolating the sine [-].
    """

    duration: float = 5.0
    rates: tuple[float, ...] = (10.0, 30.0, 100.0)
    loop_rate: float = 500.0
    amplitude: float = 0.3
    frequency: float = 0.5
    robot: str = "desk6"
    baseline: bool = True
    modes: tuple[str, ...] = ("rest",)
    delay: float | None = 0.05
    chunk_rate: float = 30.0
    chunk_size: int = 50
    chunk_every: int = 10
    inference: float = 0.3
    chunk_drift: float = 0.05

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> StreamBenchOptions:
        """Options from the parsed ``armd bench stream`` command line."""
        return cls(duration=ns.duration, rates=tuple(ns.rates), loop_rate=ns.loop_rate,
                   amplitude=ns.amplitude, frequency=ns.frequency, robot=ns.robot,
                   baseline=not ns.no_baseline, modes=tuple(dict.fromkeys(ns.modes)),
                   delay=ns.delay, chunk_rate=ns.chunk_rate, chunk_size=ns.chunk_size,
                   chunk_every=ns.chunk_every, inference=ns.inference,
                   chunk_drift=ns.chunk_drift)


def add_stream_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench stream`` flags to ``parser``."""
    parser.add_argument("--duration", type=positive_float, default=5.0, metavar="S",
                        help="streaming seconds per run (default 5)")
    parser.add_argument("--rates", type=positive_float, nargs="+", default=[10.0, 30.0, 100.0],
                        metavar="HZ", help="input rates to stream at (default 10 30 100)")
    parser.add_argument("--loop-rate", type=positive_float, default=500.0, metavar="HZ",
                        help="the daemon's control-loop rate (default 500)")
    parser.add_argument("--amplitude", type=positive_float, default=0.3, metavar="RAD",
                        help="sine amplitude on every joint (default 0.3)")
    parser.add_argument("--frequency", type=positive_float, default=0.5, metavar="HZ",
                        help=f"sine frequency of the first joint; joint j runs at "
                        f"(1 + {FREQUENCY_STEP:g} j) times it (default 0.5)")
    parser.add_argument("--robot", default="desk6",
                        help="robot name under robots/ or a robot.toml path (default desk6)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the goal-per-target baseline runs")
    parser.add_argument("--modes", nargs="+", choices=sorted(FOLLOW_MODES), default=["rest"],
                        help="the daemon's follow modes to stream (default rest); a mode the "
                        "daemon refuses is reported as not supported")
    parser.add_argument("--delay", type=_delay, default=0.05, metavar="S|auto",
                        help="the delay the track mode and the chunk stream ask for, "
                        f"0..{STREAM_MAX_DELAY:g} s (default 0.05); auto: send none, the "
                        "daemon keeps two input periods; the 30 Hz lag goal is the delay "
                        "+ 10 ms")
    parser.add_argument("--chunk-rate", type=positive_float, default=30.0, metavar="HZ",
                        help="the chunks' action rate (default 30)")
    parser.add_argument("--chunk-size", type=positive_int, default=50, metavar="N",
                        help="actions per chunk (default 50)")
    parser.add_argument("--chunk-every", type=positive_int, default=10, metavar="N",
                        help="steps between chunks (default 10: chunks overlap by 40)")
    parser.add_argument("--inference", type=non_negative_float, default=0.3, metavar="S",
                        help="a chunk's inference time, from observation to arrival "
                        "(default 0.3)")
    parser.add_argument("--chunk-drift", type=float, default=0.05, metavar="X",
                        help="the policy's relative frequency error (default 0.05; 0: every "
                        "chunk is the sine itself)")


def _delay(text: str) -> float | None:
    """``--delay``: ``auto`` (None) or seconds within what a stream may ask for."""
    if text.strip().lower() == "auto":
        return None
    value = non_negative_float(text)
    if value > STREAM_MAX_DELAY:
        raise argparse.ArgumentTypeError(f"{value:g} s is beyond the {STREAM_MAX_DELAY:g} s a "
                                         f"stream may ask for")
    return value


def expected_delay(delay: float | None, rate: float) -> float:
    """The delay [s] a ``track`` stream at ``rate`` [Hz] plays back with, asking ``delay``.

    None (not asked): the daemon's default, two input periods capped at
    :data:`armd.loop.tracking.MAX_DELAY` (what the daemon settles on once it has
    estimated the period from the stamps).
    """
    return delay if delay is not None else min(2.0 / rate, AUTO_DELAY_CAP)


# -- the motion and the limits ------------------------------------------------------


class SineMotion:
    """Joint targets on a sine around ``center``, clipped within the limits.

    Joint j follows ``center[j] + amplitude * sin(2π f_j t)`` with
    ``f_j = frequency * (1 + FREQUENCY_STEP * j)``, so it starts at ``center``.

    Args:
        center: the sine's center [rad] (home).
        limits: the joint limits; targets keep :data:`LIMIT_MARGIN` from them.
        amplitude: [rad].
        frequency: of the first joint [Hz].
    """

    def __init__(self, center: Sequence[float], limits: Limits, amplitude: float,
                 frequency: float) -> None:
        self.center = np.asarray(center, dtype=float)
        self.lower = limits.lower + LIMIT_MARGIN
        self.upper = limits.upper - LIMIT_MARGIN
        self.amplitude = amplitude
        self.frequencies = frequency * (1.0 + FREQUENCY_STEP * np.arange(len(self.center)))

    def __call__(self, t: float) -> FloatArray:
        """The targets at time ``t`` [s] from the start [rad]."""
        q: FloatArray = self.at(np.array([t]))[0]
        return q

    def at(self, times: FloatArray) -> FloatArray:
        """The targets ``(len(times), joints)`` [rad] at ``times`` [s]; home before 0."""
        return self.predict(np.zeros(len(times)), np.maximum(times, 0.0), 0.0)

    def predict(self, observed: FloatArray | float, times: FloatArray,
                drift: float) -> FloatArray:
        """What a policy that saw the sine at ``observed`` [s] predicts for ``times`` [s].

        It extrapolates the phase with the frequencies off by the relative ``drift`` [-]
        (0: the sine itself) [rad].
        """
        observed = np.broadcast_to(np.asarray(observed, dtype=float), np.shape(times))
        phase = self.frequencies[None, :] * (
            observed[:, None] + (1.0 + drift) * (np.asarray(times) - observed)[:, None])
        q = self.center + self.amplitude * np.sin(2 * np.pi * phase)
        clipped: FloatArray = np.clip(q, self.lower, self.upper)
        return clipped

    def needs(self, limits: Limits) -> tuple[float, float, float]:
        """Peak |jerk|, |acceleration|, |velocity| of the sine itself, each / its limit [-].

        The largest over the joints, from the derivatives ``A ω³, A ω², A ω`` (clipping
        at the position limits, which adds kinks, is not accounted for).
        """
        omega = 2 * np.pi * self.frequencies
        return (float((self.amplitude * omega**3 / limits.jerk).max()),
                float((self.amplitude * omega**2 / limits.acceleration).max()),
                float((self.amplitude * omega / limits.velocity).max()))


# -- recording -------------------------------------------------------------------


class _StateLog:
    """Every state sample received while subscribed; runs on a zenoh thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.rows: list[tuple[float, ArmState]] = []

    def __call__(self, state: ArmState) -> None:
        received = time.monotonic()
        with self._lock:
            self.rows.append((received, state))

    def snapshot(self) -> list[tuple[float, ArmState]]:
        """The samples so far, in the daemon's order."""
        with self._lock:
            return sorted(self.rows, key=lambda row: row[1].seq)


class States(NamedTuple):
    """The state samples of one run, as arrays in tick order.

    Attributes:
        received: client ``time.monotonic()`` at arrival [s].
        t: daemon loop time of the tick [s].
        key: stream seq (of the run's session) or goal id followed; -1 for none.
        q_cmd [rad], dq_cmd [rad/s], ddq_cmd [rad/s²]: commanded state, one row a tick.
        ignored: the stream's ``ignored`` count in the last sample (-1: no stream).
        dropped: the stream's ``dropped_targets`` in the last sample (targets the
            daemon refused: late, repeated or beyond ``max_step``; -1: not reported).
        delay: the stream's ``delay`` in use as state reports it [s] (NaN: state
            does not report it).
        missed: control ticks the daemon's loop missed between the first and the
            last sample (state's ``loop.missed``; -1: not reported).
    """

    received: FloatArray
    t: FloatArray
    key: IntArray
    q_cmd: FloatArray
    dq_cmd: FloatArray
    ddq_cmd: FloatArray
    ignored: int
    dropped: int = -1
    delay: float = math.nan
    missed: int = -1


def _states(rows: list[tuple[float, ArmState]], key: Callable[[ArmState], int]) -> States:
    """Arrays of ``rows``, ``key`` giving what each sample follows."""
    last = rows[-1][1].raw.get("stream") if rows else None
    delay = last.get("delay") if last else None
    return States(
        received=np.array([r for r, _ in rows]), t=np.array([s.t for _, s in rows]),
        key=np.array([key(s) for _, s in rows], dtype=np.int64),
        q_cmd=np.array([s.q_cmd for _, s in rows]), dq_cmd=np.array([s.dq_cmd for _, s in rows]),
        ddq_cmd=np.array([s.raw["ddq_cmd"] for _, s in rows]),
        ignored=int(last["ignored"]) if last else -1,
        dropped=int(last.get("dropped_targets", -1)) if last else -1,
        delay=float(delay) if isinstance(delay, int | float) else math.nan,
        missed=_missed(rows))


def _missed(rows: list[tuple[float, ArmState]]) -> int:
    """Ticks the daemon's loop missed from the first to the last of ``rows`` (-1: unknown)."""
    try:
        return int(rows[-1][1].raw["loop"]["missed"]) - int(rows[0][1].raw["loop"]["missed"])
    except (IndexError, KeyError, TypeError):
        return -1


def _stream_key(session: str) -> Callable[[ArmState], int]:
    def key(state: ArmState) -> int:
        stream = state.raw.get("stream")
        return int(stream["seq"]) if stream and stream["session"] == session else -1
    return key


def _goal_key(state: ArmState) -> int:
    return -1 if state.goal is None else int(state.goal["id"])


class Sent(NamedTuple):
    """What the client sent in one run, one entry per target.

    Attributes:
        origin: ``time.monotonic()`` of the motion's time 0 (the grid's start) [s].
        at: ``time.monotonic()`` just before the send [s].
        cost: how long the send call took [s].
        key: the message's seq or the goal's id.
        q: the target [rad].
        rejected: goals the daemon refused.
    """

    origin: float
    at: FloatArray
    cost: FloatArray
    key: IntArray
    q: FloatArray
    rejected: int


def _grid(rate: float, duration: float, jitter: float, start: float) -> Iterator[float]:
    """Yield grid times ``k / rate`` [s] after ``start`` in real time (late ones skipped).

    Runs for ``duration`` [s].  Each is yielded up to ``jitter`` [s] late, by a seeded
    uniform draw (the same in every run): with ``jitter`` one control period, sends
    sample every phase of the loop's tick grid even when the input period is a multiple
    of the control period.
    """
    period = 1.0 / rate
    offsets = np.random.default_rng(JITTER_SEED).uniform(0.0, jitter, int(duration * rate) + 2)
    k = 0
    while k * period < duration:
        now = time.monotonic() - start
        time.sleep(max(0.0, k * period + offsets[k] - now))
        yield k * period
        now = time.monotonic() - start
        k = max(k + 1, int(now / period) + 1)


def _send_all(send: Callable[[FloatArray, float], int | None], motion: SineMotion, rate: float,
              duration: float, jitter: float) -> Sent:
    """Call ``send(q, stamp)`` on the (jittered, see :func:`_grid`) grid.

    ``stamp`` is the ``time.monotonic()`` [s] the target ``q`` is for; ``send`` returns
    the message's seq or the goal's id, or None if the daemon refused it.
    """
    at, cost, keys, targets, rejected = [], [], [], [], 0
    origin = time.monotonic()
    for t in _grid(rate, duration, jitter, origin):
        q = motion(t)
        start = time.monotonic()
        key = send(q, origin + t)
        done = time.monotonic()
        if key is None:
            rejected += 1
            continue
        at.append(start)
        cost.append(done - start)
        keys.append(key)
        targets.append(q)
    return Sent(origin, np.array(at), np.array(cost), np.array(keys, dtype=np.int64),
                np.array(targets), rejected)


# -- results ---------------------------------------------------------------------


def _empty() -> FloatArray:
    return np.zeros(0)


@dataclass(frozen=True, eq=False)
class RunResult:
    """One row: a daemon run (a follow mode or the goal baseline) or an offline baseline.

    Attributes:
        name: the follow mode, ``goals``, ``passthru``, a :data:`CHUNK_BASELINES` name
            or :data:`CHUNK_ARMD`.
        rate: input rate [Hz].
        daemon: measured from a daemon's state (else computed offline).
        supported: False when the daemon refused the mode's messages.
        sent: targets sent (and accepted by the client call).
        rejected: goals refused by the daemon, or stream messages it rejected.
        planned: planned latency of each matched target [s].
        seen: seen latency of each matched target [s].
        send: the client's send call time of each target [s].
        peaks: peak velocity, acceleration and jerk / limits [-].
        lag: delay of the commanded motion behind the reference [s].
        errors: tracking error percentiles [rad].
        switch_jerk: peak jerk / limit at chunk switches (NaN: not a chunk row) [-].
        ticks: control ticks in the row's window.
        ignored: stream messages the daemon ignored (coalesced within a tick); -1: n/a.
        dropped: targets (or chunk rows) the daemon refused as late, repeated or beyond
            ``max_step``; -1: n/a.
        delay: the stream's playback delay [s] (NaN: not a delayed row).
        delay_from: where ``delay`` comes from: ``set`` (asked for), ``state``
            (reported by the daemon) or ``expected`` (:func:`expected_delay`).
        missed: control ticks the daemon missed during the run (-1: n/a).
    """

    name: str
    rate: float
    daemon: bool = True
    supported: bool = True
    sent: int = 0
    rejected: int = 0
    planned: FloatArray = field(default_factory=_empty)
    seen: FloatArray = field(default_factory=_empty)
    send: FloatArray = field(default_factory=_empty)
    peaks: Peaks = field(default_factory=Peaks)
    lag: float = math.nan
    errors: Errors = field(default_factory=Errors)
    switch_jerk: float = math.nan
    ticks: int = 0
    ignored: int = -1
    dropped: int = -1
    delay: float = math.nan
    delay_from: str = ""
    missed: int = -1

    @property
    def unmatched(self) -> int:
        """Targets no state sample ever showed as followed."""
        return self.sent - len(self.planned)


# -- one daemon run -----------------------------------------------------------------


class _ModeStreamer(Streamer):
    """A streamer whose joint messages carry a follow mode's extra fields."""

    def joints_with(self, q: FloatArray, fields: dict[str, Any]) -> None:
        """Stream joint position targets ``q`` [rad] with ``fields`` added to the message."""
        self._send({"type": "joint", "q": [float(x) for x in q], **fields})


def _knows_follow(arm: Arm) -> bool:
    """Whether the daemon accepts a joint stream message's ``follow`` field.

    A probe: one ``follow: rest`` target at the commanded position, from home.
    """
    arm.home(timeout=30)
    before = _stream_rejected(arm)
    streamer = _ModeStreamer(arm, 0.2, 1.0, stop_on_exit=False)
    with streamer:
        streamer.joints_with(np.asarray(arm.state().q_cmd), FOLLOW_MODES["rest"](0.0, 0.0))
    time.sleep(DRAIN)
    arm.stop()
    return _stream_rejected(arm) == before


def _run(name: str, arm: Arm, rate: float, options: StreamBenchOptions,
         motion: SineMotion, limits: Limits, knows_follow: bool = True
         ) -> tuple[RunResult, Sent]:
    """Home the arm, then stream in follow mode ``name`` or send goals (``goals``) for a run.

    ``knows_follow``: the daemon accepts the ``follow`` field (else ``rest`` omits it).
    """
    arm.home(timeout=30)
    refused = _stream_rejected(arm)
    log = _StateLog()
    unsubscribe = arm.subscribe(log)
    try:
        jitter = 1.0 / options.loop_rate
        key: Callable[[ArmState], int] = _goal_key
        if name == "goals":
            sent = _goal_run(arm, motion, rate, options.duration, jitter)
        else:
            legacy = name == "rest" and not knows_follow
            sent, key = _stream_run(arm, name, motion, rate, options, jitter, legacy)
        time.sleep(SETTLE)  # a stop in the same tick would cancel the last goal unplanned
        arm.stop()
        time.sleep(DRAIN)
    finally:
        unsubscribe()
    if name != "goals":
        sent = sent._replace(rejected=_stream_rejected(arm) - refused)
    states = _states(log.snapshot(), key)
    delay = _delay_in_use(name, rate, options.delay, states)
    return _analyse(name, rate, sent, states, motion, limits, options.loop_rate,
                    delay=delay), sent


def _delay_in_use(name: str, rate: float, asked: float | None,
                  states: States) -> tuple[float, str]:
    """Row ``name``'s playback delay [s] and where it comes from (see :class:`RunResult`)."""
    if name not in DELAYED:
        return math.nan, ""
    if math.isfinite(states.delay):
        return states.delay, "state"
    return expected_delay(asked, rate), "set" if asked is not None else "expected"


def _stream_rejected(arm: Arm) -> int:
    """State's count of stream messages the daemon refused (0 if it has none)."""
    intake = arm.state().raw.get("intake") or {}
    return int(intake.get("stream_rejected", 0))


def _stream_run(arm: Arm, mode: str, motion: SineMotion, rate: float,
                options: StreamBenchOptions, jitter: float,
                legacy: bool = False) -> tuple[Sent, Callable[[ArmState], int]]:
    """Stream the sine in follow mode ``mode``; ``legacy``: without any mode field.

    Stamps are this process's clock mapped to the daemon's (:meth:`Arm.clock_offset`).
    """
    timeout = min(MAX_TIMEOUT, max(0.2, 4.0 / rate))  # a 60 ms pause of the VM must not trip it
    fields = (lambda stamp, delay: {}) if legacy else FOLLOW_MODES[mode]
    offset = arm.clock_offset() if mode == "track" else 0.0
    streamer = _ModeStreamer(arm, timeout, 1.0, stop_on_exit=False)
    with streamer:
        def send(q: FloatArray, stamp: float) -> int:
            streamer.joints_with(q, fields(stamp + offset, options.delay))
            return streamer.seq

        sent = _send_all(send, motion, rate, options.duration, jitter)
    return sent, _stream_key(streamer.session)


def _goal_run(arm: Arm, motion: SineMotion, rate: float, duration: float,
              jitter: float) -> Sent:
    def send(q: FloatArray, stamp: float) -> int | None:
        try:
            return arm.move_joints(q, speed=1.0, wait=False).id
        except RequestError:
            return None

    return _send_all(send, motion, rate, duration, jitter)


def _analyse(name: str, rate: float, sent: Sent, states: States, motion: SineMotion,
             limits: Limits, loop_rate: float, end: float | None = None,
             steady: float = STREAM_SETTLE, delay: tuple[float, str] = (math.nan, "")
             ) -> RunResult:
    """The row of a daemon run.

    Args:
        name: the row's name.
        rate: its input rate [Hz].
        sent: what the client sent.
        states: every state sample of the run.
        motion: the sine the targets came from.
        limits: the joint limits.
        loop_rate: the daemon's control rate [Hz].
        end: the run's last instant measured [s, ``time.monotonic()``]; default the
            last send.
        steady: errors count from this long after the motion's start [s].
        delay: the stream's playback delay [s] and where it comes from.
    """
    planned, seen = _latencies(sent, states)
    window = _window(sent, states, end)
    ticks = int(window.sum())
    stream = name != "goals"
    base = RunResult(name=name, rate=rate, sent=len(sent.key), rejected=sent.rejected,
                     planned=planned, seen=seen, send=sent.cost, ticks=ticks,
                     ignored=states.ignored if stream else -1,
                     dropped=states.dropped if stream else -1,
                     delay=delay[0], delay_from=delay[1], missed=states.missed)
    if ticks < 2 or (stream and sent.rejected > 0):
        return dataclasses.replace(base, supported=False)
    t, q = _uniform(states.t[window], states.q_cmd[window], 1.0 / loop_rate)
    lag, errors = _tracking(t, q, motion, sent.origin, steady)
    return dataclasses.replace(base, peaks=_peaks(states, window, limits), lag=lag,
                               errors=errors)


def _latencies(sent: Sent, states: States) -> tuple[FloatArray, FloatArray]:
    """Planned and seen latency [s] of each target some state followed."""
    index, found = _first_following(sent, states)
    return states.t[index] - sent.at[found], states.received[index] - sent.at[found]


def _first_following(sent: Sent, states: States) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """For each message some state followed: that state's index; and which messages."""
    if len(sent.key) == 0 or len(states.key) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(len(sent.key), dtype=bool)
    followed = np.maximum.accumulate(states.key)  # first index with key >= k, by search
    index = np.searchsorted(followed, sent.key, side="left")
    found = index < len(followed)
    return index[found], found


def _window(sent: Sent, states: States, end: float | None = None) -> npt.NDArray[np.bool_]:
    """Ticks of the run: from the first target followed to ``end`` (default the last send).

    The stop after the run is excluded.
    """
    if len(sent.key) == 0 or len(states.t) == 0:
        return np.zeros(len(states.t), dtype=bool)
    last = sent.at[-1] if end is None else end
    window: npt.NDArray[np.bool_] = (states.key >= sent.key[0]) & (states.t <= last)
    return window


def _jerk(states: States, window: npt.NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """The commanded jerk (differences of ``ddq_cmd``) [rad/s³] and when it is [s]."""
    t, ddq = states.t[window], states.ddq_cmd[window]
    dt = np.diff(t)
    steps = dt > 0
    jerk: FloatArray = np.diff(ddq, axis=0)[steps] / dt[steps, None]
    return 0.5 * (t[:-1] + t[1:])[steps], jerk


def _peaks(states: States, window: npt.NDArray[np.bool_], limits: Limits) -> Peaks:
    """Peak |jerk| (differences of ``ddq_cmd``), |acceleration|, |velocity| / limits [-]."""
    _, jerk = _jerk(states, window)
    return peak_ratios(states.dq_cmd[window], states.ddq_cmd[window], jerk, limits.motion)


def _uniform(t: FloatArray, q: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """``q`` ``(n, joints)`` at ``t`` [s] resampled on a grid of spacing ``dt`` [s]."""
    grid = t[0] + dt * np.arange(round((t[-1] - t[0]) / dt) + 1)
    return grid, np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])


def _tracking(t: FloatArray, q: FloatArray, motion: SineMotion, origin: float,
              settle: float = STREAM_SETTLE) -> tuple[float, Errors]:
    """Lag [s] and errors [rad] of ``q`` on the uniform grid ``t`` behind the sine.

    The sine started at ``origin`` [s]; the lag and the errors count from ``settle``
    [s] after it (the lag's correlation window starts there).
    """
    dt = float(t[1] - t[0])
    reference = motion.at(t - origin)
    window = t - origin >= max(settle - MAX_LAG, 0.0)
    lag = lag_by_xcorr(q[window], reference[window], dt, MAX_LAG)
    steady = t - origin >= settle
    raw = tracking_error(q[steady], reference[steady])
    if math.isnan(lag):
        return lag, error_stats(np.zeros(0), raw)
    aligned = tracking_error(q[steady], motion.at(t[steady] - origin - lag))
    return lag, error_stats(aligned, raw)


# -- chunks through the daemon -----------------------------------------------------


def _chunk_run(arm: Arm, chunks: Sequence[Chunk], motion: SineMotion, limits: Limits,
               options: StreamBenchOptions) -> RunResult:
    """Home the arm, then stream ``chunks`` through the daemon: the :data:`CHUNK_ARMD` row.

    Chunk k is sent at its arrival (step ``arrival`` of the chunk clock, plus a
    seeded jitter of up to one control period, as the joint streams are) as one
    chunk message of a ``follow="track"``, ``stamped`` stream: its rows still to
    come (the ones meant for later than the send, as LeRobot's client drops the
    actions already past), ``dt`` the chunk period and ``t0`` the time its first
    row is meant for.  Measured from state like the joint streams, from the first
    chunk followed to the chunk clock's last step; the switches are the first
    ticks whose state shows each chunk after the first (from
    :func:`_chunk_settle` on, as the errors).
    """
    steps, period = _chunk_steps(options), 1.0 / options.chunk_rate
    due = [c for c in chunks if c.arrival < steps]
    arm.home(timeout=30)
    refused = _stream_rejected(arm)
    timeout = min(MAX_TIMEOUT, max(0.2, 4.0 * options.chunk_every * period))
    log = _StateLog()
    unsubscribe = arm.subscribe(log)
    try:
        with arm.stream(timeout=timeout, stop_on_exit=False, follow="track",
                        delay=options.delay, stamped=True) as stream:
            sent = _send_chunks(stream, due, period, 1.0 / options.loop_rate)
            end = sent.origin + (steps - 1) * period
            time.sleep(max(0.0, end - time.monotonic()) + SETTLE)
        arm.stop()
        time.sleep(DRAIN)
    finally:
        unsubscribe()
    sent = sent._replace(rejected=_stream_rejected(arm) - refused)
    states = _states(log.snapshot(), _stream_key(stream.session))
    settle = _chunk_settle(chunks, options)
    result = _analyse(CHUNK_ARMD, options.chunk_rate, sent, states, motion, limits,
                      options.loop_rate, end=end, steady=settle,
                      delay=_delay_in_use(CHUNK_ARMD, options.chunk_rate, options.delay, states))
    if not result.supported:
        return result
    index, _ = _first_following(sent, states)
    switches = states.t[index[1:]]
    switches = switches[switches - sent.origin >= settle]
    times, jerk = _jerk(states, _window(sent, states, end))
    switch = peak_near(jerk / limits.jerk, times, switches, SWITCH_WINDOW * period)
    return dataclasses.replace(result, switch_jerk=switch)


def _send_chunks(stream: Streamer, chunks: Sequence[Chunk], period: float,
                 jitter: float) -> Sent:
    """Send each chunk at its arrival; the chunk clock's step 0 is now.

    Args:
        stream: a stamped stream.
        chunks: the chunks, by arrival.
        period: the chunk clock's step [s].
        jitter: each send is up to this late, by a seeded uniform draw [s].

    Returns:
        What was sent: one entry per chunk message, its ``q`` the first row sent.
    """
    offsets = np.random.default_rng(JITTER_SEED).uniform(0.0, jitter, len(chunks))
    at, cost, keys, firsts = [], [], [], []
    origin = time.monotonic()
    for chunk, late in zip(chunks, offsets, strict=True):
        time.sleep(max(0.0, origin + chunk.arrival * period + late - time.monotonic()))
        start = time.monotonic()
        steps = chunk.start + np.arange(len(chunk.actions))
        ahead = origin + steps * period > start  # rows meant for later than now
        if not ahead.any():
            continue
        first = int(np.argmax(ahead))
        stream.chunk(chunk.actions[first:], period, t0=origin + int(steps[first]) * period)
        at.append(start)
        cost.append(time.monotonic() - start)
        keys.append(stream.seq)
        firsts.append(chunk.actions[first])
    return Sent(origin, np.array(at), np.array(cost), np.array(keys, dtype=np.int64),
                np.array(firsts), rejected=0)


# -- offline baselines -----------------------------------------------------------


def _passthru_row(sent: Sent, rate: float, motion: SineMotion, limits: Limits,
                  loop_rate: float) -> RunResult:
    """The naive pass-through of ``sent``: the latest target at each control tick."""
    dt = 1.0 / loop_rate
    if len(sent.at) < 2:
        return RunResult(name="passthru", rate=rate, daemon=False, supported=False)
    grid = sent.at[0] + dt * np.arange(int((sent.at[-1] - sent.at[0]) / dt) + 1)
    q = hold(sent.at, sent.q, grid)
    lag, errors = _tracking(grid, q, motion, sent.origin)
    return RunResult(name="passthru", rate=rate, daemon=False, sent=len(sent.at),
                     peaks=position_peaks(q, dt, limits.motion), lag=lag, errors=errors,
                     ticks=len(grid))


def _chunk_steps(options: StreamBenchOptions) -> int:
    """Steps of the chunk clock in a run [-]."""
    return int(options.duration * options.chunk_rate)


def _chunk_settle(chunks: Sequence[Chunk], options: StreamBenchOptions) -> float:
    """When the chunk rows' errors and switches count from [s after step 0]."""
    first = min((c.arrival for c in chunks), default=0)
    return first / options.chunk_rate + CHUNK_SETTLE


def _policy_chunks(motion: SineMotion, options: StreamBenchOptions) -> list[Chunk]:
    """The policy's chunks over ``options.duration``, one every ``chunk_every`` steps.

    Chunk k is computed from the observation at step ``s = k * chunk_every`` (time
    ``s / chunk_rate``), holds the actions for steps ``s .. s + chunk_size - 1`` and
    arrives ``inference`` seconds later (rounded up to a step).
    """
    dt = 1.0 / options.chunk_rate
    latency = math.ceil(options.inference * options.chunk_rate - 1e-9)
    chunks = []
    for start in range(0, _chunk_steps(options), options.chunk_every):
        times = (start + np.arange(options.chunk_size, dtype=float)) * dt
        actions = motion.predict(start * dt, times, options.chunk_drift)
        chunks.append(Chunk(start, start + latency, actions))
    return chunks


def _chunk_rows(motion: SineMotion, limits: Limits, options: StreamBenchOptions,
                arm: Arm | None = None) -> list[RunResult]:
    """The chunk rows, all of the same :func:`_policy_chunks`.

    The :data:`CHUNK_BASELINES`, played offline at the chunk rate, each action held;
    then, given the daemon's ``arm``, :data:`CHUNK_ARMD` (see :func:`_chunk_run`).
    """
    chunks = _policy_chunks(motion, options)
    steps, dt = _chunk_steps(options), 1.0 / options.loop_rate
    settle = _chunk_settle(chunks, options)
    rows = []
    for name, weight in CHUNK_BASELINES.items():
        played = play_chunks(chunks, steps, weight, motion(0.0))
        if played.first < 0:
            rows.append(RunResult(name=name, rate=options.chunk_rate, daemon=False,
                                  supported=False))
            continue
        step_times = np.arange(steps) / options.chunk_rate
        start = step_times[played.first]
        grid = start + dt * np.arange(int((step_times[-1] - start) / dt) + 1)
        q = hold(step_times, played.actions, grid)
        lag, errors = _tracking(grid, q, motion, 0.0, settle)
        switches = step_times[played.switches]
        switch = peak_jerk_near(q, grid, switches[switches >= settle], limits.jerk,
                                SWITCH_WINDOW / options.chunk_rate)
        rows.append(RunResult(name=name, rate=options.chunk_rate, daemon=False,
                              sent=len(chunks), peaks=position_peaks(q, dt, limits.motion),
                              lag=lag, errors=errors, switch_jerk=switch, ticks=len(grid)))
    if arm is not None:
        _progress(f"  {CHUNK_ARMD} {options.chunk_rate:g} Hz for {options.duration:g} s ...")
        rows.append(_chunk_run(arm, chunks, motion, limits, options))
    return rows


# -- the daemon ------------------------------------------------------------------


def run_stream_bench(options: StreamBenchOptions, out: TextIO | None = None) -> list[RunResult]:
    """Start a daemon, run each rate (modes, goal baseline, offline rows); print the report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.

    Returns:
        The rows, per rate: the follow modes, the goal baseline, the pass-through; and
        the chunk rows (the baselines, then armd's) after the chunk rate's (or at the
        end).
    """
    stream = sys.stdout if out is None else out
    print(_environment(options), file=stream, flush=True)
    results: list[RunResult] = []
    args = ["--backend", "sim", "--robot", options.robot, "--rate", f"{options.loop_rate:g}"]
    with daemon_process(ARM_NAME, args) as daemon, daemon.connect() as arm:
        info = arm.info()
        limits = Limits.from_info(info)
        motion = SineMotion(info["home"], limits, options.amplitude, options.frequency)
        names = (*options.modes, "goals") if options.baseline else options.modes
        knows_follow = _knows_follow(arm)
        if not knows_follow:
            _progress("  this daemon does not know the 'follow' field: rest is its default")
        chunks_done = False
        for rate in options.rates:
            sents = []
            for name in names:
                _progress(f"  {name:<6} {rate:6g} Hz for {options.duration:g} s ...")
                result, sent = _run(name, arm, rate, options, motion, limits, knows_follow)
                results.append(result)
                sents.append(sent)
            if sents:
                results.append(_passthru_row(sents[0], rate, motion, limits, options.loop_rate))
            if rate == options.chunk_rate and not chunks_done:
                results += _chunk_rows(motion, limits, options, arm)
                chunks_done = True
        if not chunks_done:
            results += _chunk_rows(motion, limits, options, arm)
    print(format_report(results, options, motion.needs(limits)), file=stream, flush=True)
    return results


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _environment(options: StreamBenchOptions) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    delay = ("auto: none sent, the daemon's two input periods" if options.delay is None
             else f"{options.delay * 1e3:g} ms")
    return (f"armd bench stream: robot {options.robot}, sim daemon at {options.loop_rate:g} Hz "
            f"(subprocess), client over zenoh tcp/127.0.0.1; joint targets on a sine of "
            f"{options.amplitude:g} rad at {options.frequency:g} Hz (+{FREQUENCY_STEP:.0%} per "
            f"joint) for {options.duration:g} s per run; follow modes: "
            f"{', '.join(options.modes)} (delay {delay}); baselines: one joint goal per "
            f"target, pass-through; chunks of {options.chunk_size} at "
            f"{options.chunk_rate:g} Hz every {options.chunk_every} steps, "
            f"{options.inference * 1e3:g} ms inference, drift {options.chunk_drift:g}: "
            f"naive switch, weighted average, armd (same delay)\n"
            f"python {platform.python_version()}, {os.cpu_count()} cpus, load {load}")


# -- the report ------------------------------------------------------------------


def format_report(results: Sequence[RunResult], options: StreamBenchOptions,
                  needs: tuple[float, float, float] | None = None) -> str:
    """Format the latency table, the tracking table, the ratios and the goals' PASS/FAIL lines.

    Args:
        results: the rows.
        options: what ran (the goals depend on the loop rate and the delay).
        needs: what the targets' own motion needs (:meth:`SineMotion.needs`), if known.
    """
    lines = ["", *_latency_table(results), "", *_motion_table(results), *_delay_notes(results)]
    if needs is not None:
        lines.append("\nthe sine itself needs at most: jerk/limit {:.3f}, acc/limit {:.3f}, "
                     "vel/limit {:.3f} (fastest joint)".format(*needs))
    lines.append("")
    lines += _comparisons(results)
    lines += ["", *_latency_verdicts(results, options.loop_rate), *_goal_verdicts(results, options),
              "(informational: timing on shared VMs is noisy; the exit code is 0 regardless)"]
    return "\n".join(lines)


#: Width of the row-name column [characters].
NAME = 11
UNSUPPORTED = "not supported by this daemon"


def _unsupported(r: RunResult) -> str:
    refused = f" ({r.rejected} of {r.sent} messages refused)" if r.rejected else ""
    return f"{r.name:<{NAME}}{r.rate:>6g}  {UNSUPPORTED}{refused}"


def _latency_table(results: Sequence[RunResult]) -> list[str]:
    header = (f"{'run':<{NAME}}{'rate':>6}{'sent':>6}{'n':>6}{'planned p50':>13}{'p90':>7}"
              f"{'p99':>7}{'max':>7}{'seen p50':>10}{'p99':>7}{'send p50':>10}{'p99':>7}"
              f"{'ignored':>9}{'rejected':>10}{'dropped':>9}{'missed':>8}")
    units = (f"{'':<{NAME}}{'[Hz]':>6}{'':>12}{'[ms]':>13}{'':>21}{'[ms]':>10}{'':>7}"
             f"{'[ms]':>10}")
    lines = [header, units, "-" * len(header)]
    for r in (r for r in results if r.daemon):
        if not r.supported:
            lines.append(_unsupported(r))
            continue
        planned, seen, send = (_ms(r.planned, [50, 90, 99, 100]), _ms(r.seen, [50, 99]),
                               _ms(r.send, [50, 99]))
        ignored = "-" if r.ignored < 0 else str(r.ignored)
        dropped = "-" if r.dropped < 0 else str(r.dropped)
        missed = "-" if r.missed < 0 else str(r.missed)
        lines.append(f"{r.name:<{NAME}}{r.rate:>6g}{r.sent:>6}{len(r.planned):>6}"
                     f"{planned[0]:>13.2f}{planned[1]:>7.2f}{planned[2]:>7.2f}{planned[3]:>7.2f}"
                     f"{seen[0]:>10.2f}{seen[1]:>7.2f}{send[0]:>10.3f}{send[1]:>7.3f}"
                     f"{ignored:>9}{r.rejected:>10}{dropped:>9}{missed:>8}")
    return lines


def _motion_table(results: Sequence[RunResult]) -> list[str]:
    header = (f"{'run':<{NAME}}{'rate':>6}{'ticks':>7}{'delay':>8}{'lag':>8}{'err p50':>9}"
              f"{'p99':>7}{'raw p50':>9}{'p99':>7}{'vel/lim':>10}{'acc/lim':>10}"
              f"{'jerk/lim':>10}{'at switch':>11}")
    units = (f"{'':<{NAME}}{'[Hz]':>6}{'':>7}{'[ms]':>8}{'[ms]':>8}{'[mrad]':>9}{'':>7}"
             f"{'[mrad]':>9}{'':>7}{'peak':>10}{'peak':>10}{'peak':>10}{'jerk/lim':>11}")
    lines = [header, units, "-" * len(header)]
    for r in results:
        if not r.supported:
            lines.append(_unsupported(r))
            continue
        e, p = r.errors, r.peaks
        switch = "-" if math.isnan(r.switch_jerk) else f"{r.switch_jerk:.3g}"
        lines.append(f"{r.name:<{NAME}}{r.rate:>6g}{r.ticks:>7}{_delay_cell(r):>8}"
                     f"{r.lag * 1e3:>8.1f}"
                     f"{e.p50 * 1e3:>9.1f}{e.p99 * 1e3:>7.1f}{e.raw_p50 * 1e3:>9.1f}"
                     f"{e.raw_p99 * 1e3:>7.1f}{p.velocity:>10.3g}{p.acceleration:>10.3g}"
                     f"{p.jerk:>10.3g}{switch:>11}")
    return lines


#: Marks of the delay column by where the delay comes from.
DELAY_MARKS = {"set": "", "state": "", "expected": "*"}


def _delay_cell(r: RunResult) -> str:
    if math.isnan(r.delay):
        return "-"
    return f"{r.delay * 1e3:.1f}{DELAY_MARKS.get(r.delay_from, '?')}"


def _delay_notes(results: Sequence[RunResult]) -> list[str]:
    """The delay column's footnote, when a delay is only the expected one."""
    if not any(r.supported and r.delay_from == "expected" for r in results):
        return []
    return ["", f"delay *: expected, not reported by state (no delay was sent, and state does not "
            f"say which delay is in use): the daemon's default, two input periods 2 / rate, "
            f"at most {AUTO_DELAY_CAP * 1e3:g} ms"]


def _ms(values: FloatArray, percentiles: list[float]) -> list[float]:
    """Percentiles of ``values`` times 1000 (s -> ms, rad -> mrad); NaN when empty."""
    if len(values) == 0:
        return [math.nan] * len(percentiles)
    return [float(x) * 1e3 for x in np.percentile(values, percentiles)]


def _comparisons(results: Sequence[RunResult]) -> list[str]:
    """Each goal baseline against the first follow mode streamed at the same rate."""
    streams: dict[float, RunResult] = {}
    for r in results:
        if r.daemon and r.supported and r.name != "goals":
            streams.setdefault(r.rate, r)
    lines = []
    for base in (r for r in results if r.name == "goals"):
        ref = streams.get(base.rate)
        if ref is None:
            continue
        planned = _ratio(base.planned, ref.planned)
        seen, send = _ratio(base.seen, ref.seen), _ratio(base.send, ref.send)
        lines.append(f"goals/{ref.name} at {base.rate:g} Hz, medians: planned latency "
                     f"{planned}; seen latency {seen}; client send {send}")
    return lines or ["goals/stream: n/a (no baseline run)"]


def _ratio(base: FloatArray, ref: FloatArray) -> str:
    b, r = _ms(base, [50])[0], _ms(ref, [50])[0]
    return f"{b:.3f} / {r:.3f} ms = {b / max(r, 1e-3):.2f}x"  # floor the divisor at 1 µs


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _latency_verdicts(results: Sequence[RunResult], loop_rate: float) -> list[str]:
    goal_ms = (1.0 / loop_rate + GOAL_MARGIN) * 1e3
    lines = []
    for r in results:
        if not (r.daemon and r.supported and r.name != "goals"):
            continue
        p50 = _ms(r.planned, [50])[0]
        lines.append(f"{_verdict(p50 < goal_ms)}  {r.rate:g} Hz {r.name}: planned latency p50 "
                     f"{p50:.2f} ms < {goal_ms:.2f} ms (one {loop_rate:g} Hz period "
                     f"+ {GOAL_MARGIN * 1e3:g} ms; the wait for the next tick alone is "
                     f"{0.5e3 / loop_rate:.2f} ms on average)")
    return lines


def _lag_goal(r: RunResult, options: StreamBenchOptions) -> float | None:
    """Row ``r``'s lag goal [s], or None at rates without one.

    At 30 Hz: the delay plus :data:`LAG_MARGIN_30`, the delay being the row's own
    (the one in use, or the expected one) or else the configured one (``auto``: the
    expected two periods).
    """
    if r.rate == 30.0:
        delay = r.delay if math.isfinite(r.delay) else expected_delay(options.delay, r.rate)
        return delay + LAG_MARGIN_30
    return LAG_GOAL_100 if r.rate == 100.0 else None


def _goals(r: RunResult, options: StreamBenchOptions) -> list[tuple[bool, str]]:
    """The tracking goals of row ``r``: (met, description) each."""
    goals = []
    lag_goal = _lag_goal(r, options)
    if lag_goal is not None:
        goals.append((r.lag <= lag_goal, f"lag {r.lag * 1e3:.1f} <= {lag_goal * 1e3:.4g} ms"))
    goals.append((r.errors.p50 <= ERROR_GOAL, f"error p50 (lag removed) {r.errors.p50 * 1e3:.1f} "
                  f"<= {ERROR_GOAL * 1e3:g} mrad"))
    goals.append((r.peaks.worst <= 1.0 + LIMIT_SLACK, f"peak vel/acc/jerk / limit "
                  f"{r.peaks.worst:.3g} <= 1"))
    if not math.isnan(r.switch_jerk):
        goals.append((r.switch_jerk <= 1.0 + LIMIT_SLACK, f"jerk / limit at chunk switches "
                      f"{r.switch_jerk:.3g} <= 1"))
    return goals


def _goal_verdicts(results: Sequence[RunResult], options: StreamBenchOptions) -> list[str]:
    """One line per row: PASS when every goal of the row is met."""
    lines = []
    for r in results:
        if not r.supported:
            lines.append(f"n/a   {r.rate:g} Hz {r.name}: {UNSUPPORTED}")
            continue
        goals = _goals(r, options)
        detail = "; ".join(f"{text} {_verdict(ok)}" for ok, text in goals)
        lines.append(f"{_verdict(all(ok for ok, _ in goals))}  {r.rate:g} Hz {r.name}: {detail}")
    return lines + _switch_verdicts(results)


def _switch_verdicts(results: Sequence[RunResult]) -> list[str]:
    """The chunk goal: at the switches no jerk over the limit where the baselines exceed it."""
    rows = {r.name: r for r in results if r.name in (*CHUNK_BASELINES, CHUNK_ARMD)}
    if not rows:
        return []
    armd = rows.get(CHUNK_ARMD)
    base = [r for name, r in rows.items() if name != CHUNK_ARMD and r.supported]
    over = [r for r in base if r.switch_jerk > 1.0 + LIMIT_SLACK]
    context = (f"where {' and '.join(f'{r.name} ({r.switch_jerk:.3g})' for r in over)} "
               f"exceed{'s' if len(over) == 1 else ''} it" if over
               else "(no baseline exceeds it in this run: nothing to compare)")
    rate = next(iter(rows.values())).rate
    if armd is None or not armd.supported or math.isnan(armd.switch_jerk):
        why = "not run" if armd is None else (
            UNSUPPORTED if not armd.supported else "no switch seen in state")
        return [f"n/a   {rate:g} Hz chunk switches: {CHUNK_ARMD} {why} (goal: no jerk over "
                f"the limit at the switches {context})"]
    ok = armd.switch_jerk <= 1.0 + LIMIT_SLACK
    return [f"{_verdict(ok)}  {rate:g} Hz chunk switches: {CHUNK_ARMD} jerk / limit "
            f"{armd.switch_jerk:.3g} <= 1 {context}"]
