"""The real daemon in a subprocess, driven through the client over loopback zenoh."""

from __future__ import annotations

import itertools
import math
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from armd.client import Arm, ArmState
from armd.errors import ArmdTimeout, GoalFailed, NotConnected, RequestError
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, armd_command, free_port, plain_session, start_daemon
from tests.conftest import Recorder as SharedRecorder

ROBOT = load_robot("desk6")
HOME = np.array(ROBOT.home)
FAR = np.array([1.2, 0.6, -0.8, 0.9, 0.4, -1.5])  # about 1.3 s from home at full speed


class Recorder(SharedRecorder):
    """The shared recorder, with the mode changes of a goal."""

    def modes(self, since_goal: int | None = None) -> list[str]:
        """Mode changes, from the activation of goal ``since_goal`` on (all if None).

        Events of an earlier goal may still be in flight when a recorder starts.
        """
        with self._lock:
            start = -math.inf
            if since_goal is not None:
                start = next(e["t"] for e in self.events if e["kind"] == "goal"
                             and e["id"] == since_goal and e["status"] == "active")
            return [e["mode"] for e in self.events if e["kind"] == "mode" and e["t"] >= start]


def wait_for(predicate: Any, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


def test_info_describes_the_arm(arm: Arm) -> None:
    info = arm.info()
    assert info["protocol"] == 1
    assert (info["arm"], info["robot"], info["backend"], info["rate"]) == ("desk6", "desk6",
                                                                           "sim", 500.0)
    assert [j["name"] for j in info["joints"]] == list(ROBOT.joint_names)
    assert info["joints"][1]["position"] == list(ROBOT.joints[1].position)
    assert info["home"] == list(ROBOT.home)
    assert "tool" in info["frames"]


def test_joint_goal_is_reached_in_the_simulation(arm: Arm) -> None:
    recorder = Recorder(arm)
    goal = arm.move_joints(FAR, speed=1.0)
    # wait() may return on the state stream before the event arrives on its own key
    wait_for(lambda: recorder.modes(since_goal=goal.id) == ["moving", "idle"])
    recorder.close()
    assert goal.status == "succeeded"
    state = arm.state()
    assert np.max(np.abs(state.q - FAR)) < ROBOT.goal_tolerance
    np.testing.assert_allclose(state.q_cmd, FAR, atol=1e-9)
    assert state.mode == "idle"
    assert recorder.goal_statuses(goal.id) == ["active", "succeeded"]
    speeds = np.array([np.abs(s.dq_cmd) for s in recorder.states])
    assert np.all(speeds <= ROBOT.max_velocity * (1 + 1e-6))


def test_ee_pose_follows_the_arm(arm: Arm) -> None:
    state = arm.state()
    # desk6 home puts the tool 0.25-0.27 m in front, pointing down
    assert 0.2 < state.ee_p[0] < 0.3 and 0.1 < state.ee_p[2] < 0.2
    assert math.isclose(float(np.linalg.norm(state.ee_quat_xyzw)), 1.0, abs_tol=1e-9)


def test_stop_mid_motion_decelerates_within_limits(arm: Arm) -> None:
    recorder = Recorder(arm)
    goal = arm.move_joints(FAR, wait=False)
    wait_for(lambda: arm.state().mode == "moving")
    time.sleep(0.4)
    arm.stop(wait=True)
    wait_for(lambda: recorder.modes(since_goal=goal.id)[-1:] == ["idle"])
    recorder.close()
    with pytest.raises(GoalFailed) as failure:
        goal.wait(1)
    assert failure.value.status == "canceled"
    state = arm.state()
    assert state.mode == "idle" and np.all(state.dq_cmd == 0)
    assert np.max(np.abs(state.q_cmd - FAR)) > 0.1  # stopped well short of the target
    assert recorder.modes(since_goal=goal.id) == ["moving", "stopping", "idle"]
    assert_smooth(recorder.states)


def test_preemption_keeps_velocity_continuous(arm: Arm) -> None:
    recorder = Recorder(arm)
    first = arm.move_joints(FAR, wait=False)
    time.sleep(0.5)
    second = arm.move_joints(HOME + 0.2 * np.sign(FAR - HOME), wait=True)
    wait_for(lambda: "succeeded" in recorder.goal_statuses(second.id))
    recorder.close()
    assert recorder.goal_statuses(first.id)[-1] == "preempted"
    assert second.status == "succeeded"
    assert_smooth(recorder.states)


def test_home_returns_home(arm: Arm) -> None:
    arm.move_joints(FAR, speed=0.8)
    arm.home(speed=0.8)
    assert np.max(np.abs(arm.state().q - HOME)) < ROBOT.goal_tolerance


def test_hold_keeps_the_pose(arm: Arm) -> None:
    arm.move_joints(FAR, wait=False)
    time.sleep(0.3)
    arm.hold(wait=True)
    first = arm.state()
    time.sleep(0.2)
    later = arm.state()
    assert later.mode == "holding"
    np.testing.assert_array_equal(first.q_cmd, later.q_cmd)


def assert_smooth(states: list[ArmState]) -> None:
    """No jump in the commanded stream: velocity changes by at most a_max per elapsed time."""
    assert len(states) > 50
    for before, after in itertools.pairwise(states):
        dt = after.t - before.t
        assert dt > 0
        dv = np.abs(after.dq_cmd - before.dq_cmd)
        assert np.all(dv <= ROBOT.max_acceleration * dt * (1 + 1e-6) + 1e-9)
        dq = np.abs(after.q_cmd - before.q_cmd)
        assert np.all(dq <= ROBOT.max_velocity * dt * (1 + 1e-6) + 1e-9)


# -- bad input ---------------------------------------------------------------------

def raw_goal(arm: Arm, payload: bytes) -> dict[str, Any]:
    """Send raw bytes to the goal key; return the decoded error or reply."""
    for reply in arm.session.get(arm.keys.goal, payload=payload, timeout=5):
        if reply.ok is not None:
            return {"ok": msgpack.unpackb(reply.ok.payload.to_bytes())}
        return msgpack.unpackb(reply.err.payload.to_bytes())  # type: ignore[no-any-return]
    raise AssertionError("no reply")


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj)  # type: ignore[no-any-return]


