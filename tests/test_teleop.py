"""Keyboard teleoperation: the key decoder, the controller against a real daemon, and the real
``armd-teleop`` program in a pseudo-terminal (keys written to the master, readout read back)."""

from __future__ import annotations

import fcntl
import os
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from armd.client import Arm, ArmState
from armd.teleop.keyboard import (
    Key,
    KeyDecoder,
    Teleop,
    quat_to_rpy,
    stream_text,
    terminal_size,
)
from tests.conftest import REPO, Daemon

ANSI = re.compile(rb"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[()][0-9A-B]")


def names(keys: list[Key]) -> list[str]:
    return [k.name for k in keys]


def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def wait_mode(arm: Arm, modes: tuple[str, ...], timeout: float = 10.0) -> ArmState:
    deadline = time.monotonic() + timeout
    while True:
        state = arm.state()
        if state.mode in modes:
            return state
        assert time.monotonic() < deadline, f"mode {state.mode}, wanted {modes}"


def wait_rest(arm: Arm, timeout: float = 10.0) -> ArmState:
    """The arm idle and not moving."""
    deadline = time.monotonic() + timeout
    while True:
        state = arm.state()
        if state.mode == "idle" and np.max(np.abs(state.dq_cmd)) < 1e-6:
            return state
        assert time.monotonic() < deadline, f"not at rest: mode {state.mode}"


# -- the decoder ------------------------------------------------------------------


def test_decoder_turns_bytes_into_keys() -> None:
    decoder = KeyDecoder()
    assert names(decoder.feed(b"aZ1+ \t\r\x03\x7f\x01")) == [
        "a", "Z", "1", "+", "space", "tab", "enter", "ctrl-c", "backspace", "ctrl-a"]
    assert names(decoder.feed(b"\x1b[A\x1b[B\x1b[C\x1b[D\x1bOA\x1bOD\x1b[Z")) == [
        "up", "down", "right", "left", "up", "left", "shift-tab"]
    assert names(decoder.feed(b"\x1b[5~\x1b[6~\x1b[1;5C\x1b[H\x1bx")) == [
        "pageup", "pagedown", "right", "home", "alt-x"]
    assert names(decoder.feed("é°".encode())) == ["é", "°"]
    assert not decoder.pending


def test_decoder_joins_sequences_split_across_reads() -> None:
    decoder = KeyDecoder()
    assert decoder.feed(b"d\x1b") == [Key("d", b"d")]
    assert decoder.pending
    assert decoder.feed(b"[") == []
    assert decoder.feed(b"1;2") == []
    assert decoder.feed(b"Dx") == [Key("left", b"\x1b[1;2D"), Key("x", b"x")]
    assert decoder.feed(b"\x1bO") == [] and decoder.feed(b"C") == [Key("right", b"\x1bOC")]
    assert decoder.feed("é".encode()[:1]) == [] and names(decoder.feed("é".encode()[1:])) == ["é"]
    assert not decoder.pending


def test_decoder_reports_unknown_sequences_and_a_lone_escape() -> None:
    decoder = KeyDecoder()
    assert decoder.feed(b"\x1b[99~\x1b[200~a") == [
        Key("unknown", b"\x1b[99~"), Key("unknown", b"\x1b[200~"), Key("a", b"a")]
    assert decoder.feed(b"\x1b[?1;2x") == [Key("unknown", b"\x1b[?1;2x")]
    assert decoder.feed(b"\x1bOz") == [Key("unknown", b"\x1bOz")]
    # a sequence broken by a control byte ends there; the byte is a key of its own
    assert names(decoder.feed(b"\x1b[1\x03")) == ["unknown", "ctrl-c"]
    # an endless sequence is cut, never buffered forever
    assert names(decoder.feed(b"\x1b[" + b"1" * 40)) == ["unknown", "1", "1", "1", "1", "1",
                                                          "1", "1", "1", "1", "1"]
    assert decoder.feed(b"\x1b") == [] and decoder.flush() == [Key("esc", b"\x1b")]
    assert decoder.feed(b"\x1b[1;") == [] and decoder.flush() == [Key("unknown", b"\x1b[1;")]
    assert names(decoder.feed(b"\x1b\x1b[A")) == ["esc", "up"]
    assert decoder.flush() == []


