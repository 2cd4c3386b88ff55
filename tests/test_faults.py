"""Fault injection: every fault ends in the documented safe state.

In-process (the control loop on a mock backend): backend reads and writes that
raise (``BackendError`` and other exceptions), a backend that stalls, a tick
stalled 100 ms mid-motion.  With real processes: a client SIGKILLed mid-stream
(twist) and while waiting on a goal, and the zenoh router between a daemon and
its client killed mid-stream, then restarted.  (A serial daemon losing its
port is in tests/test_serial.py.)
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from armd.backends.base import JointState
from armd.backends.mock import MockBackend
from armd.client import Arm, ArmState
from armd.errors import ArmdTimeout, BackendError, NotConnected, RequestError
from armd.kinematics import Kinematics
from armd.loop import ControlLoop, JointGoal, Mode, StateSample
from armd.robot import FloatArray, load_robot
from armd.trajectory import KinematicLimits, Setpoint, TrajectoryPlanner
from tests.conftest import REPO, Daemon, Recorder, free_port, start_daemon
from tests.test_loop import run_loop as run_mock_loop

ROBOT = load_robot("desk6")
KINEMATICS = Kinematics(ROBOT)
HOME = np.array(ROBOT.home)
TARGET = (0.5, 1.0, -1.2, 1.5, 1.2, 0.3)
LOWER, UPPER = np.array(ROBOT.lower), np.array(ROBOT.upper)


# -- in-process: the loop on a backend that fails on demand ------------------------------

class FaultyBackend(MockBackend):
    """The mock arm, with any exception (or a blocking stall) injected into each call."""

    def __init__(self, initial_q: tuple[float, ...]) -> None:
        super().__init__(initial_q)
        self.read_error: BaseException | None = None
        self.write_error: BaseException | None = None
        self.stop_error: BaseException | None = None
        self.read_stall = 0.0  # [s] the next read blocks the event loop this long, once
        self.stops = 0
        self.closed = False

    async def read(self, t: float) -> JointState:
        if self.read_stall:
            stall, self.read_stall = self.read_stall, 0.0
            time.sleep(stall)  # a driver blocking in a syscall: the whole loop waits
        if self.read_error is not None:
            raise self.read_error
        return await super().read(t)

    async def write(self, q: FloatArray, dq: FloatArray) -> None:
        if self.write_error is not None:
            raise self.write_error
        await super().write(q, dq)

    def stop(self) -> None:
        self.stops += 1
        if self.stop_error is not None:
            raise self.stop_error
        super().stop()

    def close(self) -> None:
        self.closed = True
        super().close()


class Sink:
    """Records states and events; can block the loop once, at a given state index."""

    def __init__(self) -> None:
        self.states: list[StateSample] = []
        self.events: list[dict[str, Any]] = []
        self.stall_at: int | None = None
        self.stall = 0.1  # [s]

    def state(self, sample: StateSample) -> None:
        self.states.append(sample)
        if self.stall_at is not None and len(self.states) == self.stall_at:
            time.sleep(self.stall)  # blocks the event loop mid-tick

    def event(self, event: dict[str, Any]) -> None:
        self.events.append(event)

    def goal_statuses(self, goal_id: int) -> list[str]:
        return [e["status"] for e in self.events if e["kind"] == "goal" and e["id"] == goal_id]


Script = Callable[[ControlLoop, Sink, FaultyBackend], Awaitable[None]]


def run_loop(script: Script) -> tuple[ControlLoop, Sink, FaultyBackend]:
    loop, sink, backend = run_mock_loop(script, backend=FaultyBackend(ROBOT.home), sink=Sink())
    return loop, sink, backend


async def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.01)


def assert_limits(states: list[StateSample]) -> None:
    """Position, velocity and acceleration limits at every tick; no velocity jump."""
    q = np.array([s.q_cmd for s in states])
    dq = np.array([s.dq_cmd for s in states])
    ddq = np.array([s.ddq_cmd for s in states])
    t = np.array([s.t for s in states])
    assert np.all(q >= LOWER - 1e-9) and np.all(q <= UPPER + 1e-9)
    assert np.all(np.abs(dq) <= np.array(ROBOT.max_velocity) * (1 + 1e-6))
    assert np.all(np.abs(ddq) <= np.array(ROBOT.max_acceleration) * (1 + 1e-6))
    dv = np.abs(np.diff(dq, axis=0))
    assert np.all(dv <= np.array(ROBOT.max_acceleration) * np.diff(t)[:, None] * (1 + 1e-6)
                  + 1e-9)


def assert_safe_fault(sink: Sink, backend: FaultyBackend, goal: int, text: str) -> None:
    """The documented fault state: goal aborted, fault event, held at rest, backend stopped."""
    assert sink.goal_statuses(goal)[-1] == "aborted"
    faults = [e for e in sink.events if e["kind"] == "fault"]
    assert len(faults) == 1 and text in faults[0]["fault"], faults
    in_fault = [s for s in sink.states if s.mode is Mode.FAULT]
    assert in_fault and all(np.all(s.dq_cmd == 0) for s in in_fault)
    assert all(np.array_equal(s.q_cmd, in_fault[0].q_cmd) for s in in_fault)  # held in place
    assert backend.stops >= 1


@pytest.mark.parametrize("error", [
    BackendError("servo 4 did not answer"),
    RuntimeError("driver bug: list index out of range"),
    OSError(5, "Input/output error"),
    ValueError("cannot convert float NaN to integer"),
], ids=lambda e: type(e).__name__)
def test_a_read_that_raises_faults_safely_and_recovers(error: Exception) -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        goal = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.3)  # mid-motion, at speed
        backend.read_error = error
        await wait_for(lambda: loop.mode is Mode.FAULT, 1.0, "the fault")
        writes = backend.writes
        await asyncio.sleep(0.3)
        assert backend.writes == writes  # nothing is commanded while reads fail
        with pytest.raises(RequestError):
            loop.submit(JointGoal(ROBOT.home))  # motion refused in fault
        assert_safe_fault(sink, backend, goal, str(error))
        backend.read_error = None
        await wait_for(lambda: loop.mode is Mode.IDLE, 3.0, "recovery")
        assert loop.faults == ()

    _, sink, backend = run_loop(script)
    assert_limits([s for s in sink.states if s.mode is not Mode.FAULT])
    recovered = next(s for s in sink.states
                     if s.mode is Mode.IDLE and s.t > sink.events[-1]["t"] - 1e-9)
    assert np.all(recovered.dq_cmd == 0)
    np.testing.assert_allclose(recovered.q_cmd, backend._q, atol=1e-12)  # from where it is


@pytest.mark.parametrize("error", [BackendError("bus overload"), OSError(32, "Broken pipe"),
                                   TypeError("bad argument")], ids=lambda e: type(e).__name__)
def test_a_write_that_raises_faults_safely_and_recovers(error: Exception) -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        goal = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.3)
        backend.write_error = error
        await wait_for(lambda: loop.mode is Mode.FAULT, 1.0, "the fault")
        await asyncio.sleep(1.2)  # recovery attempts keep failing: the fault stays
        assert loop.mode is Mode.FAULT
        assert_safe_fault(sink, backend, goal, str(error))
        backend.write_error = None
        await wait_for(lambda: loop.mode is Mode.IDLE, 3.0, "recovery")

    _, sink, _ = run_loop(script)
    kinds = [e["kind"] for e in sink.events]
    assert kinds.count("fault") == 1 and kinds.count("fault_cleared") == 1  # no flapping


def test_a_backend_whose_stop_raises_still_shuts_down_cleanly() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.2)
        backend.stop_error = RuntimeError("stop failed too")
        backend.read_error = BackendError("port vanished")
        await wait_for(lambda: loop.mode is Mode.FAULT, 1.0, "the fault")

    _, _, backend = run_loop(script)  # run() must return normally
    assert backend.closed


def test_a_backend_stop_raising_while_faulting_does_not_crash_the_loop() -> None:
    """backend.stop raising while entering the fault is logged; the loop keeps ticking."""
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        goal = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.2)
        backend.stop_error = RuntimeError("stop failed too")
        backend.read_error = BackendError("port vanished")
        await wait_for(lambda: loop.mode is Mode.FAULT, 1.0, "the fault")
        ticks = loop.stats.ticks
        await asyncio.sleep(0.2)
        assert loop.stats.ticks > ticks + 50  # still ticking
        assert sink.goal_statuses(goal)[-1] == "aborted"
        backend.read_error = None
        await wait_for(lambda: loop.mode is Mode.IDLE, 3.0, "recovery")

    run_loop(script)


PLANNER = TrajectoryPlanner(KinematicLimits.of(ROBOT))


def _assert_follows_the_wall_clock(sink: Sink, loop: ControlLoop, missed_at_least: int) -> None:
    start = next(e for e in sink.events if e.get("status") == "active")["t"]
    expected = PLANNER.to_position(Setpoint.at_rest(ROBOT.home), np.array(TARGET), start)
    assert loop.stats.missed >= missed_at_least
    during = [s for s in sink.states if start <= s.t <= expected.end]
    for sample in during:  # every setpoint is the plan at its grid time: no lag, no jump
        np.testing.assert_allclose(sample.q_cmd, expected.sample(sample.t).q, atol=1e-9)
    gaps = np.diff([s.t for s in during])
    assert gaps.max() >= 0.09  # the stall is in the motion, seen as one long step
    assert_limits(sink.states)
    done = [e for e in sink.events if e["kind"] == "goal"]
    assert done[-1]["status"] == "succeeded", done


def test_a_tick_stalled_100_ms_mid_motion_keeps_to_the_wall_clock() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        loop.submit(JointGoal(TARGET))
        sink.stall_at = len(sink.states) + 150  # at speed
        await wait_for(lambda: loop.mode is Mode.IDLE and len(sink.states) > 400, 10.0,
                       "the goal to end")

    loop, sink, _ = run_loop(script)
    _assert_follows_the_wall_clock(sink, loop, missed_at_least=45)  # 100 ms = 50 ticks


def test_a_backend_read_blocking_100_ms_mid_motion_keeps_to_the_wall_clock() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: FaultyBackend) -> None:
        loop.submit(JointGoal(TARGET, speed=0.5))
        await asyncio.sleep(0.4)
        backend.read_stall = 0.1
        await wait_for(lambda: loop.mode is Mode.IDLE and len(sink.states) > 400, 10.0,
                       "the goal to end")

    loop, sink, _ = run_loop(script)
    start = next(e for e in sink.events if e.get("status") == "active")["t"]
    expected = PLANNER.to_position(Setpoint.at_rest(ROBOT.home), np.array(TARGET), start,
                                   speed=0.5)
    assert loop.stats.missed >= 45
    for sample in [s for s in sink.states if start <= s.t <= expected.end]:
        np.testing.assert_allclose(sample.q_cmd, expected.sample(sample.t).q, atol=1e-9)
    assert_limits(sink.states)
    assert [e["status"] for e in sink.events if e["kind"] == "goal"][-1] == "succeeded"


# -- real processes: clients killed, the router killed -----------------------------------

def assert_wire_limits(states: list[ArmState]) -> None:
    assert len(states) > 20
    dq = np.array([s.dq_cmd for s in states])
    ddq = np.array([s.raw["ddq_cmd"] for s in states])
    q = np.array([s.q_cmd for s in states])
    assert np.all(q >= LOWER - 1e-9) and np.all(q <= UPPER + 1e-9)
    assert np.all(np.abs(dq) <= np.array(ROBOT.max_velocity) * (1 + 1e-6))
    assert np.all(np.abs(ddq) <= np.array(ROBOT.max_acceleration) * (1 + 1e-6))
    for before, after in itertools.pairwise(states):
        dt = after.t - before.t
        assert dt > 0
        dv = np.abs(after.dq_cmd - before.dq_cmd)
        assert np.all(dv <= np.array(ROBOT.max_acceleration) * dt * (1 + 1e-6) + 1e-9)


def wait_until_rest(arm: Arm, timeout: float) -> ArmState:
    deadline = time.monotonic() + timeout
    while True:
        state = arm.state()
        if state.mode in ("idle", "holding") and np.all(state.dq_cmd == 0):
            return state
        assert time.monotonic() < deadline, f"not at rest after {timeout} s: {state.mode}"


def spawn(script: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", script], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def read_line(process: subprocess.Popen[str], timeout: float = 30.0) -> str:
    """The child's next line of output, or fail with its stderr."""
    assert process.stdout is not None
    result: list[str] = []
    reader = threading.Thread(target=lambda: result.append(process.stdout.readline()),  # type: ignore[union-attr]
                              daemon=True)
    reader.start()
    reader.join(timeout)
    if not result or not result[0]:
        process.kill()
        raise AssertionError(f"no output from the child: {process.communicate()[1][-2000:]}")
    return result[0].strip()


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    d = start_daemon("--backend", "sim")
    yield d
    d.stop()


