"""``armd bench abuse``: how the daemon holds up when clients misbehave.

One sim daemon (subprocess, zenoh over loopback TCP) keeps the arm moving on a
slow joint goal (speed 0.1 between two far poses, re-sent whenever it ends)
while, for ``--duration`` seconds per flood, other processes flood it:

- ``none``: no flood, the reference row;
- ``big-stream``: 20 puts/s of 64 KiB of random bytes on ``stream``;
- ``big-stream-msgpack``: 20 puts/s of a 64 KiB valid msgpack stream message
  (a joint message whose ``q`` is a list of ~65,000 small ints);
- ``small-stream``: small valid joint stream messages (home, session
  ``flood``) as fast as one sender process can put them;
- ``clients-50``: 50 sessions (5 processes of 10 threads) each sending joint
  goals, fk and ik queries and stream messages as fast as they are answered;
- ``ik-hog``: 32 ik batches of 2,000 hard targets (half out of reach, random
  orientations) sent at once, then the sender disconnects;
- ``planner-flood``: 2,000 linear goals fired without waiting for replies.

Everything speaks the public wire API only (plain zenoh sessions, msgpack),
so the bench runs against any armd of this protocol, old or new; with
``--daemon-pythonpath DIR`` the daemon is started from another checkout.
Every ``--stop-interval`` seconds the bench publishes a stop (a plain put on
``armd/<arm>/stop``) and, once state shows it, re-sends the slow goal.  An
honest client asks one small ik query every 0.5 s throughout.

Measured per flood, from the bench's own state subscriber:

- ticks held: ``loop.ticks`` / (``ticks`` + ``missed``) over the flood, and
  the state samples received against ``info.state_rate`` times the window;
- state silence: the longest gap between two received state samples;
- stop latency: from the stop's put (client ``time.monotonic()``) to the
  receipt of the first state showing it (its ``stops`` count, or for daemons
  without one the mode ``stopping`` or the goal ``canceled``); a stop not seen
  within 10 s counts as 10 s and is flagged;
- setpoint step: max over consecutive samples and joints of
  ``|Δq_cmd| / (velocity limit · Δt)`` (``Δt`` from state ``t``), and the
  acceleration: ``|ddq_cmd|`` and the measured ``|Δdq| / Δt``, over the limit;
- the daemon's resident memory (``VmRSS``) before and after the flood;
- the honest ik client's latency and errors, the flood's replies by outcome.

A flood that leaves the daemon unable to answer the honest ik query within
``--recover`` seconds after it ends (a backlog of ik work) gets the daemon
restarted, so the next flood starts clean; the report says so.

Timing on these 2-core shared VMs is noisy: the numbers are informational and
the command exits 0 whatever they are.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TextIO

import msgpack
import numpy as np
import numpy.typing as npt
import zenoh

from armd.bench.process import Limits, daemon_process, positive_float

__all__ = [
    "FLOODS", "AbuseOptions", "FloodResult", "add_abuse_arguments", "format_report",
    "run_abuse_bench", "worker_main",
]

FloatArray = npt.NDArray[np.float64]

#: The floods, in the order they run.
FLOODS = ("none", "big-stream", "big-stream-msgpack", "small-stream", "clients-50", "ik-hog",
          "planner-flood")
#: The daemon's arm name (key prefix ``armd/<name>/``).
ARM_NAME = "abuse"
#: Speed of the slow goal [fraction of the limits].
SLOW_SPEED = 0.1
#: Offset of the two far poses from home, per joint, before clipping [rad].
FAR_OFFSET = (1.0, 0.4, 0.5, 0.8, 0.8, 1.0)
#: Margin kept from the position limits by the far poses [rad].
LIMIT_MARGIN = 0.05
#: A stop not seen in state within this counts as this, flagged [s].
STOP_TIMEOUT = 10.0
#: Reply time-out of the bench's own goal and ik queries [s].
QUERY_TIMEOUT = 5.0
#: Period of the honest client's ik query [s].
HONEST_PERIOD = 0.5
#: An honest ik answer within this means the daemon recovered from a flood [s].
RECOVERED_WITHIN = 1.0
#: Longest wait for flood processes to connect [s].
READY_TIMEOUT = 30.0
#: Time flood processes get to exit after SIGTERM before SIGKILL [s].
EXIT_GRACE = 8.0
#: Payload size of the big-stream floods [bytes] (the daemon's limit for a stream message).
BIG_PAYLOAD = 64 * 1024
#: Puts per second of the big-stream floods [Hz].
BIG_RATE = 20.0
#: Processes and sessions per process of ``clients-50``.
CLIENT_PROCESSES, CLIENT_SESSIONS = 5, 10
#: ``ik-hog``: batches and targets per batch.
HOG_BATCHES, HOG_TARGETS = 32, 2000
#: ``planner-flood``: linear goals fired.
PLANNER_GOALS = 2000
#: Python code that runs a flood process (see :func:`worker_main`).
WORKER_CODE = "from armd.bench.abuse import worker_main; worker_main()"


@dataclass(frozen=True)
class AbuseOptions:
    """What ``armd bench abuse`` runs.

    Attributes:
        duration: length of each flood [s].
        floods: names of the floods to run (of :data:`FLOODS`), run in that order.
        robot: robot name under ``robots/`` or a ``robot.toml`` path.
        stop_interval: time between two stops during a flood [s].
        recover: longest wait for the daemon to answer ik again after a flood [s].
        daemon_pythonpath: a checkout to run the daemon from (first on its
            ``PYTHONPATH``, and its working directory), or None for this one.
        seed: seed of the floods' random targets.
    """

    duration: float = 10.0
    floods: tuple[str, ...] = FLOODS
    robot: str = "desk6"
    stop_interval: float = 2.0
    recover: float = 20.0
    daemon_pythonpath: str | None = None
    seed: int = 1

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> AbuseOptions:
        """Options from the parsed ``armd bench abuse`` command line."""
        floods = tuple(name for name in FLOODS if name in ns.floods)
        path = None if ns.daemon_pythonpath is None else str(Path(ns.daemon_pythonpath).resolve())
        return cls(duration=ns.duration, floods=floods, robot=ns.robot,
                   stop_interval=ns.stop_interval, recover=ns.recover,
                   daemon_pythonpath=path, seed=ns.seed)


def add_abuse_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench abuse`` flags to ``parser``."""
    parser.add_argument("--duration", type=positive_float, default=10.0, metavar="S",
                        help="seconds per flood (default 10)")
    parser.add_argument("--floods", nargs="+", choices=FLOODS, default=list(FLOODS),
                        metavar="NAME", help=f"floods to run, of: {' '.join(FLOODS)} (default "
                        "all; they run in this order)")
    parser.add_argument("--robot", default="desk6",
                        help="robot name under robots/ or a robot.toml path (default desk6)")
    parser.add_argument("--stop-interval", type=positive_float, default=2.0, metavar="S",
                        help="seconds between two stops during a flood (default 2)")
    parser.add_argument("--recover", type=positive_float, default=20.0, metavar="S",
                        help="seconds to wait for ik to answer again after a flood before the "
                        "daemon is restarted (default 20)")
    parser.add_argument("--daemon-pythonpath", default=None, metavar="DIR",
                        help="run the daemon from this checkout (first on its PYTHONPATH, and "
                        "its working directory), e.g. a git worktree of a baseline commit")
    parser.add_argument("--seed", type=int, default=1, help="seed of the random flood targets")