Q_OK = [0.0, 1.0, -1.0, 1.0, 1.0, 0.0]
BAD_INPUT = [
    ("not msgpack", b"\xc1\xc1", "malformed", "not valid msgpack"),
    ("empty", b"", "malformed", "empty"),
    ("not a map", pack([1, 2, 3]), "invalid", "must be a msgpack map"),
    ("no type", pack({"q": Q_OK}), "invalid", "no 'type'"),
    ("unknown type", pack({"type": "dance"}), "unknown_type", "valid types: joint, home"),
    ("type not a string", pack({"type": 3}), "unknown_type", "unknown goal type 3"),
    ("no q", pack({"type": "joint"}), "invalid", "needs 'q'"),
    ("q not a list", pack({"type": "joint", "q": 1.0}), "invalid", "q must be a list of 6"),
    ("short q", pack({"type": "joint", "q": [0.0] * 5}), "invalid", "q has 5 values"),
    ("long q", pack({"type": "joint", "q": [0.0] * 7}), "invalid", "6 joints"),
    ("string in q", pack({"type": "joint", "q": [*Q_OK[:2], "a", *Q_OK[3:]]}), "invalid",
     "q[2] must be a number"),
    ("bool in q", pack({"type": "joint", "q": [True, *Q_OK[1:]]}), "invalid",
     "q[0] must be a number"),
    ("nan in q", pack({"type": "joint", "q": [*Q_OK[:3], float("nan"), *Q_OK[4:]]}), "invalid",
     "q[3] must be finite"),
    ("inf in q", pack({"type": "joint", "q": [*Q_OK[:5], float("inf")]}), "invalid",
     "q[5] must be finite"),
    ("q above limit", pack({"type": "joint", "q": [*Q_OK[:1], 3.0, *Q_OK[2:]]}),
     "out_of_range", "q[1] = 3 rad is outside the limits of joint j2: [-0.35, 2.8] rad"),
    ("q below limit", pack({"type": "joint", "q": [*Q_OK[:2], -2.7, *Q_OK[3:]]}),
     "out_of_range", "joint j3: [-2.6, 0.35] rad"),
    ("speed zero", pack({"type": "joint", "q": Q_OK, "speed": 0}), "out_of_range",
     "speed = 0 is outside [0.01, 1]"),
    ("speed above one", pack({"type": "home", "speed": 1.5}), "out_of_range",
     "speed = 1.5 is outside [0.01, 1]"),
    ("speed nan", pack({"type": "home", "speed": float("nan")}), "invalid",
     "speed must be finite"),
    ("speed not a number", pack({"type": "joint", "q": Q_OK, "speed": "fast"}), "invalid",
     "speed must be a number"),
    ("unknown field", pack({"type": "joint", "q": Q_OK, "sped": 0.5}), "invalid",
     "unknown field 'sped'"),
    ("field on stop", pack({"type": "stop", "now": True}), "invalid", "unknown field 'now'"),
    ("map keyed by a list", b"\x81\x91\x01\x01", "malformed", "cannot be decoded"),
    ("nested too deeply", b"\x91" * 60_000 + b"\x01", "malformed", "nested too deeply"),
    ("nested over 16", b"\x91" * 17 + b"\x01", "malformed", "nested more than 16 deep"),
    ("too big for a goal", pack({"type": "joint", "q": [0.0] * 9000}), "malformed",
     "the limit is 65536"),
    ("non-string key", pack({1: "joint"}), "invalid", "keys must be strings"),
]


