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

Measured per run:

- *planned latency*: from the client's ``time.monotonic()`` just before a
  target is sent to the ``t`` of the first state that follows it (stream
  ``seq`` >= the message's, or goal ``id`` >= the goal's): the grid time of the
  tick at which the target was first planned (same clock on one machine).
  A message that arrives while a tick wakes late is planned by that tick, so a
  value can be slightly negative;
- *seen latency*: the same, up to when the client received that state;
- *send*: how long the client's call took (a put for a stream, a query
  round trip for a goal);
- smoothness of the commanded motion over the run: peak |jerk| from finite
  differences of ``ddq_cmd`` over consecutive ticks, peak |acceleration| and
  |velocity|, each as a ratio to the joint's limit (the loop guarantees <= 1);
- tracking: max over joints of |q_cmd - the latest target followed|, and the
  lag: the delay that best aligns the commanded motion with the targets.

The baseline, run right after each stream run on the same targets and grid,
is the naive way without streaming: one ordinary joint goal (a ``goal`` query,
``move_joints(wait=False)``) per target, each preempting the previous one.
Goals and stream messages reach the loop through the same request queue, so
the planned latencies should be close; the difference a client sees is the
blocking query per target and the goal life cycle (events, preemptions).

Timing on these 2-core shared VMs is noisy: the table is a distribution, the
goals are informational, and the command exits 0 whatever the numbers say.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, TextIO

import numpy as np
import numpy.typing as npt

from armd.bench.process import daemon_process, positive_float
from armd.client import Arm, ArmState
from armd.errors import RequestError

__all__ = [
    "RunResult", "SineMotion", "StreamBenchOptions", "add_stream_arguments", "format_report",
    "run_stream_bench",
]

#: Margin kept from the position limits by the sine [rad].
LIMIT_MARGIN = 0.05
#: Frequency of joint j is ``frequency * (1 + FREQUENCY_STEP * j)`` [-].
FREQUENCY_STEP = 0.15
#: Wait after the last send before the stop, so the last target is planned first [s].
SETTLE = 0.05
#: Time left for the last state samples to arrive after a run [s].
DRAIN = 0.3
#: Longest wait for the daemon to answer after its start [s].
#: Largest lag of the commanded motion behind the targets searched for, and its step [s].
MAX_LAG, LAG_STEP = 0.5, 0.002
#: Jerk above this fraction of its limit counts as saturated [-].
SATURATED = 0.99
#: Seed of the send-time jitter (the same in every run) [-].
JITTER_SEED = 7
#: The daemon's arm name (key prefix ``armd/<name>/``).
ARM_NAME = "bench"
#: The goal: planned-latency median below one control period plus this [s].
GOAL_MARGIN = 1e-3

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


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
    """

    duration: float = 5.0
    rates: tuple[float, ...] = (10.0, 30.0, 100.0)
    loop_rate: float = 500.0
    amplitude: float = 0.3
    frequency: float = 0.5
    robot: str = "desk6"
    baseline: bool = True

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> StreamBenchOptions:
        """Options from the parsed ``armd bench stream`` command line."""
        return cls(duration=ns.duration, rates=tuple(ns.rates), loop_rate=ns.loop_rate,
                   amplitude=ns.amplitude, frequency=ns.frequency, robot=ns.robot,
                   baseline=not ns.no_baseline)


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


# -- the motion and the limits ------------------------------------------------------


class Limits(NamedTuple):
    """The arm's joint limits, as the daemon's ``info`` gives them.

    Attributes:
        lower, upper: position limits [rad].
        velocity: [rad/s]; acceleration: [rad/s²]; jerk: [rad/s³].
    """

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> Limits:
        """Limits from an ``info`` reply's ``joints``."""
        joints = info["joints"]

        def column(name: str) -> FloatArray:
            return np.array([float(j[name]) for j in joints])

        positions = np.array([j["position"] for j in joints], dtype=float)
        return cls(positions[:, 0], positions[:, 1], column("velocity"),
                   column("acceleration"), column("jerk"))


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
        q = self.center + self.amplitude * np.sin(2 * np.pi * self.frequencies * t)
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
    """

    received: FloatArray
    t: FloatArray
    key: IntArray
    q_cmd: FloatArray
    dq_cmd: FloatArray
    ddq_cmd: FloatArray
    ignored: int


def _states(rows: list[tuple[float, ArmState]], key: Callable[[ArmState], int]) -> States:
    """Arrays of ``rows``, ``key`` giving what each sample follows."""
    last = rows[-1][1].raw.get("stream") if rows else None
    return States(
        received=np.array([r for r, _ in rows]), t=np.array([s.t for _, s in rows]),
        key=np.array([key(s) for _, s in rows], dtype=np.int64),
        q_cmd=np.array([s.q_cmd for _, s in rows]), dq_cmd=np.array([s.dq_cmd for _, s in rows]),
        ddq_cmd=np.array([s.raw["ddq_cmd"] for _, s in rows]),
        ignored=int(last["ignored"]) if last else -1)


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
        at: ``time.monotonic()`` just before the send [s].
        cost: how long the send call took [s].
        key: the message's seq or the goal's id.
        q: the target [rad].
        rejected: goals the daemon refused.
    """

    at: FloatArray
    cost: FloatArray
    key: IntArray
    q: FloatArray
    rejected: int


