#!/usr/bin/env python3
"""A scripted stand-in for a learned policy, streaming action chunks the asynchronous way.

Run a daemon first (``armd``), then: ``python clients/policy.py [--seconds 20]``.

The "policy" predicts a pick-and-place-like path through the arm's joint space
(rest, above the pick, down, up, across, down at the place, up, back: smooth
minimum-jerk segments between waypoints placed relative to where the arm
starts), ``--chunk`` actions ``1 / --rate`` seconds apart per call.  Each chunk
carries a small constant bias of its own (``--bias``), so successive chunks
disagree slightly, as a real policy's do.  Inference is simulated: a worker
thread sleeps ``--latency`` seconds before it answers.

How the chunks are run (the scheme of LeRobot's asynchronous inference, in
this script's terms):

- **Steps.** The actions form one sequence of steps, step ``s`` meant to be
  *reached* at ``T(s) = T(0) + s dt`` on this process's ``time.monotonic()``.
  The step clock starts with the first chunk: the arm is at rest until it
  arrives, so its first row is meant one short lead (:data:`LEAD`) after its
  arrival and none of it is stale.
- **Observations.** An observation is the arm's latest state, labelled with
  the last step whose time has come when it was read (``k``).  The policy
  predicts the actions for steps ``k + 1 .. k + chunk``: a chunk's row ``i`` is
  meant for ``T(k) + (i + 1) dt``, so it is stamped ``t0 = T(k) + dt``, the
  observation's step time plus one period.  (The first action is the one
  *after* the observation, as in recorded data, where the action logged with a
  frame is the target commanded then and reached by the next frame.)  The
  policy itself only uses ``k``: its path is a function of the step's time.
- **Requests.** The robot side keeps executing the actions already queued
  (the daemon plays them) while the policy computes the next chunk.  A new
  observation is sent when fewer than ``--threshold`` x ``--chunk`` steps are
  left (0.5 x 50: fewer than 25), and at most one inference runs at a time.
- **Arrival.** By the time a chunk arrives, its first rows are already in the
  past (about ``latency / dt`` of them) or too close to send (within
  :data:`LEAD`): they are dropped here, as the asynchronous client drops
  actions for steps already executed, and the rest is sent with ``t0`` the
  time of its first kept step.  The daemon maps ``t0`` to its clock (the
  streamer is ``stamped``), replaces the old chunk's steps from there on, and
  cross-fades the two over the steps they share (docs/api.md), where LeRobot
  would average the two per step.

Per chunk a line is printed: its index, the observation's step, the latency
measured (from reading the observation to the chunk being ready to send),
how many steps of the old chunk were still ahead when it arrived (the
overlap), how many rows were stale and how many were sent.  At the end a
summary: chunks sent, mean latency and overlap, the daemon's stream state and
stream events (``target_dropped``: rows it refused), the peak commanded
velocity, acceleration and jerk against the limits, and how far the commanded
position stayed from the policy's path (from the state samples subscribed to).
After ``--seconds`` no new observation is sent; the chunk in flight is still
sent and played out, the arm is held at the last action (sent again as
one-row chunks after the last step, which also keeps the watchdog fed) until
it has settled there, and then stopped.  Should the daemon end the stream
first (a stop or a goal from another client, the watchdog, a fault), the
script says why and exits 1.  Options that would leave the stream silent
for longer than the daemon's watchdog allows (2 s at most: for example
100-step chunks at 30 Hz and the default threshold) are refused.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_for
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from armd.bench.process import Limits
from armd.client import Arm, ArmState, Streamer
from armd.errors import NotConnected
from armd.robot import FloatArray

#: The soonest a row may be meant after it is sent [s]: it must reach the daemon's
#: loop before its time, or the daemon refuses it as late.
LEAD = 0.04
#: Waypoints of the pick-and-place path, relative to the start pose [rad] (joints
#: beyond the sixth stay put), each with the time to reach it and to dwell there [s].
WAYPOINTS: tuple[tuple[tuple[float, ...], float, float], ...] = (
    ((0.5, -0.2, 0.3, 0.0, -0.2, 0.0), 1.0, 0.0),     # above the pick
    ((0.5, 0.05, 0.45, -0.15, -0.2, 0.5), 0.8, 0.3),  # down, wrist turned: grasp
    ((0.5, -0.2, 0.3, 0.0, -0.2, 0.5), 0.8, 0.0),     # up
    ((-0.5, -0.2, 0.3, 0.0, 0.2, 0.5), 1.6, 0.0),     # across, above the place
    ((-0.5, 0.05, 0.45, -0.15, 0.2, 0.0), 0.8, 0.3),  # down, wrist back: release
    ((-0.5, -0.2, 0.3, 0.0, 0.2, 0.0), 0.8, 0.0),     # up
    ((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 1.2, 0.4),       # back to the start pose
)
#: Waypoints are kept this far inside the position limits [rad].
LIMIT_MARGIN = 0.05
#: The daemon's watchdog timeout the stream asks for [s] (its largest).
WATCHDOG = 2.0
#: At the end: how often the last action is sent again to hold it [s], how close the
#: commanded position must come to it (and how slow, [rad/s]) [rad], and how long after
#: the last step that may take [s].
HOLD_EVERY, SETTLED, SETTLE_TIME = 0.5, 1e-3, 3.0


# -- the stand-in policy -------------------------------------------------------------


def min_jerk(u: float) -> float:
    """The minimum-jerk blend 10u^3 - 15u^4 + 6u^5 of ``u`` in [0, 1] (clipped) [-]."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (6.0 * u - 15.0))