@pytest.fixture
def arm(daemon: Daemon) -> Iterator[Arm]:
    with daemon.arm() as client:
        client.stop()
        client.home(timeout=20)
        yield client


def test_a_client_killed_mid_twist_stream_is_stopped_by_the_watchdog(
        daemon: Daemon, arm: Arm) -> None:
    recorder = Recorder(arm)
    client = spawn(
        "from armd.client import Arm\n"
        f"arm = Arm('desk6', {daemon.endpoint!r})\n"
        "stream = arm.stream(timeout=0.25)\n"
        "for k in stream.ticks(50.0):\n"
        "    stream.twist([0.0, 0.08, 0.0], [0.0, 0.0, 0.3], frame='base')\n"
        "    if k == 10: print('streaming', flush=True)\n")
    try:
        assert read_line(client) == "streaming"
        time.sleep(0.3)
        moving = arm.state()
        assert moving.mode == "streaming" and np.abs(moving.dq_cmd).max() > 0.05
        client.send_signal(signal.SIGKILL)  # no goodbye, no stop
        client.wait()
        at_rest = wait_until_rest(arm, 5.0)
    finally:
        client.kill()
        client.communicate()
        recorder.close()
    states, events = recorder.snapshot()
    ended = [e for e in events if e["kind"] == "stream" and e["status"] == "ended"]
    assert ended and ended[-1]["reason"].startswith("watchdog"), ended
    assert at_rest.raw["stream"]["type"] == "twist"
    assert at_rest.mode == "idle" and np.all(at_rest.dq_cmd == 0)
    assert_wire_limits(states)  # a jerk-limited stop, not a freeze