def test_bad_input_is_answered_and_the_motion_goes_on(arm: Arm) -> None:
    goal = arm.move_joints(FAR, speed=0.5, wait=False)
    for label, payload, code, text in BAD_INPUT:
        answer = raw_goal(arm, payload)
        assert answer.get("error") == code, (label, answer)
        assert text in answer["message"], (label, answer["message"])
    assert arm.state().mode == "moving"  # the goal in progress was not disturbed
    assert goal.wait(20) == "succeeded"


def test_rejected_goal_raises_request_error(arm: Arm) -> None:
    with pytest.raises(RequestError) as rejected:
        arm.move_joints([0.0, 9.0, 0.0, 0.0, 0.0, 0.0])
    assert rejected.value.code == "out_of_range"
    assert "joint j2" in rejected.value.message


# -- start-up, shutdown, duplicates ------------------------------------------------

def test_startup_commands_the_measured_pose() -> None:
    start = [0.3, 0.9, -1.1, 0.5, -0.4, 0.2]
    daemon = start_daemon("--backend", "mock", "--initial-q", *map(str, start))
    try:
        with daemon.arm() as arm:
            state = arm.state()
            np.testing.assert_allclose(state.q_cmd, start, atol=1e-12)
            np.testing.assert_allclose(state.q, start, atol=1e-12)
            assert state.mode == "idle"
            assert arm.info()["backend"] == "mock"
    finally:
        assert daemon.stop()[0] == 0


def test_sigterm_mid_motion_stops_and_exits_cleanly() -> None:
    daemon = start_daemon("--backend", "sim")
    with daemon.arm() as arm:
        recorder = Recorder(arm)
        arm.move_joints(FAR, wait=False)
        wait_for(lambda: arm.state().mode == "moving")
        time.sleep(0.3)
        started = time.monotonic()
        code, err = daemon.stop(signal.SIGTERM)
        elapsed = time.monotonic() - started
        recorder.close()
    assert code == 0, err
    assert elapsed < 5.0
    assert "stopped cleanly" in err
    assert "stopping" in recorder.modes()
    last = recorder.states[-1]
    assert np.max(np.abs(last.dq_cmd)) < 0.5  # it was braking when the publisher went away


def test_sigint_exits_cleanly() -> None:
    daemon = start_daemon("--backend", "mock")
    code, err = daemon.stop(signal.SIGINT)
    assert code == 0, err


def test_second_daemon_on_the_same_endpoint_fails_clearly(sim_daemon: Daemon) -> None:
    port = sim_daemon.endpoint.rsplit(":", 1)[1]
    result = subprocess.run(
        armd_command("--backend", "mock", "--name", "other", "--listen",
                     f"tcp/127.0.0.1:{port}"),
        capture_output=True, text=True, timeout=30,
    )
    assert result.returncode == 2
    assert "already in use" in result.stderr and "another armd" in result.stderr


def test_second_daemon_for_the_same_arm_on_this_machine_fails_clearly(sim_daemon: Daemon) -> None:
    # another port, no --connect: the two would never meet on zenoh, but they would
    # share this machine (and its serial ports)
    result = subprocess.run(
        armd_command("--backend", "mock", "--listen", f"tcp/127.0.0.1:{free_port()}"),
        capture_output=True, text=True, timeout=30,
    )
    assert result.returncode == 2
    assert (f"an armd for arm 'desk6' is already running on this machine "
            f"(pid {sim_daemon.process.pid})") in result.stderr


def test_an_arm_name_is_free_again_once_its_daemon_is_killed() -> None:
    first = start_daemon("--backend", "mock", "--name", "reused", name="reused")
    first.process.kill()  # no clean-up of any kind
    first.process.wait()
    second = start_daemon("--backend", "mock", "--name", "reused", name="reused")
    assert second.stop()[0] == 0


def test_second_daemon_for_an_arm_on_the_zenoh_network_fails_clearly() -> None:
    # a daemon for arm 'remote' elsewhere on the network (another machine: here a bare
    # zenoh session that answers info as that daemon would)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    elsewhere = plain_session(endpoint, listen=True)
    info = msgpack.packb({"arm": "remote"})
    queryable = elsewhere.declare_queryable(
        "armd/remote/info", lambda query: query.reply(query.key_expr, info))
    try:
        result = subprocess.run(
            armd_command("--backend", "mock", "--name", "remote", "--listen",
                         f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint),
            capture_output=True, text=True, timeout=30,
        )
    finally:
        queryable.undeclare()
        elsewhere.close()
    assert result.returncode == 2
    assert "an armd for arm 'remote' is already running on this zenoh network" in result.stderr


