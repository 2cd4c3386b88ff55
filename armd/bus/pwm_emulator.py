"""An emulated PWM-serial servo controller on a pseudo-terminal.

The controller of a hobby 6-DOF kit takes ``FF id pulse_hi pulse_lo
checksum`` packets (:mod:`armd.bus.pwm`) and answers nothing.
:class:`PwmController` opens a pty, decodes every packet that arrives on it
and keeps the pulse width each channel was last given, so a program (armd's
serial backend, or a learner's own five bytes) can be checked against what
a real controller would have received.  A bad packet (wrong checksum, a
pulse out of range, a stray byte) is counted and skipped: the decoder finds
the next ``FF``, as the controller's firmware does.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

from armd.bus import pwm
from armd.errors import PacketError


class PwmController:
    """A PWM-serial servo controller with ``channels``, on a pty.

    Args:
        channels: the channel ids servos are plugged into.
        link: a symlink to create pointing at the pty (a stable name), or None.

    Example:
        >>> with PwmController(range(6)) as controller:
        ...     port = controller.port  # open it at 115200 baud and send packets
    """

    def __init__(self, channels: Sequence[int], link: str | Path | None = None) -> None:
        self.channels = tuple(int(c) for c in channels)
        self.link = Path(link) if link is not None else None
        self._lock = threading.Condition()
        self._pulses: dict[int, int] = {}
        self.packets = 0  # valid packets received
        self.bad = 0  # packets (or stray bytes) skipped
        self.last_error = ""
        self.unknown_channels: set[int] = set()
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    # -- life cycle ------------------------------------------------------------

    def start(self) -> PwmController:
        """Open the pty (and link) and start listening; returns self."""
        master, slave = os.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        if self.link is not None:
            self.link.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(os.ttyname(slave))
        self._stopping.clear()
        self._thread = threading.Thread(target=self._listen, name="armd-pwm-controller",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop listening, close the pty and remove the link (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stopping.set()
        thread.join()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> PwmController:
        return self.start()

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.stop()

    # -- what it received ----------------------------------------------------------

    @property
    def port(self) -> str:
        """The path a program opens: the link if one was given, else the pty's."""
        if self.link is not None:
            return str(self.link)
        if self._slave is None:
            raise RuntimeError("the controller is not running")
        return os.ttyname(self._slave)

    def pulses(self) -> dict[int, int]:
        """The pulse width [µs] each channel was last given (channels never given: absent)."""
        with self._lock:
            return dict(self._pulses)

    def wait_for_packets(self, count: int, timeout: float = 5.0) -> bool:
        """Until ``count`` valid packets in all have arrived; False at ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self.packets < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(left)
            return True

    def summary(self) -> str:
        """One line: every channel's pulse, and the packets taken and skipped."""
        pulses = self.pulses()
        shown = " ".join(f"{c}:{pulses[c]}" if c in pulses else f"{c}:-" for c in self.channels)
        return f"pulses [µs] {shown} ({self.packets} packets, {self.bad} bad)"

    # -- internals ---------------------------------------------------------------------

    def _listen(self) -> None:
        assert self._master is not None
        os.set_blocking(self._master, False)
        buffer = b""
        while not self._stopping.is_set():
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                self._stopping.wait(0.002)
                continue
            except OSError:  # the other side closed: keep waiting for a new opener
                self._stopping.wait(0.01)
                continue
            buffer = self._take(buffer + chunk)

    def _take(self, buffer: bytes) -> bytes:
        """Decode the whole packets at the start of ``buffer``; the rest, kept for later."""
        with self._lock:
            while len(buffer) >= pwm.PACKET_SIZE:
                if buffer[0] != pwm.START:
                    buffer = self._skip(buffer, f"stray byte 0x{buffer[0]:02x}")
                    continue
                try:
                    channel, pulse = pwm.decode(buffer[:pwm.PACKET_SIZE])
                except PacketError as exc:
                    buffer = self._skip(buffer, str(exc))
                    continue
                buffer = buffer[pwm.PACKET_SIZE:]
                self.packets += 1
                self._pulses[channel] = pulse
                if channel not in self.channels:
                    self.unknown_channels.add(channel)
            self._lock.notify_all()
        return buffer

    def _skip(self, buffer: bytes, error: str) -> bytes:
        """Count a bad packet and go on from the next start byte after its first."""
        self.bad += 1
        self.last_error = error
        following = buffer.find(bytes([pwm.START]), 1)
        return buffer[following:] if following >= 0 else b""
