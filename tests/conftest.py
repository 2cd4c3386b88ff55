"""Shared fixtures: free loopback ports and real daemons in subprocesses.

Every zenoh session in the tests uses explicit ``tcp/127.0.0.1:<free port>``
endpoints with multicast and gossip scouting off (armd's defaults), so test
sessions never find each other.
"""

from __future__ import annotations

import atexit
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from armd.claim import ArmNameClaim
from armd.client import Arm, ArmState
from armd.errors import ConfigError, NotConnected
from armd.robot import Robot

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Daemon:
    """A running ``armd`` subprocess."""

    process: subprocess.Popen[str]
    endpoint: str
    name: str

    def arm(self, timeout: float = 5.0) -> Arm:
        """A client connected to this daemon."""
        return Arm(self.name, self.endpoint, timeout=timeout)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[int, str]:
        """Signal the daemon and return (exit code, stderr)."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            _, err = self.process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            _, err = self.process.communicate()
            raise
        return self.process.returncode, err


# The emulated servo buses run in this process, beside the tests' clients: hand the GIL
# over every 0.5 ms (Python's default, 5 ms, can leave an emulator that has bytes to
# answer waiting past its reply's deadline, which real servos never do).
sys.setswitchinterval(0.0005)

#: Where the tests' daemons keep their scenes (a test may set ``ARMD_SCENE_DIR`` itself):
#: never the user's own state folder.
SCENES = tempfile.mkdtemp(prefix="armd-test-scenes-")

#: Every daemon the tests started: any still running when the session ends is killed,
#: so a test that failed before stopping its daemon leaves no process behind.  A test
#: module that imports this one as ``tests.conftest`` gets a second copy of this module
#: (pytest loads it as ``conftest``): each copy kills its own at exit too.
_STARTED: list[subprocess.Popen[str]] = []


@atexit.register
def _kill_started() -> None:
    for process in _STARTED:
        if process.poll() is None:
            process.kill()
            process.wait()


def _name_taken(name: str) -> bool:
    """Whether a daemon on this machine holds arm name ``name``."""
    try:
        ArmNameClaim(name).close()
    except ConfigError:
        return True
    return False


@pytest.fixture(scope="session", autouse=True)
def _no_daemon_left_behind() -> Iterator[None]:
    yield
    _kill_started()


def armd_command(*args: str) -> list[str]:
    """The ``armd`` command line, run with this interpreter."""
    return [sys.executable, "-m", "armd.cli", *args]


def start_daemon(*args: str, name: str = "desk6", port: int | None = None) -> Daemon:
    """Start ``armd`` on a free loopback port and wait until it answers.

    armd refuses a second daemon for an arm name on one machine: when one
    still runs under ``name`` (a module's shared daemon) and ``args`` set no
    ``--name``, this one gets ``<name>-<port>``.
    """
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    if "--name" not in args and _name_taken(name):
        name = f"{name}-{port}"
        args = (*args, "--name", name)
    env = {"ARMD_SCENE_DIR": SCENES, **os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(armd_command("--listen", endpoint, *args), cwd=REPO, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    daemon = Daemon(process, endpoint, name)
    _STARTED.append(process)
    deadline = time.monotonic() + 30
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"armd exited early: {process.communicate()[1]}")
        try:
            daemon.arm(timeout=1.0).close()
            return daemon
        except NotConnected:
            if time.monotonic() > deadline:
                process.kill()
                raise
        time.sleep(0.1)


@pytest.fixture(scope="module")
def sim_daemon() -> Iterator[Daemon]:
    """One simulated desk6 daemon shared by a test module."""
    daemon = start_daemon("--backend", "sim")
    yield daemon
    daemon.stop()


@pytest.fixture
def arm(sim_daemon: Daemon) -> Iterator[Arm]:
    """A client of the module's daemon, with the arm at home and at rest."""
    with sim_daemon.arm() as client:
        client.home(timeout=20)
        yield client


class Recorder:
    """Collects the state samples and events a client receives, thread-safely."""

    def __init__(self, arm: Arm) -> None:
        self.states: list[ArmState] = []
        self.events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._off = [arm.subscribe(self._state), arm.on_event(self._event)]

    def _state(self, state: ArmState) -> None:
        with self._lock:
            self.states.append(state)

    def _event(self, event: dict[str, Any]) -> None:
        with self._lock:
            self.events.append(event)

    def close(self) -> None:
        """Stop recording."""
        for off in self._off:
            off()

    def snapshot(self) -> tuple[list[ArmState], list[dict[str, Any]]]:
        """Copies of what was recorded so far."""
        with self._lock:
            return list(self.states), list(self.events)

    def goal_statuses(self, goal_id: int) -> list[str]:
        """The statuses goal ``goal_id`` went through, in order."""
        with self._lock:
            return [e["status"] for e in self.events if e["kind"] == "goal" and e["id"] == goal_id]


def plain_session(endpoint: str, mode: str = "peer", listen: bool = False) -> zenoh.Session:
    """A bare zenoh session (no armd code) connected to ``endpoint``, scouting off.

    ``mode="client"`` makes the daemon route for it, so what it declares reaches
    the daemon's other clients (an attacker's or impostor's session).  With
    ``listen``, it listens on ``endpoint`` instead (a peer others connect to).
    """
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    side = "listen" if listen else "connect"
    config.insert_json5(f"{side}/endpoints", json.dumps([endpoint]))
    return zenoh.open(config)


def assert_within_limits(states: list[ArmState], robot: Robot) -> None:
    """Commanded velocity, acceleration and jerk within the joint limits at every tick."""
    states = list(states)  # a recorder's list grows on zenoh's thread meanwhile: one snapshot
    t = np.array([s.t for s in states])
    dq = np.array([s.dq_cmd for s in states])
    ddq = np.array([s.raw["ddq_cmd"] for s in states])
    assert np.all(np.abs(dq) <= robot.max_velocity * (1 + 1e-6))
    assert np.all(np.abs(ddq) <= robot.max_acceleration * (1 + 1e-6))
    jerk = np.abs(np.diff(ddq, axis=0)) / np.diff(t)[:, None]
    assert np.all(jerk <= robot.max_jerk * (1 + 1e-3) + 1e-6)


def wait_for_state(arm: Arm, check: Callable[[ArmState], bool], timeout: float = 10.0
                   ) -> ArmState:
    """The first state sample of ``arm`` that passes ``check``, within ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while True:
        state = arm.state()
        if check(state):
            return state
        if time.monotonic() > deadline:
            raise AssertionError(f"no such state within {timeout} s; last: {state.mode} "
                                 f"{state.faults}")


def intake_losses(arm: Arm) -> int:
    """Stream messages the daemon replaced or dropped before its loop saw them, so far."""
    while (intake := arm.state().raw["intake"]) is None:  # sent every few samples
        pass
    return int(intake["streams_replaced"] + intake["streams_dropped"])