# -- zenoh and the wire ---------------------------------------------------------------


def peer_config(endpoint: str) -> zenoh.Config:
    """A peer-mode config connecting to ``endpoint``: no listening, no scouting."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return config


def pack(message: Any) -> bytes:
    """Pack ``message`` into msgpack bytes."""
    return msgpack.packb(message, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(payload: bytes) -> Any:
    """The message in msgpack ``payload`` (None when it is not msgpack)."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
        return None


def outcome(reply: zenoh.Reply) -> str:
    """``ok``, ``timeout`` or the error code of a query's reply."""
    if reply.ok is not None:
        return "ok"
    raw = b"" if reply.err is None else reply.err.payload.to_bytes()
    if raw == b"Timeout":
        return "timeout"
    error = unpack(raw)
    return str(error.get("error", "error")) if isinstance(error, dict) else "error"


def query(session: zenoh.Session, key: str, message: Any,
          timeout: float = QUERY_TIMEOUT, identify: bool = False) -> tuple[str, Any]:
    """Ask ``key`` and wait for the reply.

    ``identify`` names the session in the query's source info, as armd's own
    client does: the daemon then shares its work out per sender, while senders
    that give none (the floods here) share one queue.

    Returns:
        The outcome (``ok``, ``timeout`` or an error code) and the decoded reply (None
        unless ok).
    """
    payload = None if message is None else pack(message)
    source = zenoh.SourceInfo(session.id, 0) if identify else None
    for reply in session.get(key, payload=payload, timeout=timeout, source_info=source):
        code = outcome(reply)
        return code, unpack(reply.ok.payload.to_bytes()) if reply.ok is not None else None
    return "timeout", None