def test_quaternion_to_roll_pitch_yaw() -> None:
    half = np.sqrt(0.5)
    assert np.allclose(quat_to_rpy([0, 0, 0, 1]), (0, 0, 0))
    assert np.allclose(quat_to_rpy([half, 0, 0, half]), (np.pi / 2, 0, 0))
    assert np.allclose(quat_to_rpy([0, 0, half, half]), (0, 0, np.pi / 2))
    assert np.allclose(quat_to_rpy([1, 0, 0, 0]), (np.pi, 0, 0))


# -- the controller, fed key events, against the real daemon --------------------------


def jog(teleop: Teleop, key: str, duration: float, repeat: float = 0.03) -> None:
    """Press ``key`` repeatedly for ``duration`` [s], ticking the stream in between."""
    end = time.monotonic() + duration
    while time.monotonic() < end:
        teleop.handle(Key(key, key.encode()))
        stop = time.monotonic() + repeat
        while time.monotonic() < stop:
            teleop.tick()
            time.sleep(0.005)


def tick_for(teleop: Teleop, duration: float) -> None:
    end = time.monotonic() + duration
    while time.monotonic() < end:
        teleop.tick()
        time.sleep(0.005)


@pytest.fixture
def teleop(arm: Arm) -> Iterator[Teleop]:
    controller = Teleop(arm, rate=50.0, timeout=0.2)
    yield controller
    controller.close()


def test_controller_jogs_the_selected_joint_and_lets_the_watchdog_end_at_rest(
        arm: Arm, teleop: Teleop) -> None:
    before = arm.state().q
    teleop.handle(Key("3", b"3"))
    assert teleop.joint == 2
    jog(teleop, "right", 0.5)
    assert arm.state().mode == "streaming"
    tick_for(teleop, 0.5)  # released: zero velocity until at rest, then quiet
    wait_for(lambda: teleop.streamer is None, 5.0, "the stream to go quiet")
    state = wait_rest(arm)
    moved = state.q - before
    assert moved[2] > 0.05, moved
    assert np.max(np.abs(np.delete(moved, 2))) < 0.02, moved
    assert state.raw["stream"]["reason"].startswith("watchdog")
    assert any(line.startswith("joints [deg]") for line in teleop.readout())

    jog(teleop, "a", 0.4)  # a: the other way
    assert arm.state().mode == "streaming"
    teleop.handle(Key("space", b" "))
    assert teleop.streamer is None and teleop.jog is not None and teleop.jog.blocked
    jog(teleop, "a", 0.2)  # the key still repeats: nothing is sent until it is released
    assert teleop.streamer is None
    state = wait_rest(arm)
    assert state.q[2] < before[2] + moved[2] - 0.02
    assert not state.raw["stream"]["reason"].startswith("watchdog")


def test_controller_twists_the_tool_in_base_and_tool_frames(arm: Arm, teleop: Teleop) -> None:
    teleop.handle(Key("m", b"m"))
    assert teleop.mode == "cartesian"
    start = arm.state().ee_p
    jog(teleop, "r", 0.5)  # +z
    tick_for(teleop, 0.3)
    after = wait_rest(arm).ee_p
    assert after[2] - start[2] > 0.01, after - start
    assert teleop.state is not None and teleop.state.raw["stream"]["type"] == "twist"

    teleop.handle(Key("t", b"t"))  # the tool points down at home: its +z is the base's -z
    jog(teleop, "r", 0.5)
    tick_for(teleop, 0.3)
    final = wait_rest(arm).ee_p
    assert final[2] < after[2] - 0.01, final - after
    assert any("frame tool" in line for line in teleop.readout())


def test_controller_shows_errors_and_goals_instead_of_raising(
        arm: Arm, teleop: Teleop) -> None:
    teleop.handle(Key("g", b"g"))
    assert "has no gripper" in teleop.notes[-1]
    teleop.info = {**teleop.info, "gripper": {"joint": "j6", "open": 1.0, "closed": 0.0}}
    teleop.handle(Key("G", b"G"))  # the daemon refuses it: the note says why
    assert "RequestError" in teleop.notes[-1], teleop.notes
    teleop.handle(Key("unknown", b"\x1b[99~"))
    assert "does nothing" in teleop.notes[-1]
    for _ in range(12):
        teleop.handle(Key("+", b"+"))
    assert teleop.speed == 1.0
    for _ in range(12):
        teleop.handle(Key("-", b"-"))
    assert teleop.speed == pytest.approx(0.1)
    jog(teleop, "d", 0.3)
    teleop.handle(Key("H", b"H"))  # a goal ends the stream session
    assert teleop.streamer is None and "home: goal" in teleop.notes[-1]
    wait_for(lambda: teleop.state is not None and teleop.state.goal is not None
             and teleop.state.goal["status"] == "succeeded", 15.0, "home")
    wait_for(lambda: any("succeeded" in e for e in teleop.events), 5.0, "the goal event")
    teleop.handle(Key("q", b"q"))
    assert teleop.quit


