"""Transactions on one Feetech bus, on the port's file descriptor.

A transaction sends one instruction packet and collects the status packets it
asks for, until they are all in or its deadline passes.  The deadline is what
the bytes need on the wire at the bus's baud rate (10 bits per byte) plus a
fixed allowance for the servos' return delay and the USB adapter's latency
(``latency``; an FTDI adapter left at its default 16 ms latency timer needs
more: set it to 1 ms).  Received bytes are framed
incrementally: noise is skipped, a corrupted packet is counted and skipped.

The wait for the replies blocks the calling thread (a ``select`` on the
port, never longer than the deadline) instead of going through the event
loop: the control tick waits for its reading either way, and the event
loop's reader, event and timeout machinery cost about 100 µs of CPU per
transaction, more than the protocol work itself (measured with the
emulator: 123-155 µs per SYNC_READ through pyserial-asyncio, 21 µs here).
The methods stay coroutines, so callers are free to change how they wait.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import serial

from armd.bus import feetech
from armd.bus.feetech import STS, Protocol, Status
from armd.errors import BusError, BusTimeout, PacketError

#: Default allowance for return delay, adapter latency and scheduling [s].
DEFAULT_LATENCY = 0.005
#: Bytes asked of the port per read.
CHUNK = 4096
#: Longest wait for the port to take a request's bytes [s].
WRITE_TIMEOUT = 0.05


class _Line:
    """An open port: non-blocking reads and writes on its file descriptor.

    Args:
        device: the opened pyserial port (it set the baud rate and raw mode).
    """

    def __init__(self, device: serial.Serial) -> None:
        self.device = device
        self.fd = device.fileno()
        os.set_blocking(self.fd, False)
        self.buffer = bytearray()  # received, not yet framed
        self.lost: str | None = None  # why the port went away
        self.owed = True  # answers asked for may still come (so, before a request: drain)

    def write(self, data: bytes) -> None:
        """Write all of ``data`` (waiting at most :data:`WRITE_TIMEOUT` for room).

        Raises:
            BusError: the port went away or does not take the bytes.
        """
        view, deadline = memoryview(data), time.monotonic() + WRITE_TIMEOUT
        while view:
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not select.select([], [self.fd], [], remaining)[1]:
                    raise BusError("the port takes no more bytes (flow control?)") from None
            except OSError as exc:
                self._lose(exc)
                raise BusError(f"the port closed: {exc}") from exc

    def receive(self, timeout: float) -> bool:
        """Wait up to ``timeout`` [s] for bytes; append what is there; True if any came.

        Raises:
            BusError: the port went away.
        """
        if not select.select([self.fd], [], [], timeout)[0]:
            return False
        return self._read(True) > 0

    def drain(self) -> None:
        """Append what has arrived, without waiting (reads until one comes back short)."""
        while self._read(False) == CHUNK:
            pass

    def _read(self, ready: bool) -> int:
        """One read of what is there: the bytes appended (0 when none).

        Args:
            ready: ``select`` said the port is readable (so no bytes means unplugged).
        """
        try:
            data = os.read(self.fd, CHUNK)
        except BlockingIOError:
            return 0
        except OSError as exc:
            self._lose(exc)
            raise BusError(f"the port closed: {exc}") from exc
        if not data and ready:  # readable yet empty: the device was unplugged
            self._lose(None)
            raise BusError("the port closed")
        self.buffer += data
        return len(data)

    def discard(self) -> None:
        """Drop what has arrived unasked for (a late answer to an earlier request).

        Once every answer asked for was taken there is nothing to drain (a
        read fewer per cycle); noise that comes anyway is framed away later.
        """
        if self.owed:
            self.drain()
        self.buffer.clear()

    def _lose(self, exc: OSError | None) -> None:
        self.lost = f"the port closed: {exc}" if exc else "the port closed"

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a port that vanished
            self.device.close()


@dataclass(frozen=True)
class PendingRead:
    """A SYNC_READ sent and not yet collected.

    Attributes:
        register: the first register read.
        length: bytes read from it per servo.
        ids: the servos asked.
        sent: when it went out [s, monotonic].
        due: when its replies are through on the wire [s, monotonic].
        deadline: when its last reply is due at the latest [s, monotonic]:
            ``due`` plus the allowance for return delays and the adapter.
    """

    register: feetech.Register
    length: int
    ids: tuple[int, ...]
    sent: float
    due: float
    deadline: float

    @property
    def size(self) -> int:
        """Bytes of all its answers."""
        return len(self.ids) * (feetech.MIN_PACKET + self.length)


class BusClient:
    """One Feetech bus on one serial port.

    Args:
        port: the serial device (``/dev/ttyACM0``, a pty of the emulator...).
        baud: bus rate [bit/s].
        protocol: :data:`~armd.bus.feetech.STS` or ``SCS``.
        latency: allowance added to every reply's wire time [s].
        retries: attempts after the first for a transaction that failed.
    """

    def __init__(self, port: str, baud: int = 1_000_000, protocol: Protocol = STS,
                 latency: float = DEFAULT_LATENCY, retries: int = 2) -> None:
        self.port = port
        self.baud = baud
        self.protocol = protocol
        self.latency = latency
        self.retries = retries
        self.timeouts = 0  # replies that did not come in time
        self.corrupted = 0  # packets dropped for a bad checksum or length
        self.waited = 0.0  # how long the last sync_read_block waited for answers not there [s]
        self._line: _Line | None = None
        self._pending: PendingRead | None = None  # the SYNC_READ sent and not yet collected

    # -- the port --------------------------------------------------------------

    async def open(self) -> None:
        """Open the port.

        Raises:
            BusError: it does not exist, is busy, or this user may not open it.
        """
        try:
            device = serial.Serial(self.port, self.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise BusError(f"cannot open {self.port}: {exc}") from exc
        self._line = _Line(device)

    @property
    def is_open(self) -> bool:
        """True while the port is open and has not gone away."""
        return self._line is not None and self._line.lost is None

    def close(self) -> None:
        """Close the port (never raises)."""
        line, self._line = self._line, None
        if line is not None:
            line.close()

    def send(self, data: bytes) -> None:
        """Write bytes to the port without waiting for any answer (safe from a stop path).

        While servos may still be answering a SYNC_READ asked ahead, it waits
        for them first (at most until that read's deadline): the bus is half
        duplex, and bytes sent over their answers would garble both.

        Raises:
            BusError: the port is not open, went away or takes no bytes.
        """
        line = self._open_line()
        if self._pending is not None:
            self._receive_all(line, self._pending)
        line.write(data)

    def _open_line(self) -> _Line:
        line = self._line
        if line is None or line.lost is not None:
            raise BusError(f"{self.port}: {self._why_closed()}")
        return line

    def wire_time(self, size: int) -> float:
        """Time ``size`` bytes take on the bus [s] (start, 8 data and stop bits each)."""
        return size * 10 / self.baud

    # -- transactions ------------------------------------------------------------

    async def transact(self, request: bytes, replies: int, reply_size: int) -> list[Status]:
        """Send ``request``; collect up to ``replies`` status packets of ``reply_size`` bytes.

        Returns:
            The statuses that arrived before the deadline, in arrival order.

        Raises:
            BusError: the port is closed or went away.
        """
        due = self._request(request, replies, reply_size)
        return self._collect(replies, due + self.latency)

    def _request(self, request: bytes, replies: int, reply_size: int) -> float:
        """Send ``request``; when its replies are through on the wire [s, monotonic]."""
        line = self._open_line()
        line.discard()  # a late answer to an earlier request is not this one's
        self._pending = None  # ... nor one to a SYNC_READ sent ahead
        line.write(request)
        line.owed = replies > 0
        return time.monotonic() + self.wire_time(len(request) + replies * reply_size)

    def _collect(self, replies: int, deadline: float) -> list[Status]:
        """The status packets that have come or come before ``deadline``, up to ``replies``.

        Raises:
            BusError: the port is closed or went away.
        """
        line = self._open_line()
        line.drain()  # what came while nobody waited (an answer collected late)
        statuses = self._frame(line)
        while len(statuses) < replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not line.receive(remaining):
                break
            statuses += self._frame(line)
        return statuses

    def _frame(self, line: _Line) -> list[Status]:
        """Every whole status packet in the buffer; corrupted ones are counted and dropped."""
        found = []
        buffer = line.buffer
        while buffer:
            try:
                packet, used = feetech.split_packet(buffer)
            except PacketError as exc:
                self.corrupted += 1
                del buffer[:exc.consumed]
                continue
            del buffer[:used]
            if packet is None:
                break
            servo_id, error, params = packet
            found.append(Status(servo_id, feetech.ERROR_FLAGS[error], params))
        return found

    async def _one(self, servo_id: int, request: bytes, reply_size: int, what: str) -> Status:
        """A request to one servo and its status, retried.

        Raises:
            BusTimeout: no valid answer after the retries.
        """
        for _ in range(self.retries + 1):
            for status in await self.transact(request, 1, reply_size):
                # the right servo and size: a late reply to an earlier request is not the answer
                if status.servo_id == servo_id and len(status.params) == \
                        reply_size - feetech.MIN_PACKET:
                    return status
            self.timeouts += 1
        raise BusTimeout(f"servo {servo_id} did not answer {what} on {self.port} "
                         f"({self.retries + 1} tries, {self.baud} baud)")

    async def ping(self, servo_id: int) -> Status:
        """PING a servo.

        Raises:
            BusTimeout: it did not answer.
        """
        return await self._one(servo_id, feetech.ping(servo_id), feetech.MIN_PACKET, "a ping")

    async def read(self, servo_id: int, first: str, length: int) -> tuple[dict[str, int], Status]:
        """READ ``length`` bytes from register ``first`` of one servo.

        Returns:
            (the registers wholly inside the bytes read, the status).

        Raises:
            BusTimeout: no answer of the right size.
        """
        register = feetech.register_of(self.protocol, first)
        request = feetech.read(servo_id, register.address, length)
        size = feetech.MIN_PACKET + length
        status = await self._one(servo_id, request, size, f"a read of {first}")
        return feetech.decode_block(register, status.params, self.protocol), status

    async def write(self, servo_id: int, name: str, value: int) -> Status:
        """WRITE one register of one servo and wait for its status.

        Raises:
            BusTimeout: no answer.
        """
        register = feetech.register_of(self.protocol, name)
        data = feetech.encode_value(register, value, self.protocol)
        request = feetech.write(servo_id, register.address, data)
        return await self._one(servo_id, request, feetech.MIN_PACKET, f"a write of {name}")

    def sync_write(self, name: str, values: Mapping[int, int]) -> None:
        """SYNC_WRITE one register of several servos (no reply, so no wait)."""
        register = feetech.register_of(self.protocol, name)
        self.send(feetech.sync_write_values(register, list(values), list(values.values()),
                                            self.protocol))

    async def sync_read(self, first: str, length: int, ids: Iterable[int]
                        ) -> dict[int, tuple[dict[str, int], feetech.ServoError]]:
        """SYNC_READ ``length`` bytes from register ``first`` of each servo in ``ids``.

        Returns:
            For each servo that answered with the right size: (its registers,
            its error bits).  Servos missing from the answer are for the caller to
            retry or report.
        """
        return await self.sync_read_answers(self.sync_read_request(first, length, ids))

    def sync_read_request(self, first: str, length: int, ids: Iterable[int],
                          preceding: bytes = b"") -> PendingRead:
        """Send a SYNC_READ now; :meth:`sync_read_answers` collects its answers later.

        The servos answer at once and their replies wait in the port's buffer,
        so a reading requested at the end of one tick is there at the start of
        the next without waiting (it is as old as the time between).

        Args:
            first: the first register to read.
            length: bytes to read from it.
            ids: the servos to ask, in the order they answer.
            preceding: packets that need no answer (a SYNC_WRITE), sent just
                before the request, in the same write.

        Raises:
            BusError: the port is closed or went away.
        """
        register = feetech.register_of(self.protocol, first)
        wanted = tuple(ids)
        request = feetech.sync_read(register.address, length, wanted)
        sent = time.monotonic()
        due = self._request(preceding + request, len(wanted), feetech.MIN_PACKET + length)
        self._pending = PendingRead(register, length, wanted, sent, due, due + self.latency)
        return self._pending

    async def sync_read_block(self, pending: PendingRead) -> feetech.Block | None:
        """Every servo's answer to a :meth:`sync_read_request`, or None.

        Waits until its deadline at most for all of them (and notes how long
        in :attr:`waited`).  None when any is missing, late or garbled:
        :meth:`sync_read_answers` then takes what came, servo by servo.

        Raises:
            BusError: the port is closed or went away.
        """
        line = self._open_line()
        self.waited = self._receive_all(line, pending)
        block = feetech.unpack_block(line.buffer, pending.register, pending.length,
                                     pending.ids, self.protocol)
        if block is not None:
            line.buffer.clear()
            line.owed = False
            self._pending = None
        return block

    def _receive_all(self, line: _Line, pending: PendingRead) -> float:
        """Take in ``pending``'s answers: until they are all there, or its deadline passes.

        Returns:
            How long it waited for answers not yet there [s] (0 when all were).
        """
        started = time.monotonic()
        if started >= pending.due:  # through on the wire: there already, most likely
            line.drain()
            if len(line.buffer) >= pending.size:
                return 0.0
        while len(line.buffer) < pending.size and line.receive(
                max(0.0, pending.deadline - time.monotonic())):
            pass
        return time.monotonic() - started

    async def sync_read_answers(self, pending: PendingRead
                                ) -> dict[int, tuple[dict[str, int], feetech.ServoError]]:
        """The answers to a :meth:`sync_read_request`, waiting until its deadline at most.

        Returns:
            As :meth:`sync_read`.

        Raises:
            BusError: the port is closed or went away.
        """
        wanted, length = pending.ids, pending.length
        answers = {}
        self._pending = None
        for status in self._collect(len(wanted), pending.deadline):
            if status.servo_id in wanted and len(status.params) == length:
                answers[status.servo_id] = (
                    feetech.decode_block(pending.register, status.params, self.protocol),
                    status.error)
        self.timeouts += len(set(wanted) - set(answers))
        return answers

    def _why_closed(self) -> str:
        if self._line is None:
            return "the port is not open"
        return self._line.lost or "the port is not open"

    def stats(self) -> dict[str, Any]:
        """Counters of failed replies (for state and ``armd scan``)."""
        return {"timeouts": self.timeouts, "corrupted": self.corrupted}
