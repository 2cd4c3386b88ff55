"""Fuzzing every key of one real daemon: random bytes, random msgpack, plausible-but-wrong.

One simulated desk6 daemon runs for the whole module; a raw zenoh session of a
client sends what hypothesis draws to ``goal``, ``ik``, ``fk`` and ``info``
(queries) and to ``stream`` and ``stop`` (puts).  The properties:

- every query gets exactly one answer, within a generous time-out: a reply, or
  an error map whose ``error`` is a documented code (``internal`` is a bug);
- puts never crash anything;
- after each batch the daemon is alive, answers ``info``, and its loop kept its
  rate (ticks + missed add up to the grid time, ticks advance at ~500 Hz of wall
  time, medians over windows, wide margins);
- at every state sample received during the fuzzing the command is inside the
  position limits and within the velocity and acceleration limits.

Hypothesis runs derandomized with bounded ``max_examples`` so CI is
reproducible and the module takes about a minute.  The bugs it found (deep
nesting, a huge line, a tiny speed, huge error replies) have regression tests at
the end; an open one would be written there as a strict xfail, with the exact
error it produces listed in :data:`KNOWN_BUGS` so the fuzz properties count it.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from armd.client import Arm, ArmState
from armd.robot import load_robot
from tests.conftest import Daemon, start_daemon

ROBOT = load_robot("desk6")
LOWER, UPPER = np.array(ROBOT.lower), np.array(ROBOT.upper)
VELOCITY, ACCELERATION = np.array(ROBOT.max_velocity), np.array(ROBOT.max_acceleration)
RATE = ROBOT.rate
CODES = {"malformed", "invalid", "unknown_type", "out_of_range", "unavailable", "unreachable",
         "canceled", "collision", "internal"}
QUERY_TIMEOUT = 20.0  # [s] generous: a 10,000-pose fk batch takes ~0.2 s here
MAX_REQUEST_BYTES = 1 << 20

#: Bugs found by this file and fixed (their regression tests are at the end): an
#: ``internal`` answer whose message holds such a text would be counted under the
#: test's name instead of failing the run. None open.
KNOWN_BUGS: dict[str, str] = {}


def settings_for(examples: int) -> settings:
    return settings(max_examples=examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.large_base_example,
                                           HealthCheck.filter_too_much])


# -- the daemon, a monitor of its state, and the accounting of what was sent ----------

@dataclass
class Sample:
    wall: float  # client monotonic time of arrival [s]
    t: float  # daemon grid time of the tick [s]
    ticks: int
    missed: int


@dataclass
class Monitor:
    """Checks every state sample against the limits and keeps the loop's counters."""

    samples: list[Sample] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    checked: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, state: ArmState) -> None:
        ddq = np.asarray(state.raw["ddq_cmd"])
        problems = []
        if np.any(state.q_cmd < LOWER - 1e-9) or np.any(state.q_cmd > UPPER + 1e-9):
            problems.append(f"q_cmd {state.q_cmd.tolist()} outside the position limits")
        if np.any(np.abs(state.dq_cmd) > VELOCITY * (1 + 1e-6)):
            problems.append(f"dq_cmd {state.dq_cmd.tolist()} beyond the velocity limits")
        if np.any(np.abs(ddq) > ACCELERATION * (1 + 1e-6)):
            problems.append(f"ddq_cmd {ddq.tolist()} beyond the acceleration limits")
        if not (np.all(np.isfinite(state.q_cmd)) and np.all(np.isfinite(state.dq_cmd))):
            problems.append(f"non-finite command {state.q_cmd.tolist()}")
        loop = state.loop
        with self.lock:
            self.checked += 1
            self.samples.append(Sample(time.monotonic(), state.t, loop["ticks"], loop["missed"]))
            if problems and len(self.violations) < 20:
                self.violations.append(f"t={state.t:.3f} mode={state.mode}: {'; '.join(problems)}")

    def lags(self, samples: list[Sample]) -> list[int]:
        """Grid ticks since the first sample, less the ticks and misses counted [ticks]."""
        with self.lock:
            first = self.samples[0]
        return [round((s.t - first.t) * RATE) - (s.ticks + s.missed - first.ticks - first.missed)
                for s in samples]

    def baseline(self) -> int:
        """The lag of most samples of the whole run (those without a gap just before)."""
        with self.lock:
            samples = list(self.samples)
        return statistics.mode(self.lags(samples))

    def since(self, wall: float) -> list[Sample]:
        with self.lock:
            return [s for s in self.samples if s.wall >= wall]


