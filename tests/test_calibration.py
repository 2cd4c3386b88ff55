"""``armd calibrate`` against the STS emulator on a real pty; LeRobot import; calibration files."""

from __future__ import annotations

import asyncio
import errno
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np
import pytest

from armd.bus import calibrate, calibration
from armd.bus.calibration import Calibration, JointCalibration
from armd.bus.emulator import VirtualBus
from armd.errors import ConfigError
from armd.robot import Robot, load_robot
from tests.conftest import REPO

IDS = (1, 2, 3, 4, 5, 6)
#: The zero pose of the test arm [ticks], by id.
ZERO = {1: 2000, 2: 2100, 3: 1900, 4: 2048, 5: 2048, 6: 1500}
#: The range each joint is moved through [ticks], by id.  wrist_flex (4) is narrower than
#: the model's limits (+-1.658 rad = +-1081 ticks): the only joint that must be warned about.
RANGES = {1: (700, 3300), 2: (900, 3300), 3: (790, 3010), 4: (900, 3100), 5: (200, 3950),
          6: (1380, 2900)}

Step = Callable[[str], Awaitable[str]]
T = TypeVar("T")


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("so101")


@pytest.fixture
def bus() -> Iterator[VirtualBus]:
    with VirtualBus(IDS) as virtual:
        yield virtual


def move_to(bus: VirtualBus, servo_id: int, ticks: int) -> None:
    """Turn a servo by hand to ``ticks`` (the emulator's push is relative)."""
    bus.push(servo_id, ticks - bus.position(servo_id))


#: Longest a scripted calibration may take [s] (it takes ~2 s; a hang fails with its prompts).
FLOW_TIMEOUT = 30.0
#: Longest the sampler may take to read the bus twice [s] (it reads at 50 Hz).
SAMPLED_TIMEOUT = 10.0


def _sampled_message(bus: VirtualBus, target: int, timeout: float) -> str:
    return (f"the sampler stopped reading: the emulator got {bus.requests} requests, "
            f"not {target}, in {timeout} s")


async def seen_by_client(bus: VirtualBus, requests: int = 2,
                         timeout: float = SAMPLED_TIMEOUT) -> None:
    """Wait until the emulator has received ``requests`` more packets.

    The sampler sends one SYNC_READ at a time, so once two more have arrived, the answer
    to the first (which saw the state at the time of the call) has been recorded.
    """
    target = bus.requests + requests
    deadline = time.monotonic() + timeout
    while bus.requests < target:
        assert time.monotonic() < deadline, _sampled_message(bus, target, timeout)
        await asyncio.sleep(0.005)


def seen_by_process(bus: VirtualBus, requests: int = 2,
                    timeout: float = SAMPLED_TIMEOUT) -> None:
    """:func:`seen_by_client` for a client in another process (blocks this thread)."""
    target = bus.requests + requests
    deadline = time.monotonic() + timeout
    while bus.requests < target:
        assert time.monotonic() < deadline, _sampled_message(bus, target, timeout)
        time.sleep(0.005)


class Script:
    """A scripted user: each prompt runs the next step and returns what it types."""

    def __init__(self, steps: list[Step]) -> None:
        self.steps = steps
        self.prompts: list[str] = []

    async def __call__(self, prompt: str) -> str:
        self.prompts.append(prompt)
        assert self.steps, f"unexpected prompt {prompt!r}"
        return await self.steps.pop(0)(prompt)


def zero_pose(bus: VirtualBus, zero: dict[int, int] = ZERO) -> Step:
    async def step(prompt: str) -> str:
        assert "Enter" in prompt
        for servo_id, ticks in zero.items():
            move_to(bus, servo_id, ticks)
        return ""
    return step


def sweep(bus: VirtualBus, servo_id: int, *positions: int, also: dict[int, int] | None = None,
          answer: str = "") -> Step:
    """Move one joint through ``positions`` [ticks] (default: its range, via its zero)."""
    low, high = RANGES[servo_id]
    path = positions or (low, ZERO[servo_id], high, ZERO[servo_id])

    async def step(prompt: str) -> str:
        assert "whole range" in prompt
        for other, ticks in (also or {}).items():
            move_to(bus, other, ticks)
        for ticks in path:
            move_to(bus, servo_id, ticks)
            await seen_by_client(bus)
        return answer
    return step