def _grid(rate: float, duration: float, jitter: float) -> Iterator[float]:
    """Yield grid times ``k / rate`` [s] in real time for ``duration`` [s] (late ones skipped).

    Each is yielded up to ``jitter`` [s] late, by a seeded uniform draw (the same in every
    run): with ``jitter`` one control period, sends sample every phase of the loop's tick
    grid even when the input period is a multiple of the control period.
    """
    period, start = 1.0 / rate, time.monotonic()
    offsets = np.random.default_rng(JITTER_SEED).uniform(0.0, jitter, int(duration * rate) + 2)
    k = 0
    while k * period < duration:
        now = time.monotonic() - start
        time.sleep(max(0.0, k * period + offsets[k] - now))
        yield k * period
        now = time.monotonic() - start
        k = max(k + 1, int(now / period) + 1)


def _send_all(send: Callable[[FloatArray], int | None], motion: SineMotion, rate: float,
              duration: float, jitter: float) -> Sent:
    """Call ``send(q)`` on the (jittered, see :func:`_grid`) grid.

    ``send`` returns the message's seq or the goal's id, or None if the daemon refused it.
    """
    at, cost, keys, targets, rejected = [], [], [], [], 0
    for t in _grid(rate, duration, jitter):
        q = motion(t)
        start = time.monotonic()
        key = send(q)
        done = time.monotonic()
        if key is None:
            rejected += 1
            continue
        at.append(start)
        cost.append(done - start)
        keys.append(key)
        targets.append(q)
    return Sent(np.array(at), np.array(cost), np.array(keys, dtype=np.int64),
                np.array(targets), rejected)


# -- one run ---------------------------------------------------------------------


class RunResult(NamedTuple):
    """One run (a stream or its goal baseline) at one input rate.

    Attributes:
        name: ``stream`` or ``goals``.
        rate: input rate [Hz].
        sent: targets sent (and accepted).
        rejected: goals refused by the daemon.
        planned: planned latency of each matched target [s].
        seen: seen latency of each matched target [s].
        send: the client's send call time of each target [s].
        jerk, acceleration, velocity: peak |value| / limit over the run [-].
        saturated: fraction of ticks with some joint's |jerk| above
            :data:`SATURATED` of its limit [-].
        tracking: max over joints of |q_cmd - latest target|, per tick [rad].
        lag: the delay that best aligns q_cmd with the targets sent (least squares) [s].
        ticks: state samples in the run's window.
        ignored: stream messages the daemon ignored (coalesced within a tick); -1 for goals.
    """

    name: str
    rate: float
    sent: int
    rejected: int
    planned: FloatArray
    seen: FloatArray
    send: FloatArray
    jerk: float
    acceleration: float
    velocity: float
    saturated: float
    tracking: FloatArray
    lag: float
    ticks: int
    ignored: int

    @property
    def unmatched(self) -> int:
        """Targets no state sample ever showed as followed."""
        return self.sent - len(self.planned)