# -- the real program in a pseudo-terminal ----------------------------------------------


class PtyProgram:
    """``armd-teleop`` on a pseudo-terminal that is its controlling terminal."""

    def __init__(self, *args: str, size: tuple[int, int] = (40, 140)) -> None:
        self.master, self.slave = os.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", *size, 0, 0))
        self.settings = termios.tcgetattr(self.slave)
        self.output = bytearray()
        self._lock = threading.Lock()
        self._running = True
        self._master_open = True
        self.holding = threading.Event()
        self.process = subprocess.Popen(
            [*teleop_command(), *args], cwd=REPO,
            stdin=self.slave, stdout=self.slave, stderr=self.slave,
            start_new_session=True, preexec_fn=_take_controlling_terminal,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while self._running:
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            with self._lock:
                self.output += data

    def text(self) -> str:
        with self._lock:
            return ANSI.sub(b"", bytes(self.output)).decode(errors="replace")

    def wait_text(self, pattern: str, timeout: float = 20.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while True:
            match = re.search(pattern, self.text())
            if match:
                return match
            assert self.process.poll() is None, f"exited {self.process.returncode}: " \
                f"{self.text()[-2000:]}"
            assert time.monotonic() < deadline, f"no {pattern!r} in {self.text()[-2000:]}"
            time.sleep(0.05)

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def hold(self, key: bytes, duration: float, repeat: float = 0.03) -> None:
        """Auto-repeat ``key`` for ``duration`` [s], as a held key does."""
        end = time.monotonic() + duration
        self.holding.set()
        while time.monotonic() < end and self.holding.is_set():
            self.send(key)
            time.sleep(repeat)

    def hang_up(self, writer: threading.Thread) -> None:
        """Close the master, as a terminal window closing does (the kernel sends SIGHUP)."""
        self.holding.clear()
        writer.join()
        self._running = False
        self._reader.join(2)
        self._master_open = False
        os.close(self.master)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(10)
        self._running = False
        self._reader.join(2)
        if self._master_open:
            os.close(self.master)
        os.close(self.slave)


def teleop_command() -> list[str]:
    """The installed ``armd-teleop`` console script (its entry point, if not installed)."""
    script = Path(sys.executable).parent / "armd-teleop"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from armd.teleop import main; sys.exit(main())"]


def _take_controlling_terminal() -> None:
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


@pytest.fixture
def program(sim_daemon: Daemon, arm: Arm) -> Iterator[Callable[..., PtyProgram]]:
    started: list[PtyProgram] = []

    def start(*args: str, size: tuple[int, int] = (40, 140)) -> PtyProgram:
        prog = PtyProgram("--connect", sim_daemon.endpoint, "--arm", sim_daemon.name, *args,
                          size=size)
        started.append(prog)
        prog.wait_text(r"mode: idle")
        return prog

    yield start
    for prog in started:
        prog.close()


def test_armd_teleop_in_a_terminal_jogs_stops_and_quits_cleanly(
        arm: Arm, program: Callable[..., PtyProgram]) -> None:
    prog = program()
    screen = prog.wait_text(r"joints \[deg\]:(.|\n)*j6")
    assert "control: joint" in screen.string and "speed 30%" in screen.string
    before = arm.state().q

    prog.send(b"3")
    prog.wait_text(r"joint 3 \(j3\) selected")
    prog.hold(b"\x1b[C", 0.6)  # right arrow
    prog.wait_text(r"mode: streaming(.|\n)*> 3 j3 +[+-]\d+\.\d\d")
    state = wait_rest(arm)
    moved = state.q - before
    assert moved[2] > 0.05, moved
    assert np.max(np.abs(np.delete(moved, 2))) < 0.02, moved

    prog.hold(b"a", 0.4)
    assert arm.state().mode == "streaming"
    prog.send(b" ")
    state = wait_rest(arm)
    assert not state.raw["stream"]["reason"].startswith("watchdog"), state.raw["stream"]
    prog.wait_text(r"stop sent")

    prog.send(b"c")
    prog.wait_text(r"control: cartesian")
    start = arm.state().ee_p
    prog.hold(b"r", 0.6)
    after = wait_rest(arm).ee_p
    assert after[2] - start[2] > 0.01, after - start
    prog.wait_text(r"stream: twist")

    prog.send(b"q")
    assert prog.process.wait(15) == 0, prog.text()[-2000:]
    assert termios.tcgetattr(prog.slave) == prog.settings
    raw = bytes(prog.output)
    assert raw.rfind(b"\x1b[?1049l") > raw.rfind(b"\x1b[?1049h") >= 0  # left the alt screen
    assert raw.rfind(b"\x1b[?25h") > raw.rfind(b"\x1b[?25l")  # cursor shown again
    wait_rest(arm)


def test_a_terminal_without_a_size_gets_80x24(program: Callable[..., PtyProgram]) -> None:
    master, slave = os.openpty()
    try:
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 0, 0, 0, 0))
        assert tuple(terminal_size(slave)) == (80, 24)
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 0, 0, 0))
        assert tuple(terminal_size(slave)) == (80, 30)
    finally:
        os.close(slave)
        os.close(master)
    prog = program(size=(0, 0))  # the readout is drawn (it waits for "mode: idle")
    screen = prog.wait_text(r"joints \[deg\]:(.|\n)*j6")
    assert "control: joint" in screen.string
    prog.send(b"q")
    assert prog.process.wait(15) == 0, prog.text()[-2000:]