FAR = [0.6, 0.9, -1.1, 1.3, 1.0, 0.4]


def test_a_client_killed_while_waiting_on_a_goal_leaves_the_goal_running(
        daemon: Daemon, arm: Arm) -> None:
    """Goals are not owned by clients (yet): the motion goes on and succeeds."""
    recorder = Recorder(arm)
    client = spawn(
        "from armd.client import Arm\n"
        f"arm = Arm('desk6', {daemon.endpoint!r})\n"
        f"goal = arm.move_joints({FAR!r}, speed=0.3, wait=False)\n"
        "print(goal.id, flush=True)\n"
        "goal.wait(timeout=60)\n"
        "print('finished', flush=True)\n")
    try:
        goal_id = int(read_line(client))
        time.sleep(0.3)
        client.send_signal(signal.SIGKILL)
        client.wait()
        assert arm.state().mode == "moving"
        deadline = time.monotonic() + 30
        while True:
            _, events = recorder.snapshot()
            statuses = [e["status"] for e in events if e["kind"] == "goal" and e["id"] == goal_id]
            if statuses and statuses[-1] in ("succeeded", "aborted", "canceled", "preempted"):
                break
            assert time.monotonic() < deadline, statuses
            time.sleep(0.05)
    finally:
        client.kill()
        client.communicate()
        recorder.close()
    assert statuses[-1] == "succeeded", statuses
    np.testing.assert_allclose(arm.state().q, FAR, atol=ROBOT.goal_tolerance)
    assert_wire_limits(recorder.snapshot()[0])