def wait_for_info(session: zenoh.Session, arm: str, timeout: float = READY_TIMEOUT,
                  alive: Callable[[], bool] = lambda: True) -> dict[str, Any]:
    """The daemon's ``info``, once it answers.

    Raises:
        RuntimeError: no answer within ``timeout`` [s], or ``alive()`` turned false.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and alive():
        code, info = query(session, f"armd/{arm}/info", None, timeout=1.0)
        if code == "ok" and isinstance(info, dict):
            return info
        time.sleep(0.05)
    raise RuntimeError(f"armd/{arm}/info did not answer within {timeout:g} s")


@contextlib.contextmanager
def open_session(endpoint: str) -> Iterator[zenoh.Session]:
    """A peer session connected to ``endpoint``, closed at the end."""
    session = zenoh.open(peer_config(endpoint))
    try:
        yield session
    finally:
        session.close()


# -- the arm --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmModel:
    """What the bench needs of the daemon's ``info``.

    Attributes:
        home: [rad]; lower, upper: position limits [rad].
        velocity: [rad/s]; acceleration: [rad/s²] limits per joint.
        state_rate: state samples per second the daemon publishes [Hz].
        rate: its control-loop rate [Hz].
    """

    home: FloatArray
    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    state_rate: float
    rate: float

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> ArmModel:
        """The model from an ``info`` reply."""
        limits = Limits.from_info(info)
        return cls(np.array(info["home"], dtype=float), limits.lower, limits.upper,
                   limits.velocity, limits.acceleration,
                   float(info.get("state_rate", info["rate"])), float(info["rate"]))

    def far_poses(self) -> tuple[list[float], list[float]]:
        """Two poses far apart (home ± :data:`FAR_OFFSET`, kept within the limits) [rad]."""
        offset = np.resize(np.array(FAR_OFFSET), self.home.size)
        low, high = self.lower + LIMIT_MARGIN, self.upper - LIMIT_MARGIN
        return (np.clip(self.home + offset, low, high).tolist(),
                np.clip(self.home - offset, low, high).tolist())


# -- what the bench records -----------------------------------------------------------


@dataclass
class _PendingStop:
    """A stop published and not yet seen in state."""

    at: float  # client monotonic time of the put [s]
    before: tuple[Any, Any]  # (goal id, status) of the latest state at the put
    stops: int | None = None  # the state's count of applied stops at the put, if it has one
    seen: float | None = None  # receipt of the first state showing it [s]
    event_seen: float | None = None  # receipt of the first event showing it [s]
    done: threading.Event = field(default_factory=threading.Event)

    def latencies(self) -> tuple[float | None, float | None]:
        """From the put to the first state and to the first event showing it [s]."""
        state = None if self.seen is None else self.seen - self.at
        event = None if self.event_seen is None else self.event_seen - self.at
        return state, event


def _shows_stop(pending: _PendingStop, mode: str, goal: tuple[Any, Any],
                stops: int | None) -> bool:
    """True when a state sample shows the pending stop.

    A daemon that counts applied stops in state shows it there, even when a
    goal that arrived after the stop moves the arm again within the same tick;
    otherwise the mode ``stopping`` or a newly canceled goal shows it.
    """
    if stops is not None and pending.stops is not None:
        return stops > pending.stops
    return mode == "stopping" or (goal[1] == "canceled" and goal != pending.before)


class StateRecorder:
    """Subscriber callback: keeps every state sample's numbers and sees stops land."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rows: list[tuple[float, float, int, int, float, float]] = []
        self._vectors: list[tuple[list[float], list[float], list[float]]] = []
        self.mode = ""
        self.goal: tuple[Any, Any] = (None, None)
        self.stream: dict[str, Any] | None = None
        self.stops: int | None = None  # state's ``stops`` (daemons that report it)
        self._pending: _PendingStop | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        received = time.monotonic()
        state = unpack(sample.payload.to_bytes())
        if not isinstance(state, dict):
            return
        loop, goal = state.get("loop") or {}, state.get("goal") or {}
        mode, pair = str(state.get("mode")), (goal.get("id"), goal.get("status"))
        stops = state.get("stops")
        with self._lock:
            self.mode, self.goal, self.stream = mode, pair, state.get("stream")
            self.stops = stops if isinstance(stops, int) else None
            self._rows.append((received, float(state["t"]), int(loop.get("ticks", 0)),
                               int(loop.get("missed", 0)),
                               float((loop.get("lateness_us") or {}).get("max", math.nan)),
                               float((loop.get("compute_us") or {}).get("max", math.nan))))
            self._vectors.append((state["q_cmd"], state["dq"], state["ddq_cmd"]))
            pending = self._pending
        if pending is not None and pending.seen is None and _shows_stop(pending, mode, pair,
                                                                        self.stops):
            pending.seen = received
            pending.done.set()

    def on_event(self, sample: zenoh.Sample) -> None:
        """Event subscriber callback: notes the first event showing a pending stop."""
        received = time.monotonic()
        event = unpack(sample.payload.to_bytes())
        pending = self._pending
        if not isinstance(event, dict) or pending is None or pending.event_seen is not None:
            return
        if ((event.get("kind") == "mode" and event.get("mode") == "stopping")
                or (event.get("kind") == "goal" and event.get("status") == "canceled")):
            pending.event_seen = received

    def arm_stop(self, at: float) -> _PendingStop:
        """Watch for a stop put at ``at`` (client monotonic [s])."""
        with self._lock:
            self._pending = _PendingStop(at, self.goal, self.stops)
            return self._pending

    def take(self) -> Recording:
        """Everything recorded since the last call (and forget it)."""
        with self._lock:
            rows, vectors, self._rows, self._vectors = self._rows, self._vectors, [], []
        return Recording.build(rows, vectors)


@dataclass(frozen=True)
class Recording:
    """State samples as arrays, one row per sample.

    Attributes:
        received: client monotonic time of receipt [s].
        t: the tick's time in state [s]; ticks, missed: the loop's counters.
        lateness_max, compute_max: the loop's reported maxima [µs].
        q_cmd [rad], dq [rad/s], ddq_cmd [rad/s²]: per joint.
    """

    received: FloatArray
    t: FloatArray
    ticks: FloatArray
    missed: FloatArray
    lateness_max: FloatArray
    compute_max: FloatArray
    q_cmd: FloatArray
    dq: FloatArray
    ddq_cmd: FloatArray

    def between(self, start: float, end: float) -> Recording:
        """The samples received in [start, end] (client monotonic [s])."""
        keep = (self.received >= start) & (self.received <= end)
        return Recording(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))

    @classmethod
    def build(cls, rows: list[tuple[float, float, int, int, float, float]],
              vectors: list[tuple[list[float], list[float], list[float]]]) -> Recording:
        """Arrays from the recorder's rows."""
        table = np.array(rows, dtype=float).reshape(-1, 6)
        q_cmd, dq, ddq = (np.array([v[i] for v in vectors], dtype=float) for i in range(3))
        received, t, ticks, missed, lateness, compute = table.T
        return cls(received, t, ticks, missed, lateness, compute, q_cmd, dq, ddq)


# -- the slow goal, the stops and the honest client ------------------------------------