@dataclass
class Fuzz:
    daemon: Daemon
    arm: Arm
    monitor: Monitor
    sent: Counter[str] = field(default_factory=Counter)
    outcomes: Counter[tuple[str, str]] = field(default_factory=Counter)
    known: Counter[str] = field(default_factory=Counter)
    batches: list[str] = field(default_factory=list)

    # -- sending --------------------------------------------------------------

    def query(self, name: str, payload: bytes | None) -> tuple[str, Any]:
        """One query: exactly one answer, ok or a documented error; never internal."""
        key = getattr(self.arm.keys, name)
        self.sent[name] += 1
        replies = list(self.arm.session.get(key, payload=payload, timeout=QUERY_TIMEOUT))
        assert len(replies) == 1, f"{name}: {len(replies)} answers to {_show(payload)}"
        reply = replies[0]
        if reply.ok is not None:
            self.outcomes[(name, "ok")] += 1
            return "ok", msgpack.unpackb(reply.ok.payload.to_bytes(), strict_map_key=False)
        assert reply.err is not None
        raw = reply.err.payload.to_bytes()
        assert raw != b"Timeout", f"{name}: no answer within {QUERY_TIMEOUT} s to {_show(payload)}"
        error = msgpack.unpackb(raw, strict_map_key=False)
        assert isinstance(error, dict) and isinstance(error.get("message"), str), error
        code = error.get("error")
        assert code in CODES, f"{name}: undocumented error {error!r}"
        if code == "internal":
            bug = next((test for text, test in KNOWN_BUGS.items() if text in error["message"]),
                       None)
            assert bug is not None, f"{name}: internal error {error!r} for {_show(payload)}"
            self.known[bug] += 1
        self.outcomes[(name, code)] += 1
        return code, error

    def put(self, name: str, payload: bytes) -> None:
        key = getattr(self.arm.keys, name)
        self.sent[name] += 1
        self.arm.session.put(key, payload)

    # -- after each batch ------------------------------------------------------

    def check_batch(self, label: str, started: float) -> None:
        """The daemon is up, answers, kept its rate, and no limit was exceeded."""
        assert self.daemon.process.poll() is None, "the daemon died"
        assert self.query("info", None)[0] == "ok"
        # a few more samples after the last request, and at least 2.5 s to measure the rate:
        # five windows, so one whose samples arrived late at this (loaded) client does not
        # decide the median
        time.sleep(max(0.3, started + 2.5 - time.monotonic()))
        samples = self.monitor.since(started)
        assert len(samples) > 10, f"{label}: {len(samples)} state samples"
        windows = _windows(samples, 0.5)
        assert windows, f"{label}: too short to measure the rate"
        executed = statistics.median(w[0] for w in windows)
        grid = statistics.median(w[1] for w in windows)
        assert 0.8 * RATE < grid < 1.2 * RATE, (label, windows)  # ticks + missed vs wall
        assert executed > 0.5 * RATE, (label, windows)  # most grid ticks were run
        # accounting: a sample's ticks + missed is its grid index, less the gap just before
        # it (published before that tick is recorded): so the lag is a constant for most
        # samples, never below it, and a silently lost tick would shift it for good
        lag = self.monitor.lags(samples)
        baseline = self.monitor.baseline()
        assert min(lag) >= baseline, (label, baseline, sorted(set(lag)))
        on_grid = sum(1 for x in lag if x == baseline) / len(lag)
        assert on_grid > 0.5, (label, baseline, Counter(lag).most_common(5))
        assert not self.monitor.violations, self.monitor.violations
        self.batches.append(f"{label}: {len(samples)} samples, ticks {executed:.0f}/s, "
                            f"ticks+missed {grid:.0f}/s")

    def rest(self) -> None:
        """Bring the arm back to rest at home between batches."""
        self.arm.session.put(self.arm.keys.stop, b"")
        time.sleep(0.1)
        self.arm.home(timeout=30)


