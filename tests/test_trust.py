"""Trust on an open bus: impostors and spoofers with plain zenoh sessions.

The attacker's sessions run in zenoh's client mode, connected to the daemon:
that is how their samples and queryables reach other clients through it (a
listening peer routes for client-mode sessions).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh

from armd.client import Arm
from armd.errors import NotConnected, RequestError
from armd.robot import load_robot
from tests.conftest import (
    REPO,
    Daemon,
    free_port,
    plain_session,
    start_daemon,
    wait_for_state,
)

DESK6 = load_robot("desk6")
FAR = [0.8, 1.2, -1.0, 1.0, 1.0, 0.5]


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


def test_spoofed_state_and_events_do_not_end_a_goal(daemon: Daemon, arm: Arm) -> None:
    spoofer = plain_session(daemon.endpoint, "client")
    stop = threading.Event()
    state = arm.state().raw

    def spoof() -> None:
        while not stop.is_set():
            for goal_id in range(arm.state().raw["goal"]["id"], arm.state().raw["goal"]["id"] + 3):
                fake = {**state, "mode": "idle", "goal": {"id": goal_id, "status": "succeeded"},
                        "seq": 10**9}
                spoofer.put(arm.keys.state, msgpack.packb(fake))
                spoofer.put(arm.keys.event, msgpack.packb(
                    {"kind": "goal", "id": goal_id, "type": "joint", "status": "succeeded"}))
            time.sleep(0.002)

    thread = threading.Thread(target=spoof)
    thread.start()
    try:
        time.sleep(0.3)
        goal = arm.move_joints(FAR, speed=0.5, wait=False)
        assert goal.wait(30) == "succeeded"
        np.testing.assert_allclose(arm.state().q, FAR, atol=DESK6.goal_tolerance)
        assert arm.untrusted > 0  # the spoofed samples arrived, and were ignored
    finally:
        stop.set()
        thread.join()
        spoofer.close()


def test_an_impostor_answering_goals_is_never_believed(daemon: Daemon, arm: Arm) -> None:
    impostor = plain_session(daemon.endpoint, "client")
    fake_id = 4242

    def answer(query: zenoh.Query) -> None:
        query.reply(arm.keys.goal, msgpack.packb({"id": fake_id, "status": "accepted",
                                                 "type": "joint"}))

    queryable = impostor.declare_queryable(arm.keys.goal, answer)
    try:
        time.sleep(0.5)
        try:
            goal = arm.move_joints(FAR, speed=0.5, wait=False)
        except RequestError as exc:  # the impostor answered first: the arm was stopped
            assert exc.code == "impostor", exc
            wait_for_state(arm, lambda s: s.mode == "idle")
        else:  # the daemon answered first: its goal, never the impostor's
            assert goal.id != fake_id
            assert goal.wait(30) == "succeeded"
    finally:
        queryable.undeclare()
        impostor.close()


def test_two_sessions_answering_info_are_refused_at_connect(daemon: Daemon) -> None:
    impostor = plain_session(daemon.endpoint, "client")
    queryable = impostor.declare_queryable(
        "armd/desk6/info", lambda q: q.reply("armd/desk6/info", msgpack.packb({"arm": "desk6"})))
    try:
        time.sleep(0.5)
        with pytest.raises(NotConnected, match="more than one zenoh session answers"):
            Arm("desk6", daemon.endpoint, timeout=3.0)
    finally:
        queryable.undeclare()
        impostor.close()


def test_a_goal_naming_the_lease_owner_from_another_session_is_refused(
        daemon: Daemon, arm: Arm) -> None:
    arm.take_control(name="owner")
    other = plain_session(daemon.endpoint)
    try:
        goal = msgpack.packb({"type": "joint", "q": FAR, "client": {"id": arm.client["id"]}})
        [reply] = list(other.get(arm.keys.goal, payload=goal, timeout=5.0))
        assert reply.err is not None
        error = msgpack.unpackb(reply.err.payload.to_bytes())
        assert error["error"] == "unavailable" and "controlled by" in error["message"], error
    finally:
        other.close()
        arm.release_control()


def test_a_duplicated_owner_token_does_not_keep_a_dead_owner_s_lease(daemon: Daemon) -> None:
    owner = subprocess.Popen([sys.executable, "-c", f"""
import time
from armd.client import Arm
arm = Arm("desk6", {daemon.endpoint!r})
arm.take_control(name="doomed")
print(arm.client["id"], flush=True)
time.sleep(60)
"""], cwd=REPO, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert owner.stdout is not None
    owner_id = owner.stdout.readline().strip()
    squatter = plain_session(daemon.endpoint, "client")
    token = squatter.liveliness().declare_token(f"armd/desk6/clients/{owner_id}")
    try:
        with daemon.arm() as watcher:
            assert watcher.control()["owner"] == owner_id
            owner.send_signal(signal.SIGKILL)
            owner.wait()
            deadline = time.monotonic() + 20
            while watcher.control() is not None:
                assert time.monotonic() < deadline, "the lease outlived its owner"
                time.sleep(0.1)
    finally:
        token.undeclare()
        squatter.close()


def test_a_bare_alive_token_does_not_stop_a_daemon_from_starting() -> None:
    port = free_port()
    squatter_config = zenoh.Config()
    squatter_config.insert_json5("mode", '"peer"')
    squatter_config.insert_json5("scouting/multicast/enabled", "false")
    squatter_config.insert_json5("scouting/gossip/enabled", "false")
    squatter_config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    squatter = zenoh.open(squatter_config)
    tokens = [squatter.liveliness().declare_token(key) for key in ("armd/desk6/alive", "armd/**")]
    try:
        daemon = start_daemon("--backend", "mock", "--connect", f"tcp/127.0.0.1:{port}")
        code, err = daemon.stop()
        assert code == 0, err
    finally:
        for token in tokens:
            token.undeclare()
        squatter.close()