# -- the zenoh router between the daemon and its client vanishes ---------------------------

ROUTER = (
    "import sys, time, zenoh\n"
    "c = zenoh.Config()\n"
    "c.insert_json5('mode', '\"router\"')\n"
    "c.insert_json5('scouting/multicast/enabled', 'false')\n"
    "c.insert_json5('scouting/gossip/enabled', 'false')\n"
    "c.insert_json5('listen/endpoints', '[\"' + sys.argv[1] + '\"]')\n"
    "s = zenoh.open(c)\n"
    "print('ready', flush=True)\n"
    "while True: time.sleep(1)\n"
)


def start_router(endpoint: str) -> subprocess.Popen[str]:
    router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], cwd=REPO, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert read_line(router) == "ready"
    return router


#: A client-mode session: everything goes through the router.  (In the default peer
#: mode a client connected to the router does not reach a peer daemon behind it: the
#: router does not broker between peers.)
CLIENT_MODE = ('{ mode: "client", scouting: { multicast: { enabled: false }, '
               'gossip: { enabled: false } } }')


def answers(arm: Arm, timeout: float) -> bool:
    """True once the daemon answers this client's info query."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            arm._query(arm.keys.info, None, timeout=1.0)
            return True
        except (ArmdTimeout, RequestError):
            time.sleep(0.1)
    return False


def test_the_router_vanishing_mid_stream_stops_the_arm_and_service_resumes(
        tmp_path: Path) -> None:
    config = tmp_path / "client.json5"
    config.write_text(CLIENT_MODE)
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(router_endpoint)
    daemon = start_daemon("--backend", "mock", "--connect", router_endpoint)
    client: Arm | None = None
    observer: Arm | None = None
    try:
        client = Arm(daemon.name, router_endpoint, zenoh_config=config, timeout=5.0)
        observer = daemon.arm()  # straight to the daemon: sees it while the router is gone
        recorder = Recorder(observer)
        stream = client.stream(timeout=0.3, stop_on_exit=False)
        stop_sending = threading.Event()

        def send() -> None:
            for _ in stream.ticks(50.0):
                if stop_sending.is_set():
                    return
                with contextlib.suppress(Exception):  # zenoh may refuse while disconnected
                    stream.velocities([0.5, -0.3, 0.4, 0.0, 0.0, 0.0])

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        deadline = time.monotonic() + 5
        while observer.state().mode != "streaming":
            assert time.monotonic() < deadline, "the stream never reached the daemon"
        time.sleep(0.2)
        router.kill()  # the network between them is gone; the client keeps sending
        router.communicate()
        killed = time.monotonic()
        at_rest = wait_until_rest(observer, 5.0)
        assert time.monotonic() - killed < 3.0
        assert at_rest.raw["stream"]["reason"].startswith("watchdog"), at_rest.raw["stream"]
        stop_sending.set()
        sender.join(2)
        assert_wire_limits(recorder.snapshot()[0])
        recorder.close()

        router = start_router(router_endpoint)  # same endpoint: both sides reconnect
        assert answers(client, 20.0), "the old client never got an answer again"
        with Arm(daemon.name, router_endpoint, zenoh_config=config, timeout=10.0) as fresh:
            goal = fresh.move_joints(ROBOT.home, speed=1.0)
            assert goal.status == "succeeded"
    finally:
        for c in (client, observer):
            if c is not None:
                with contextlib.suppress(Exception):
                    c.close()
        router.kill()
        router.communicate()
        code, err = daemon.stop()
    assert code == 0, err[-2000:]


def test_nothing_answers_while_the_router_is_down(tmp_path: Path) -> None:
    """A client behind a dead router gets a clear time-out, not a hang."""
    config = tmp_path / "client.json5"
    config.write_text(CLIENT_MODE)
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(router_endpoint)
    daemon = start_daemon("--backend", "mock", "--connect", router_endpoint)
    try:
        with Arm(daemon.name, router_endpoint, zenoh_config=config, timeout=5.0) as client:
            router.kill()
            router.communicate()
            started = time.monotonic()
            with pytest.raises((ArmdTimeout, RequestError, NotConnected)):
                client.move_joints(TARGET, wait=False)
            assert time.monotonic() - started < 10.0
    finally:
        router.kill()
        router.communicate()
        daemon.stop()
