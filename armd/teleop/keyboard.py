"""Keyboard teleoperation in a terminal: ``armd-teleop [OPTIONS]``.

Three layers, so each can be tested on its own:

- :class:`KeyDecoder` turns the bytes a terminal sends into :class:`Key` events
  (arrow keys arrive as escape sequences, possibly split across reads);
- :class:`Teleop` turns key events into client calls: a velocity or twist
  stream while a jog key repeats, goals, stops, and the text of the readout;
- :func:`main` owns the terminal (raw mode, restored on every exit) and runs the
  select loop that feeds one to the other.

Terminals send no key-up: a held key is a first key press, a pause (the
auto-repeat delay, 250–660 ms), then repeats every 30–50 ms.  A jog is
therefore held for ``hold`` [s] (0.5 by default) after a single press, and once
repeats come, until no repeat arrived for three repeat intervals (clamped to
0.1–0.3 s): then it counts as released, zero velocity is streamed until the arm
is at rest, and the stream goes quiet (the daemon's watchdog ends the session).
Jog speeds are fractions of the robot's limits; the stream itself follows at the
full limits so a released key stops crisply.

If this program dies, or the terminal goes away, the stream stops and the
daemon's watchdog brings the arm to rest; on every exit it can run (``q``,
Ctrl-C, SIGTERM, SIGHUP, an exception) it also sends a stop.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import sys
import termios
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, NamedTuple

import numpy as np

from armd.api.transport import DEFAULT_ENDPOINT
from armd.client import Arm, ArmState, Streamer
from armd.errors import ArmdError

#: Longest escape sequence accepted before it counts as unknown [bytes].
MAX_SEQUENCE = 32
#: A lone ESC (or an unfinished sequence) is a key of its own after this long [s].
ESCAPE_TIMEOUT = 0.05
#: Readout refresh period [s].
REDRAW_PERIOD = 0.1
#: The size assumed for a terminal that reports none (0x0, or no size at all)
#: [columns, lines].
FALLBACK_SIZE = os.terminal_size((80, 24))
#: Tool speeds at 100 %: linear [m/s] and angular [rad/s].
LINEAR_SPEED, ANGULAR_SPEED = 0.2, 1.0
#: Speed of the home goal, as a fraction of the limits.
HOME_SPEED = 0.5
#: Commanded joint speed under which a released jog is at rest [rad/s].
REST_SPEED = 1e-3
#: Longest time zero velocity is streamed after a release [s].
MAX_LINGER = 2.0
#: State older than this is reported as missing [s].
STALE_STATE = 1.0

_CSI_FINAL = {"A": "up", "B": "down", "C": "right", "D": "left", "H": "home", "F": "end",
              "Z": "shift-tab"}
_CSI_TILDE = {"1": "home", "2": "insert", "3": "delete", "4": "end", "5": "pageup",
              "6": "pagedown", "7": "home", "8": "end"}
_SS3 = {"A": "up", "B": "down", "C": "right", "D": "left", "H": "home", "F": "end"}
_CONTROL = {0x03: "ctrl-c", 0x09: "tab", 0x0A: "enter", 0x0D: "enter", 0x1B: "esc",
            0x7F: "backspace", 0x08: "backspace", 0x20: "space"}


class Key(NamedTuple):
    """One key event.

    Attributes:
        name: a printable character (``"a"``, ``"A"``, ``"+"``), or a name:
            ``up down left right home end pageup pagedown insert delete tab
            shift-tab enter esc backspace space ctrl-<letter> alt-<char>``, or
            ``unknown`` for a sequence this decoder does not know.
        raw: the bytes it came from.
    """

    name: str
    raw: bytes


class KeyDecoder:
    """Bytes from a terminal in, key events out; sequences may be split across reads."""

    def __init__(self) -> None:
        self._buffer = b""

    @property
    def pending(self) -> bool:
        """Bytes wait for the rest of a sequence (call :meth:`flush` after a pause)."""
        return bool(self._buffer)

    def feed(self, data: bytes) -> list[Key]:
        """Decode ``data`` (with what was left over); an unfinished sequence waits."""
        self._buffer += data
        keys: list[Key] = []
        while self._buffer:
            key, size = self._next(self._buffer)
            if size == 0:
                break
            keys.append(key)
            self._buffer = self._buffer[size:]
        return keys

    def flush(self) -> list[Key]:
        """After a pause: a lone ESC is the Esc key, anything else left is unknown."""
        data, self._buffer = self._buffer, b""
        if not data:
            return []
        if data == b"\x1b":
            return [Key("esc", data)]
        return [Key("unknown", data)]

    def _next(self, buf: bytes) -> tuple[Key, int]:
        """The first key of ``buf`` and its length in bytes (0: incomplete)."""
        first = buf[0]
        if first == 0x1B:
            return self._escape(buf)
        if first in _CONTROL:
            return Key(_CONTROL[first], buf[:1]), 1
        if first < 0x20:
            return Key(f"ctrl-{chr(first + 0x60)}", buf[:1]), 1
        if first < 0x80:
            return Key(chr(first), buf[:1]), 1
        return self._utf8(buf)

    def _escape(self, buf: bytes) -> tuple[Key, int]:
        if len(buf) < 2:
            return Key("", b""), 0
        second = buf[1]
        if second == ord("["):
            return self._csi(buf)
        if second == ord("O"):
            if len(buf) < 3:
                return Key("", b""), 0
            return Key(_SS3.get(chr(buf[2]), "unknown"), buf[:3]), 3
        if 0x20 < second < 0x7F:
            return Key(f"alt-{chr(second)}", buf[:2]), 2
        return Key("esc", buf[:1]), 1  # ESC then another key (ESC ESC, ESC Ctrl-x...)

    def _csi(self, buf: bytes) -> tuple[Key, int]:
        """``ESC [ params final``: params and intermediates 0x20–0x3F, final 0x40–0x7E."""
        for i in range(2, min(len(buf), MAX_SEQUENCE)):
            byte = buf[i]
            if 0x40 <= byte <= 0x7E:
                return Key(self._csi_name(buf[2:i].decode(), chr(byte)), buf[: i + 1]), i + 1
            if not 0x20 <= byte <= 0x3F:  # not a sequence after all: it ends here
                return Key("unknown", buf[:i]), i
        if len(buf) >= MAX_SEQUENCE:
            return Key("unknown", buf[:MAX_SEQUENCE]), MAX_SEQUENCE
        return Key("", b""), 0

    @staticmethod
    def _csi_name(params: str, final: str) -> str:
        if final == "~":
            return _CSI_TILDE.get(params.split(";")[0], "unknown")
        if final in _CSI_FINAL and all(p.isdigit() for p in params.split(";") if p):
            return _CSI_FINAL[final]  # modifiers (ESC [ 1 ; 5 C) are ignored
        return "unknown"

    @staticmethod
    def _utf8(buf: bytes) -> tuple[Key, int]:
        first = buf[0]
        size = 2 if first >> 5 == 0b110 else 3 if first >> 4 == 0b1110 else \
            4 if first >> 3 == 0b11110 else 1
        if len(buf) < size:
            return Key("", b""), 0
        try:
            return Key(buf[:size].decode(), buf[:size]), size
        except UnicodeDecodeError:
            return Key("unknown", buf[:1]), 1


# -- the controller -----------------------------------------------------------

#: Joint mode jog keys: direction of the selected joint.
JOINT_JOGS = {"left": -1.0, "right": 1.0, "a": -1.0, "d": 1.0}
#: Cartesian jog keys: (twist axis vx vy vz wx wy wz, direction).
CARTESIAN_JOGS = {
    "w": (0, 1.0), "s": (0, -1.0), "up": (0, 1.0), "down": (0, -1.0),
    "a": (1, 1.0), "d": (1, -1.0), "left": (1, 1.0), "right": (1, -1.0),
    "r": (2, 1.0), "f": (2, -1.0), "pageup": (2, 1.0), "pagedown": (2, -1.0),
    "u": (3, 1.0), "o": (3, -1.0), "i": (4, 1.0), "k": (4, -1.0),
    "j": (5, 1.0), "l": (5, -1.0),
}
AXES = ("x", "y", "z", "roll", "pitch", "yaw")

HELP = """\
keys (h or ? toggles this help)
  m: joint / Cartesian mode     c: Cartesian mode     J: joint mode
  joint mode: 1-9 select a joint, tab / shift-tab / up / down: next / previous joint
              right or d: jog + , left or a: jog -
  Cartesian:  w/s or up/down: +x/-x   a/d or left/right: +y/-y   r/f or PgUp/PgDn: +z/-z
              u/o: +roll/-roll   i/k: +pitch/-pitch   j/l: +yaw/-yaw
              b: base frame   t: tool frame
  + or =: speed +10 %    - : speed -10 %   (10..100 % of the limits)
  space: stop    H or 0: home    g or [: open gripper    G or ]: close gripper
  q or Ctrl-C: stop the arm and quit
  A jog lasts while the key repeats (0.5 s after a single press)."""


@dataclass
class Jog:
    """A jog key being held.

    Attributes:
        mode: ``joint`` or ``cartesian``.
        axis: joint index, or twist axis (0–5).
        sign: +1 or -1.
        last: time of its latest press or repeat [s].
        presses: how many presses and repeats were seen.
        interval: shortest time between two repeats so far [s].
        blocked: a stop or a goal ended it: nothing is sent until it is released.
    """

    mode: str
    axis: int
    sign: float
    last: float
    presses: int = 1
    interval: float = math.inf
    blocked: bool = False

    def same(self, mode: str, axis: int, sign: float) -> bool:
        """The same key (direction included)."""
        return (self.mode, self.axis, self.sign) == (mode, axis, sign)

    def repeat(self, now: float) -> None:
        """One more auto-repeat at ``now`` [s]."""
        self.interval = min(self.interval, now - self.last)
        self.last = now
        self.presses += 1

    def released_at(self, hold: float) -> float:
        """When it counts as released [s] if no repeat comes first."""
        if self.presses == 1:
            return self.last + hold
        return self.last + min(max(3.0 * self.interval, 0.1), 0.3)


@dataclass
class Teleop:
    """Turns key events into client calls and keeps what the readout shows.

    Args:
        arm: a connected client.
        rate: stream rate [Hz].
        timeout: the daemon's watchdog timeout asked for [s].
        hold: how long a single press jogs [s].
        speed: initial jog speed, a fraction of the limits in [0.1, 1].
        clock: monotonic time [s] (a test may pass its own).
    """

    arm: Arm
    rate: float = 50.0
    timeout: float = 0.2
    hold: float = 0.5
    speed: float = 0.3
    clock: Callable[[], float] = time.monotonic
    mode: str = "joint"
    frame: str = "base"
    joint: int = 0
    quit: bool = False
    help: bool = False
    jog: Jog | None = None
    streamer: Streamer | None = None
    notes: deque[str] = field(default_factory=lambda: deque(maxlen=3))
    events: deque[str] = field(default_factory=lambda: deque(maxlen=3))

    def __post_init__(self) -> None:
        self.info = self.arm.info()
        self.names = [j["name"] for j in self.info["joints"]]
        self.limits = np.array([j["velocity"] for j in self.info["joints"]], dtype=float)
        self.state: ArmState | None = None
        self._state_at = 0.0
        self._next_send = 0.0
        self._linger_since: float | None = None
        self._last_type = "velocity"
        self._undo = [self.arm.subscribe(self._on_state), self.arm.on_event(self._on_event)]

    # -- keys ------------------------------------------------------------------

    def handle(self, key: Key, now: float | None = None) -> None:
        """Act on one key event at time ``now`` [s]; errors become notes, never exceptions."""
        now = self.clock() if now is None else now
        try:
            self._dispatch(key.name, now)
        except Exception as exc:  # a failed call must never end the UI
            self.note(f"{key.name}: {type(exc).__name__}: {exc}")

    def _dispatch(self, name: str, now: float) -> None:
        if self._jog_key(name, now):
            return
        action = self._actions().get(name)
        if action is not None:
            action()
        elif name.isdigit() and self.mode == "joint":
            self._select(int(name) - 1)
        else:
            self.note(f"key {name!r} does nothing here (h: help)")

    def _actions(self) -> dict[str, Callable[[], None]]:
        actions: dict[str, Callable[[], None]] = {
            "q": self._quit, "ctrl-c": self._quit, "space": self.stop, "H": self.home,
            "0": self.home, "g": lambda: self.gripper("open"), "[": lambda: self.gripper("open"),
            "G": lambda: self.gripper("close"), "]": lambda: self.gripper("close"),
            "+": lambda: self._speed(+1), "=": lambda: self._speed(+1),
            "-": lambda: self._speed(-1), "_": lambda: self._speed(-1),
            "h": self._toggle_help, "?": self._toggle_help,
            "m": lambda: self._set_mode("cartesian" if self.mode == "joint" else "joint"),
            "c": lambda: self._set_mode("cartesian"), "J": lambda: self._set_mode("joint"),
        }
        if self.mode == "joint":
            actions.update({"tab": lambda: self._select(self.joint + 1),
                            "down": lambda: self._select(self.joint + 1),
                            "shift-tab": lambda: self._select(self.joint - 1),
                            "up": lambda: self._select(self.joint - 1)})
        else:
            actions.update({"b": lambda: self._set_frame("base"),
                            "t": lambda: self._set_frame("tool")})
        return actions

    def _jog_key(self, name: str, now: float) -> bool:
        """Start or extend a jog if ``name`` is a jog key of the present mode."""
        if self.mode == "joint" and name in JOINT_JOGS:
            axis, sign = self.joint, JOINT_JOGS[name]
        elif self.mode == "cartesian" and name in CARTESIAN_JOGS:
            axis, sign = CARTESIAN_JOGS[name]
        else:
            return False
        if self.jog is not None and self.jog.same(self.mode, axis, sign):
            self.jog.repeat(now)
        else:
            self.jog = Jog(self.mode, axis, sign, now)
            self._linger_since = None
        return True

    def _select(self, joint: int) -> None:
        if not 0 <= joint < len(self.names):
            joint %= len(self.names)
        self._release()
        self.joint = joint
        self.note(f"joint {joint + 1} ({self.names[joint]}) selected")

    def _set_mode(self, mode: str) -> None:
        self._release()
        self.mode = mode
        self.note(f"{mode} mode")

    def _set_frame(self, frame: str) -> None:
        self._release()
        self.frame = frame
        self.note(f"Cartesian jogs in the {frame} frame")

    def _speed(self, step: int) -> None:
        self.speed = min(1.0, max(0.1, round(self.speed + 0.1 * step, 1)))
        self.note(f"speed {self.speed:.0%}")

    def _toggle_help(self) -> None:
        self.help = not self.help

    def _quit(self) -> None:
        self.quit = True

    def _release(self) -> None:
        """End the jog now (zero velocity is streamed until the arm is at rest)."""
        if self.jog is not None:
            self.jog = None
            self._linger_since = self.clock()

    # -- goals -----------------------------------------------------------------

    def stop(self) -> None:
        """Stop the arm (jerk-limited); the stream session ends for good."""
        self._end_session()
        self.arm.stop()
        self.note("stop sent")

    def home(self) -> None:
        """Send the home goal (it ends the stream session)."""
        self._end_session()
        goal = self.arm.home(speed=HOME_SPEED, wait=False, timeout=None)
        self.note(f"home: goal {goal.id} accepted")

    def gripper(self, command: str) -> None:
        """Open or close the gripper, if the robot has one."""
        if self.info.get("gripper") is None:
            self.note(f"robot {self.info.get('robot')!r} has no gripper")
            return
        goal = self.arm.gripper(command, wait=False, timeout=None)
        self.note(f"gripper {command}: goal {goal.id} accepted")

    def _end_session(self) -> None:
        """Forget the stream (a stop or a goal ends its session on the daemon)."""
        if self.jog is not None:
            self.jog.blocked = True
        self._linger_since = None
        self._close_streamer()

    def _close_streamer(self) -> None:
        streamer, self.streamer = self.streamer, None
        if streamer is not None:
            try:
                streamer.close()
            except Exception as exc:
                self.note(f"closing the stream: {exc}")

    # -- streaming -------------------------------------------------------------

    def deadline(self, now: float) -> float:
        """When :meth:`tick` has something to do next [s]."""
        times = [now + REDRAW_PERIOD]
        if self.jog is not None:
            times.append(self.jog.released_at(self.hold))
        if self.streamer is not None or (self.jog is not None and not self.jog.blocked):
            times.append(self._next_send)
        return min(times)

    def tick(self, now: float | None = None) -> None:
        """Stream at ``rate`` while a jog is held or the arm slows after a release."""
        now = self.clock() if now is None else now
        try:
            self._tick(now)
        except Exception as exc:  # a failed stream must never end the UI
            self.note(f"stream: {type(exc).__name__}: {exc}")
            self._end_session()  # no retry until the key is released
            self._next_send = now + 1.0 / self.rate

    def _tick(self, now: float) -> None:
        if self.jog is not None and now >= self.jog.released_at(self.hold):
            self._release()
        self._check_session()
        if now < self._next_send:
            return
        if self.jog is not None and not self.jog.blocked:
            self._send(self.jog.sign, self.jog)
        elif self._linger_since is not None and self.streamer is not None:
            self._send(0.0, None)
            if self._at_rest(now) or now - self._linger_since > MAX_LINGER:
                self._linger_since = None
                self._close_streamer()  # quiet: the watchdog ends the session at rest
        else:
            return
        self._next_send = max(self._next_send + 1.0 / self.rate, now)

    def _send(self, sign: float, jog: Jog | None) -> None:
        if self.streamer is None:
            self.streamer = self.arm.stream(timeout=self.timeout, stop_on_exit=False)
        kind = self._last_type if jog is None else \
            ("velocity" if jog.mode == "joint" else "twist")
        if kind == "velocity":
            dq = np.zeros(len(self.names))
            if jog is not None:
                dq[jog.axis] = sign * self.speed * self.limits[jog.axis]
            self.streamer.velocities(dq)
        else:
            twist = np.zeros(6)
            if jog is not None:
                twist[jog.axis] = sign * self.speed * (
                    LINEAR_SPEED if jog.axis < 3 else ANGULAR_SPEED)
            frame = self.frame if jog is None or jog.mode == "cartesian" else "base"
            self.streamer.twist(twist[:3].tolist(), twist[3:].tolist(), frame=frame)
        self._last_type = kind

    def _at_rest(self, now: float) -> bool:
        state = self.state
        if state is None or self._linger_since is None or now - self._linger_since < 0.1:
            return False
        return float(np.max(np.abs(state.dq_cmd), initial=0.0)) < REST_SPEED

    def _check_session(self) -> None:
        """A stop or goal from anywhere ended our session: stop sending until released."""
        stream = None if self.state is None else self.state.raw.get("stream")
        if self.streamer is None or not stream or stream.get("session") != self.streamer.session:
            return
        reason = str(stream.get("reason", ""))
        if not stream.get("active", True) and not reason.startswith("watchdog"):
            self.note(f"stream ended: {reason}")
            self._end_session()

    # -- daemon ------------------------------------------------------------------

    def _on_state(self, state: ArmState) -> None:
        self.state = state  # zenoh thread: one reference assignment
        self._state_at = time.monotonic()

    def _on_event(self, event: dict[str, Any]) -> None:
        text = describe_event(event)
        if text:
            self.events.append(text)

    def note(self, text: str) -> None:
        """A message of this program for the readout."""
        self.notes.append(text)

    def close(self) -> None:
        """Stop the arm and stop listening; never raises (a second call stops again)."""
        for undo in self._undo:
            undo()
        self._undo = []
        self._close_streamer()
        try:
            self.arm.stop()
        except Exception as exc:
            self.note(f"stop on exit failed: {exc}")

    # -- readout -------------------------------------------------------------------

    def readout(self) -> list[str]:
        """The lines of the live readout (plain text)."""
        lines = [self._title(), self._controls(), ""]
        state = self.state
        if state is None or time.monotonic() - self._state_at > STALE_STATE:
            age = "never" if state is None else f"for {time.monotonic() - self._state_at:.1f} s"
            lines.append(f"no state from the daemon ({age})")
        if state is not None:
            lines += [*self._joint_lines(state), "", *state_lines(state)]
        lines += ["", f"jog: {self._jog_text()}"]
        lines += [f"daemon: {text}" for text in self.events]
        lines += [f"teleop: {text}" for text in self.notes]
        if self.help:
            lines += ["", *HELP.splitlines()]
        return lines

    def _title(self) -> str:
        info, state = self.info, self.state
        mode = "?" if state is None else state.mode
        faults = "none" if state is None or not state.faults else "; ".join(state.faults)
        return (f"armd-teleop  arm {info.get('arm')} ({info.get('robot')}, "
                f"{info.get('backend')})  mode: {mode}  faults: {faults}")

    def _controls(self) -> str:
        where = (f"joint {self.joint + 1} ({self.names[self.joint]})" if self.mode == "joint"
                 else f"frame {self.frame}")
        return (f"control: {self.mode}  {where}  speed {self.speed:.0%}  "
                "[h: help, space: stop, q: quit]")

    def _joint_lines(self, state: ArmState) -> list[str]:
        lines = ["joints [deg]:"]
        for i, (name, q) in enumerate(zip(self.names, state.q, strict=False)):
            mark = ">" if self.mode == "joint" and i == self.joint else " "
            lines.append(f" {mark} {i + 1} {name:<10} {math.degrees(q):+8.2f}  "
                         f"({float(q):+.4f} rad)")
        return lines

    def _jog_text(self) -> str:
        jog = self.jog
        if jog is None:
            return "slowing to rest" if self._linger_since is not None else "none"
        what = self.names[jog.axis] if jog.mode == "joint" else AXES[jog.axis]
        sign = "+" if jog.sign > 0 else "-"
        return f"{sign}{what}" + (" (blocked until released)" if jog.blocked else "")


def state_lines(state: ArmState) -> list[str]:
    """Tool pose, goal, stream and loop timing of a state sample."""
    x, y, z = (1000.0 * float(v) for v in state.ee_p)
    roll, pitch, yaw = (math.degrees(a) for a in quat_to_rpy(state.ee_quat_xyzw))
    goal = state.goal
    loop = state.loop
    late, compute = loop.get("lateness_us", {}), loop.get("compute_us", {})
    return [
        f"tool [mm]: x {x:+8.1f}  y {y:+8.1f}  z {z:+8.1f}   rpy [deg]: {roll:+7.1f} "
        f"{pitch:+7.1f} {yaw:+7.1f}",
        "goal: none" if goal is None else f"goal: {goal.get('id')} {goal.get('status')}",
        f"stream: {stream_text(state.raw.get('stream'))}",
        f"loop: {loop.get('rate', 0):g} Hz  lateness p50/p99 {late.get('p50', 0):.0f}/"
        f"{late.get('p99', 0):.0f} us  compute p50/p99 {compute.get('p50', 0):.0f}/"
        f"{compute.get('p99', 0):.0f} us  missed {loop.get('missed', 0)}/{loop.get('ticks', 0)}",
    ]


def stream_text(stream: dict[str, Any] | None) -> str:
    """One line about ``state.stream``."""
    if not stream:
        return "none"
    text = (f"{stream.get('type')} {'active' if stream.get('active') else 'ended'}  "
            f"seq {stream.get('seq')}  received {stream.get('received')}  "
            f"ignored {stream.get('ignored')}  age {float(stream.get('age', 0.0)):.2f} s")
    dropped = stream.get("dropped")
    if dropped:
        text += (f"  dropped {1000 * float(np.linalg.norm(dropped[:3])):.1f} mm/s "
                 f"{math.degrees(float(np.linalg.norm(dropped[3:]))):.1f} deg/s")
    if stream.get("held"):
        text += f"  held: {stream['held']}"
    elif stream.get("reason"):
        text += f"  ({stream['reason']})"
    return text


def describe_event(event: dict[str, Any]) -> str:
    """The text of a daemon event worth showing, or ``""``."""
    kind = event.get("kind")
    reason = f": {event['reason']}" if event.get("reason") else ""
    if kind == "goal" and event.get("status") != "active":
        return f"goal {event.get('id')} ({event.get('type', '?')}) {event.get('status')}{reason}"
    if kind == "stream" and event.get("status") in ("ended", "rejected"):
        detail = reason or f": {event.get('message', '')}"
        return f"stream {event.get('status')}{detail}"
    if kind == "fault":
        return f"fault: {event.get('fault')}"
    if kind == "fault_cleared":
        return "faults cleared"
    return ""


def quat_to_rpy(quat_xyzw: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] of a unit quaternion, with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


# -- the terminal ---------------------------------------------------------------


class Hangup(SystemExit):
    """SIGTERM or SIGHUP arrived: leave through every ``finally``."""


class Terminal:
    """The controlling terminal in raw mode, and the readout drawn on it.

    Args:
        fd_in: the terminal's input.
        fd_out: the terminal's output.
    """

    ENTER = b"\x1b[?1049h\x1b[?25l\x1b[H\x1b[2J"  # alternate screen, cursor hidden
    LEAVE = b"\x1b[?25h\x1b[?1049l"

    def __init__(self, fd_in: int, fd_out: int) -> None:
        self.fd_in, self.fd_out = fd_in, fd_out
        self._saved: list[Any] | None = None
        self._last = ""

    def __enter__(self) -> Terminal:
        self._saved = termios.tcgetattr(self.fd_in)
        raw = termios.tcgetattr(self.fd_in)
        raw[0] &= ~(termios.BRKINT | termios.ICRNL | termios.INPCK | termios.ISTRIP
                    | termios.IXON)
        raw[3] &= ~(termios.ECHO | termios.ICANON | termios.IEXTEN | termios.ISIG)
        raw[6][termios.VMIN], raw[6][termios.VTIME] = 1, 0
        termios.tcsetattr(self.fd_in, termios.TCSANOW, raw)
        self.write(self.ENTER)
        return self

    def __exit__(self, *exc: object) -> None:
        """Restore what was saved; a terminal that went away is no error."""
        with suppress(OSError):
            self.write(self.LEAVE)
        if self._saved is not None:
            with suppress(OSError, termios.error):
                termios.tcsetattr(self.fd_in, termios.TCSADRAIN, self._saved)

    def write(self, data: bytes) -> None:
        """Write all of ``data`` (blocks while the terminal is not read)."""
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd_out, view):]

    def draw(self, lines: list[str]) -> None:
        """Redraw the readout in place if it changed, clipped to the terminal's size."""
        columns, rows = terminal_size(self.fd_out)
        text = "".join(line[:columns] + "\x1b[K\r\n" for line in lines[:rows])
        if text != self._last:
            self._last = text
            self.write(b"\x1b[H" + text.encode() + b"\x1b[J")

    def read(self) -> bytes:
        """What the terminal has sent; ``b""`` when it is gone."""
        try:
            return os.read(self.fd_in, 1024)
        except OSError:
            return b""


def terminal_size(fd: int) -> os.terminal_size:
    """The size of the terminal on ``fd`` [columns, lines].

    A dimension the terminal reports as 0 (a serial console, some pseudo-terminals
    whose creator set no size), or a terminal that reports none, falls back to
    :data:`FALLBACK_SIZE` (80x24) instead of clipping the readout to nothing.
    """
    try:
        size = os.get_terminal_size(fd)
    except OSError:
        return FALLBACK_SIZE
    return os.terminal_size((size.columns or FALLBACK_SIZE.columns,
                             size.lines or FALLBACK_SIZE.lines))


@contextmanager
def hangup_signals() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Hangup` (exit code 128 + signal) while inside."""
    def raise_hangup(signum: int, frame: FrameType | None) -> None:
        raise Hangup(128 + signum)

    previous = {sig: signal.signal(sig, raise_hangup) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run(teleop: Teleop, terminal: Terminal) -> int:
    """The select loop: keys to the controller, stream ticks, readout at 10 Hz.

    Returns:
        The exit code: 0 after ``q``, 129 when the terminal went away.
    """
    decoder = KeyDecoder()
    next_draw = 0.0
    last_input = time.monotonic()
    while not teleop.quit:
        now = time.monotonic()
        wait = min(teleop.deadline(now), next_draw) - now
        if decoder.pending:
            wait = min(wait, last_input + ESCAPE_TIMEOUT - now)
        ready, _, _ = select.select([terminal.fd_in], [], [], max(0.0, wait))
        if ready:
            data = terminal.read()
            if not data:
                return 128 + signal.SIGHUP
            last_input = time.monotonic()
            for key in decoder.feed(data):
                teleop.handle(key, last_input)
        elif decoder.pending and time.monotonic() - last_input >= ESCAPE_TIMEOUT:
            for key in decoder.flush():
                teleop.handle(key)
        teleop.tick()
        if time.monotonic() >= next_draw:
            terminal.draw(teleop.readout())
            next_draw = time.monotonic() + REDRAW_PERIOD
    return 0


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line of ``armd-teleop``."""
    parser = argparse.ArgumentParser(
        prog="armd-teleop", usage="%(prog)s [options]\n       %(prog)s leader --port DEV "
        "[options]", description="Jog an armd arm from the keyboard (h: keys).\n\n"
        "armd-teleop leader --port DEV [--arm NAME]: leader-follower teleoperation, a\n"
        "leader arm moved by hand streamed to the follower daemon (its options:\n"
        "armd-teleop leader --help).",
        epilog=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arm", default="desk6", help="the arm's name (default: desk6)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint of the daemon, repeatable (default: "
                             f"{DEFAULT_ENDPOINT})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file")
    parser.add_argument("--rate", type=float, default=50.0, help="stream rate [Hz] (default 50)")
    parser.add_argument("--timeout", type=float, default=0.2,
                        help="the daemon's watchdog timeout [s] (default 0.2, at most 2)")
    parser.add_argument("--hold", type=float, default=0.5,
                        help="how long a single key press jogs [s] (default 0.5)")
    args = parser.parse_args(None if argv is None else list(argv))
    if not 1.0 <= args.rate <= 1000.0:
        parser.error(f"--rate must be in [1, 1000] Hz, got {args.rate:g}")
    if not 0.0 < args.timeout <= 2.0:
        parser.error(f"--timeout must be in (0, 2] s, got {args.timeout:g}")
    if not 0.0 < args.hold <= 2.0:
        parser.error(f"--hold must be in (0, 2] s, got {args.hold:g}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``armd-teleop``: connect, take the terminal, run until ``q``."""
    args = parse_args(argv)
    fd_in, fd_out = sys.stdin.fileno(), sys.stdout.fileno()
    if not (os.isatty(fd_in) and os.isatty(fd_out)):
        print("armd-teleop: needs a terminal on stdin and stdout", file=sys.stderr)
        return 2
    try:
        arm = Arm(args.arm, args.connect or None, zenoh_config=args.zenoh_config,
                  timeout=2.0)
    except ArmdError as exc:
        print(f"armd-teleop: {exc}", file=sys.stderr)
        return 1
    with arm, hangup_signals():
        teleop = Teleop(arm, rate=args.rate, timeout=args.timeout, hold=args.hold)
        code = 1
        try:
            with Terminal(fd_in, fd_out) as terminal:
                try:
                    code = run(teleop, terminal)
                finally:
                    teleop.close()  # the stop first, then the terminal is restored
        except KeyboardInterrupt:
            code = 130
        except Hangup as exc:
            code = int(exc.code or 1)
        finally:
            teleop.close()
        _say(f"armd-teleop: arm {args.arm!r} stopped, exit {code}")
        return code


def _say(text: str) -> None:
    with suppress(OSError):  # the terminal may be gone
        print(text, file=sys.stderr)
