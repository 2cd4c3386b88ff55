"""Leader-follower teleoperation: an emulated leader bus, a simulated follower daemon.

The leader is a :class:`~armd.bus.emulator.VirtualBus` of six STS3215 servos
(the SO-101's ids 1..6) on a pty, torque off, posed by hand with ``push``; the
follower is a real simulated ``so101`` daemon; the tool runs as a subprocess
through the ``armd-teleop`` dispatch, with the leader's nominal calibration.
"""

from __future__ import annotations

import asyncio
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from armd.backends.serial import nominal_calibration
from armd.bus.emulator import VirtualBus
from armd.client import Arm, ArmState
from armd.errors import BusError, ConfigError
from armd.robot import load_robot
from armd.teleop.leader import JointMap, LeaderArm, LeaderFollower, LeaderOptions
from tests.conftest import REPO, Daemon, Recorder, start_daemon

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


def test_the_follower_tracks_the_leader_at_100_hz(arm: Arm, follower: Daemon,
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
    assert sent >= 80, (sent, received)
    assert received >= 80, (sent, received)
    assert "torque off" in out and "Hz" in out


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