def test_stop_key_takes_any_payload(arm: Arm) -> None:
    goal = arm.move_joints(FAR, wait=False)
    wait_for(lambda: arm.state().mode == "moving")
    arm.session.put(arm.keys.stop, b"\xc1 not msgpack at all")
    with pytest.raises(GoalFailed):
        goal.wait(5)
    wait_for(lambda: arm.state().mode == "idle")


def test_waiting_on_a_goal_times_out_clearly(arm: Arm) -> None:
    goal = arm.move_joints(FAR, speed=0.3, wait=False)
    with pytest.raises(ArmdTimeout, match=f"goal {goal.id} still"):
        goal.wait(timeout=0.05)
    arm.stop(wait=True)


def test_client_without_daemon_says_so() -> None:
    with pytest.raises(NotConnected, match="no armd for arm 'nobody'"):
        Arm("nobody", f"tcp/127.0.0.1:{free_port()}", timeout=0.5)


def test_state_decimation() -> None:
    daemon = start_daemon("--backend", "mock", "--state-decimation", "10")
    try:
        with daemon.arm() as arm:
            assert arm.info()["state_rate"] == 50.0
            samples = [arm.state() for _ in range(20)]
        steps = np.diff([s.loop["ticks"] for s in samples])
        assert np.all(steps % 10 == 0) and np.min(steps) == 10  # every 10th tick, no other
    finally:
        assert daemon.stop()[0] == 0


def test_bad_initial_pose_is_a_configuration_error() -> None:
    for args, text in [(["0", "1"], "--initial-q has 2 values"),
                       (["0", "3.1", "-1.5", "1.8", "1.57", "0"], "outside the limits of joint j2"),
                       (["nan", "1", "-1", "1", "1", "0"], "--initial-q[0] must be finite")]:
        result = subprocess.run(
            armd_command("--backend", "mock", "--listen", f"tcp/127.0.0.1:{free_port()}",
                         "--initial-q", *args),
            capture_output=True, text=True, timeout=30,
        )
        assert result.returncode == 2, result.stderr
        assert text in result.stderr


def test_a_client_survives_a_daemon_restart() -> None:
    port = free_port()
    daemon = start_daemon("--backend", "mock", port=port)
    with daemon.arm() as arm:
        assert arm.move_joints(FAR).status == "succeeded"
        assert daemon.stop()[0] == 0
        daemon = start_daemon("--backend", "mock", port=port)  # starts at home again
        try:
            goal = arm.move_joints(FAR, speed=0.5, wait=False)
            assert goal.status in ("accepted", "active")  # not taken for the old run's goal
            assert goal.wait(20) == "succeeded"
            np.testing.assert_allclose(arm.state().q, FAR, atol=1e-9)
        finally:
            assert daemon.stop()[0] == 0


def test_waiting_on_a_goal_when_the_daemon_dies_says_so() -> None:
    daemon = start_daemon("--backend", "mock")
    with daemon.arm() as arm:
        goal = arm.move_joints(FAR, speed=0.2, wait=False)
        daemon.process.kill()
        daemon.process.wait()
        with pytest.raises((NotConnected, GoalFailed)):
            goal.wait(timeout=15)


def test_a_gripper_goal_on_an_arm_without_one_is_refused(arm: Arm) -> None:
    with pytest.raises(RequestError, match="desk6 has no gripper") as refused:
        arm.gripper("open")
    assert refused.value.code == "unknown_type"


def test_listening_beyond_loopback_from_a_config_file_is_logged(tmp_path: Path) -> None:
    config = tmp_path / "open.json5"
    port = free_port()
    config.write_text(f'{{mode: "peer", listen: {{endpoints: ["tcp/0.0.0.0:{port}"]}}, '
                      'scouting: {multicast: {enabled: false}, gossip: {enabled: false}}}')
    process = subprocess.Popen(armd_command("--zenoh-config", str(config), "--name", "open"),
                               cwd=REPO, text=True, stderr=subprocess.PIPE)
    try:
        assert process.stderr is not None
        deadline = time.monotonic() + 30
        for line in process.stderr:
            if "listening beyond this machine on tcp/0.0.0.0" in line:
                break
            assert time.monotonic() < deadline, "no warning"
        else:
            raise AssertionError("armd exited without the warning")
    finally:
        process.send_signal(signal.SIGTERM)
        process.communicate(timeout=20)


def test_the_clock_offset_to_the_daemon_is_measured(arm: Arm) -> None:
    offset = arm.clock_offset()
    assert abs(offset) < 0.05  # one machine, one monotonic clock: about zero (wide margin)
    state = arm.state()
    received = time.monotonic()
    assert -0.05 < received + offset - state.t < 0.5  # state's t is on the daemon's clock