def typed(answer: str) -> Step:
    async def step(prompt: str) -> str:
        return answer
    return step


def full_script(bus: VirtualBus) -> list[Step]:
    return [zero_pose(bus), *(sweep(bus, i) for i in IDS)]


def within(timeout: float, run: Callable[[], T], hung: Callable[[], str]) -> T:
    """``run()`` in a thread given ``timeout`` [s] to return; its result or its exception.

    A hang fails the test with ``hung()`` (what it reached) instead of running into
    pytest's timeout, which cannot stop an event loop whose tasks ignore cancellation.
    """
    results: list[T] = []
    errors: list[BaseException] = []

    def target() -> None:
        try:
            results.append(run())
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    thread = threading.Thread(target=target, name="test-calibration-flow", daemon=True)
    thread.start()
    thread.join(timeout)
    assert not thread.is_alive(), f"did not finish in {timeout} s: {hung()}"
    if errors:
        raise errors[0]
    return results[0]


def run_main(args: list[str], script: Script,
             timeout: float = FLOW_TIMEOUT) -> tuple[int, str]:
    """``calibrate.main`` with the scripted user, given ``timeout`` [s] to end.

    (After a hang, the bus fixture closes the port, which ends the stuck flow with a
    bus error.)
    """
    lines: list[str] = []
    code = within(timeout, lambda: calibrate.main(args, ask=script, out=lines.append),
                  lambda: (f"armd calibrate; prompts answered: {script.prompts}, steps left: "
                           f"{len(script.steps)}; output:\n" + "\n".join(lines)))
    return code, "\n".join(lines)


# -- (a) the interactive flow ------------------------------------------------------