class WaypointPath:
    """A looping pick-and-place path through joint space: rest to rest, minimum-jerk.

    Args:
        start: the pose it starts from and comes back to [rad].
        lower, upper: the position limits the waypoints are kept inside [rad].
    """

    def __init__(self, start: FloatArray, lower: FloatArray, upper: FloatArray) -> None:
        n = len(start)
        poses = [np.array(start, dtype=float)]
        self.segments: list[tuple[FloatArray, FloatArray, float, float]] = []
        for offset, move, dwell in WAYPOINTS:
            delta = np.zeros(n)
            delta[:min(n, len(offset))] = offset[:n]
            inside = np.clip(start + delta, lower + LIMIT_MARGIN, upper - LIMIT_MARGIN)
            pose = np.where(delta == 0.0, start, inside)  # joints at rest stay where they are
            self.segments.append((poses[-1], pose, move, dwell))
            poses.append(pose)
        self.period = sum(move + dwell for _, _, move, dwell in self.segments)  # [s]

    def at(self, t: float) -> FloatArray:
        """The pose at time ``t`` since the path began [s] -> [rad]."""
        t = math.fmod(max(t, 0.0), self.period)
        for a, b, move, dwell in self.segments:
            if t < move + dwell:
                pose: FloatArray = a + (b - a) * min_jerk(t / move)
                return pose
            t -= move + dwell
        return self.segments[-1][1].copy()


@dataclass(frozen=True)
class Observation:
    """What the policy is given.

    Attributes:
        step: the last step whose time had come when it was read [-].
        t: when the state was sampled [s, this process's ``time.monotonic()``].
        q: the measured joint positions [rad] (the stand-in ignores them).
    """

    step: int
    t: float
    q: FloatArray


@dataclass(frozen=True)
class Chunk:
    """A policy's answer.

    Attributes:
        index: its number, from 0 [-].
        first_step: the step of its first row (the observation's step + 1) [-].
        rows: the actions, one row of joint targets per step [rad].
        observation: what it was computed from.
    """

    index: int
    first_step: int
    rows: FloatArray
    observation: Observation


class ScriptedPolicy:
    """The stand-in for a learned policy: the path ahead of the observed step, plus a bias.

    Args:
        path: the motion it "learned".
        size: actions per chunk [-].
        dt: their spacing [s].
        latency: the simulated inference time [s].
        bias: amplitude of each chunk's own constant offset [rad].
    """

    def __init__(self, path: WaypointPath, size: int, dt: float, latency: float,
                 bias: float) -> None:
        self.path, self.size, self.dt = path, size, dt
        self.latency, self.bias = latency, bias

    def offset(self, index: int, joints: int) -> FloatArray:
        """Chunk ``index``'s bias: deterministic, different from its neighbours' [rad]."""
        offset: FloatArray = self.bias * np.sin(2.1 * index + 0.9 * np.arange(joints))
        return offset

    def infer(self, index: int, observation: Observation) -> Chunk:
        """The chunk for the steps after the observation's (takes ``latency`` [s])."""
        time.sleep(self.latency)
        first = observation.step + 1
        rows = np.array([self.path.at((first + i) * self.dt) for i in range(self.size)])
        return Chunk(index, first, rows + self.offset(index, rows.shape[1]), observation)


