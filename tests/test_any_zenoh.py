"""Issue 12, "any zenoh program": what a program that is not armd's client can read.

A late joiner's ``get`` on the state key, wall-clock stamps on state and
events, and the ``armd echo``/``list``/``info`` commands, each through a bare
zenoh session or the command line against a sim daemon.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import time
from typing import Any

import msgpack
import pytest

from armd.client import Arm
from tests.conftest import REPO, Daemon, Recorder, armd_command, free_port, plain_session


def get_once(endpoint: str, key: str, timeout: float = 5.0) -> list[Any]:
    """The decoded ok replies of one ``get`` on ``key`` from a bare zenoh session."""
    session = plain_session(endpoint)
    try:
        deadline = time.monotonic() + timeout
        while True:
            replies = list(session.get(key, timeout=2.0))
            values = [msgpack.unpackb(r.ok.payload.to_bytes()) for r in replies
                      if r.ok is not None]
            if values or time.monotonic() > deadline:
                return values
            time.sleep(0.1)  # the session may still be connecting
    finally:
        session.close()


def test_a_late_joiner_gets_the_latest_state(sim_daemon: Daemon, arm: Arm) -> None:
    published = arm.state()
    value, = get_once(sim_daemon.endpoint, "armd/desk6/state")
    assert set(published.raw) == set(value)  # the very map of the state publication
    assert value["seq"] >= published.seq and value["mode"] == "idle"
    assert len(value["q"]) == 6


def test_state_and_events_carry_wall_clock_time(arm: Arm) -> None:
    recorder = Recorder(arm)
    try:
        arm.move_joints(list(arm.state().q + 0.05), speed=0.5)
    finally:
        recorder.close()
    states, events = recorder.snapshot()
    now = time.time()
    for state in states[-5:]:
        assert abs(state.wall - now) < 5.0
        assert state.raw["wall"] == state.wall
    gaps = [b.wall - a.wall - (b.t - a.t) for a, b in itertools.pairwise(states)]
    assert max(abs(g) for g in gaps) < 0.01  # wall follows t (both one instant)
    goal_events = [e for e in events if e["kind"] == "goal"]
    assert goal_events
    for event in goal_events:
        assert isinstance(event["t"], float) and abs(event["wall"] - now) < 30.0


def run_armd(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    """``python -m armd.cli ARGS`` from the repository, its output captured."""
    return subprocess.run(armd_command(*args), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def json_lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_echo_prints_state_samples_as_json_lines(sim_daemon: Daemon) -> None:
    done = run_armd("echo", "armd/desk6/state", "--count", "3", "--connect", sim_daemon.endpoint)
    assert done.returncode == 0, done.stderr
    lines = json_lines(done.stdout)
    assert len(lines) == 3
    for line in lines:
        assert line["key"] == "armd/desk6/state"
        assert len(line["value"]["q"]) == 6 and "wall" in line["value"]
    seqs = [line["value"]["seq"] for line in lines]
    assert seqs == sorted(seqs)


def test_echo_takes_wildcards_and_shows_each_sample_key(sim_daemon: Daemon, arm: Arm) -> None:
    with subprocess.Popen(armd_command("echo", "armd/desk6/event", "--count", "1", "--connect",
                                       sim_daemon.endpoint), cwd=REPO, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE) as echo:
        time.sleep(3.0)  # python and zenoh start, the subscriber is declared
        arm.move_joints(list(arm.state().q + 0.02), speed=0.5)
        out, err = echo.communicate(timeout=20)
    line, = json_lines(out)
    # the first event is the goal's or the mode's, or (on a busy host) the loop saying it is late
    assert line["key"] == "armd/desk6/event", err
    assert line["value"]["kind"] in ("goal", "mode", "loop"), err


def test_echo_get_answers_the_queryables(sim_daemon: Daemon) -> None:
    done = run_armd("echo", "--get", "armd/desk6/info", "--connect", sim_daemon.endpoint)
    assert done.returncode == 0, done.stderr
    line, = json_lines(done.stdout)
    assert line["key"] == "armd/desk6/info" and line["value"]["robot"] == "desk6"


def test_list_shows_the_running_arms(sim_daemon: Daemon) -> None:
    done = run_armd("list", "--connect", sim_daemon.endpoint)
    assert done.returncode == 0, done.stderr
    line, = done.stdout.splitlines()
    fields = line.split()
    assert fields[:3] == ["desk6", "desk6", "sim"], line
    assert sim_daemon.endpoint in line


def test_info_prints_an_arms_info_as_json(sim_daemon: Daemon) -> None:
    done = run_armd("info", "desk6", "--connect", sim_daemon.endpoint)
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["arm"] == "desk6" and info["backend"] == "sim" and len(info["joints"]) == 6
    every = json.loads(run_armd("info", "--connect", sim_daemon.endpoint).stdout)
    assert list(every) == ["desk6"] and every["desk6"]["robot"] == "desk6"


@pytest.mark.parametrize("args", [["list"], ["info", "nosuch"]])
def test_no_arm_found_exits_1_and_says_where(args: list[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    done = run_armd(*args, "--connect", endpoint, "--timeout", "0.5")
    assert done.returncode == 1
    assert endpoint in done.stderr


def test_listen_replaces_the_default_endpoint_and_help_says_so(sim_daemon: Daemon) -> None:
    done = run_armd("info", "desk6", "--connect", sim_daemon.endpoint)
    assert json.loads(done.stdout)["endpoints"] == [sim_daemon.endpoint]  # not 7447 too
    text = " ".join(run_armd("--help").stdout.split())
    assert "replaces the default tcp/127.0.0.1:7447" in text
    assert "echo" in text and "list" in text and "info" in text