def test_interactive_calibration(bus: VirtualBus, robot: Robot, tmp_path: Path) -> None:
    out = tmp_path / "arm7.json"
    script = Script(full_script(bus))
    code, text = run_main(["--port", bus.port, "--name", "arm7", "--out", str(out)], script)
    assert code == 0, text
    assert not script.steps
    assert [p.split(" through")[0] for p in script.prompts[1:]] == [
        f"Move {name}" for name in robot.joint_names]
    loaded = calibration.load(out)
    assert (loaded.arm, loaded.robot, loaded.ticks_per_turn) == ("arm7", "so101", 4096)
    for name, servo_id in zip(robot.joint_names, IDS, strict=True):
        joint = loaded.joints[name]
        assert joint.servo_id == servo_id
        assert joint.offset == ZERO[servo_id]
        assert joint.range == RANGES[servo_id]
        assert joint.direction == 1 and joint.homing_offset == 0
    ticks = loaded.mapping(robot.joint_names)
    at_zero = ticks.to_radians(np.array([bus.position(i) for i in IDS], dtype=float))
    np.testing.assert_allclose(at_zero, 0.0, atol=1e-9)
    lifted = ticks.to_radians(np.array([ZERO[i] + 1024 for i in IDS], dtype=float))
    np.testing.assert_allclose(lifted, np.pi / 2)
    warned = [line for line in text.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and "wrist_flex" in warned[0]
    assert "offset [ticks]" in text and "wrist_roll" in text
    assert "torque is still OFF" in text
    assert all(bus.read_register(i, "torque_enable") == 0 for i in IDS)


class SlowBus:
    """A bus client's SYNC_READ that takes a while and swallows a cancel.

    As a transaction does on Python 3.11 when the cancel lands just as the reply
    arrives (``asyncio.wait_for`` then returns the reply instead of raising).
    """

    def __init__(self) -> None:
        self.reading = asyncio.Event()
        self.cancelled = 0

    async def sync_read(self, first: str, length: int, ids: Iterable[int]
                        ) -> dict[int, tuple[dict[str, int], None]]:
        self.reading.set()
        try:
            await asyncio.sleep(0.005)
        except asyncio.CancelledError:
            self.cancelled += 1
        self.reading.clear()
        return {i: ({first: 2048}, None) for i in ids}


def test_sampler_stops_while_a_read_is_in_flight() -> None:
    """Stopping never cancels a transaction, so a swallowed cancel cannot hang it."""
    bus = SlowBus()
    sampler = calibrate.Sampler(cast(Any, bus), IDS, 4096, period=0.001)

    async def scenario() -> None:
        async with sampler:
            await sampler.wait(3)
            bus.reading.clear()
            await asyncio.wait_for(bus.reading.wait(), 5)  # the sampler is mid-read
        with pytest.raises(TimeoutError, match=r"0 of 1 sampling rounds in 0\.05 s"):
            await sampler.wait(1, timeout=0.05)  # stopped: nothing more is read

    within(10, lambda: asyncio.run(scenario()),
           lambda: f"Sampler.stop() with a read in flight ({sampler.count} rounds read)")
    assert bus.cancelled == 0
    assert sampler.measured(1) == calibrate.Measured(2048, 2048, sampler.count, False)


def test_torque_is_turned_off_and_a_bad_range_is_measured_again(
        bus: VirtualBus, robot: Robot, tmp_path: Path) -> None:
    for servo_id in IDS:
        bus.write_register(servo_id, "torque_enable", 1)
    out = tmp_path / "cal.json"
    steps = full_script(bus)
    # far too small a move, and the elbow knocked away from its zero pose meanwhile
    steps.insert(1, sweep(bus, 1, ZERO[1] - 20, ZERO[1] + 20, also={3: 2800}))
    steps.insert(4, sweep(bus, 3, 3500))  # so its range misses the zero pose
    script = Script(steps)
    code, text = run_main(["--port", bus.port, "--out", str(out),
                           "--invert", "elbow_flex"], script)
    assert code == 0, text
    assert "shoulder_pan: moved only 3.5 deg" in text
    assert "does not hold its zero pose (1900 ticks)" in text
    assert "again" in script.prompts[2] and "again" in script.prompts[5]
    loaded = calibration.load(out)
    assert loaded.joints["shoulder_pan"].range == RANGES[1]
    assert loaded.joints["elbow_flex"].direction == -1
    ticks = loaded.mapping(["elbow_flex"])
    assert float(ticks.to_radians(np.array([ZERO[3] + 100.0]))[0]) < 0


def test_keep_accepts_a_range_that_failed_its_check(bus: VirtualBus, tmp_path: Path) -> None:
    steps = full_script(bus)
    steps[1:2] = [sweep(bus, 1, ZERO[1] - 20, ZERO[1] + 20), typed("keep")]
    code, text = run_main(["--port", bus.port, "--out", str(tmp_path / "c.json")],
                          Script(steps))
    assert code == 0, text
    assert calibration.load(tmp_path / "c.json").joints["shoulder_pan"].range == (1980, 2020)


def test_missing_servo_is_named(bus: VirtualBus, tmp_path: Path) -> None:
    bus.remove(3)
    out = tmp_path / "cal.json"
    code, text = run_main(["--port", bus.port, "--out", str(out)], Script([]))
    assert code == 1
    assert "no answer from servo id 3 (elbow_flex)" in text and "armd scan" in text
    assert not out.exists()


def test_quit_writes_nothing(bus: VirtualBus, tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    code, text = run_main(["--port", bus.port, "--out", str(out)],
                          Script([zero_pose(bus), typed("quit")]))
    assert code == 1 and "not saved" in text
    assert not out.exists()


def test_invert_names_a_joint(bus: VirtualBus) -> None:
    with pytest.raises(ConfigError, match="elbow: not a joint of so101"):
        calibrate.main(["--port", bus.port, "--invert", "elbow"], ask=Script([]),
                       out=lambda _: None)


def test_port_is_required(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--port"):
        calibrate.main(["--out", str(tmp_path / "x.json")])


class Terminal:
    """A subprocess's stdout read in a thread, to wait for its prompts."""

    def __init__(self, process: subprocess.Popen[str]) -> None:
        self.process = process
        self.text = ""
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        while chunk := self.process.stdout.read(1):
            with self._lock:
                self.text += chunk

    def wait_for(self, needle: str, count: int, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while self.text.count(needle) < count:
            assert time.monotonic() < deadline, f"no {needle!r} #{count} in:\n{self.text}"
            time.sleep(0.01)

    def type(self, line: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()


def test_cli_reads_the_terminal(bus: VirtualBus, tmp_path: Path) -> None:
    """The real command line, answering on stdin: input never stops the sampling."""
    out = tmp_path / "cal.json"
    process = subprocess.Popen(
        [sys.executable, "-m", "armd.cli", "calibrate", "--port", bus.port, "--out", str(out)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    terminal = Terminal(process)
    try:
        terminal.wait_for("press Enter: ", 1)
        for servo_id, ticks in ZERO.items():
            move_to(bus, servo_id, ticks)
        terminal.type("")
        for n, servo_id in enumerate(IDS, start=2):
            terminal.wait_for("press Enter: ", n)
            high = RANGES[servo_id][1]
            for ticks in (ZERO[servo_id] + (high - ZERO[servo_id]) // 2, high):
                move_to(bus, servo_id, ticks)
                seen_by_process(bus)  # sampled while the prompt waits
            terminal.type("")
        assert process.wait(timeout=30) == 0, terminal.text + process.communicate()[1]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    loaded = calibration.load(out)
    for name, servo_id in zip(load_robot("so101").joint_names, IDS, strict=True):
        assert loaded.joints[name].offset == ZERO[servo_id]
        assert loaded.joints[name].range == (ZERO[servo_id], RANGES[servo_id][1])
    assert "torque is still OFF" in terminal.text


# -- (b) LeRobot import ----------------------------------------------------------------

LEROBOT_SO101 = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1470,
                     "range_min": 758, "range_max": 3292},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 157,
                      "range_min": 612, "range_max": 3401},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": 1105,
                   "range_min": 882, "range_max": 3100},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": -1093,
                   "range_min": 850, "range_max": 3236},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": 1614,
                   "range_min": 142, "range_max": 3987},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1407,
                "range_min": 2037, "range_max": 3521},
}


def write_json(path: Path, message: Any) -> Path:
    path.write_text(json.dumps(message, indent=4))
    return path


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "armd.cli", "calibrate", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, **(env or {})})


