"""Leader-follower teleoperation: an emulated leader bus, a simulated follower daemon.

The leader is a :class:`~armd.bus.emulator.VirtualBus` of six STS3215 servos
(the SO-101's ids 1..6) on a pty, torque off, posed by hand with ``push``; the
follower is a real simulated ``so101`` daemon; the tool runs as a subprocess
through the ``armd-teleop`` dispatch, with the leader's nominal calibration.
For the end-to-end lag a thread of the test moves the leader's shafts along a
known sine (:class:`LeaderMotion`), as a hand would.
"""

from __future__ import annotations

import asyncio
import math
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from armd.api.keys import Keys
from armd.backends.serial import nominal_calibration
from armd.bench.tracking_metrics import hold, lag_by_xcorr
from armd.bus.emulator import VirtualBus
from armd.client import Arm, ArmState
from armd.errors import BusError, ConfigError
from armd.robot import load_robot
from armd.teleop.leader import (
    JointMap,
    LeaderArm,
    LeaderFollower,
    LeaderOptions,
    options_from,
    parser,
)
from tests.conftest import (
    REPO,
    Daemon,
    Recorder,
    assert_within_limits,
    plain_session,
    start_daemon,
)

ROBOT = load_robot("so101")
HOME = np.array(ROBOT.home)
IDS = ROBOT.bus.ids if ROBOT.bus is not None else ()
TURN = 4096
#: How close the follower's command must come to the leader's pose [rad].
TOLERANCE = 0.02
DISPATCH = "import sys; from armd.teleop import main; sys.exit(main(sys.argv[1:]))"


def ticks_of(q: np.ndarray) -> dict[int, int]:
    """Leader servo positions [ticks] of joint angles [rad], nominal calibration."""
    return {i: round(TURN / 2 + x * TURN / (2 * math.pi)) for i, x in zip(IDS, q, strict=True)}


def leader_q(bus: VirtualBus) -> np.ndarray:
    """The leader's joint angles [rad], nominal calibration."""
    return np.array([(bus.position(i) - TURN / 2) * 2 * math.pi / TURN for i in IDS])