# -- the robot side: the queue of steps, and what the daemon did ----------------------


class Schedule:
    """When each step is meant, and which step was sent last.

    Args:
        dt: the step spacing [s].
    """

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.origin: float | None = None  # T(0) [s, time.monotonic()]; None before the first chunk
        self.last = 0  # the last step queued [-]

    def time_of(self, step: int) -> float:
        """When step ``step`` is meant to be reached [s, time.monotonic()]."""
        assert self.origin is not None, "the step clock starts with the first chunk"
        return self.origin + step * self.dt

    def reached(self, t: float) -> int:
        """The last step whose time has come at ``t`` [s] (0 before the clock starts)."""
        if self.origin is None:
            return 0
        return max(0, math.floor((t - self.origin) / self.dt + 1e-9))

    def remaining(self, t: float) -> int:
        """Steps queued that are still ahead at ``t`` [s]."""
        return max(0, self.last - self.reached(t))

    def first_fresh(self, chunk: Chunk, t: float) -> int:
        """The first step of ``chunk`` that can still be sent at ``t`` [s] (starts the clock)."""
        if self.origin is None:  # the arm waited at rest for this one: play it all
            self.origin = t + LEAD - chunk.first_step * self.dt
            return chunk.first_step
        soonest = math.ceil((t + LEAD - self.origin) / self.dt - 1e-9)
        return max(chunk.first_step, soonest)


class Monitor:
    """The state samples and stream events the daemon publishes, kept for the summary.

    The subscription callbacks (zenoh threads) only append; :meth:`drain` hands
    the samples over to the main thread, which folds them into peaks.
    """

    def __init__(self, arm: Arm) -> None:
        self._lock = threading.Lock()
        self._states: list[ArmState] = []
        self.events: list[dict[str, Any]] = []
        self._off = [arm.subscribe(self._on_state), arm.on_event(self._on_event)]

    def _on_state(self, state: ArmState) -> None:
        with self._lock:
            self._states.append(state)

    def _on_event(self, event: dict[str, Any]) -> None:
        if event.get("kind") in ("stream", "fault"):
            with self._lock:
                self.events.append(event)

    def ended(self, session: str) -> str | None:
        """Why the daemon ended stream ``session``, or None while it goes on."""
        with self._lock:
            for event in self.events:
                if event.get("kind") == "stream" and event.get("status") == "ended" \
                        and event.get("session") == session:
                    return str(event.get("reason", "ended"))
        return None

    def drain(self) -> list[ArmState]:
        """The samples received since the last call."""
        with self._lock:
            states, self._states = self._states, []
        return states

    def close(self) -> None:
        """Unsubscribe."""
        for off in self._off:
            off()


@dataclass
class Peaks:
    """Peak commanded motion as a share of the limits, and the distance from the path.

    Attributes:
        velocity, acceleration, jerk: per joint, peak / limit [-].
        deviation: per sample while steps are played (streaming), the largest joint's
            distance of the commanded position from the policy's (unbiased) path [rad].
        samples: state samples seen [-].
    """

    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray
    deviation: list[float] = field(default_factory=list)
    samples: int = 0
    _previous: tuple[float, FloatArray] | None = None

    def add(self, state: ArmState, limits: Limits) -> None:
        """Fold in one sample (in order)."""
        ddq = np.array(state.raw.get("ddq_cmd", np.zeros_like(state.dq_cmd)), dtype=float)
        self.velocity = np.maximum(self.velocity, np.abs(state.dq_cmd) / limits.velocity)
        self.acceleration = np.maximum(self.acceleration, np.abs(ddq) / limits.acceleration)
        if self._previous is not None and state.t > self._previous[0]:
            jerk = np.abs(ddq - self._previous[1]) / (state.t - self._previous[0])
            self.jerk = np.maximum(self.jerk, jerk / limits.jerk)
        self._previous = (state.t, ddq)
        self.samples += 1


# -- running it -----------------------------------------------------------------------


