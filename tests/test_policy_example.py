"""clients/policy.py, the stand-in policy streaming action chunks, run as a user runs it.

The script runs as a subprocess against the module's simulated daemon while
this test records the daemon's state samples with its own client: the chunks
must be sent at the asynchronous-inference cadence, followed within the joint
limits as a ``chunk`` stream, and the commanded position must follow the
policy's path.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from collections.abc import Iterator
from types import ModuleType

import numpy as np
import pytest

from armd.client import Arm
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, Recorder, assert_within_limits

ROBOT = load_robot("desk6")
SECONDS = 5.0
CHUNK, RATE = 50, 30.0


def load_policy() -> ModuleType:
    """clients/policy.py as a module (clients/ is not a package)."""
    spec = importlib.util.spec_from_file_location("policy_example", REPO / "clients" / "policy.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


policy = load_policy()


def grab(pattern: str, text: str) -> str:
    """The first group of ``pattern``'s first match in ``text`` (which must match)."""
    match = re.search(pattern, text)
    assert match is not None, f"no {pattern!r} in:\n{text}"
    return match[1]


@pytest.fixture
def recorder(arm: Arm) -> Iterator[Recorder]:
    rec = Recorder(arm)
    yield rec
    rec.close()


def test_help_lists_the_options() -> None:
    result = subprocess.run([sys.executable, "clients/policy.py", "--help"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for option in ("--arm", "--connect", "--seconds", "--latency", "--chunk", "--rate",
                   "--threshold"):
        assert option in result.stdout


def test_options_the_watchdog_would_cut_short_are_refused() -> None:
    result = subprocess.run([sys.executable, "clients/policy.py", "--chunk", "100"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "watchdog" in result.stderr


def test_chunks_follow_the_path_and_disagree_a_little() -> None:
    home = np.array(ROBOT.home)
    path = policy.WaypointPath(home, ROBOT.lower, ROBOT.upper)
    scripted = policy.ScriptedPolicy(path, CHUNK, 1 / RATE, latency=0.0, bias=0.01)
    seen = policy.Observation(step=26, t=0.0, q=home)
    a, b = scripted.infer(3, seen), scripted.infer(4, seen)
    assert a.first_step == 27 and a.rows.shape == (CHUNK, ROBOT.dof)
    unbiased = np.array([path.at((27 + i) / RATE) for i in range(CHUNK)])
    assert np.max(np.abs(a.rows - unbiased)) <= 0.01 + 1e-12
    assert 1e-3 < np.max(np.abs(a.rows - b.rows)) <= 0.02 + 1e-12
    assert np.allclose(path.at(0.0), home) and np.allclose(path.at(path.period), home)
    assert np.all(np.array([path.at(x) for x in np.arange(0.0, path.period, 0.05)])
                  <= ROBOT.upper)


def test_the_policy_example_streams_chunks_the_arm_follows(
        sim_daemon: Daemon, arm: Arm, recorder: Recorder) -> None:
    start = arm.state().q.copy()
    result = subprocess.run(
        [sys.executable, "clients/policy.py", "--connect", sim_daemon.endpoint,
         "--seconds", str(SECONDS)],
        cwd=REPO, capture_output=True, text=True, timeout=90,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    chunks = [line for line in out.splitlines() if line.startswith("chunk ")]
    # one chunk per ~0.87 s (26 steps at 30 Hz) from t = 0: 6 in 5 s; wide for slow CI
    assert len(chunks) >= 5, out
    latencies = [float(grab(r"latency\s+(\d+) ms", line)) for line in chunks]
    assert all(290 <= x <= 600 for x in latencies), out
    overlaps = [int(grab(r"old left\s+(\d+)", line)) for line in chunks[1:]]
    assert all(0 < x < 25 for x in overlaps), out  # asked below 25 left, arrived before the end
    assert grab(r"sent (\d+) chunks", out) == str(len(chunks))
    assert "stream chunk active=True" in out and "ignored 0" in out, out
    assert int(grab(r"dropped targets (\d+)", out)) <= 3, out
    end = float(grab(r"at the end ([\d.]+) mrad", out))
    assert end < 2.0, out

    states, events = recorder.snapshot()
    streaming = [s for s in states if s.mode == "streaming"]
    assert len(streaming) > 1000
    assert {s.raw["stream"]["type"] for s in streaming} == {"chunk"}
    assert not [e for e in events if e["kind"] == "stream" and e["status"] == "rejected"]
    assert_within_limits(states, ROBOT)

    # the commanded position along the policy's path, on the step clock the script printed
    origin = float(grab(r"step 0 at daemon time ([\d.]+) s", out))
    last_step = int(grab(r"obs step\s+(\d+)", chunks[-1])) + CHUNK
    path = policy.WaypointPath(start, ROBOT.lower, ROBOT.upper)
    played = [s for s in streaming if origin + 1 / RATE <= s.t <= origin + last_step / RATE]
    q_cmd = np.array([s.q_cmd for s in played])
    wanted = np.array([path.at(s.t - origin) for s in played])
    error = np.max(np.abs(q_cmd - wanted), axis=1)
    assert np.median(error) < 0.03  # the chunks' own bias is at most 0.01 rad
    assert np.ptp(q_cmd[:, 0]) > 0.5  # the base swung from the pick towards the place
    moved, meant = (q_cmd - start).ravel(), (wanted - start).ravel()
    assert np.corrcoef(moved, meant)[0, 1] > 0.99
    for j in range(ROBOT.dof):  # each joint that moves a little (0.15..1 rad) too, despite the bias
        if np.ptp(wanted[:, j]) > 0.1:
            assert np.corrcoef(q_cmd[:, j], wanted[:, j])[0, 1] > 0.9
