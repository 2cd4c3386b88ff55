"""Streaming through the daemon: joint, velocity and twist streams, the watchdog, ordering."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest

from armd.client import Arm
from armd.kinematics import Kinematics
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, assert_within_limits, intake_losses, wait_for_state
from tests.conftest import Recorder as SharedRecorder

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)
HOME = np.array(ROBOT.home)


class Recorder(SharedRecorder):
    """The shared recorder, with the stream events."""

    def stream_events(self) -> list[tuple[str, str]]:
        return [(e["status"], e.get("reason", "")) for e in self.events if e["kind"] == "stream"]

    def wait_stream_event(self, status: str, reason: str, timeout: float = 3.0) -> None:
        """Wait until a stream event with this status and reason has arrived."""
        deadline = time.monotonic() + timeout
        while (status, reason) not in self.stream_events():
            assert time.monotonic() < deadline, f"no {status} {reason!r}: {self.stream_events()}"
            time.sleep(0.01)


@pytest.fixture
def recorder(arm: Arm) -> Iterator[Recorder]:
    rec = Recorder(arm)
    yield rec
    rec.close()


def test_a_30_hz_joint_stream_is_followed_smoothly_within_limits(
        arm: Arm, recorder: Recorder) -> None:
    targets = []
    lost_before = intake_losses(arm)
    # the longest watchdog timeout: on a busy VM the arm can take over 1 s to settle after
    # the last message, and a watchdog stop then would leave it short of the target
    with arm.stream(timeout=2.0) as stream:
        for k in stream.ticks(30.0):
            if k >= 45:
                break
            # shoulder and elbow together: the arm stays 38 mm or more from the floor even
            # 1 rad past the sine (a stalled start can still carry the tracker that far
            # on a loaded machine); folding them against each other came within the
            # collision guard's 12 mm, and the guard held the stream there
            target = HOME + 0.4 * math.sin(2 * math.pi * k / 45) * np.array([1, 1, -1, 1, 1, 1])
            targets.append(target)
            stream.joints(target)
        # tracked: the stream ends at 1.7 rad/s, so the arm brakes past the last target
        # (about 0.27 rad at the limits) and comes back to rest on it
        try:
            state = wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - targets[-1])))
                                   < 1e-6 and float(np.max(np.abs(s.dq_cmd))) < 1e-6, timeout=3)
        except AssertionError as error:
            last = arm.state()
            raise AssertionError(f"{error}; stream events {recorder.stream_events()}; "
                                 f"stream {last.raw['stream']}; off target "
                                 f"{last.q_cmd - targets[-1]}") from None
        assert state.mode == "streaming"
    streamed = [s for s in recorder.states if s.mode == "streaming"]
    assert streamed[-1].t - streamed[0].t > 1.4  # 45 messages at 30 Hz, then at rest
    assert_within_limits(recorder.states, ROBOT)
    assert recorder.stream_events()[0][0] == "started"
    recorder.wait_stream_event("ended", "stop requested")  # the block's exit stopped it
    # every message sent (a late sender skips ticks) followed, or replaced in ingestion by a
    # newer one and counted there (a loaded machine takes several in at once); most followed
    received = streamed[-1].raw["stream"]["received"]
    lost = intake_losses(arm) - lost_before
    sent = len(targets)
    assert received + lost >= sent and 2 * sent <= 3 * received <= 3 * sent, (sent, received,
                                                                                lost)


def test_the_watchdog_brings_the_arm_to_rest_when_the_client_dies(
        sim_daemon: Daemon, arm: Arm, recorder: Recorder) -> None:
    script = (
        "import sys, time\n"
        "from armd.client import Arm\n"
        f"arm = Arm('desk6', {sim_daemon.endpoint!r})\n"
        "stream = arm.stream(timeout=0.2)\n"
        "for k in stream.ticks(50.0):\n"
        "    stream.velocities([0.6, -0.4, 0.5, 0.0, 0.0, 0.0])\n"
        "    if k == 10: print('streaming', flush=True)\n"
    )
    client = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, text=True,
                              stdout=subprocess.PIPE)
    assert client.stdout is not None and client.stdout.readline().strip() == "streaming"
    time.sleep(0.3)  # moving at speed
    moving = arm.state()
    assert moving.mode == "streaming" and abs(moving.dq_cmd[0]) > 0.5
    client.kill()  # no goodbye: only the watchdog can stop the arm
    client.wait()
    killed_at = time.monotonic()
    while arm.state().mode != "idle":
        assert time.monotonic() - killed_at < 5.0, "the arm did not come to rest"
    at_rest = arm.state()
    assert np.all(at_rest.dq_cmd == 0.0)
    ended = [r for s, r in recorder.stream_events() if s == "ended"]
    assert ended and ended[-1].startswith("watchdog: no stream message for")
    assert at_rest.raw["stream"]["reason"].startswith("watchdog")
    assert_within_limits(recorder.states, ROBOT)  # a jerk-limited stop, not a freeze
    arm.home(timeout=20)


def put(arm: Arm, message: dict[str, Any]) -> None:
    arm.session.put(arm.keys.stream, msgpack.packb(message))


def test_stale_and_out_of_order_messages_are_ignored_and_counted(arm: Arm) -> None:
    target = (HOME + 0.1).tolist()
    base = {"session": "order-test", "type": "joint", "timeout": 1.0}
    put(arm, {**base, "seq": 5, "q": target})
    time.sleep(0.2)
    put(arm, {**base, "seq": 3, "q": HOME.tolist()})  # older: ignored
    time.sleep(0.05)
    put(arm, {**base, "seq": 5, "q": HOME.tolist()})  # repeated: ignored
    time.sleep(0.3)
    state = arm.state()
    assert state.mode == "streaming"
    assert state.raw["stream"]["received"] == 1 and state.raw["stream"]["ignored"] == 2
    np.testing.assert_allclose(state.q_cmd, target, atol=1e-6)  # still the seq-5 target
    arm.stop(wait=True)
    put(arm, {**base, "seq": 9, "q": HOME.tolist()})  # after a stop the session is over
    time.sleep(0.2)
    assert arm.state().mode == "idle"
    assert arm.state().raw["stream"]["ignored"] == 3
    arm.home(timeout=20)


def test_twist_jogging_moves_the_tool_in_the_commanded_direction(arm: Arm) -> None:
    start = arm.state().ee_p
    with arm.stream(timeout=0.2) as stream:
        for k in stream.ticks(50.0):
            if k >= 50:
                break
            stream.twist([0.0, 0.05, -0.05])  # 7 cm/s along (0, 1, -1)
        travelled = arm.state().ee_p - start
    direction = np.array([0.0, 1.0, -1.0]) / math.sqrt(2)
    assert np.linalg.norm(travelled) > 0.03
    assert travelled @ direction / np.linalg.norm(travelled) > 0.99
    arm.home(timeout=20)


def test_goals_and_streams_preempt_each_other_smoothly(arm: Arm, recorder: Recorder) -> None:
    goal = arm.move_joints(HOME + np.array([0.5, 0.3, 0.3, -0.5, -0.5, 0.5]), speed=0.3, wait=False)
    time.sleep(0.3)
    with arm.stream(timeout=1.0, stop_on_exit=False) as stream:
        stream.joints(HOME - 0.2)  # a stream preempts the goal
        time.sleep(0.3)
        assert arm.state().mode == "streaming"
        home = arm.home(wait=False)  # and a goal preempts the stream
        assert home.wait(timeout=20) == "succeeded"
    goal_events = [e for e in recorder.events if e["kind"] == "goal" and e["id"] == goal.id]
    assert goal_events[-1]["status"] == "preempted"
    assert goal_events[-1]["reason"].startswith("preempted by stream")
    recorder.wait_stream_event("ended", f"preempted by goal {home.id}")
    assert_within_limits(recorder.states, ROBOT)


@pytest.mark.parametrize(("message", "words"), [
    ({"type": "joint", "seq": 1, "q": [0.0] * 6}, "session must be a string"),
    ({"type": "spin", "session": "s", "seq": 1}, "stream type 'spin' is not one of"),
    ({"type": "velocity", "session": "s", "seq": 1, "dq": [9.0] + [0.0] * 5},
     "beyond the velocity limit of joint j1"),
    ({"type": "twist", "session": "s", "seq": 1, "v": [1.0, 0, 0], "w": [0, 0, 0]},
     "beyond the robot's Cartesian limit"),
    ({"type": "joint", "session": "s", "seq": -1, "q": [0.0] * 6}, "seq must be an integer"),
])
def test_bad_stream_messages_are_rejected_with_an_event(
        arm: Arm, recorder: Recorder, message: dict[str, Any], words: str) -> None:
    time.sleep(1.0)  # one rejection event per second at most
    put(arm, message)
    deadline = time.monotonic() + 3
    while not any(e.get("status") == "rejected" for e in recorder.events):
        assert time.monotonic() < deadline, "no rejection event"
        time.sleep(0.02)
    [event] = [e for e in recorder.events if e.get("status") == "rejected"]
    assert words in event["message"]
    assert arm.state().mode == "idle"