class Driver:
    """Keeps the arm moving on a slow joint goal and publishes stops on a schedule.

    Args:
        session: the bench's session.
        arm: the arm's name.
        recorder: the state subscriber.
        poses: the two far poses the slow goal goes between [rad].
    """

    def __init__(self, session: zenoh.Session, arm: str, recorder: StateRecorder,
                 poses: tuple[list[float], list[float]]) -> None:
        self.session, self.arm, self.recorder, self.poses = session, arm, recorder, poses
        self._target = 0
        self._in_flight_until = 0.0
        self.goal_replies: Counter[str] = Counter()

    def run(self, duration: float, interval: float) -> list[tuple[float | None, float | None]]:
        """Drive the arm for ``duration`` [s], one stop every ``interval`` [s].

        A stop not yet seen in state when ``duration`` ends is waited for (at
        most :data:`STOP_TIMEOUT`), the flood going on meanwhile.

        Returns:
            Each stop's latency to the first state and to the first event showing it [s],
            None when it was not seen within :data:`STOP_TIMEOUT`.
        """
        start = time.monotonic()
        next_stop = start + min(interval, duration) / 2
        latencies: list[tuple[float | None, float | None]] = []
        while time.monotonic() < start + duration:
            self._keep_moving()
            if time.monotonic() >= next_stop:
                latencies.append(self._stop())
                self._send_goal()
                next_stop += interval
            time.sleep(0.02)
        return latencies

    def _keep_moving(self) -> None:
        if self.recorder.mode in ("idle", "holding") and time.monotonic() > self._in_flight_until:
            self._target = 1 - self._target
            self._send_goal()

    def _send_goal(self) -> None:
        goal = {"type": "joint", "q": self.poses[self._target], "speed": SLOW_SPEED}
        self._in_flight_until = time.monotonic() + QUERY_TIMEOUT

        def on_reply(reply: zenoh.Reply) -> None:
            self.goal_replies[outcome(reply)] += 1
            self._in_flight_until = 0.0

        self.session.get(f"armd/{self.arm}/goal", on_reply, payload=pack(goal),
                         timeout=QUERY_TIMEOUT)

    def _stop(self) -> tuple[float | None, float | None]:
        deadline = time.monotonic() + 0.5  # let a just-sent goal start, so the stop shows
        while self.recorder.mode not in ("moving", "streaming") and time.monotonic() < deadline:
            time.sleep(0.005)
        at = time.monotonic()
        pending = self.recorder.arm_stop(at)
        self.session.put(f"armd/{self.arm}/stop", b"")
        pending.done.wait(STOP_TIMEOUT)
        return pending.latencies()


class HonestIk:
    """One small ik query every :data:`HONEST_PERIOD`, in a thread, latency recorded.

    Args:
        session: the bench's session.
        arm: the arm's name.
        target: the ik query (a reachable pose).
    """

    def __init__(self, session: zenoh.Session, arm: str, target: dict[str, Any]) -> None:
        self.session, self.arm, self.target = session, arm, target
        self.latencies: list[float] = []
        self.outcomes: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="honest ik", daemon=True)

    def __enter__(self) -> HonestIk:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(QUERY_TIMEOUT + 1)

    def ask(self, timeout: float = QUERY_TIMEOUT) -> tuple[str, float]:
        """One query: its outcome and latency [s]."""
        start = time.monotonic()
        code, _ = query(self.session, f"armd/{self.arm}/ik", self.target, timeout,
                        identify=True)
        return code, time.monotonic() - start

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            code, latency = self.ask()
            self.outcomes[code] += 1
            if code == "ok":
                self.latencies.append(latency)
            next_at = max(next_at + HONEST_PERIOD, time.monotonic())
            self._stop.wait(next_at - time.monotonic())


# -- the flood processes (worker side) -------------------------------------------------


class _Tally:
    """A thread-safe counter of outcomes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: Counter[str] = Counter()

    def add(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counts[key] += n

    def on_reply(self, reply: zenoh.Reply) -> None:
        """A query callback: counts the reply's outcome."""
        self.add(outcome(reply))


@dataclass(frozen=True)
class WorkerSpec:
    """What one flood process does.

    Attributes:
        flood: the flood's name.
        endpoint: the daemon's endpoint; arm: its name.
        home: the arm's home [rad].
        seed: of the random targets.
        sessions: sessions (threads) in this process (``clients-50``).
    """

    flood: str
    endpoint: str
    arm: str
    home: tuple[float, ...]
    seed: int
    sessions: int = 1


def worker_main(argv: Sequence[str] | None = None) -> None:
    """Run one flood process: ``python -c WORKER_CODE SPEC_JSON``.

    Prints ``ready`` once connected, then floods until SIGTERM (or its parent
    dies), then prints the counts as one JSON line.
    """
    args = sys.argv[1:] if argv is None else list(argv)
    raw = json.loads(args[0])
    spec = WorkerSpec(**{**raw, "home": tuple(raw["home"])})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    parent = os.getppid()
    threading.Thread(target=_watch_parent, args=(parent, stop), daemon=True).start()
    tally = _Tally()
    _FLOOD_WORKERS[spec.flood](spec, stop, tally)
    print(json.dumps(dict(tally.counts)), flush=True)


def _watch_parent(parent: int, stop: threading.Event) -> None:
    while not stop.wait(0.5):
        if os.getppid() != parent:
            stop.set()


def _ready(session: zenoh.Session, spec: WorkerSpec, stop: threading.Event) -> None:
    wait_for_info(session, spec.arm, alive=lambda: not stop.is_set())


def _big_payloads(spec: WorkerSpec) -> Callable[[int], bytes]:
    """Random bytes, or a valid joint stream message, of about :data:`BIG_PAYLOAD` bytes."""
    if spec.flood == "big-stream":
        return lambda n: os.urandom(BIG_PAYLOAD)
    base = {"type": "joint", "session": "big", "seq": 0, "q": []}
    n_ints = BIG_PAYLOAD - len(pack(base)) - 8  # array32 header, room for a growing seq
    ints = [k % 100 for k in range(n_ints)]
    return lambda n: pack({**base, "seq": n, "q": ints})


def _flood_big(spec: WorkerSpec, stop: threading.Event, tally: _Tally) -> None:
    payload = _big_payloads(spec)
    with open_session(spec.endpoint) as session:
        _ready(session, spec, stop)
        publisher = session.declare_publisher(f"armd/{spec.arm}/stream")
        print("ready", flush=True)
        start, n = time.monotonic(), 0
        while not stop.wait(max(0.0, start + n / BIG_RATE - time.monotonic())):
            publisher.put(payload(n))
            tally.add("sent")
            n += 1
        publisher.undeclare()