def test_import_lerobot_cli(tmp_path: Path, robot: Robot) -> None:
    source = write_json(tmp_path / "my_awesome_follower_arm.json", LEROBOT_SO101)
    result = run_cli("--import-lerobot", str(source), "--name", "follower",
                     env={"ARMD_CALIBRATION_DIR": str(tmp_path / "state")})
    assert result.returncode == 0, result.stdout + result.stderr
    out = tmp_path / "state" / "follower.json"
    assert f"to {out}" in result.stdout and "model limits [rad]" in result.stdout
    message = json.loads(out.read_text())
    assert message["format"] == "armd-calibration" and message["source"] == "lerobot"
    assert list(message["joints"]) == list(robot.joint_names)
    loaded = calibration.load(out)
    assert (loaded.arm, loaded.robot) == ("follower", "so101")
    pan = loaded.joints["shoulder_pan"]
    assert pan == JointCalibration(1, (758 + 3292) / 2, 1, (758, 3292), -1470)
    direct = calibration.load(source)
    assert direct.joints == loaded.joints
    # zero: mid-range for the joints (LeRobot's degrees), the closed end for the gripper
    zero = np.array([m["range_min"] if name == "gripper" else (m["range_min"] + m["range_max"]) / 2
                     for name, m in LEROBOT_SO101.items()])
    ticks = loaded.mapping(robot.joint_names)
    np.testing.assert_allclose(ticks.to_radians(zero), 0.0, atol=1e-12)


def test_import_replaces_a_previous_file_keeping_a_backup(tmp_path: Path) -> None:
    source = write_json(tmp_path / "lr.json", LEROBOT_SO101)
    out = tmp_path / "cal.json"
    out.write_text("old")
    lines: list[str] = []
    assert calibrate.main(["--import-lerobot", str(source), "--out", str(out)],
                          out=lines.append) == 0
    assert (tmp_path / "cal.json.bak").read_text() == "old"
    assert calibration.load(out).source == "lerobot"


# -- (c) bad files ---------------------------------------------------------------------


def lerobot_with(motor: str, **changes: Any) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(json.dumps(LEROBOT_SO101))
    for key, value in changes.items():
        if value is None:
            del message[motor][key]
        else:
            message[motor][key] = value
    return message