def _windows(samples: list[Sample], width: float) -> list[tuple[float, float]]:
    """(ticks/s of wall time, (ticks+missed)/s of wall time) per window."""
    out = []
    start = samples[0]
    for s in samples[1:]:
        if s.wall - start.wall >= width:
            wall = s.wall - start.wall
            ticks = s.ticks - start.ticks
            grid = ticks + s.missed - start.missed
            out.append((ticks / wall, grid / wall))
            start = s
    return out


def _show(payload: bytes | None) -> str:
    if payload is None:
        return "no payload"
    return f"{len(payload)} bytes {payload[:120]!r}"


@pytest.fixture(scope="module")
def fuzz() -> Iterator[Fuzz]:
    daemon = start_daemon("--backend", "sim")
    arm = daemon.arm(timeout=10.0)
    monitor = Monitor()
    unsubscribe = arm.subscribe(monitor)
    try:
        yield Fuzz(daemon, arm, monitor)
    finally:
        unsubscribe()
        arm.close()
        code, err = daemon.stop()
        assert code == 0, err[-3000:]


# -- strategies -------------------------------------------------------------------

HUGE_INTS = st.sampled_from([2**64 - 1, 2**63, -(2**63), 2**53 + 1, -1, 0])
FLOATS = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0])
SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | HUGE_INTS | FLOATS
           | st.text(max_size=12) | st.binary(max_size=12)
           | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=12))
           | st.builds(msgpack.Timestamp, st.integers(0, 2**34), st.integers(0, 999_999_999)))
MAP_KEYS = (st.text(max_size=8) | st.integers(-(2**63), 2**64 - 1) | st.booleans() | st.none()
            | st.floats(allow_nan=False) | st.binary(max_size=4)
            | st.tuples(st.integers(0, 3)))  # a map keyed by an array
STRUCTURES = st.recursive(
    SCALARS, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(MAP_KEYS, inner,
                                                                           max_size=6),
    max_leaves=30)

FIELDS = {
    "goal": ["type", "q", "speed", "p", "quat_xyzw", "mode", "weights", "frame",
             "plan_timeout", "relative", "reference", "position", "command"],
    "ik": ["p", "quat_xyzw", "mode", "seed", "weights", "frame", "targets"],
    "fk": ["q", "frame"],
    "info": ["q"],
    "stream": ["type", "session", "seq", "timeout", "speed", "q", "dq", "v", "w", "frame"],
    "stop": ["type"],
}
NAMED_VALUES = st.sampled_from(["joint", "home", "stop", "hold", "pose", "linear", "gripper",
                                "velocity", "twist", "axis", "position", "base", "tool",
                                "open", "close", "desk6", "tool_frame"])


def random_map(name: str) -> st.SearchStrategy[dict[Any, Any]]:
    """Maps mostly keyed by the key's own field names, with arbitrary values."""
    keys = st.sampled_from(FIELDS[name]) | MAP_KEYS
    return st.dictionaries(keys, NAMED_VALUES | STRUCTURES, max_size=8)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]


def _deep(depth: int, leaf: bytes = b"\x01", container: bytes = b"\x91") -> bytes:
    """``depth`` nested one-element arrays (or maps) around ``leaf``, as raw msgpack."""
    return container * depth + leaf


RAW_BYTES = (st.binary(max_size=64)
             | st.binary(min_size=1, max_size=8).map(lambda b: b * 50)
             | st.sampled_from([b"", b"\xc1", b"\x91", b"\x81", b"\xdd\xff\xff\xff\xff",
                                b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                                b"\x80\x80", b"\xa4type\xa5joint",
                                b"\xd5\xff\x00\x00", b"\x81\xd5\xff\x00\x00\x01",
                                b"\x00" * (MAX_REQUEST_BYTES + 1)])
             | st.builds(_deep, st.integers(1, 1100), st.just(b"\x01"),
                         st.sampled_from([b"\x91", b"\x81\xa1k"]))
             | st.builds(_deep, st.integers(1100, 200_000)))


# -- plausible-but-wrong messages -------------------------------------------------------