def _flood_small(spec: WorkerSpec, stop: threading.Event, tally: _Tally) -> None:
    with open_session(spec.endpoint) as session:
        _ready(session, spec, stop)
        publisher = session.declare_publisher(f"armd/{spec.arm}/stream")
        print("ready", flush=True)
        home, n = list(spec.home), 0
        while not stop.is_set():
            n += 1
            publisher.put(pack({"type": "joint", "q": home, "session": "flood", "seq": n}))
        tally.add("sent", n)
        publisher.undeclare()


def _flood_clients(spec: WorkerSpec, stop: threading.Event, tally: _Tally) -> None:
    sessions = [zenoh.open(peer_config(spec.endpoint)) for _ in range(spec.sessions)]
    try:
        for session in sessions:
            _ready(session, spec, stop)
        print("ready", flush=True)
        threads = [threading.Thread(target=_client_loop, args=(s, spec, i, stop, tally),
                                    daemon=True) for i, s in enumerate(sessions)]
        for thread in threads:
            thread.start()
        while not stop.wait(0.2):
            pass
        for thread in threads:
            thread.join(QUERY_TIMEOUT + 1)
    finally:
        for session in sessions:
            session.close()


def _client_loop(session: zenoh.Session, spec: WorkerSpec, index: int, stop: threading.Event,
                 tally: _Tally) -> None:
    """One client: a joint goal, an fk, an ik and a stream message, again and again."""
    rng = np.random.default_rng(spec.seed * 1000 + os.getpid() % 1000 * 10 + index)
    home, key, cycle = np.array(spec.home), f"armd/{spec.arm}", 0
    code, pose = query(session, f"{key}/fk", {"q": list(spec.home)})
    ik = {"p": pose["p"], "quat_xyzw": pose["quat_xyzw"]} if code == "ok" else {"p": [0.3, 0, 0.2]}
    while not stop.is_set():
        cycle += 1
        q = (home + rng.uniform(-0.3, 0.3, home.size)).tolist()
        for name, message in (("goal", {"type": "joint", "q": q, "speed": 1.0}),
                              ("fk", {"q": q}), ("ik", ik)):
            code, _ = query(session, f"{key}/{name}", message, timeout=2.0)
            tally.add(f"{name} {code}")
        session.put(f"{key}/stream", pack({"type": "joint", "q": q, "seq": 1,
                                           "session": f"c{os.getpid()}-{index}-{cycle}"}))
        tally.add("stream sent")


def hard_targets(rng: np.random.Generator, n: int) -> list[dict[str, Any]]:
    """``n`` ik targets, half beyond desk6's reach, all with random orientations."""
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = np.where(np.arange(n) % 2 == 0, rng.uniform(0.65, 1.0, n), rng.uniform(0.1, 0.6, n))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    p = direction * radius[:, None] + np.array([0.0, 0.0, 0.1])
    return [{"p": a.tolist(), "quat_xyzw": b.tolist()} for a, b in zip(p, quat, strict=True)]


def _flood_ik_hog(spec: WorkerSpec, stop: threading.Event, tally: _Tally) -> None:
    rng = np.random.default_rng(spec.seed)
    batches = [pack({"targets": hard_targets(rng, HOG_TARGETS)}) for _ in range(HOG_BATCHES)]
    with open_session(spec.endpoint) as session:
        _ready(session, spec, stop)
        print("ready", flush=True)
        for payload in batches:
            session.get(f"armd/{spec.arm}/ik", tally.on_reply, payload=payload, timeout=600.0)
            tally.add("sent")
        stop.wait(1.0)  # time for the queries to leave, then disconnect with them unanswered
    tally.add("disconnected")


def _flood_planner(spec: WorkerSpec, stop: threading.Event, tally: _Tally) -> None:
    rng = np.random.default_rng(spec.seed)
    with open_session(spec.endpoint) as session:
        _ready(session, spec, stop)
        print("ready", flush=True)
        for _ in range(PLANNER_GOALS):
            goal = {"type": "linear", "p": rng.uniform(-0.02, 0.02, 3).tolist(),
                    "relative": True, "speed": 0.5}
            session.get(f"armd/{spec.arm}/goal", tally.on_reply, payload=pack(goal),
                        timeout=30.0)
            tally.add("sent")
        while not stop.wait(0.2):
            pass


_FLOOD_WORKERS: dict[str, Callable[[WorkerSpec, threading.Event, _Tally], None]] = {
    "big-stream": _flood_big, "big-stream-msgpack": _flood_big, "small-stream": _flood_small,
    "clients-50": _flood_clients, "ik-hog": _flood_ik_hog, "planner-flood": _flood_planner,
}


# -- the flood processes (bench side) --------------------------------------------------


@dataclass(frozen=True)
class _Worker:
    process: subprocess.Popen[bytes]
    out: IO[str]
    err: IO[str]

    def lines(self) -> list[str]:
        self.out.seek(0)
        return self.out.read().splitlines()


def _specs(flood: str, endpoint: str, model: ArmModel, seed: int) -> list[WorkerSpec]:
    if flood == "none":
        return []
    home = tuple(model.home.tolist())
    if flood == "clients-50":
        return [WorkerSpec(flood, endpoint, ARM_NAME, home, seed + k, CLIENT_SESSIONS)
                for k in range(CLIENT_PROCESSES)]
    return [WorkerSpec(flood, endpoint, ARM_NAME, home, seed)]


