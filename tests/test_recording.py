"""``armd record``, ``armd replay`` and ``armd plot`` against a simulated daemon.

The recording is read back with readers armd did not write (``mcap-ros2-support``
and ``rosbags``), and compared with the states a client saw live.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from armd.recording.file import RecordingWriter, read_recording
from armd.recording.plot import make_figures
from armd.recording.replay import ReplayError, check_playable
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, Recorder, armd_command, start_daemon

DESK6 = load_robot("desk6")
GOAL = [0.3, 0.6, -0.7, 0.2, 0.5, -0.3]


@pytest.fixture(scope="module")
def recorded(sim_daemon: Daemon, tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[tuple[Path, list[dict[str, Any]], Daemon]]:
    """A recording of a joint goal and a line, and the state samples a client saw meanwhile."""
    path = tmp_path_factory.mktemp("recording") / "goal_and_line.mcap"
    with sim_daemon.arm() as arm:
        arm.home(timeout=20)
        recorder = _record(sim_daemon, path)
        try:
            _wait_for_states(path)
            seen = Recorder(arm)
            arm.move_joints(GOAL, speed=0.8, timeout=20)
            arm.move_linear([0.0, 0.0, -0.05], relative=True, timeout=20)
            time.sleep(0.3)
            seen.close()
        finally:
            recorder.send_signal(signal.SIGTERM)
            _, err = recorder.communicate(timeout=20)
        assert recorder.returncode == 0, err
        assert "none dropped" in err, err
        yield path, [s.raw for s in seen.snapshot()[0]], sim_daemon


def _record(daemon: Daemon, path: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        armd_command("record", "--arm", daemon.name, "--connect", daemon.endpoint, "-o",
                     str(path), *extra),
        cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for_states(path: Path, timeout: float = 20.0) -> None:
    """Until the recorder has written its header (it is subscribed by then)."""
    deadline = time.monotonic() + timeout
    while not (path.exists() and path.stat().st_size > 0):
        assert time.monotonic() < deadline, "the recorder wrote nothing"
        time.sleep(0.05)
    time.sleep(0.5)


def test_joint_states_read_by_ros2_tools_are_the_states_seen_live(
        recorded: tuple[Path, list[dict[str, Any]], Daemon]) -> None:
    path, live, _ = recorded
    by_stamp = {round(s["wall"] * 1e9): s for s in live}
    matched = 0
    for message in read_ros2_messages(str(path), topics=["/joint_states"]):
        joint_state = message.ros_msg
        stamp = joint_state.header.stamp.sec * 1_000_000_000 + joint_state.header.stamp.nanosec
        sample = by_stamp.get(stamp)
        if sample is None:
            continue  # before or after the live client listened
        matched += 1
        assert list(joint_state.name) == [j.name for j in DESK6.joints]
        np.testing.assert_array_equal(joint_state.position, sample["q"])
        np.testing.assert_array_equal(joint_state.velocity, sample["dq"])
    assert matched >= 0.99 * len(live)  # every sample the client saw
    moved = [s for s in live if s["mode"] == "moving"]
    assert len(moved) > 100  # the goal and the line are in it


def test_the_tool_pose_is_on_tf_and_armd_s_own_messages_are_beside(
        recorded: tuple[Path, list[dict[str, Any]], Daemon]) -> None:
    path, live, _ = recorded
    by_stamp = {round(s["wall"] * 1e9): s for s in live}
    store = get_typestore(Stores.ROS2_HUMBLE)
    topics: set[str] = set()
    with AnyReader([path], default_typestore=store) as reader:
        topics = {connection.topic for connection in reader.connections}
        tf = [c for c in reader.connections if c.topic == "/tf"]
        checked = 0
        for connection, _, raw in reader.messages(connections=tf):
            message = reader.deserialize(raw, connection.msgtype)
            [transform] = message.transforms
            stamp = transform.header.stamp.sec * 1_000_000_000 + transform.header.stamp.nanosec
            if stamp in by_stamp:
                p = transform.transform.translation
                np.testing.assert_allclose([p.x, p.y, p.z], by_stamp[stamp]["ee"]["p"])
                assert transform.child_frame_id == DESK6.tool_frame
                checked += 1
        assert checked > 100
    assert {"/joint_states", "/tf", "/armd/desk6/state", "/armd/desk6/event"} <= topics
    recording = read_recording(path)
    assert recording.truncated is None and recording.info["robot"] == "desk6"
    statuses = [e["status"] for e in recording.messages["event"] if e.get("kind") == "goal"]
    assert statuses.count("succeeded") >= 2  # the joint goal and the line


def test_sigterm_closes_the_file_with_its_index(
        recorded: tuple[Path, list[dict[str, Any]], Daemon]) -> None:
    path, _, _ = recorded
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 0


def test_a_recording_cut_short_by_a_crash_reads_up_to_its_last_chunk(
        sim_daemon: Daemon, tmp_path: Path) -> None:
    path = tmp_path / "crashed.mcap"
    recorder = _record(sim_daemon, path)
    try:
        deadline = time.monotonic() + 30
        while not path.exists() or path.stat().st_size < 600_000:  # a chunk or more written
            assert time.monotonic() < deadline and recorder.poll() is None
            time.sleep(0.1)
    finally:
        recorder.kill()  # no clean-up: as a crash or a power cut of the recorder
        recorder.communicate(timeout=10)
    recording = read_recording(path)
    assert recording.truncated is not None  # said so
    seqs = [s["seq"] for s in recording.states]
    assert len(seqs) > 100 and seqs == sorted(seqs)  # the chunks before the cut, in order


def test_replay_brings_the_arm_to_the_start_then_follows_the_recorded_path(
        recorded: tuple[Path, list[dict[str, Any]], Daemon]) -> None:
    path, _, daemon = recorded
    recording = read_recording(path)
    with daemon.arm() as arm:
        arm.move_joints(DESK6.home, timeout=20)
        seen = Recorder(arm)
        try:
            result = subprocess.run(
                armd_command("replay", str(path), "--arm", daemon.name, "--connect",
                             daemon.endpoint), cwd=REPO, capture_output=True, text=True,
                timeout=120)
        finally:
            seen.close()
    assert result.returncode == 0, result.stderr
    replayed = np.array([s.q for s in seen.snapshot()[0] if s.mode == "streaming"])
    original = recording.series("q")[[s["mode"] != "idle" for s in recording.states]]
    assert len(replayed) > 100
    # the same path (at its own time): every original pose is near a replayed one and back
    gap = np.linalg.norm(original[:, None, :] - replayed[None, :, :], axis=2)
    assert gap.min(axis=1).max() < 0.03, gap.min(axis=1).max()
    assert gap.min(axis=0).max() < 0.03, gap.min(axis=0).max()


def test_replay_refuses_another_robot_or_a_path_outside_the_limits(tmp_path: Path) -> None:
    recording = _recording(tmp_path, DESK6.joints[1].position[1] + 0.1)
    so101 = {"robot": "so101", "arm": "so101", "joints": []}
    with pytest.raises(ReplayError, match="robot 'desk6'; arm 'so101' is a 'so101'"):
        check_playable(recording, so101)
    with pytest.raises(ReplayError, match=f"joint {DESK6.joints[1].name} goes to"):
        check_playable(recording, _info())


def test_replay_of_another_robot_s_recording_is_refused_by_the_command(
        tmp_path: Path) -> None:
    daemon = start_daemon("--robot", "so101", "--backend", "mock", name="so101")
    try:
        path = tmp_path / "desk6.mcap"
        _recording(tmp_path, 0.0, path)
        result = subprocess.run(
            armd_command("replay", str(path), "--arm", daemon.name, "--connect",
                         daemon.endpoint), cwd=REPO, capture_output=True, text=True, timeout=60)
        assert result.returncode == 1
        assert "the recording is of robot 'desk6'" in result.stderr, result.stderr
    finally:
        daemon.stop()


def _info() -> dict[str, Any]:
    return {"robot": "desk6", "arm": "desk6", "tool_frame": DESK6.tool_frame,
            "joints": [{"name": j.name, "position": list(j.position), "velocity": j.velocity,
                        "acceleration": j.acceleration, "jerk": j.jerk} for j in DESK6.joints]}


def _recording(tmp_path: Path, joint1: float, path: Path | None = None) -> Any:
    """A short recording written directly, joint 1 moving to ``joint1`` [rad]."""
    path = path or tmp_path / "made.mcap"
    writer = RecordingWriter(path, "desk6", _info())
    for k in range(50):
        q = list(DESK6.home)
        q[1] = DESK6.home[1] + (joint1 - DESK6.home[1]) * k / 49
        state = {"t": k * 0.01, "wall": 1.7e9 + k * 0.01, "seq": k + 1, "mode": "moving",
                 "q": q, "dq": [0.0] * 6, "q_cmd": q, "dq_cmd": [0.0] * 6, "ddq_cmd": [0.0] * 6,
                 "ee": {"p": [0.3, 0.0, 0.3], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}}
        writer.write("state", msgpack.packb(state), int((1.7e9 + k * 0.01) * 1e9))
    writer.close()
    return read_recording(path)


def test_plot_writes_every_figure_with_its_axes(
        recorded: tuple[Path, list[dict[str, Any]], Daemon], tmp_path: Path) -> None:
    path, _, _ = recorded
    result = subprocess.run(armd_command("plot", str(path), "--out", str(tmp_path)), cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    names = [f"joint_{j.name}" for j in DESK6.joints] + ["tool_path", "tracking", "loop"]
    for name in names:
        png = tmp_path / f"{path.stem}_{name}.png"
        assert png.stat().st_size > 20_000, name  # a drawn figure, not an empty canvas
    axes = {name: len(figure.axes) for name, figure in make_figures(read_recording(path)).items()}
    assert axes == {**{f"joint_{j.name}": 4 for j in DESK6.joints}, "tool_path": 3,
                    "tracking": 1, "loop": 2}


def test_a_recording_reads_past_anything_a_client_sent_on_stream(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mcap"
    writer = RecordingWriter(path, "desk6", _info())
    writer.write("stream", b"\xc1 not msgpack", 1)  # anyone may put anything on stream
    writer.write("stream", msgpack.packb({"type": "joint", "q": [0.0] * 6}), 2)
    writer.close()
    recording = read_recording(path)
    assert [m["type"] for m in recording.messages["stream"]] == ["joint"]
