"""The PWM-serial backend through the daemon: the packets a servo controller would receive."""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import serial

from armd.bus import pwm
from armd.bus.calibration import Calibration, JointCalibration, save
from armd.bus.pwm_emulator import PwmController
from armd.errors import PacketError
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, armd_command, start_daemon

DESK6 = load_robot("desk6")
US_PER_RAD = 4000 / (2 * math.pi)


def pulses_of(q: np.ndarray) -> np.ndarray:
    """Pulse widths [µs] of the test's calibration: 1500 µs at home."""
    return np.rint(1500 + (np.asarray(q) - DESK6.home) * US_PER_RAD)


class Controller:
    """The servo controller's side of the line: collects and decodes every packet."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.frames: list[list[int]] = []  # one pulse list per complete set of channels
        self._current: dict[int, int] = {}
        self._running = True
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        buffer = b""
        while self._running:
            try:
                buffer += os.read(self.master, 4096)
            except OSError:
                return
            while len(buffer) >= pwm.PACKET_SIZE:
                channel, pulse = pwm.decode(buffer[:pwm.PACKET_SIZE])  # raises if misaligned
                buffer = buffer[pwm.PACKET_SIZE:]
                self._current[channel] = pulse
                if channel == DESK6.bus.ids[-1]:  # type: ignore[union-attr]
                    self.frames.append([self._current[c] for c in DESK6.bus.ids])  # type: ignore[union-attr]

    def close(self) -> None:
        self._running = False
        os.close(self.slave)
        os.close(self.master)


@pytest.fixture
def line(tmp_path: Path) -> Iterator[tuple[Controller, Daemon]]:
    """A kit whose servos were horned at 1500 µs with the arm at home."""
    joints = {name: JointCalibration(channel, 1500 - home * US_PER_RAD, 1, (500, 2500))
              for name, channel, home in zip(DESK6.joint_names, DESK6.bus.ids,  # type: ignore[union-attr]
                                             DESK6.home, strict=True)}
    file = tmp_path / "kit.json"
    save(Calibration("kit", "desk6", 4000, joints), file)
    controller = Controller()
    daemon = start_daemon("--backend", "serial", "--port", controller.port,
                          "--calibration", str(file))
    yield controller, daemon
    assert daemon.stop()[0] == 0
    controller.close()


def test_start_up_commands_the_parked_pose_then_moves_smoothly(
        line: tuple[Controller, Daemon]) -> None:
    controller, daemon = line
    assert controller.frames, "no packets"
    np.testing.assert_array_equal(controller.frames[0], pulses_of(np.array(DESK6.home)))
    goal = np.array(DESK6.home) + np.array([0.4, -0.3, 0.3, -0.5, -0.4, 0.6])
    with daemon.arm() as arm:
        before = arm.state()
        assert arm.move_joints(goal, speed=0.8, timeout=20).status == "succeeded"
        state = arm.state()
        missed = (state.loop["missed"] - before.loop["missed"]  # ticks the loop or the line
                  + state.raw["backend"]["skipped"] - before.raw["backend"]["skipped"])
        np.testing.assert_allclose(state.q, goal, atol=0.6 / US_PER_RAD)  # state = the pulses sent
        assert state.raw["backend"]["measured"] is False
    frames = np.array(controller.frames, dtype=float)
    np.testing.assert_array_equal(frames[-1], pulses_of(goal))
    steps = np.abs(np.diff(frames, axis=0))  # one frame per tick at 500 Hz
    allowed = DESK6.max_velocity * US_PER_RAD / DESK6.rate + 1.0
    # no jump anywhere: each tick within the speed limit; a tick the loop missed (this host
    # pauses) or the line skipped makes the next frame cover two ticks, never more
    beyond = np.any(steps > allowed, axis=1)
    assert beyond.sum() <= missed, (beyond.sum(), missed)
    assert np.all(steps <= allowed * (missed + 1))


def test_pwm_codec_vectors_and_bad_packets() -> None:
    assert pwm.encode(1, 1500) == bytes([0xFF, 0x01, 0x05, 0xDC, 0xE2])
    assert pwm.decode(pwm.encode(17, 2500)) == (17, 2500)
    assert pwm.angle_to_pulse(0.0) == 500 and pwm.angle_to_pulse(math.pi) == 2500
    assert pwm.angle_to_pulse(math.pi / 2) == 1500
    with pytest.raises(PacketError, match="bad checksum for servo 1"):
        pwm.decode(bytes([0xFF, 0x01, 0x05, 0xDC, 0x00]))
    with pytest.raises(PacketError, match="not a PWM-serial packet"):
        pwm.decode(bytes([0xFE, 0x01, 0x05, 0xDC, 0xE2]))
    with pytest.raises(ValueError, match=r"outside 500\.\.2500"):
        pwm.encode(1, 2600)
    rng = np.random.default_rng(5)
    for channel, pulse in zip(rng.integers(0, 255, 200), rng.integers(500, 2501, 200),
                              strict=True):
        assert pwm.decode(pwm.encode(int(channel), int(pulse))) == (channel, pulse)


def test_the_emulated_controller_keeps_each_channels_pulse_and_skips_bad_packets() -> None:
    with PwmController(range(6)) as controller, serial.Serial(controller.port, 115200) as line:
        line.write(pwm.encode(0, 1500) + pwm.encode(3, 2100))
        line.write(b"\x42\x17")  # line noise
        line.write(bytes([0xFF, 0x01, 0x05, 0xDC, 0x00]))  # a bad checksum
        line.write(pwm.encode(3, 900))  # a later pulse replaces the earlier one
        assert controller.wait_for_packets(3)
        line.write(pwm.encode(9, 1000))  # nothing is plugged into channel 9
        assert controller.wait_for_packets(4)
    assert controller.pulses() == {0: 1500, 3: 900, 9: 1000}
    assert controller.unknown_channels == {9}
    assert controller.bad == 2 and "bad checksum for servo 1" in controller.last_error
    assert controller.summary().startswith("pulses [µs] 0:1500 1:- 2:- 3:900 4:- 5:-")


def test_armd_emulate_desk6_is_a_pwm_controller_that_prints_the_daemons_pulses(
        tmp_path: Path) -> None:
    link = tmp_path / "ttyPWM"
    emulator = subprocess.Popen(armd_command("emulate", "--robot", "desk6", "--link", str(link)),
                                cwd=REPO, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert emulator.stdout is not None
        first = emulator.stdout.readline()
        assert "PWM-serial controller with channels [0, 1, 2, 3, 4, 5]" in first, first
        daemon = start_daemon("--backend", "serial", "--port", str(link),
                              "--calibration", "nominal")
        goal = np.array([0.3, 0.5, -0.4, 0.9, 0.5, -0.2])  # within ±90° of 1500 µs
        with daemon.arm() as arm:
            assert arm.move_joints(goal, timeout=20).status == "succeeded"
        time.sleep(2.5)  # a report a second, once the pulses changed
        assert daemon.stop()[0] == 0
    finally:
        emulator.terminate()
        out, err = emulator.communicate(timeout=10)
    assert emulator.returncode == 0, err
    expected = np.rint(1500 + goal * US_PER_RAD).astype(int)
    last = [line for line in out.splitlines() if "pulses [µs]" in line][-1]
    assert " ".join(f"{c}:{p}" for c, p in enumerate(expected)) in last, last
    assert "0 bad" in last