def wait_for(what: str, check: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def follower() -> Iterator[Daemon]:
    daemon = start_daemon("--robot", "so101", name="so101")
    yield daemon
    daemon.stop()


@pytest.fixture
def arm(follower: Daemon) -> Iterator[Arm]:
    """A client of the follower, the follower at home and at rest."""
    with follower.arm() as client:
        client.move_joints(HOME, timeout=20)
        yield client


class Tool:
    """``armd-teleop leader`` in a subprocess."""

    def __init__(self, port: str, endpoint: str, *extra: str) -> None:
        command = [sys.executable, "-c", DISPATCH, "leader", "--port", port,
                   "--leader-calibration", "nominal", "--connect", endpoint, "--arm", "so101",
                   *extra]
        self.process = subprocess.Popen(command, cwd=REPO, text=True, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE)

    def finish(self, sig: int | None = None, timeout: float = 15.0) -> tuple[int, str, str]:
        """Signal it (None: let it end) and return (exit code, stdout, stderr)."""
        if sig is not None and self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            out, err = self.process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            out, err = self.process.communicate()
            raise
        return self.process.returncode, out, err


@pytest.fixture
def tools() -> Iterator[list[Tool]]:
    """Tools started by a test; any still running at its end are killed."""
    started: list[Tool] = []
    yield started
    for tool in started:
        if tool.process.poll() is None:
            tool.process.kill()
            tool.process.communicate()


def start(tools: list[Tool], bus: VirtualBus, follower: Daemon, *extra: str) -> Tool:
    tool = Tool(bus.port, follower.endpoint, *extra)
    tools.append(tool)
    return tool


def wait_streaming(arm: Arm, tool: Tool, timeout: float = 20.0) -> ArmState:
    """The first follower state in streaming mode (the tool must not have ended)."""
    deadline = time.monotonic() + timeout
    while True:
        state = arm.state()
        if state.mode == "streaming":
            return state
        if tool.process.poll() is not None:
            pytest.fail(f"the tool ended early: {tool.finish()}")
        assert time.monotonic() < deadline, f"the follower never streamed: {state.mode}"


def test_the_follower_tracks_the_leader_at_150_hz(arm: Arm, follower: Daemon,
                                                  tools: list[Tool]) -> None:
    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        tool = start(tools, bus, follower)
        wait_streaming(arm, tool)
        assert all(bus.read_register(i, "torque_enable") == 0 for i in IDS)
        first = arm.state()
        for _ in range(20):  # a hand moving three joints over ~1 s
            bus.push(1, 12)
            bus.push(3, -10)
            bus.push(6, 15)
            time.sleep(0.05)
        target = leader_q(bus)
        assert np.max(np.abs(target - HOME)) > 0.3
        wait_for("the follower to reach the leader",
                 lambda: bool(np.max(np.abs(arm.state().q_cmd - target)) < TOLERANCE))
        time.sleep(0.5)
        last = arm.state()
        code, out, err = tool.finish(signal.SIGTERM)
    assert code == 0, err
    elapsed = last.t - first.t
    sent = (last.raw["stream"]["seq"] - first.raw["stream"]["seq"]) / elapsed
    received = (last.raw["stream"]["received"] - first.raw["stream"]["received"]) / elapsed
    assert first.raw["stream"]["session"] == last.raw["stream"]["session"]
    assert sent >= 100, (sent, received)  # 150 Hz, on a shared machine
    assert received >= 90, (sent, received)  # the daemon keeps one message a tick
    assert "torque off" in out and "Hz" in out


class LeaderMotion(threading.Thread):
    """Moves the emulated leader's shafts along ``HOME + amplitude sin(2 pi f t)``.

    Every ``step`` seconds each servo is pushed to the tick of the sine at that
    instant (torque off: it stays there); what was set and when is recorded, so
    the leader's actual (staircase) motion is known.

    Args:
        bus: the emulated leader bus.
        amplitude: per joint [rad].
        frequency: [Hz].
        step: time between updates [s].
    """

    def __init__(self, bus: VirtualBus, amplitude: np.ndarray, frequency: float,
                 step: float = 0.002) -> None:
        super().__init__(daemon=True)
        self.bus, self.amplitude, self.frequency, self.step = bus, amplitude, frequency, step
        self.times: list[float] = []  # when each pose was set [s, time.monotonic()]
        self.poses: list[np.ndarray] = []  # the pose set [rad]
        self.done = threading.Event()

    def run(self) -> None:
        start = time.monotonic()
        while not self.done.is_set():
            now = time.monotonic()
            q = HOME + self.amplitude * math.sin(2 * math.pi * self.frequency * (now - start))
            for servo_id, ticks in ticks_of(q).items():
                self.bus.push(servo_id, ticks - self.bus.position(servo_id))
            self.times.append(0.5 * (now + time.monotonic()))
            self.poses.append(leader_q(self.bus))
            self.done.wait(self.step)


def end_to_end(motion: LeaderMotion, states: list[ArmState], offset: float,
               joints: np.ndarray, grid_step: float = 0.002) -> tuple[float, float, float]:
    """The follower's ``q_cmd`` against the leader's motion, on a common grid.

    Args:
        motion: the leader's recorded motion.
        states: the follower's states while it streamed.
        offset: the daemon's clock minus this process's ``time.monotonic()`` [s].
        joints: indices of the joints that moved.
        grid_step: the grid [s].

    Returns:
        The lag [s] by cross-correlation, and the p50 and p99 of the error with
        that lag removed (largest joint) [rad].
    """
    t_cmd = np.array([s.t for s in states]) - offset
    q_cmd = np.array([s.q_cmd for s in states])[:, joints]
    times, poses = np.array(motion.times), np.array(motion.poses)[:, joints]
    grid = np.arange(max(t_cmd[0], times[0]), min(t_cmd[-1], times[-1]), grid_step)
    commanded = np.column_stack([np.interp(grid, t_cmd, q) for q in q_cmd.T])
    lag = lag_by_xcorr(commanded, hold(times, poses, grid), grid_step, max_lag=0.3)
    error = np.abs(commanded - hold(times, poses, grid - lag)).max(axis=1)
    return lag, float(np.percentile(error, 50)), float(np.percentile(error, 99))


def status_rates(out: str) -> list[float]:
    """The rates [Hz] of the tool's status lines (not its summary)."""
    return [float(m.group(1)) for m in re.finditer(r"^\s*([\d.]+) Hz .*$", out, re.MULTILINE)
            if "sent in all" not in m.group(0)]


class StreamSpy:
    """The follower's stream messages, as a zenoh client of its daemon sees them.

    Attributes:
        messages: the decoded messages with their arrival [s, the daemon's clock].
    """

    def __init__(self, follower: Daemon, offset: float) -> None:
        self.offset = offset
        self.messages: list[tuple[float, dict[str, Any]]] = []
        self._session = plain_session(follower.endpoint, mode="client")
        self._sub = self._session.declare_subscriber(Keys(follower.name).stream, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic() + self.offset
        self.messages.append((arrival, msgpack.unpackb(sample.payload.to_bytes())))

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


@dataclass
class Followed:
    """What following a sine on the leader measured.

    Attributes:
        lag: the follower's ``q_cmd`` behind the leader's motion [s].
        error: p50 and p99 of ``|q_cmd - leader|`` with the lag removed [rad].
        received: stream messages the follower received per second [Hz].
        rates: the rates of the tool's status lines [Hz].
        dropped: targets the follower dropped.
        states: the follower's states while it streamed.
        messages: the stream messages and their arrival [s, daemon clock].
        out: the tool's output.
    """

    lag: float
    error: tuple[float, float]
    received: float
    rates: list[float]
    dropped: int
    states: list[ArmState]
    messages: list[tuple[float, dict[str, Any]]]
    out: str

    def __str__(self) -> str:
        return (f"leader -> follower q_cmd lag {self.lag * 1e3:.1f} ms, error p50/p99 "
                f"{self.error[0] * 1e3:.1f}/{self.error[1] * 1e3:.1f} mrad; "
                f"{self.received:.1f} Hz received by the follower, status lines median "
                f"{statistics.median(self.rates):.1f} Hz (min {min(self.rates):.1f}); "
                f"dropped targets {self.dropped}")


class SenderStalled(Exception):
    """The daemon's watchdog ended the stream: the host paused the sending tool."""


def follow_a_sine_again_if_stalled(arm: Arm, follower: Daemon, tools: list[Tool],
                                   *extra: str) -> Followed:
    """:func:`follow_a_sine`, run again (twice at most) when the host stalled the sender."""
    for _ in range(2):
        try:
            return follow_a_sine(arm, follower, tools, *extra)
        except SenderStalled as stalled:
            print(f"\ntried again: {stalled}")
            arm.home(timeout=20)
    return follow_a_sine(arm, follower, tools, *extra)


def follow_a_sine(arm: Arm, follower: Daemon, tools: list[Tool], *extra: str,
                  seconds: float = 4.0, frequency: float = 0.5) -> Followed:
    """Run the tool while the leader's shafts move along a sine; measure the follower."""
    # the wrist opens as the elbow folds: the upper arm and the wrist stay 27 mm or more
    # apart (12.9 mm at 1.5 times the swing); with the wrist folding too they came within
    # 23 mm at the peak, where a stop at full limits would end inside the collision
    # guard's 12 mm, and the guard held the stream in one run of five
    amplitude = np.array([0.3, -0.25, 0.3, -0.2, 0.3, 0.0])
    assert np.all(HOME + np.abs(amplitude) < ROBOT.upper)
    assert np.all(HOME - np.abs(amplitude) > ROBOT.lower)
    offset = arm.clock_offset()
    spy = StreamSpy(follower, offset)
    try:
        with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
            tool = start(tools, bus, follower, *extra)
            wait_streaming(arm, tool)
            recorder = Recorder(arm)
            motion = LeaderMotion(bus, amplitude, frequency)
            motion.start()
            try:
                time.sleep(seconds)
            finally:
                motion.done.set()
                motion.join()
                recorder.close()
            code, out, err = tool.finish(signal.SIGTERM)
    finally:
        spy.close()
    assert code == 0, err
    states = recorder.states
    if not all(s.mode == "streaming" for s in states):
        reasons = {str(s.raw["stream"].get("reason", "")) for s in states if s.raw.get("stream")}
        if any(r.startswith("watchdog") for r in reasons):  # the sender stalled, not armd
            raise SenderStalled(f"the stream paused: {sorted(reasons)}")
        raise AssertionError(f"{ {s.mode for s in states} }: {sorted(reasons)}")
    settled = [s for s in states if s.t - offset > motion.times[0] + 0.5]  # past the start
    lag, p50, p99 = end_to_end(motion, settled, offset, np.flatnonzero(amplitude))
    first, last = states[0].raw["stream"], states[-1].raw["stream"]
    received = (last["received"] - first["received"]) / (states[-1].t - states[0].t)
    return Followed(lag, (p50, p99), received, status_rates(out),
                    int(last.get("dropped_targets", 0)), states, spy.messages, out)


@pytest.mark.parametrize(("extra", "lag_range"), [
    # The daemon's automatic buffer: it is being worked on (issue 11) and sizes itself
    # from the targets' period, lateness and noise (the leader's 1-tick encoder steps),
    # up to a cap (0.25 s now); the lag measured here moved between about 0 and 100 ms
    # as it changed, and grows on a loaded machine: bounds wide.
    ((), (0.0, 0.3)),
    # A 50 ms buffer: the lag is the buffer (49-52 ms measured).
    (("--delay", "0.05", "--max-step", "0.5"), (0.03, 0.15)),
], ids=["daemon-delay", "delay-50ms"])
def test_the_follower_follows_a_moving_leader_at_150_hz_with_its_lag_measured(
        arm: Arm, follower: Daemon, tools: list[Tool], extra: tuple[str, ...],
        lag_range: tuple[float, float]) -> None:
    """Leader read -> follower ``q_cmd``: lag, error, rates; every tick within the limits.

    ``pytest -s -k lag_measured tests/test_leader.py`` prints the measurements.
    """
    followed = follow_a_sine_again_if_stalled(arm, follower, tools, *extra)
    print(f"\n{' '.join(extra) or 'defaults'}: {followed}")
    assert "150 Hz (follow track, stamped" in followed.out, followed.out
    states = followed.states  # what the recorder got: all of it while streaming
    assert states[-1].t - states[0].t > 0.9 * 4.0 and len(states) > 0.5 * 4.0 * ROBOT.rate
    assert_within_limits(states, ROBOT)
    assert lag_range[0] < followed.lag < lag_range[1]
    assert followed.error[0] < 0.1  # not following at all: about 0.2 rad
    assert statistics.median(followed.rates) > 100  # the tool's cycle keeps up
    # The daemon's inbox keeps only the newest message of a stream per tick: a late
    # tick loses targets (a few % idle, up to ~15 % measured on a loaded machine).
    assert followed.received > 90
    joints = [m for _, m in followed.messages if m.get("type") == "joint"]
    assert joints and all(m["follow"] == "track" for m in joints)
    options = dict(zip(extra[::2], extra[1::2], strict=True))
    assert all(m.get("delay") == _float(options.get("--delay")) for m in joints)
    assert all(m.get("max_step") == _float(options.get("--max-step")) for m in joints)
    stamps = np.array([m["stamp"] for m in joints])
    assert np.all(np.diff(stamps) > 0)
    assert 1 / 200 < float(np.median(np.diff(stamps))) < 1 / 100  # read every 6.7 ms
    transit = np.array([arrival - m["stamp"] for arrival, m in followed.messages
                        if m.get("type") == "joint"])
    assert 0 < float(np.median(transit)) < 0.02  # stamped when read, just before sent


def _float(text: str | None) -> float | None:
    return None if text is None else float(text)


def test_a_far_follower_is_first_brought_to_the_leader_by_a_goal(
        arm: Arm, follower: Daemon, tools: list[Tool]) -> None:
    pose = np.array([0.6, 0.2, 0.3, -0.4, 0.5, 0.8])  # 1.2 rad from home at most
    recorder = Recorder(arm)
    try:
        with VirtualBus(IDS, initial_ticks=ticks_of(pose)) as bus:
            tool = start(tools, bus, follower)
            streaming = wait_streaming(arm, tool)
            time.sleep(0.3)
            code, out, err = tool.finish(signal.SIGTERM)
    finally:
        recorder.close()
    assert code == 0, err
    assert "moving it there first" in out
    goals = [e for e in recorder.events if e["kind"] == "goal" and e["type"] == "joint"]
    assert goals and goals[-1]["status"] == "succeeded", recorder.events
    assert np.max(np.abs(streaming.q_cmd - pose)) < 0.1  # no big step when streaming starts
    limits = np.array([j.velocity for j in ROBOT.joints])
    moving = [s for s in recorder.states if s.mode == "moving"]
    assert moving, "the follower never moved by a goal"
    for state in recorder.states:
        assert np.all(np.abs(state.dq_cmd) <= limits * (1 + 1e-6)), state.dq_cmd
    fastest = max(float(np.max(np.abs(s.dq_cmd) / limits)) for s in moving)
    assert fastest <= 0.3 + 1e-3  # the approach runs at reduced speed


def test_sigterm_stops_the_follower_and_exits_0(arm: Arm, follower: Daemon,
                                                tools: list[Tool]) -> None:
    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        tool = start(tools, bus, follower)
        wait_streaming(arm, tool)
        code, out, err = tool.finish(signal.SIGTERM)
        assert code == 0, err
        assert "the follower was told to stop" in out
        wait_for("the follower to stop", lambda: arm.state().mode == "idle", timeout=5)
        assert "stop" in arm.state().raw["stream"]["reason"]


def test_a_killed_tool_leaves_the_follower_to_its_watchdog(arm: Arm, follower: Daemon,
                                                           tools: list[Tool]) -> None:
    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        tool = start(tools, bus, follower, "--timeout", "0.3")
        wait_streaming(arm, tool)
        tool.finish(signal.SIGKILL)
        wait_for("the watchdog", lambda: arm.state().mode == "idle", timeout=5)
        assert "watchdog" in arm.state().raw["stream"]["reason"]


def test_a_missing_leader_servo_is_named_and_the_tool_fails(arm: Arm, follower: Daemon,
                                                            tools: list[Tool]) -> None:
    with VirtualBus(IDS) as bus:
        bus.remove(3)
        code, out, err = start(tools, bus, follower).finish()
    assert code == 1
    assert "servo 3 (elbow_flex) did not answer" in err, err
    assert "torque off" not in out  # it stopped before touching anything
    assert arm.state().mode in ("idle", "holding")


def test_a_leader_lost_while_streaming_stops_the_follower(arm: Arm, follower: Daemon,
                                                          tools: list[Tool]) -> None:
    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        tool = start(tools, bus, follower)
        wait_streaming(arm, tool)
        bus.remove(2)
        code, out, err = tool.finish()
        assert code == 1
        assert "could not be read" in err and "2 (shoulder_lift)" in err, err
        assert "leader read errors" in out
        wait_for("the follower to stop", lambda: arm.state().mode == "idle", timeout=5)


def test_the_joint_map_clamps_into_the_follower_limits_and_scales_the_gripper() -> None:
    info = {"arm": "so101", "gripper": {"joint": "gripper"},
            "joints": [{"name": n, "position": [lo, hi]}
                       for n, lo, hi in zip(ROBOT.joint_names, ROBOT.lower, ROBOT.upper,
                                            strict=True)]}
    joints = JointMap.build(ROBOT.joint_names, info, HOME, gripper_scale=2.0)
    q = joints(np.array([3.0, -3.0, 0.5, 0.0, 0.1, 0.4]))
    assert q.tolist() == pytest.approx([ROBOT.upper[0], ROBOT.lower[1], 0.5, 0.0, 0.1, 0.8])
    fewer = JointMap.build(ROBOT.joint_names[:5], info, HOME)  # a leader with no gripper
    assert fewer(np.zeros(5))[5] == HOME[5] and fewer.unmapped == [5]
    with pytest.raises(ConfigError, match="no name in common"):
        JointMap.build(["a", "b"], info, HOME)
    with pytest.raises(ConfigError, match="speed"):
        LeaderOptions(port="/dev/null", speed=1.5)


def test_the_stream_options_default_to_150_hz_tracked_and_are_checked() -> None:
    options = options_from(parser().parse_args(["--port", "/dev/null"]))
    assert (options.rate, options.follow, options.delay, options.max_step) == (
        150.0, "track", None, None)
    options = options_from(parser().parse_args(
        ["--port", "/dev/null", "--follow", "rest", "--delay", "0.05", "--max-step", "0.3"]))
    assert (options.follow, options.delay, options.max_step) == ("rest", 0.05, 0.3)
    for bad, text in ((["--delay", "0.6"], "delay = 0.6 s is outside"),
                      (["--max-step", "0"], "max_step = 0 rad must be > 0"),
                      (["--rate", "0"], "rate = 0 is outside")):
        with pytest.raises(ConfigError, match=text):
            options_from(parser().parse_args(["--port", "/dev/null", *bad]))


def test_a_servo_missing_from_a_sync_read_is_asked_once_more() -> None:
    async def scenario(bus: VirtualBus) -> None:
        leader = LeaderArm(ROBOT, bus.port, nominal_calibration(ROBOT))
        await leader.open()
        try:
            assert await leader.read() == pytest.approx(HOME, abs=2e-3)
            bus.drop_replies(4, count=1)  # the retry answers
            assert await leader.read() == pytest.approx(HOME, abs=2e-3)
            assert leader.retried == 1
            bus.drop_replies(4, count=2)  # the retry is lost too: this read fails
            with pytest.raises(BusError, match=r"4 \(wrist_flex\) did not answer"):
                await leader.read()
        finally:
            leader.close()

    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        bus.write_register(2, "torque_enable", 1)  # the tool switches it off
        asyncio.run(scenario(bus))
        assert bus.read_register(2, "torque_enable") == 0


def test_the_tool_runs_in_process_until_its_stop_event(arm: Arm, follower: Daemon) -> None:
    lines: list[str] = []

    async def scenario(port: str) -> None:
        stop = asyncio.Event()
        options = LeaderOptions(port=port, connect=(follower.endpoint,),
                                leader_calibration="nominal")
        tool = LeaderFollower(options, say=lines.append)
        task = asyncio.create_task(tool.run(stop))
        while not (tool.follower_state is not None and tool.follower_state.mode == "streaming"):
            assert not task.done(), lines
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.6)
        stop.set()
        await task
        assert tool.counters.sent > 0 and tool.counters.read_errors == 0

    with VirtualBus(IDS, initial_ticks=ticks_of(HOME)) as bus:
        asyncio.run(scenario(bus.port))
    assert any("Hz" in line and "follower streaming" in line for line in lines), lines
    wait_for("the follower to stop", lambda: arm.state().mode == "idle", timeout=5)