def _run(name: str, arm: Arm, rate: float, options: StreamBenchOptions,
         motion: SineMotion, limits: Limits) -> RunResult:
    """Home the arm, then stream (``name`` stream) or send goals (``goals``) for a run."""
    arm.home(timeout=30)
    log = _StateLog()
    unsubscribe = arm.subscribe(log)
    try:
        jitter = 1.0 / options.loop_rate
        if name == "stream":
            sent, key = _stream_run(arm, motion, rate, options.duration, jitter)
        else:
            sent, key = _goal_run(arm, motion, rate, options.duration, jitter), _goal_key
        time.sleep(SETTLE)  # a stop in the same tick would cancel the last goal unplanned
        arm.stop()
        time.sleep(DRAIN)
    finally:
        unsubscribe()
    return _analyse(name, rate, sent, _states(log.snapshot(), key), limits)


def _stream_run(arm: Arm, motion: SineMotion, rate: float, duration: float,
                jitter: float) -> tuple[Sent, Callable[[ArmState], int]]:
    timeout = min(2.0, max(0.2, 4.0 / rate))  # a 60 ms pause of the VM must not trip it
    with arm.stream(timeout=timeout, speed=1.0, stop_on_exit=False) as streamer:
        def send(q: FloatArray) -> int:
            streamer.joints(q)
            return streamer.seq

        sent = _send_all(send, motion, rate, duration, jitter)
    return sent, _stream_key(streamer.session)


def _goal_run(arm: Arm, motion: SineMotion, rate: float, duration: float,
              jitter: float) -> Sent:
    def send(q: FloatArray) -> int | None:
        try:
            return arm.move_joints(q, speed=1.0, wait=False).id
        except RequestError:
            return None

    return _send_all(send, motion, rate, duration, jitter)


def _analyse(name: str, rate: float, sent: Sent, states: States, limits: Limits) -> RunResult:
    planned, seen = _latencies(sent, states)
    window = _window(sent, states)
    jerk, acceleration, velocity, saturated = _peaks(states, window, limits)
    return RunResult(
        name=name, rate=rate, sent=len(sent.key), rejected=sent.rejected, planned=planned,
        seen=seen, send=sent.cost, jerk=jerk, acceleration=acceleration, velocity=velocity,
        saturated=saturated,
        tracking=_tracking(sent, states, window), lag=_lag(sent, states, window),
        ticks=int(window.sum()),
        ignored=states.ignored if name == "stream" else -1)


def _latencies(sent: Sent, states: States) -> tuple[FloatArray, FloatArray]:
    """Planned and seen latency [s] of each target some state followed."""
    if len(sent.key) == 0 or len(states.key) == 0:
        return np.array([]), np.array([])
    followed = np.maximum.accumulate(states.key)  # first index with key >= k, by search
    index = np.searchsorted(followed, sent.key, side="left")
    found = index < len(followed)
    index, at = index[found], sent.at[found]
    return states.t[index] - at, states.received[index] - at


def _window(sent: Sent, states: States) -> npt.NDArray[np.bool_]:
    """Ticks of the run: from the first target followed to the last send (the stop excluded)."""
    if len(sent.key) == 0:
        return np.zeros(len(states.t), dtype=bool)
    window: npt.NDArray[np.bool_] = (states.key >= sent.key[0]) & (states.t <= sent.at[-1])
    return window


def _peaks(states: States, window: npt.NDArray[np.bool_],
           limits: Limits) -> tuple[float, float, float, float]:
    """Peak |jerk|, |acceleration|, |velocity| over ``window``, each / its limit [-].

    Returns:
        The three peaks and the fraction of jerk samples above :data:`SATURATED`.
    """
    if window.sum() < 2:
        return math.nan, math.nan, math.nan, math.nan
    t, ddq = states.t[window], states.ddq_cmd[window]
    dt = np.diff(t)
    steps = dt > 0
    jerk = (np.abs(np.diff(ddq, axis=0)[steps]) / dt[steps, None] / limits.jerk).max(axis=1)
    return (float(jerk.max()), float((np.abs(ddq) / limits.acceleration).max()),
            float((np.abs(states.dq_cmd[window]) / limits.velocity).max()),
            float(np.mean(jerk > SATURATED)))


def _tracking(sent: Sent, states: States, window: npt.NDArray[np.bool_]) -> FloatArray:
    """Max over joints of |q_cmd - the target followed| at each tick of ``window`` [rad]."""
    keys = states.key[window]
    index = np.searchsorted(sent.key, keys)
    known = (index < len(sent.key)) & (sent.key[np.minimum(index, len(sent.key) - 1)] == keys)
    error = np.abs(states.q_cmd[window][known] - sent.q[index[known]])
    tracking: FloatArray = error.max(axis=1) if len(error) else np.array([])
    return tracking


