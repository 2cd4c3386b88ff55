"""Joint streams followed as a reference (``follow: track``) and chunks, through the daemon.

The tracking mode is opt-in while its tracking quality is worked on (issue 11):
these tests hold it to what it already guarantees: every tick within the
velocity, acceleration and jerk limits, the stream's targets reached, chunks
accepted and blended, bad fields refused by name.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest

from armd.client import Arm
from armd.robot import load_robot
from tests.conftest import Recorder, assert_within_limits, wait_for_state

ROBOT = load_robot("desk6")
HOME = np.array(ROBOT.home)
SIGNS = np.array([1, -1, 1, 1, 1, 1])


@pytest.fixture
def recorder(arm: Arm) -> Iterator[Recorder]:
    rec = Recorder(arm)
    yield rec
    rec.close()


def sine(t: float) -> np.ndarray:
    return HOME + 0.3 * math.sin(2 * math.pi * 0.5 * t) * SIGNS


def test_a_tracked_joint_stream_holds_the_limits_and_reaches_its_target(
        arm: Arm, recorder: Recorder) -> None:
    with arm.stream(timeout=1.0, follow="track") as stream:
        start = time.monotonic()
        for _ in stream.ticks(30.0):
            now = time.monotonic() - start
            if now > 2.5:
                break
            stream.joints(sine(now))
        last = sine(now)
        stream.joints(last)
        state = wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - last))) < 1e-3
                               and float(np.max(np.abs(s.dq_cmd))) < 1e-3, timeout=5)
        assert state.mode == "streaming"
    states, _ = recorder.snapshot()
    assert len([s for s in states if s.mode == "streaming"]) > 1000
    assert_within_limits(states, ROBOT)


def test_overlapping_chunks_are_blended_within_the_limits(arm: Arm, recorder: Recorder) -> None:
    dt = 1 / 30
    with arm.stream(timeout=2.0, follow="track") as stream:  # the last chunk lasts 1.7 s
        start = time.monotonic()
        for k in range(6):  # a 50-row chunk every 10 rows: 40 rows of overlap each time
            t0 = k * 10 * dt
            offset = 0.02 * (k % 2)  # successive chunks disagree a little, as policies do
            rows = [sine(t0 + i * dt) + offset for i in range(50)]
            stream.chunk(rows, dt)
            time.sleep(max(0.0, start + (k + 1) * 10 * dt - time.monotonic()))
        final = rows[-1]
        state = wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - final))) < 1e-3,
                               timeout=5)
        assert state.raw["stream"]["type"] == "chunk"
    states, _ = recorder.snapshot()
    assert_within_limits(states, ROBOT)


@pytest.mark.parametrize(("fields", "text"), [
    ({"type": "joint", "q": HOME.tolist(), "follow": "fast"}, "follow 'fast' is not one of"),
    ({"type": "joint", "q": HOME.tolist(), "delay": 2.0}, "delay = 2 s is outside"),
    ({"type": "joint", "q": HOME.tolist(), "max_step": 0}, "max_step must be > 0"),
    ({"type": "chunk", "q": [HOME.tolist()]}, "a chunk needs 'dt'"),
    ({"type": "chunk", "q": [HOME.tolist()], "dt": 5.0}, "dt = 5 s is outside"),
    ({"type": "chunk", "q": [[0.0] * 5], "dt": 0.1}, "q[0] has 5 values"),
    ({"type": "chunk", "q": [], "dt": 0.1}, "a chunk's 'q' must be a list of 1..200"),
])
def test_bad_tracking_fields_are_refused_by_name(arm: Arm, recorder: Recorder,
                                                  fields: dict[str, object], text: str) -> None:
    time.sleep(1.1)  # rejections are reported by at most one event a second
    before = arm.state().raw["intake"]["stream_rejected"]
    arm.session.put(arm.keys.stream, msgpack.packb({"session": f"bad-{text[:8]}", "seq": 1,
                                                    **fields}))
    state = wait_for_state(arm, lambda s: s.raw["intake"]["stream_rejected"] > before,
                           timeout=5)
    assert state.mode == "idle"
    deadline = time.monotonic() + 3
    while not any(text in e.get("message", "") for e in recorder.snapshot()[1]):
        assert time.monotonic() < deadline, recorder.snapshot()[1][-3:]
        time.sleep(0.05)