@contextlib.contextmanager
def flood_processes(specs: Sequence[WorkerSpec]) -> Iterator[Counter[str]]:
    """Start the flood processes, wait until they are connected, yield; then end them.

    Yields:
        A counter that, once the block ends, holds the processes' counts (and
        ``no report`` for each process that printed none).
    """
    counts: Counter[str] = Counter()
    workers: list[_Worker] = []
    try:
        for spec in specs:
            workers.append(_start_worker(spec))
        _wait_ready(workers)
        yield counts
    finally:
        for worker in workers:
            counts.update(_end_worker(worker))


def _start_worker(spec: WorkerSpec) -> _Worker:
    # closed by _end_worker; O_APPEND: the child writes at the end whatever offset we read at
    out = tempfile.TemporaryFile("a+")  # noqa: SIM115
    err = tempfile.TemporaryFile("a+")  # noqa: SIM115
    process = subprocess.Popen(
        [sys.executable, "-c", WORKER_CODE, json.dumps(spec.__dict__)], stdout=out, stderr=err,
        stdin=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    return _Worker(process, out, err)


def _wait_ready(workers: Sequence[_Worker]) -> None:
    deadline = time.monotonic() + READY_TIMEOUT
    waiting = list(workers)
    while waiting and time.monotonic() < deadline:
        waiting = [w for w in waiting if "ready" not in w.lines() and w.process.poll() is None]
        time.sleep(0.05)
    if waiting:
        _progress(f"    {len(waiting)} flood process(es) not connected after {READY_TIMEOUT:g} s")


def _end_worker(worker: _Worker) -> Counter[str]:
    process = worker.process
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        process.wait(EXIT_GRACE)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    counts: Counter[str] = Counter()
    for line in worker.lines():
        if line.startswith("{"):
            counts.update(json.loads(line))
            break
    else:
        counts["no report"] += 1
        worker.err.seek(0)
        tail = worker.err.read()[-600:].strip()
        if tail:
            _progress(f"    flood process {process.pid} (exit {process.returncode}): {tail}")
    worker.out.close()
    worker.err.close()
    return counts


# -- the daemon ------------------------------------------------------------------------


@contextlib.contextmanager
def _daemon_environment(pythonpath: str | None) -> Iterator[None]:
    """While inside, this process's cwd and ``PYTHONPATH`` put ``pythonpath`` first.

    :func:`daemon_process` starts the daemon with this process's environment and
    working directory, so it then runs ``armd.cli`` from that checkout.
    """
    if pythonpath is None:
        yield
        return
    cwd, old = os.getcwd(), os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (pythonpath, old) if p)
    os.chdir(pythonpath)
    try:
        yield
    finally:
        os.chdir(cwd)
        if old is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = old


def daemon_code(pythonpath: str | None) -> str:
    """Where ``python -m armd.cli`` resolves for a daemon started as :func:`_daemon_environment`."""
    with _daemon_environment(pythonpath):
        found = subprocess.run([sys.executable, "-c", "import armd.cli; print(armd.cli.__file__)"],
                               capture_output=True, text=True, timeout=60, check=False)
    return found.stdout.strip() or f"? ({found.stderr.strip()[-200:]})"


class Target:
    """The daemon under test, the bench's session to it and its state subscriber.

    Args:
        options: the bench's options.
    """

    def __init__(self, options: AbuseOptions) -> None:
        self.options = options
        self._stack = contextlib.ExitStack()
        self.recorder = StateRecorder()
        self.starts = 0

    def start(self) -> None:
        """Start a daemon, connect, wait for its info and subscribe to state."""
        args = ["--backend", "sim", "--robot", self.options.robot]
        with _daemon_environment(self.options.daemon_pythonpath):
            self.daemon = self._stack.enter_context(daemon_process(ARM_NAME, args))
        self.session = self._stack.enter_context(open_session(self.daemon.endpoint))
        self.info = wait_for_info(self.session, ARM_NAME,
                                  alive=lambda: self.daemon.process.poll() is None)
        self.model = ArmModel.from_info(self.info)
        self.recorder = StateRecorder()
        for key, callback in (("state", self.recorder), ("event", self.recorder.on_event)):
            subscriber = self.session.declare_subscriber(f"armd/{ARM_NAME}/{key}", callback)
            self._stack.callback(subscriber.undeclare)
        code, pose = query(self.session, f"armd/{ARM_NAME}/fk", {"q": self.model.home.tolist()})
        self.ik_target = ({"p": pose["p"], "quat_xyzw": pose["quat_xyzw"]} if code == "ok"
                          else {"p": [0.25, 0.0, 0.2]})
        self.starts += 1

    def close(self) -> None:
        """Unsubscribe, close the session and SIGTERM the daemon."""
        self._stack.close()
        self._stack = contextlib.ExitStack()

    def restart(self) -> None:
        """A fresh daemon (the old one SIGTERMed)."""
        self.close()
        self.start()

    @property
    def pid(self) -> int:
        """The daemon's process id."""
        return self.daemon.process.pid

    def alive(self) -> bool:
        """True while the daemon runs."""
        return self.daemon.process.poll() is None


