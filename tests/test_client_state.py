"""``ArmState``'s typed fields against a real sim daemon: backend, stream, control and the rest."""

from __future__ import annotations

import ast
import inspect
import re
import time

import numpy as np

from armd.client import Arm, ArmState
from tests.conftest import REPO, Daemon, wait_for_state


def test_state_carries_backend_stream_and_control(arm: Arm) -> None:
    state = arm.state()
    assert state.backend is None  # simulation: no servo bus
    assert state.control is None and state.stops >= 0
    assert state.ddq_cmd.shape == state.q.shape
    assert state.stream == state.raw.get("stream")
    arm.take_control(name="state-test")
    try:
        with arm.stream(timeout=0.2) as stream:
            for _ in range(10):
                stream.joints(state.q)
                time.sleep(0.02)
            held = wait_for_state(arm, lambda s: s.stream is not None and s.stream["active"])
        assert held.control is not None and held.control["name"] == "state-test"
        assert held.control["owner"] == arm.client["id"]
        assert held.stream is not None and held.stream["type"] == "joint"
        assert held.stream["received"] >= 1
    finally:
        arm.release_control()
    assert wait_for_state(arm, lambda s: s.control is None).control is None


def test_state_from_an_older_daemon_leaves_the_new_fields_empty() -> None:
    old = {"t": 1.0, "seq": 3, "mode": "idle", "q": [0.0], "dq": [0.0], "q_cmd": [0.0],
           "dq_cmd": [0.0], "ee": {"p": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}, "goal": None,
           "faults": [], "loop": {}}
    state = ArmState.from_wire(old)
    assert (state.backend, state.stream, state.control, state.stops) == (None, None, None, 0)
    assert state.ddq_cmd.size == 0 and state.raw is old
    assert np.array_equal(state.q, [0.0])


def test_the_readmes_snippet_calls_arm_as_it_is_defined(sim_daemon: Daemon) -> None:
    """Every ``Arm(...)`` in the README's Python snippet binds to the real signature, and
    the remote form (``connect=``) reaches a daemon."""
    text = (REPO / "README.md").read_text()
    snippet = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "Arm(" in b)
    calls = [n for n in ast.walk(ast.parse(snippet)) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Name) and n.func.id == "Arm"]
    assert any(k.arg == "connect" for c in calls for k in c.keywords), snippet
    signature = inspect.signature(Arm)
    for call in calls:
        signature.bind(*[ast.literal_eval(a) for a in call.args],
                       **{k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg})
    with Arm(sim_daemon.name, connect=sim_daemon.endpoint) as arm:
        assert arm.info()["arm"] == sim_daemon.name