@pytest.mark.parametrize(("changes", "pattern"), [
    ({"range_max": None}, r"motor 'gripper': range_max must be an integer, got None"),
    ({"drive_mode": 2}, r"motor 'gripper' needs drive_mode 0 or 1"),
    ({"id": "6"}, r"motor 'gripper': id must be an integer, got '6'"),
    ({"range_min": 3600}, r"range_min < range_max"),
])
def test_bad_lerobot_files_name_the_field(tmp_path: Path, changes: dict[str, Any],
                                          pattern: str) -> None:
    path = write_json(tmp_path / "bad.json", lerobot_with("gripper", **changes))
    with pytest.raises(ConfigError, match=pattern):
        calibration.load(path)


def test_bad_armd_files(tmp_path: Path) -> None:
    good = tmp_path / "good.json"
    calibration.save(Calibration("a", "so101", 4096, {
        "shoulder_pan": JointCalibration(1, 2048.0, 1, (100, 4000))}), good)
    message = json.loads(good.read_text())
    message["joints"]["shoulder_pan"]["direction"] = 2
    with pytest.raises(ConfigError, match="direction 1 or -1"):
        calibration.load(write_json(tmp_path / "dir.json", message))
    del message["joints"]["shoulder_pan"]["range"]
    with pytest.raises(ConfigError, match="range"):
        calibration.load(write_json(tmp_path / "range.json", message))
    with pytest.raises(ConfigError, match="no calibration at"):
        calibration.load(tmp_path / "absent.json")
    (tmp_path / "garbage.json").write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read"):
        calibration.load(tmp_path / "garbage.json")


def test_lerobot_names_must_match_the_robot(tmp_path: Path, robot: Robot) -> None:
    message: dict[str, Any] = json.loads(json.dumps(LEROBOT_SO101))
    message["jaw"] = message.pop("gripper")
    path = write_json(tmp_path / "koch.json", message)
    with pytest.raises(ConfigError, match="unknown jaw; missing gripper"):
        calibrate.import_lerobot(robot, path, "arm")
    result = run_cli("--import-lerobot", str(path), "--out", str(tmp_path / "out.json"))
    assert result.returncode == 2
    assert "unknown jaw; missing gripper" in result.stderr
    assert not (tmp_path / "out.json").exists()


def test_lerobot_ids_must_match_the_bus_map(tmp_path: Path, robot: Robot) -> None:
    path = write_json(tmp_path / "ids.json", lerobot_with("gripper", id=7))
    with pytest.raises(ConfigError, match="gripper has id 7, the bus map says 6"):
        calibrate.import_lerobot(robot, path, "arm")


# -- (d) files and the tick map ----------------------------------------------------------


def random_calibration(rng: np.random.Generator, names: tuple[str, ...]) -> Calibration:
    joints = {}
    for i, name in enumerate(names):
        low = int(rng.integers(0, 2000))
        high = int(rng.integers(low + 1, 4096))
        offset = float(rng.uniform(low, high))
        homing = None if rng.random() < 0.5 else int(rng.integers(-2047, 2048))
        joints[name] = JointCalibration(i + 1, offset, int(rng.choice([-1, 1])), (low, high),
                                        homing)
    return Calibration("arm", "so101", 4096, joints)


def test_save_load_round_trip(tmp_path: Path, robot: Robot) -> None:
    rng = np.random.default_rng(7)
    for n in range(20):
        original = random_calibration(rng, robot.joint_names)
        path = tmp_path / f"{n}.json"
        calibration.save(original, path)
        assert calibration.load(path) == original


def test_tick_map_is_invertible(robot: Robot) -> None:
    rng = np.random.default_rng(1234)
    for _ in range(200):
        ticks = random_calibration(rng, robot.joint_names).mapping(robot.joint_names)
        q = rng.uniform(robot.lower, robot.upper)
        np.testing.assert_allclose(ticks.to_radians(ticks.to_ticks(q)), q, atol=1e-12)
        raw = rng.uniform(0, 4095, size=robot.dof)
        np.testing.assert_allclose(ticks.to_ticks(ticks.to_radians(raw)), raw, atol=1e-9)
        low, high = ticks.range_radians()
        assert np.all(low < high)
        np.testing.assert_allclose(np.abs(high - low),
                                   (ticks.high - ticks.low) * 2 * np.pi / 4096)