def test_help_names_the_leader_subcommand() -> None:
    done = subprocess.run([*teleop_command(), "--help"], capture_output=True, text=True,
                          timeout=30)
    assert done.returncode == 0, done.stderr
    assert "armd-teleop leader --port DEV" in done.stdout
    assert "armd-teleop leader --help" in done.stdout
    leader = subprocess.run([*teleop_command(), "leader", "--help"], capture_output=True,
                            text=True, timeout=30)
    assert leader.returncode == 0 and "--port" in leader.stdout


def test_a_killed_teleop_is_stopped_by_the_watchdog(
        arm: Arm, program: Callable[..., PtyProgram]) -> None:
    prog = program()
    writer = threading.Thread(target=prog.hold, args=(b"d", 1.0))
    writer.start()
    wait_mode(arm, ("streaming",))
    prog.process.send_signal(signal.SIGKILL)
    writer.join()
    state = wait_rest(arm)
    assert state.raw["stream"]["reason"].startswith("watchdog"), state.raw["stream"]


@pytest.mark.parametrize("how", ["SIGTERM", "hangup"])
def test_sigterm_or_a_closed_terminal_stops_the_arm(
        arm: Arm, program: Callable[..., PtyProgram], how: str) -> None:
    prog = program()
    writer = threading.Thread(target=prog.hold, args=(b"d", 0.8))
    writer.start()
    wait_mode(arm, ("streaming",))
    if how == "SIGTERM":
        prog.process.send_signal(signal.SIGTERM)
        assert prog.process.wait(15) == 128 + signal.SIGTERM
        assert termios.tcgetattr(prog.slave) == prog.settings
        writer.join()
    else:
        prog.hang_up(writer)
        assert prog.process.wait(15) == 128 + signal.SIGHUP
    wait_rest(arm)


def test_a_dead_connection_is_reported_never_raised(sim_daemon: Daemon) -> None:
    client = sim_daemon.arm()
    controller = Teleop(client)
    client.close()  # every zenoh call now fails
    jog(controller, "d", 0.2)
    assert controller.streamer is None and controller.jog is not None and controller.jog.blocked
    assert any(note.startswith("stream:") for note in controller.notes), controller.notes
    controller.handle(Key("H", b"H"))
    assert controller.notes[-1].startswith("H:"), controller.notes
    controller.readout()
    controller.close()


def test_the_status_line_says_when_the_collision_guard_holds_the_stream() -> None:
    stream = {"type": "twist", "active": True, "seq": 9, "received": 9, "ignored": 0,
              "age": 0.01, "reason": "", "held": "collision guard: a stop ... link6 and floor"}
    assert "held: collision guard: a stop ... link6 and floor" in stream_text(stream)
    assert "held" not in stream_text({**stream, "held": None})