@dataclass(frozen=True)
class Options:
    """The command line.

    Attributes:
        arm: the arm's name; connect: the daemon's zenoh endpoint.
        seconds: how long observations are sent [s].
        latency: the simulated inference time [s].
        chunk: actions per chunk [-]; rate: actions per second [Hz].
        threshold: a new chunk is asked for below this share of a chunk left [-].
        bias: amplitude of each chunk's own offset [rad].
    """

    arm: str = "desk6"
    connect: str = "tcp/127.0.0.1:7447"
    seconds: float = 20.0
    latency: float = 0.3
    chunk: int = 50
    rate: float = 30.0
    threshold: float = 0.5
    bias: float = 0.01


@dataclass
class Run:
    """What the robot side saw: one record per chunk sent, and how it ended.

    Attributes:
        latencies: per chunk, observation to chunk ready [s].
        overlaps: per chunk, steps of the previous one still ahead on arrival [-].
        last_row: the last action sent [rad].
        end_distance: the commanded position's distance from it at the end [rad].
    """

    latencies: list[float] = field(default_factory=list)
    overlaps: list[int] = field(default_factory=list)
    last_row: FloatArray | None = None
    end_distance: float = math.nan


class AsyncRunner:
    """The robot-client side: observes, asks the policy, sends and accounts for chunks.

    Args:
        arm: the connected arm.
        stream: a ``stamped`` streamer of the arm.
        policy: the stand-in policy.
        options: the command line.
        limits: the arm's joint limits.
    """

    def __init__(self, arm: Arm, stream: Streamer, policy: ScriptedPolicy, options: Options,
                 limits: Limits) -> None:
        self.arm, self.stream, self.policy = arm, stream, policy
        self.options, self.limits = options, limits
        self.dt = 1.0 / options.rate
        self.schedule = Schedule(self.dt)
        self.run = Run()
        n = len(limits.velocity)
        self.peaks = Peaks(np.zeros(n), np.zeros(n), np.zeros(n))
        self.offset = float(stream.offset or 0.0)  # daemon clock - ours [s]

    def observe(self) -> Observation:
        """The arm's latest state, labelled with the step reached when it was sampled."""
        state = self.arm.state()
        t = state.t - self.offset
        return Observation(self.schedule.reached(t), t, state.q.copy())

    def send(self, chunk: Chunk) -> None:
        """Drop a chunk's stale rows, send the rest stamped, print its line."""
        now = time.monotonic()
        latency = now - chunk.observation.t
        overlap = self.schedule.remaining(now)
        first = self.schedule.first_fresh(chunk, now)
        rows = chunk.rows[first - chunk.first_step:]
        stale = len(chunk.rows) - len(rows)
        if len(rows):
            self.stream.chunk(rows, self.dt, t0=self.schedule.time_of(first))
            self.schedule.last = chunk.first_step + len(chunk.rows) - 1
            self.run.latencies.append(latency)
            self.run.overlaps.append(overlap)
            self.run.last_row = rows[-1]
        note = "" if overlap or chunk.index == 0 else "  (the queue had run out)"
        print(f"chunk {chunk.index:3d}  obs step {chunk.observation.step:5d}  "
              f"latency {latency * 1e3:5.0f} ms  old left {overlap:3d}  stale {stale:3d}  "
              f"sent {len(rows):3d}{note}", flush=True)

    def fold(self, monitor: Monitor) -> None:
        """Fold the new state samples into the peaks and the distance from the path."""
        for state in monitor.drain():
            self.peaks.add(state, self.limits)
            if self.schedule.origin is None or state.mode != "streaming":
                continue
            t = state.t - self.offset
            if self.schedule.time_of(1) <= t <= self.schedule.time_of(self.schedule.last):
                path = self.policy.path.at(t - self.schedule.origin)
                self.peaks.deviation.append(float(np.max(np.abs(state.q_cmd - path))))

    def loop(self, monitor: Monitor) -> str | None:
        """Observe and send until ``seconds`` are up; then send the chunk in flight.

        Returns:
            None, or why the daemon ended the stream early (a stop, a goal, the
            watchdog, a fault): then no more chunks are asked for.
        """
        options = self.options
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy") as executor:
            start = time.monotonic()
            pending: Future[Chunk] | None = None
            asked = 0
            while True:
                now = time.monotonic()
                if pending is not None and pending.done():
                    self.send(pending.result())
                    pending = None
                ended = monitor.ended(self.stream.session)
                asking = now - start < options.seconds and ended is None
                if pending is None and asking and \
                        self.schedule.remaining(now) < options.threshold * options.chunk:
                    pending = executor.submit(self.policy.infer, asked, self.observe())
                    asked += 1
                if pending is None and not asking:
                    return ended
                self.fold(monitor)
                self._wait(pending, start + (math.floor((now - start) / self.dt) + 1) * self.dt)

    @staticmethod
    def _wait(pending: Future[Chunk] | None, until: float) -> None:
        """Sleep until ``until`` [s, time.monotonic()], or until ``pending`` is ready."""
        timeout = max(0.0, until - time.monotonic())
        if pending is not None:
            wait_for([pending], timeout=timeout)
        else:
            time.sleep(timeout)

    def drain(self, monitor: Monitor) -> ArmState:
        """Play out the steps sent, then hold the last action until the arm has settled on it.

        The last action is sent again as one-row chunks after the last step
        (every :data:`HOLD_EVERY`), which keeps the watchdog fed; the wait ends
        when the commanded position is within :data:`SETTLED` of it and at rest,
        or :data:`SETTLE_TIME` after the last step.
        """
        last = self.run.last_row
        if last is None or self.schedule.origin is None:
            return self.arm.state()
        deadline = self.schedule.time_of(self.schedule.last) + SETTLE_TIME
        hold, held_at = self.schedule.last, -math.inf
        while True:
            now = time.monotonic()
            if now - held_at >= HOLD_EVERY:
                hold = max(hold + 1, self.schedule.reached(now + LEAD) + 1)
                self.stream.chunk(last.reshape(1, -1), self.dt, t0=self.schedule.time_of(hold))
                held_at = now
            state = self.arm.state()
            self.fold(monitor)
            distance = float(np.max(np.abs(state.q_cmd - last)))
            if (distance < SETTLED and float(np.max(np.abs(state.dq_cmd))) < SETTLED) \
                    or now > deadline:
                self.run.end_distance = distance
                return state
            time.sleep(0.02)