Q_OK = [0.0, 1.0, -1.0, 1.0, 1.0, 0.0]
P_OK = [0.25, 0.0, 0.3]
QUAT_OK = [1.0, 0.0, 0.0, 0.0]
TEMPLATES: dict[str, list[dict[str, Any]]] = {
    "goal": [
        {"type": "joint", "q": Q_OK, "speed": 0.5},
        {"type": "home", "speed": 0.8},
        {"type": "stop"},
        {"type": "hold"},
        {"type": "pose", "p": P_OK, "quat_xyzw": QUAT_OK, "mode": "pose", "speed": 0.5,
         "weights": [1.0] * 6, "frame": "tool", "plan_timeout": 2.0},
        {"type": "linear", "p": [0.0, 0.0, -0.01], "relative": True, "reference": "tool",
         "mode": "position", "speed": 0.5, "plan_timeout": 2.0},
        {"type": "gripper", "command": "open", "speed": 1.0},
        {"type": "gripper", "position": 0.1},
    ],
    "ik": [
        {"p": P_OK, "quat_xyzw": QUAT_OK, "mode": "pose", "seed": Q_OK, "weights": [1.0] * 6,
         "frame": "tool"},
        {"p": P_OK},
        {"targets": [{"p": P_OK, "quat_xyzw": QUAT_OK}, {"p": P_OK, "mode": "position"}],
         "mode": "axis", "seed": Q_OK},
    ],
    "fk": [{"q": Q_OK, "frame": "tool"}, {"q": [Q_OK, Q_OK]}],
    "stream": [
        {"type": "joint", "session": "fuzz", "seq": 1, "timeout": 0.2, "q": Q_OK, "speed": 0.5},
        {"type": "velocity", "session": "fuzz", "seq": 1, "dq": [0.1] * 6},
        {"type": "twist", "session": "fuzz", "seq": 1, "v": [0.01, 0.0, 0.0],
         "w": [0.0, 0.0, 0.1], "frame": "tool", "timeout": 0.1},
    ],
}
WRONG = st.sampled_from([math.nan, math.inf, -math.inf, None, True, False, "x", "", [], {},
                         2**64 - 1, -(2**63), 1e308, -1e308, 5e-324, b"\x00", [[1.0]],
                         {"a": 1.0}, [math.nan] * 6, [0.0] * 5, [0.0] * 7])
SIZES = st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 8, 100, 10_000, 10_001, 100_000])
OVER_LIMIT = 120_000  # floats: 9 bytes each, so 1.08 MB > the 1 MiB request limit