def test_a_range_across_the_servo_wrap_is_refused(bus: VirtualBus, tmp_path: Path) -> None:
    steps = full_script(bus)
    steps.insert(5, sweep(bus, 5, 300, 3900, 100, 4000, 2048))  # jumps of most of a turn
    script = Script(steps)
    code, text = run_main(["--port", bus.port, "--out", str(tmp_path / "c.json")], script)
    assert code == 0, text
    assert "wrist_roll: the position jumped across the servo's 0/4095 wrap" in text
    assert calibration.load(tmp_path / "c.json").joints["wrist_roll"].range == RANGES[5]


# -- (d) a save that fails keeps the previous calibration --------------------------------


def file_size_limit(limit: int) -> Callable[[], None]:
    """A ``preexec_fn``: files larger than ``limit`` bytes cannot be written (EFBIG).

    SIGXFSZ is ignored, as the kernel would otherwise kill the process instead of
    failing the write.
    """
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_a_file_size_limit_keeps_the_previous_calibration(tmp_path: Path) -> None:
    """`armd calibrate` with writes failing (EFBIG): old file byte-identical, exit 1, one line."""
    source = write_json(tmp_path / "lr.json", LEROBOT_SO101)
    out = tmp_path / "cal.json"
    assert run_cli("--import-lerobot", str(source), "--out", str(out)).returncode == 0
    before = out.read_bytes()
    result = subprocess.run(
        [sys.executable, "-m", "armd.cli", "calibrate", "--import-lerobot", str(source),
         "--name", "other", "--out", str(out)], cwd=REPO, capture_output=True, text=True,
        timeout=60, preexec_fn=file_size_limit(len(before) // 2))
    assert result.returncode == 1, result.stdout + result.stderr
    assert result.stdout == (f"armd calibrate: cannot write the calibration to {out}: "
                             "File too large; the previous calibration there is unchanged\n")
    assert "Traceback" not in result.stderr, result.stderr
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", "lr.json"]


def full_disk(monkeypatch: pytest.MonkeyPatch, folder: Path, call: str = "write") -> None:
    """``os.<call>`` fails with ENOSPC on files under ``folder`` (others work as before)."""
    real = getattr(os, call)

    def failing(fd: int, *args: Any) -> Any:
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(folder)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd, *args)
    monkeypatch.setattr(os, call, failing)


@pytest.mark.parametrize("call", ["write", "fsync"])
def test_a_full_disk_after_the_interactive_flow_keeps_the_previous_calibration(
        bus: VirtualBus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, call: str) -> None:
    out = tmp_path / "cal.json"
    out.write_text('{"previous": true}\n')
    full_disk(monkeypatch, tmp_path, call)
    code, text = run_main(["--port", bus.port, "--out", str(out)], Script(full_script(bus)))
    assert code == 1, text
    assert text.splitlines()[-1] == (f"armd calibrate: cannot write the calibration to {out}: "
                                     "No space left on device; the previous calibration "
                                     "there is unchanged")
    assert out.read_text() == '{"previous": true}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]


def test_a_failed_first_save_writes_nothing(tmp_path: Path, robot: Robot,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    full_disk(monkeypatch, tmp_path)
    path = tmp_path / "new.json"
    with pytest.raises(calibration.SaveError, match="No space left on device; nothing was"):
        calibration.save(random_calibration(np.random.default_rng(3), robot.joint_names), path)
    assert list(tmp_path.iterdir()) == []


def test_the_backup_is_a_copy_where_hard_links_fail(tmp_path: Path, robot: Robot,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    def no_link(*_: Any) -> None:
        raise OSError(errno.EPERM, os.strerror(errno.EPERM))
    monkeypatch.setattr(os, "link", no_link)
    path = tmp_path / "c.json"
    rng = np.random.default_rng(5)
    first, second = (random_calibration(rng, robot.joint_names) for _ in range(2))
    assert calibration.save(first, path, backup=True) is None
    assert calibration.save(second, path, backup=True) == tmp_path / "c.json.bak"
    assert calibration.load(tmp_path / "c.json.bak") == first
    assert calibration.load(path) == second
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "c.json.bak"]