def summary(runner: AsyncRunner, final: ArmState, events: list[dict[str, Any]],
            names: Sequence[str]) -> list[str]:
    """The closing lines: chunks, the daemon's stream state and events, peaks, the path."""
    lines = [_chunks_line(runner.run), _daemon_line(runner, final, events),
             _peaks_line(runner.peaks, names)]
    if runner.peaks.deviation:
        deviation = np.array(runner.peaks.deviation) * 1e3
        end = runner.run.end_distance
        ending = ("the stream ended before the last action" if math.isnan(end) else
                  f"at the end {end * 1e3:.2f} mrad from the last action sent")
        lines.append(f"commanded from the policy's path: p50 {np.median(deviation):.1f} mrad, "
                     f"max {np.max(deviation):.1f} mrad; {ending}")
    if runner.schedule.origin is not None:
        origin = runner.schedule.origin + runner.offset
        lines.append(f"step clock: step 0 at daemon time {origin:.6f} s, "
                     f"{runner.dt * 1e3:.2f} ms a step")
    return lines


def _chunks_line(run: Run) -> str:
    if not run.latencies:
        return "sent 0 chunks"
    overlaps = run.overlaps[1:] or [0]  # the first chunk overlaps nothing
    return (f"sent {len(run.latencies)} chunks: latency mean {np.mean(run.latencies) * 1e3:.0f}"
            f" ms (max {np.max(run.latencies) * 1e3:.0f}), overlap mean "
            f"{np.mean(overlaps):.1f} steps (min {min(overlaps)})")


def _daemon_line(runner: AsyncRunner, final: ArmState, events: list[dict[str, Any]]) -> str:
    stream = final.raw.get("stream") or {}
    counts: dict[str, int] = {}
    for event in events:
        status = str(event.get("status", event.get("kind")))
        counts[status] = counts.get(status, 0) + 1
    told = ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none"
    line = (f"daemon: mode {final.mode}, stream {stream.get('type')} "
            f"active={stream.get('active')} received {stream.get('received')} "
            f"ignored {stream.get('ignored')} dropped targets "
            f"{stream.get('dropped_targets')}; stream events: {told}")
    if runner.schedule.origin is not None:
        drops = [runner.schedule.reached(float(e["t"]) - runner.offset) for e in events
                 if e.get("status") == "target_dropped"]
        if drops:
            line += f" (target_dropped at step {', '.join(map(str, drops))})"
    return line