def _lag(sent: Sent, states: States, window: npt.NDArray[np.bool_]) -> float:
    """The delay ``d`` [s] in [0, :data:`MAX_LAG`] minimising |q_cmd(t) - target(t - d)|².

    ``target`` interpolates the targets linearly between their send times; only
    ticks at least :data:`MAX_LAG` after the first send count (NaN if none).
    """
    if len(sent.at) < 2:
        return math.nan
    use = window & (states.t - MAX_LAG >= sent.at[0])
    if not use.any():
        return math.nan
    t, q_cmd = states.t[use], states.q_cmd[use]
    lags = np.arange(0.0, MAX_LAG + LAG_STEP / 2, LAG_STEP)
    shifted = t[None, :] - lags[:, None]
    cost = np.zeros(len(lags))
    for j in range(q_cmd.shape[1]):
        target = np.interp(shifted, sent.at, sent.q[:, j])
        cost += ((q_cmd[None, :, j] - target) ** 2).sum(axis=1)
    return float(lags[int(np.argmin(cost))])


# -- the daemon ------------------------------------------------------------------


def run_stream_bench(options: StreamBenchOptions, out: TextIO | None = None) -> list[RunResult]:
    """Start a daemon, run each rate (stream, then the goal baseline) and print the report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.

    Returns:
        The runs, per rate: the stream, then its baseline.
    """
    stream = sys.stdout if out is None else out
    print(_environment(options), file=stream, flush=True)
    results = []
    args = ["--backend", "sim", "--robot", options.robot, "--rate", f"{options.loop_rate:g}"]
    with daemon_process(ARM_NAME, args) as daemon, daemon.connect() as arm:
        info = arm.info()
        limits = Limits.from_info(info)
        motion = SineMotion(info["home"], limits, options.amplitude, options.frequency)
        names = ("stream", "goals") if options.baseline else ("stream",)
        for rate in options.rates:
            for name in names:
                _progress(f"  {name:<6} {rate:6g} Hz for {options.duration:g} s ...")
                results.append(_run(name, arm, rate, options, motion, limits))
    print(format_report(results, options.loop_rate, motion.needs(limits)), file=stream,
          flush=True)
    return results


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _environment(options: StreamBenchOptions) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"armd bench stream: robot {options.robot}, sim daemon at {options.loop_rate:g} Hz "
            f"(subprocess), client over zenoh tcp/127.0.0.1; joint targets on a sine of "
            f"{options.amplitude:g} rad at {options.frequency:g} Hz (+{FREQUENCY_STEP:.0%} per "
            f"joint) for {options.duration:g} s per run; baseline: one joint goal per target\n"
            f"python {platform.python_version()}, {os.cpu_count()} cpus, load {load}")


def format_report(results: Sequence[RunResult], loop_rate: float,
                  needs: tuple[float, float, float] | None = None) -> str:
    """Format the latency table, the motion table, the ratios and the goals' PASS/MISS lines.

    Args:
        results: the runs.
        loop_rate: the daemon's loop rate [Hz] (the latency goal depends on it).
        needs: what the targets' own motion needs (:meth:`SineMotion.needs`), if known.
    """
    lines = ["", *_latency_table(results), "", *_motion_table(results)]
    if needs is not None:
        lines.append("\nthe sine itself needs at most: jerk/limit {:.3f}, acc/limit {:.3f}, "
                     "vel/limit {:.3f} (fastest joint)".format(*needs))
    lines.append("")
    lines += _comparisons(results)
    lines += ["", *_verdicts(results, loop_rate)]
    return "\n".join(lines)