def read_rss_mb(pid: int) -> float:
    """``VmRSS`` of a process [MB] (Linux); NaN once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


# -- one flood -------------------------------------------------------------------------


@dataclass(frozen=True)
class FloodResult:
    """What one flood did to the daemon.

    Attributes:
        name: the flood.
        window: its length as run [s].
        ticks, missed: the loop's counters' increase over the flood.
        samples, expected: state samples received, and ``state_rate * window``.
        silence: longest gap between received state samples [s].
        stops: each stop's latency to the first state showing it [s] (None: not seen
            within :data:`STOP_TIMEOUT`).
        event_stops: the same to the first event showing it (mode ``stopping``, goal
            ``canceled``) [s].
        step, acc_cmd, acc_measured: peak setpoint step, ``|ddq_cmd|`` and measured
            acceleration, each over its limit [-] (NaN without samples).
        lateness_max, compute_max: the largest loop maxima the daemon reported [µs].
        rss_before, rss_after: the daemon's VmRSS [MB].
        honest: the honest ik client's latencies [s] (answered queries).
        honest_outcomes: its queries by outcome.
        flood_counts: the flood processes' counts (sent, replies by outcome).
        goal_replies: replies to the bench's slow goals by outcome.
        recovered: time from the flood's end until ik answered again [s] (None: never).
        stream: the daemon's stream map in the last state of the flood (or None).
        notes: what else happened (daemon exited, restarted).
    """

    name: str
    window: float
    ticks: int
    missed: int
    samples: int
    expected: float
    silence: float
    stops: tuple[float | None, ...]
    event_stops: tuple[float | None, ...]
    step: float
    acc_cmd: float
    acc_measured: float
    lateness_max: float
    compute_max: float
    rss_before: float
    rss_after: float
    honest: tuple[float, ...]
    honest_outcomes: dict[str, int]
    flood_counts: dict[str, int]
    goal_replies: dict[str, int]
    recovered: float | None
    stream: dict[str, Any] | None = None
    notes: tuple[str, ...] = ()

    @property
    def held(self) -> float:
        """Ticks run over ticks due [%] (NaN without samples)."""
        due = self.ticks + self.missed
        return 100.0 * self.ticks / due if due > 0 else math.nan


def run_flood(target: Target, name: str, options: AbuseOptions) -> FloodResult:
    """Run one flood against ``target`` while driving the arm; measure it."""
    specs = _specs(name, target.daemon.endpoint, target.model, options.seed)
    driver = Driver(target.session, ARM_NAME, target.recorder, target.model.far_poses())
    rss_before = read_rss_mb(target.pid)
    with flood_processes(specs) as counts:
        target.recorder.take()
        with HonestIk(target.session, ARM_NAME, target.ik_target) as honest:
            start = time.monotonic()
            stops = driver.run(options.duration, options.stop_interval)
            end = time.monotonic()
            recording = target.recorder.take().between(start, end)
        stream = target.recorder.stream
    rss_after = read_rss_mb(target.pid)
    recovered = _recovery(target, options.recover)
    motion = _motion(recording, target.model)
    return FloodResult(
        name=name, window=end - start, ticks=_delta(recording.ticks),
        missed=_delta(recording.missed), samples=len(recording.t),
        expected=target.model.state_rate * (end - start),
        silence=_silence(recording.received, start, end), stops=tuple(s[0] for s in stops),
        event_stops=tuple(s[1] for s in stops),
        step=motion[0], acc_cmd=motion[1], acc_measured=motion[2],
        lateness_max=_nanmax(recording.lateness_max), compute_max=_nanmax(recording.compute_max),
        rss_before=rss_before, rss_after=rss_after, honest=tuple(honest.latencies),
        honest_outcomes=dict(honest.outcomes), flood_counts=dict(counts),
        goal_replies=dict(driver.goal_replies), recovered=recovered,
        stream=stream)


def _recovery(target: Target, limit: float) -> float | None:
    """Seconds until the daemon answers a small ik within :data:`RECOVERED_WITHIN`."""
    start = time.monotonic()
    probe = HonestIk(target.session, ARM_NAME, target.ik_target)
    while target.alive() and time.monotonic() - start < limit:
        code, latency = probe.ask(timeout=min(QUERY_TIMEOUT, limit))
        if code == "ok" and latency <= RECOVERED_WITHIN:
            return time.monotonic() - start
        time.sleep(0.1)
    return None


def _delta(values: FloatArray) -> int:
    return int(values[-1] - values[0]) if len(values) >= 2 else 0


def _nanmax(values: FloatArray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.max()) if len(finite) else math.nan


def _silence(received: FloatArray, start: float, end: float) -> float:
    """Longest time without a state sample in [start, end] [s]."""
    inside = received[(received >= start) & (received <= end)]
    return float(np.diff(np.concatenate([[start], inside, [end]])).max())


def _motion(recording: Recording, model: ArmModel) -> tuple[float, float, float]:
    """Peak setpoint step / velocity limit, |ddq_cmd| / acc limit, measured acc / limit."""
    if len(recording.t) < 2:
        return math.nan, math.nan, math.nan
    dt = np.diff(recording.t)
    use = dt > 0
    dt = dt[use, None]
    step = np.abs(np.diff(recording.q_cmd, axis=0)[use]) / (model.velocity * dt)
    measured = np.abs(np.diff(recording.dq, axis=0)[use]) / dt / model.acceleration
    commanded = np.abs(recording.ddq_cmd) / model.acceleration
    return (_peak(step), _peak(commanded), _peak(measured))


def _peak(values: FloatArray) -> float:
    return float(values.max()) if values.size else math.nan


# -- the bench -------------------------------------------------------------------------


def run_abuse_bench(options: AbuseOptions, out: TextIO | None = None) -> list[FloodResult]:
    """Start a daemon, run each flood and print the report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.

    Returns:
        One result per flood run.
    """
    stream = sys.stdout if out is None else out
    results: list[FloodResult] = []
    target = Target(options)
    try:
        target.start()
        print(_environment(options, target), file=stream, flush=True)
        for name in options.floods:
            _progress(f"  {name:<20} for {options.duration:g} s ...")
            result = run_flood(target, name, options)
            results.append(_after_flood(target, result))
            _progress("    " + _main_row(results[-1]))
    finally:
        target.close()
    print(format_report(results), file=stream, flush=True)
    return results


def _after_flood(target: Target, result: FloodResult) -> FloodResult:
    """Restart a daemon that died or did not recover; note it in the result."""
    notes: list[str] = []
    if not target.alive():
        notes.append(f"daemon exited with {target.daemon.process.returncode}; restarted")
    elif result.recovered is None:
        notes.append("ik not answering after the flood; daemon restarted")
    if notes:
        target.restart()
        return dataclasses.replace(result, notes=tuple(notes))
    return result


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _environment(options: AbuseOptions, target: Target) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    info = target.info
    cwd = os.readlink(f"/proc/{target.pid}/cwd") if os.path.exists(f"/proc/{target.pid}") else "?"
    return (f"armd bench abuse: robot {options.robot}, sim daemon (subprocess) at "
            f"{info.get('rate')} Hz, state at {info.get('state_rate')} Hz, zenoh "
            f"tcp/127.0.0.1; {options.duration:g} s per flood, a stop every "
            f"{options.stop_interval:g} s, slow joint goal at speed {SLOW_SPEED:g}\n"
            f"daemon code: {daemon_code(options.daemon_pythonpath)} (daemon cwd {cwd}; info "
            f"version {info.get('version')}, protocol {info.get('protocol')})\n"
            f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, load {load}")


def format_report(results: Sequence[FloodResult]) -> str:
    """The main table (one row per flood), the detail table and the notes."""
    lines = ["", *_main_table(results), "", *_detail_table(results), ""]
    for r in results:
        lines += [f"{r.name}: {note}" for note in r.notes]
        if r.flood_counts or r.goal_replies:
            lines.append(f"{r.name}: flood {_counts(r.flood_counts)}; slow goals "
                         f"{_counts(r.goal_replies)}; honest ik {_counts(r.honest_outcomes)}")
        if r.stops:
            events = [STOP_TIMEOUT if s is None else s for s in r.event_stops]
            lines.append(f"{r.name}: stop latency to the first event showing it: p50 "
                         f"{_ms(events, 50):.1f} ms, max {_ms(events, 100):.1f} ms, unseen "
                         f"{sum(s is None for s in r.event_stops)} of {len(events)}")
        if r.stream:
            lines.append(f"{r.name}: daemon's last stream: session {r.stream.get('session')!r}, "
                         f"received {r.stream.get('received')}, ignored {r.stream.get('ignored')}, "
                         f"reason {r.stream.get('reason')!r}")
    lines.append("(informational: timing on shared VMs is noisy; the exit code is 0 regardless)")
    return "\n".join(lines)


_MAIN_HEADER = (f"{'flood':<19}{'ticks held':>11}{'states':>8}{'silence':>9}{'stops':>6}"
                f"{'stop p50':>9}{'max':>8}{'unseen':>7}{'step/v':>8}{'acc cmd':>8}"
                f"{'acc meas':>9}{'RSS before':>11}{'after':>7}")
_MAIN_UNITS = (f"{'':<19}{'[%]':>11}{'[%]':>8}{'max [ms]':>9}{'':>6}{'[ms]':>9}{'[ms]':>8}"
               f"{'':>7}{'/lim':>8}{'/lim':>8}{'/lim':>9}{'[MB]':>11}{'[MB]':>7}")


def _main_table(results: Sequence[FloodResult]) -> list[str]:
    return [_MAIN_HEADER, _MAIN_UNITS, "-" * len(_MAIN_HEADER),
            *(_main_row(r) for r in results)]


def _main_row(r: FloodResult) -> str:
    stops = [STOP_TIMEOUT if s is None else s for s in r.stops]
    p50, worst = (_ms(stops, 50), _ms(stops, 100))
    received = 100.0 * r.samples / r.expected if r.expected > 0 else math.nan
    unseen = sum(s is None for s in r.stops)
    return (f"{r.name:<19}{r.held:>11.2f}{received:>8.1f}{r.silence * 1e3:>9.1f}"
            f"{len(r.stops):>6}{p50:>9.1f}{worst:>8.1f}{unseen:>7}{r.step:>8.3f}"
            f"{r.acc_cmd:>8.3f}{r.acc_measured:>9.2f}{r.rss_before:>11.1f}{r.rss_after:>7.1f}")


def _detail_table(results: Sequence[FloodResult]) -> list[str]:
    header = (f"{'flood':<19}{'ticks':>7}{'missed':>7}{'states':>7}{'expected':>9}"
              f"{'late max':>9}{'comp max':>9}{'ik n':>6}{'ik p50':>8}{'max':>8}{'ik err':>7}"
              f"{'recovered':>10}")
    units = (f"{'':<19}{'':>7}{'':>7}{'':>7}{'':>9}{'[µs]':>9}{'[µs]':>9}{'':>6}{'[ms]':>8}"
             f"{'[ms]':>8}{'':>7}{'[s]':>10}")
    lines = [header, units, "-" * len(header)]
    for r in results:
        errors = sum(n for code, n in r.honest_outcomes.items() if code != "ok")
        recovered = "never" if r.recovered is None else f"{r.recovered:.1f}"
        lines.append(
            f"{r.name:<19}{r.ticks:>7}{r.missed:>7}{r.samples:>7}{r.expected:>9.0f}"
            f"{r.lateness_max:>9.0f}{r.compute_max:>9.0f}{len(r.honest):>6}"
            f"{_ms(r.honest, 50):>8.1f}{_ms(r.honest, 100):>8.1f}{errors:>7}{recovered:>10}")
    return lines


def _ms(values: Sequence[float], percentile: float) -> float:
    """A percentile of ``values`` [s] in ms; NaN when empty."""
    return float(np.percentile(values, percentile)) * 1e3 if len(values) else math.nan


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "-"