def _peaks_line(peaks: Peaks, names: Sequence[str]) -> str:
    parts = []
    for label, ratio in (("velocity", peaks.velocity), ("acceleration", peaks.acceleration),
                         ("jerk", peaks.jerk)):
        j = int(np.argmax(ratio))
        parts.append(f"{label} {ratio[j]:.2f} ({names[j]})")
    return f"peak / limit over {peaks.samples} samples: " + ", ".join(parts)


def parse_args(argv: Sequence[str] | None = None) -> Options:
    """The command line -> :class:`Options` (exits 2 on a bad value)."""
    parser = argparse.ArgumentParser(
        description="A scripted stand-in for a learned policy: action chunks, asynchronous "
                    "inference (see the module docstring for the scheme).")
    parser.add_argument("--arm", default="desk6", help="arm name (default desk6)")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="daemon endpoint")
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="how long observations are sent [s] (default 20)")
    parser.add_argument("--latency", type=float, default=0.3,
                        help="simulated inference time [s] (default 0.3)")
    parser.add_argument("--chunk", type=int, default=50, help="actions per chunk (default 50)")
    parser.add_argument("--rate", type=float, default=30.0,
                        help="actions per second [Hz] (default 30)")
    parser.add_argument("--threshold", type=float, default=0.5,
                        help="ask for a new chunk when fewer than this share of a chunk is "
                             "left (default 0.5)")
    parser.add_argument("--bias", type=float, default=0.01,
                        help="amplitude of each chunk's own offset [rad] (default 0.01)")
    ns = parser.parse_args(argv)
    if not 1 <= ns.chunk <= 200:
        parser.error("--chunk must be 1..200 (the daemon's largest chunk)")
    if not (ns.rate > 0 and ns.seconds >= 0 and ns.latency >= 0 and 0 < ns.threshold <= 1):
        parser.error("--rate must be > 0, --seconds and --latency >= 0, --threshold in (0, 1]")
    options = Options(ns.arm, ns.connect, ns.seconds, ns.latency, ns.chunk, ns.rate,
                      ns.threshold, ns.bias)
    gap = longest_gap(options)
    if gap >= WATCHDOG:
        parser.error(f"chunks would be up to {gap:.2f} s apart, and the daemon's watchdog "
                     f"(at most {WATCHDOG:g} s) stops a stream that long silent: use a smaller "
                     "--chunk or --latency, or a larger --threshold or --rate")
    return options


def longest_gap(options: Options) -> float:
    """The longest time between two chunks sent [s]: the first chunk and the second.

    The second is asked for once the first has fewer than ``threshold x chunk``
    steps left, and arrives ``latency`` later.
    """
    steps = options.chunk - math.ceil(options.threshold * options.chunk) + 1
    return LEAD + steps / options.rate + options.latency


def main(argv: Sequence[str] | None = None) -> int:
    """Connect, run the policy against the arm for ``--seconds``, print the summary."""
    options = parse_args(argv)
    try:
        return run(options)
    except KeyboardInterrupt:  # the streamer's block has stopped the arm
        print("interrupted: the arm was stopped", file=sys.stderr)
        return 130
    except NotConnected as exc:
        print(f"policy: {exc}", file=sys.stderr)
        return 1


def run(options: Options) -> int:
    """Run the policy against the arm for ``options.seconds``; print the summary."""
    with Arm(options.arm, options.connect) as arm:
        info = arm.info()
        limits = Limits.from_info(info)
        names = [j["name"] for j in info["joints"]]
        start = arm.state().q.copy()
        dt = 1.0 / options.rate
        policy = ScriptedPolicy(WaypointPath(start, limits.lower, limits.upper),
                                options.chunk, dt, options.latency, options.bias)
        print(f"connected to {info['arm']}: {options.chunk}-step chunks at {options.rate:g} Hz, "
              f"{options.latency * 1e3:.0f} ms inference, threshold {options.threshold:g}",
              flush=True)
        monitor = Monitor(arm)
        try:
            with arm.stream(timeout=WATCHDOG, follow="track", stamped=True) as stream:
                runner = AsyncRunner(arm, stream, policy, options, limits)
                ended = runner.loop(monitor)
                final = runner.drain(monitor) if ended is None else arm.state()
        finally:
            monitor.close()
        for line in summary(runner, final, list(monitor.events), names):
            print(line)
    if ended is not None:
        print(f"the daemon ended the stream early: {ended}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