def _latency_table(results: Sequence[RunResult]) -> list[str]:
    header = (f"{'run':<8}{'rate':>6}{'sent':>6}{'n':>6}{'planned p50':>13}{'p90':>7}{'p99':>7}"
              f"{'max':>7}{'seen p50':>10}{'p99':>7}{'send p50':>10}{'p99':>7}")
    units = f"{'':<8}{'[Hz]':>6}{'':>12}{'[ms]':>13}{'':>21}{'[ms]':>10}{'':>7}{'[ms]':>10}"
    lines = [header, units, "-" * len(header)]
    for r in results:
        planned, seen, send = (_ms(r.planned, [50, 90, 99, 100]), _ms(r.seen, [50, 99]),
                               _ms(r.send, [50, 99]))
        lines.append(f"{r.name:<8}{r.rate:>6g}{r.sent:>6}{len(r.planned):>6}"
                     f"{planned[0]:>13.2f}{planned[1]:>7.2f}{planned[2]:>7.2f}{planned[3]:>7.2f}"
                     f"{seen[0]:>10.2f}{seen[1]:>7.2f}{send[0]:>10.3f}{send[1]:>7.3f}")
    return lines


def _motion_table(results: Sequence[RunResult]) -> list[str]:
    header = (f"{'run':<8}{'rate':>6}{'ticks':>7}{'jerk/lim':>10}{'at lim':>8}{'acc/lim':>9}"
              f"{'vel/lim':>9}"
              f"{'track p50':>11}{'p99':>7}{'lag':>6}{'ignored':>9}{'rejected':>10}")
    units = (f"{'':<8}{'[Hz]':>6}{'':>7}{'peak':>10}{'[%]':>8}{'peak':>9}{'peak':>9}"
             f"{'[mrad]':>11}"
             f"{'':>7}{'[ms]':>6}")
    lines = [header, units, "-" * len(header)]
    for r in results:
        track = _ms(r.tracking, [50, 99])  # rad * 1e3: mrad
        ignored = "-" if r.ignored < 0 else str(r.ignored)
        lines.append(f"{r.name:<8}{r.rate:>6g}{r.ticks:>7}{r.jerk:>10.3f}"
                     f"{r.saturated * 100:>8.1f}{r.acceleration:>9.3f}"
                     f"{r.velocity:>9.3f}{track[0]:>11.1f}{track[1]:>7.1f}{r.lag * 1e3:>6.0f}"
                     f"{ignored:>9}"
                     f"{r.rejected:>10}")
    return lines


def _ms(values: FloatArray, percentiles: list[float]) -> list[float]:
    """Percentiles of ``values`` times 1000 (s -> ms, rad -> mrad); NaN when empty."""
    if len(values) == 0:
        return [math.nan] * len(percentiles)
    return [float(x) * 1e3 for x in np.percentile(values, percentiles)]


def _comparisons(results: Sequence[RunResult]) -> list[str]:
    """Each goal baseline against the stream at the same rate."""
    streams = {r.rate: r for r in results if r.name == "stream"}
    lines = []
    for base in (r for r in results if r.name == "goals"):
        ref = streams.get(base.rate)
        if ref is None:
            continue
        planned = _ratio(base.planned, ref.planned)
        seen, send = _ratio(base.seen, ref.seen), _ratio(base.send, ref.send)
        lines.append(f"goals/stream at {base.rate:g} Hz, medians: planned latency {planned}; "
                     f"seen latency {seen}; client send {send}")
    return lines or ["goals/stream: n/a (no baseline run)"]


def _ratio(base: FloatArray, ref: FloatArray) -> str:
    b, r = _ms(base, [50])[0], _ms(ref, [50])[0]
    return f"{b:.3f} / {r:.3f} ms = {b / max(r, 1e-3):.2f}x"  # floor the divisor at 1 µs


def _verdicts(results: Sequence[RunResult], loop_rate: float) -> list[str]:
    goal_ms = (1.0 / loop_rate + GOAL_MARGIN) * 1e3
    lines = []
    for r in (r for r in results if r.name == "stream"):
        p50 = _ms(r.planned, [50])[0]
        lines.append(f"{'PASS' if p50 < goal_ms else 'MISS'}  {r.rate:g} Hz stream: planned "
                     f"latency p50 {p50:.2f} ms < {goal_ms:.2f} ms (one {loop_rate:g} Hz period "
                     f"+ {GOAL_MARGIN * 1e3:g} ms; the wait for the next tick alone is "
                     f"{0.5e3 / loop_rate:.2f} ms on average)")
        lines.append(f"{'PASS' if r.jerk <= 1.0 + 1e-3 else 'MISS'}  {r.rate:g} Hz stream: peak "
                     f"jerk/limit {r.jerk:.3f} <= 1")
    return [*lines, "(informational: timing on shared VMs is noisy; the exit code is 0 regardless)"]