@st.composite
def plausible(draw: st.DrawFn, name: str) -> dict[str, Any]:
    """A valid template, then a few mutations: wrong types, lengths, NaN, huge arrays."""
    message = dict(draw(st.sampled_from(TEMPLATES[name])))
    for _ in range(draw(st.integers(0, 3))):
        field_names = list(message) or ["q"]
        target = draw(st.sampled_from(field_names))
        value = message.get(target)
        kind = draw(st.sampled_from(["wrong", "length", "element", "drop", "extra",
                                     "number", "huge", "named", "same"]))
        if kind == "wrong":
            message[target] = draw(WRONG | STRUCTURES)
        elif kind == "length":
            n = draw(SIZES)
            message[target] = [draw(FLOATS | st.floats(-3, 3))] * n
        elif kind == "element" and isinstance(value, list) and value:
            i = draw(st.integers(0, len(value) - 1))
            message[target] = [*value[:i], draw(WRONG | FLOATS | STRUCTURES), *value[i + 1:]]
        elif kind == "drop":
            message.pop(target, None)
        elif kind == "extra":
            message[draw(st.text(max_size=8))] = draw(STRUCTURES)
        elif kind == "number":
            message[target] = draw(FLOATS | st.integers(-(2**63), 2**64 - 1)
                                   | st.floats(-4, 4))
        elif kind == "huge":  # an array at or above the request size limit
            n = draw(st.sampled_from([MAX_REQUEST_BYTES // 9 - 1000, OVER_LIMIT]))
            message[target] = [0.5] * n
        elif kind == "named":
            message[target] = draw(NAMED_VALUES)
        elif kind == "same" and isinstance(value, list):  # in-range values: often accepted
            message[target] = [draw(st.floats(-2.0, 2.0)) for _ in value]
    if name == "stream":
        message["seq"] = draw(st.integers(0, 2**64 - 1)) if "seq" in message else 0
    return message


def _sent(obj: Any) -> bytes:
    try:
        return _pack(obj)
    except (TypeError, ValueError, OverflowError):  # not packable (an int beyond 64 bits)
        return b"\xc1"


# -- the fuzz runs: one batch per key and family ----------------------------------------

QUERY_KEYS = ["goal", "ik", "fk", "info"]
PUT_KEYS = ["stream", "stop"]


@pytest.mark.parametrize("name", QUERY_KEYS)
def test_random_bytes_are_answered(fuzz: Fuzz, name: str) -> None:
    started = time.monotonic()

    @settings_for(100)
    @given(payload=RAW_BYTES)
    def run(payload: bytes) -> None:
        fuzz.query(name, payload)

    run()
    fuzz.check_batch(f"{name} bytes", started)


@pytest.mark.parametrize("name", QUERY_KEYS)
def test_random_msgpack_is_answered(fuzz: Fuzz, name: str) -> None:
    started = time.monotonic()

    @settings_for(150)
    @given(message=STRUCTURES | random_map(name))
    def run(message: Any) -> None:
        code, _ = fuzz.query(name, _sent(message))
        if not isinstance(message, dict) and name != "info":
            assert code in ("malformed", "invalid"), (message, code)

    run()
    fuzz.rest()
    fuzz.check_batch(f"{name} msgpack", started)


@pytest.mark.parametrize("name", ["goal", "ik", "fk"])
def test_plausible_but_wrong_requests_are_answered(fuzz: Fuzz, name: str) -> None:
    started = time.monotonic()

    @settings_for(250)
    @given(message=plausible(name))
    def run(message: dict[str, Any]) -> None:
        payload = _sent(message)
        code, answer = fuzz.query(name, payload)
        if len(payload) > MAX_REQUEST_BYTES:
            assert code == "malformed" and "limit" in answer["message"], answer

    run()
    fuzz.rest()
    fuzz.check_batch(f"{name} plausible", started)


@pytest.mark.parametrize("name", PUT_KEYS)
def test_random_puts_crash_nothing(fuzz: Fuzz, name: str) -> None:
    started = time.monotonic()

    @settings_for(200)
    @given(payload=RAW_BYTES | (STRUCTURES | random_map(name)).map(_sent))
    def run(payload: bytes) -> None:
        fuzz.put(name, payload)

    run()
    fuzz.rest()
    fuzz.check_batch(f"{name} random", started)


def test_plausible_but_wrong_stream_messages_crash_nothing(fuzz: Fuzz) -> None:
    started = time.monotonic()

    @settings_for(400)
    @given(message=plausible("stream"))
    def run(message: dict[str, Any]) -> None:
        fuzz.put("stream", _sent(message))
        time.sleep(0.002)  # about one tick: the loop follows some of them

    run()
    fuzz.rest()
    fuzz.check_batch("stream plausible", started)


def test_valid_goals_and_streams_interleaved_stay_within_limits(fuzz: Fuzz) -> None:
    """In-range goals, preemptions, streams and stops in any order: the limits hold."""
    started = time.monotonic()
    session = Counter[str]()

    @settings_for(150)
    @given(step=st.one_of(
        st.builds(lambda q, s: ("goal", {"type": "joint", "q": q, "speed": s}),
                  st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(
                      lambda d: [float(np.clip(h + x, lo, hi)) for h, x, lo, hi in
                                 zip(ROBOT.home, d, LOWER, UPPER, strict=True)]),
                  st.floats(0.05, 1.0)),
        st.builds(lambda v: ("stream", {"type": "velocity", "dq": v}),
                  st.lists(st.floats(-1.5, 1.5), min_size=6, max_size=6)),
        st.builds(lambda v, w: ("stream", {"type": "twist", "v": v, "w": w, "frame": "tool"}),
                  st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3),
                  st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3)),
        st.just(("stop", {})), st.just(("goal", {"type": "hold"})),
        st.just(("goal", {"type": "home", "speed": 1.0}))),
        pause=st.sampled_from([0.0, 0.01, 0.05, 0.15]))
    def run(step: tuple[str, dict[str, Any]], pause: float) -> None:
        name, message = step
        if name == "goal":
            fuzz.query("goal", _pack(message))
        elif name == "stream":
            session["seq"] += 1
            fuzz.put("stream", _pack({**message, "session": "interleaved", "seq": session["seq"],
                                      "timeout": 0.3}))
        else:
            fuzz.put("stop", b"")
        time.sleep(pause)

    run()
    fuzz.rest()
    fuzz.check_batch("interleaved valid", started)


# -- regression tests of the bugs this file found (fixed) -----------------------------------

def _answer(fuzz: Fuzz, name: str, payload: bytes) -> dict[str, Any]:
    key = getattr(fuzz.arm.keys, name)
    [reply] = list(fuzz.arm.session.get(key, payload=payload, timeout=QUERY_TIMEOUT))
    if reply.ok is not None:
        return {"ok": msgpack.unpackb(reply.ok.payload.to_bytes(), strict_map_key=False)}
    assert reply.err is not None
    return msgpack.unpackb(reply.err.payload.to_bytes())  # type: ignore[no-any-return]


@pytest.mark.parametrize("name", ["goal", "fk", "ik"])
def test_nesting_just_under_the_decoder_limit_is_not_internal(fuzz: Fuzz, name: str) -> None:
    nested = _deep(1000)
    field = {"goal": b"\xa4type", "fk": b"\xa5frame", "ik": b"\xa4mode"}[name]
    rest = {"goal": b"", "fk": b"\xa1q" + _pack(Q_OK), "ik": b"\xa1p" + _pack(P_OK)}[name]
    count = 1 if name == "goal" else 2
    payload = bytes([0x80 | count]) + field + nested + rest
    answer = _answer(fuzz, name, payload)
    assert answer.get("error") in ("malformed", "invalid", "unknown_type"), answer


def test_a_linear_goal_with_a_huge_displacement_is_refused(fuzz: Fuzz) -> None:
    fuzz.rest()
    answer = _answer(fuzz, "goal", _pack({"type": "linear", "p": [1e300, 0.0, 0.0],
                                          "relative": True}))
    assert answer.get("error") in ("out_of_range", "unreachable"), answer


@pytest.mark.parametrize("speed", [1e-5, 1e-300])
def test_a_tiny_speed_is_refused_or_followed(fuzz: Fuzz, speed: float) -> None:
    fuzz.rest()
    events: list[dict[str, Any]] = []
    undo = fuzz.arm.on_event(events.append)
    try:
        answer = _answer(fuzz, "goal", _pack({"type": "joint", "q": Q_OK, "speed": speed}))
        if "error" in answer:
            assert answer["error"] == "out_of_range", answer
            return
        goal_id = answer["ok"]["id"]
        time.sleep(0.3)
        statuses = [e for e in events if e.get("kind") == "goal" and e.get("id") == goal_id]
        assert statuses and statuses[0]["status"] == "active", statuses
    finally:
        undo()
        fuzz.arm.session.put(fuzz.arm.keys.stop, b"")


@pytest.mark.parametrize("name", ["goal", "fk"])
def test_error_replies_stay_small_whatever_the_request(fuzz: Fuzz, name: str) -> None:
    big = [0.5] * (MAX_REQUEST_BYTES // 9 - 1000)
    message = {"type": big} if name == "goal" else {"q": Q_OK, "frame": big}
    key = getattr(fuzz.arm.keys, name)
    [reply] = list(fuzz.arm.session.get(key, payload=_pack(message), timeout=QUERY_TIMEOUT))
    assert reply.err is not None
    assert len(reply.err.payload.to_bytes()) < 4096


# -- the summary ------------------------------------------------------------------------

def test_summary(fuzz: Fuzz, capsys: pytest.CaptureFixture[str]) -> None:
    """Print what was fuzzed; the daemon is still up and no limit was ever exceeded."""
    fuzz.check_batch("final", time.monotonic() - 1.0)
    lines = ["", "fuzzed requests per key: " + ", ".join(
        f"{k} {fuzz.sent[k]}" for k in [*QUERY_KEYS, *PUT_KEYS])]
    for name in QUERY_KEYS:
        codes = {code: n for (key, code), n in sorted(fuzz.outcomes.items()) if key == name}
        lines.append(f"  {name}: {codes}")
    lines.append(f"  state samples checked against the limits: {fuzz.monitor.checked}")
    lines.append(f"  known bugs hit: {dict(fuzz.known) or 'none'}")
    lines += [f"  {b}" for b in fuzz.batches]
    with capsys.disabled():
        print("\n".join(lines))
    assert fuzz.sent["goal"] > 200 and fuzz.sent["stream"] > 300
    assert not fuzz.monitor.violations
