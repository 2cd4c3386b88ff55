"""Safety under load and under attack, through a real daemon and plain zenoh clients.

Floods come from other processes (plain zenoh, no armd code), as an attacker's
would.  Timing is asserted as accounting with wide margins only: this machine
has 2 shared cores; ``armd bench abuse`` measures the distributions.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from armd.bus.emulator import VirtualBus
from armd.client import Arm
from armd.robot import load_robot
from tests.conftest import Daemon, Recorder, plain_session, start_daemon, wait_for_state

DESK6 = load_robot("desk6")
FAR = [0.8, 1.2, -1.0, 1.0, 1.0, 0.5]

#: A flooder: plain zenoh, sends PAYLOAD on KEY as fast as it can for SECONDS.
FLOODER = """
import json, sys, time, zenoh
endpoint, key, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
payload = bytes.fromhex(sys.argv[4])
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([endpoint]))
s = zenoh.open(c)
p = s.declare_publisher(key)
end = time.monotonic() + seconds
n = 0
while time.monotonic() < end:
    p.put(payload)
    n += 1
print(n)
p.undeclare()
s.close()
"""


def flood(daemon: Daemon, key: str, payload: bytes, seconds: float) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", FLOODER, daemon.endpoint, key, str(seconds),
                             payload.hex()], stdout=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    daemon = start_daemon("--backend", "sim")
    yield daemon
    code, err = daemon.stop()
    assert code == 0, err


@pytest.fixture
def arm(daemon: Daemon) -> Iterator[Arm]:
    with daemon.arm() as client:
        client.home(timeout=20)
        yield client


def stop_latency(arm: Arm) -> float:
    """Seconds from a plain stop put to the first state showing the arm stopping."""
    arm.move_joints(FAR, speed=0.2, wait=False)
    wait_for_state(arm, lambda s: s.mode == "moving")
    sent = time.monotonic()
    arm.stop()
    wait_for_state(arm, lambda s: s.mode in ("stopping", "idle"), timeout=10)
    return time.monotonic() - sent


@pytest.mark.parametrize("payload", [
    msgpack.packb({"type": "joint", "q": list(DESK6.home), "session": "flood", "seq": 1}),
    msgpack.packb({"type": "joint", "q": list(range(16000)), "session": "f", "seq": 1}),
], ids=["small-valid", "big"])
def test_a_stream_flood_neither_starves_the_loop_nor_delays_a_stop(
        daemon: Daemon, arm: Arm, payload: bytes) -> None:
    recorder = Recorder(arm)
    sender = flood(daemon, arm.keys.stream, payload, 4.0)
    time.sleep(1.0)  # the flood is on
    started = time.monotonic()
    before = arm.state()
    latencies = [stop_latency(arm) for _ in range(3)]
    time.sleep(2.0 - (time.monotonic() - started))  # count ticks over 2 s of flood
    after = arm.state()
    sent = int(sender.communicate(timeout=30)[0])
    assert sent > 1000  # it really flooded
    ticks = after.loop["ticks"] - before.loop["ticks"]
    missed = after.loop["missed"] - before.loop["missed"]
    # accounting, wide margin (this host is shared): starved, the old loop kept 1.5 %
    assert missed <= 0.25 * (ticks + missed), (ticks, missed)
    assert sorted(latencies)[1] < 0.5, latencies  # the median stop, very wide margin
    intake = after.raw["intake"]
    assert intake["streams_replaced"] + intake["oversized"] + intake["stream_rejected"] > 0
    _, events = recorder.snapshot()
    recorder.close()
    reports = [e for e in events if e["kind"] in ("intake", "stream") and "intake" in e]
    assert 1 <= len(reports) <= 8  # reported, at most about one per second


def test_a_wildcard_goal_is_refused_and_moves_nothing(daemon: Daemon, arm: Arm) -> None:
    session = plain_session(daemon.endpoint)
    try:
        goal = msgpack.packb({"type": "joint", "q": FAR})
        replies = list(session.get("armd/**", payload=goal, timeout=3.0))
        errors = [msgpack.unpackb(r.err.payload.to_bytes()) for r in replies if r.err]
        assert any(e.get("error") == "wildcard" and "armd/desk6/goal" in e["message"]
                   for e in errors), errors
        assert not any(r.ok is not None and b"accepted" in r.ok.payload.to_bytes()
                       for r in replies)
        session.put("armd/*/stream", msgpack.packb(
            {"type": "joint", "q": FAR, "session": "wild", "seq": 1}))
        time.sleep(0.5)
        state = arm.state()
        assert state.mode == "idle"
        # where the home goal left it (Ruckig lands within a few nrad): nothing moved
        np.testing.assert_allclose(state.q_cmd, DESK6.home, atol=1e-6)
    finally:
        session.close()


def test_a_stop_after_the_watchdog_ends_the_session_for_good(arm: Arm) -> None:
    target = (np.array(DESK6.home) + 0.1).tolist()
    base = {"session": "watched", "type": "joint", "timeout": 0.1}
    arm.session.put(arm.keys.stream, msgpack.packb({**base, "seq": 1, "q": target}))
    ended = wait_for_state(arm, lambda s: s.raw["stream"] is not None
                           and s.raw["stream"]["session"] == "watched"
                           and "watchdog" in s.raw["stream"]["reason"] and s.mode == "idle")
    arm.stop()
    time.sleep(0.2)
    arm.session.put(arm.keys.stream, msgpack.packb({**base, "seq": 2, "q": DESK6.home}))
    time.sleep(0.4)
    state = arm.state()
    assert state.mode == "idle"  # the sender's next message did not move the arm
    np.testing.assert_allclose(state.q_cmd, ended.q_cmd, atol=1e-9)


def test_another_sender_cannot_lock_a_stream_session_out(daemon: Daemon, arm: Arm) -> None:
    attacker = plain_session(daemon.endpoint)
    try:
        with arm.stream(timeout=1.0) as stream:
            stream.joints(DESK6.home)
            wait_for_state(arm, lambda s: s.mode == "streaming")
            attacker.put(arm.keys.stream, msgpack.packb(
                {"type": "joint", "q": DESK6.home, "session": stream.session,
                 "seq": 10**12, "timeout": 1.0}))
            time.sleep(0.2)
            target = (np.array(DESK6.home) + 0.05).tolist()
            for _ in range(20):
                stream.joints(target)
                time.sleep(0.02)
            state = wait_for_state(arm, lambda s: np.allclose(s.q_cmd, target, atol=1e-3))
            assert state.raw["stream"]["session"] == stream.session
    finally:
        attacker.close()


def test_a_client_hogging_ik_keeps_nobody_waiting(daemon: Daemon, arm: Arm) -> None:
    hog = plain_session(daemon.endpoint)
    hard = msgpack.packb({"targets": [{"p": [2.0, 2.0, 2.0]}] * 2000})
    for _ in range(32):
        hog.get(arm.keys.ik, lambda reply: None, payload=hard, timeout=120.0)
    time.sleep(0.3)
    hog.close()  # gone, its work queued
    waits = []
    for _ in range(5):
        started = time.monotonic()
        result = arm.ik([0.2, 0.0, 0.3], timeout=10)
        waits.append(time.monotonic() - started)
        assert "q" in result
    assert sorted(waits)[2] < 1.0, waits  # median: one 50 ms slice plus its own work, wide


@pytest.fixture
def blocked_so101(tmp_path: Path) -> Iterator[tuple[VirtualBus, Arm, Daemon]]:
    so101 = load_robot("so101")
    bus = VirtualBus(list(so101.bus.ids), initial_ticks=dict.fromkeys(range(1, 7), 2048),
                     link=tmp_path / "tty").start()
    daemon = start_daemon("--robot", "so101", "--backend", "serial", "--port", bus.port,
                          "--calibration", "nominal", name="so101")
    arm = daemon.arm()
    yield bus, arm, daemon
    arm.close()
    code, err = daemon.stop()
    bus.stop()
    assert code == 0, err


def test_a_blocked_servo_released_after_the_abort_does_not_lunge(
        blocked_so101: tuple[VirtualBus, Arm, Daemon]) -> None:
    bus, arm, _ = blocked_so101
    goal = arm.move_joints([0.0, -1.0, 1.0, 0.0, 0.0, 0.0], speed=0.5, wait=False)
    time.sleep(0.3)
    bus.block(2)  # shoulder_lift jammed mid-motion
    wait_for_state(arm, lambda s: s.mode == "idle" and s.goal is not None
                   and s.goal["status"] == "aborted", timeout=10)
    assert goal.status == "aborted"
    state = arm.state()
    assert abs(state.q_cmd[1] - state.q[1]) < 0.05  # commanded where it is, not where it was
    held = bus.position(2)
    bus.block(2, blocked=False)  # the obstacle is gone
    time.sleep(1.0)
    assert abs(bus.position(2) - held) <= 25  # ~0.04 rad: it stayed, no lunge
    assert arm.state().mode not in ("moving", "stopping")  # nothing moved it (a bus fault
    # under load is possible here: recovering, the arm is held where it is, too)


def test_a_goal_sent_right_after_a_stop_is_not_canceled_by_it(arm: Arm) -> None:
    targets = [FAR, list(DESK6.home)]
    for k in range(20):
        arm.stop()  # a put on the stop key, then at once a goal: they arrive in order
        goal = arm.move_joints(targets[k % 2], speed=1.0, wait=False)
        assert goal.wait(20) == "succeeded", k
