"""Transactions on one Feetech bus, over pyserial-asyncio.

A transaction sends one instruction packet and collects the status packets it
asks for, until they are all in or its deadline passes.  The deadline is what
the bytes need on the wire at the bus's baud rate (10 bits per byte) plus a
fixed allowance for the servos' return delay and the USB adapter's latency
(``latency``; an FTDI adapter left at its default 16 ms latency timer needs
more: set it to 1 ms).  Received bytes are framed
incrementally: noise is skipped, a corrupted packet is counted and skipped.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterable, Mapping
from typing import Any

import serial
import serial_asyncio

from armd.bus import feetech
from armd.bus.feetech import STS, Protocol, Status
from armd.errors import BusError, BusTimeout, PacketError

#: Default allowance for return delay, adapter latency and scheduling [s].
DEFAULT_LATENCY = 0.005


class _Receiver(asyncio.Protocol):
    """Collects bytes from the port; notes when the port goes away."""

    def __init__(self) -> None:
        self.buffer = bytearray()
        self.arrived = asyncio.Event()
        self.lost: str | None = None

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        self.arrived.set()

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost = f"the port closed: {exc}" if exc else "the port closed"
        self.arrived.set()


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
        self._transport: asyncio.Transport | None = None
        self._receiver: _Receiver | None = None

    # -- the port --------------------------------------------------------------

    async def open(self) -> None:
        """Open the port.

        Raises:
            BusError: it does not exist, is busy, or this user may not open it.
        """
        loop = asyncio.get_running_loop()
        try:
            transport, receiver = await serial_asyncio.create_serial_connection(
                loop, _Receiver, self.port, baudrate=self.baud)
        except (serial.SerialException, OSError) as exc:
            raise BusError(f"cannot open {self.port}: {exc}") from exc
        self._transport, self._receiver = transport, receiver

    @property
    def is_open(self) -> bool:
        """True while the port is open and has not gone away."""
        return self._receiver is not None and self._receiver.lost is None

    def close(self) -> None:
        """Close the port (never raises)."""
        transport, self._transport, self._receiver = self._transport, None, None
        if transport is not None:
            with contextlib.suppress(Exception):  # closing a port that vanished
                transport.close()

    def send(self, data: bytes) -> None:
        """Queue bytes for the port without waiting (safe from a stop path).

        Raises:
            BusError: the port is not open.
        """
        receiver, transport = self._receiver, self._transport
        if transport is None or receiver is None or receiver.lost is not None:
            raise BusError(f"{self.port}: {self._why_closed()}")
        transport.write(data)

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
        receiver = self._receiver
        if receiver is not None:
            receiver.buffer.clear()  # a late answer to an earlier request
        self.send(request)
        assert receiver is not None
        budget = self.wire_time(len(request) + replies * reply_size) + self.latency
        return await self._collect(receiver, replies, time.monotonic() + budget)

    async def _collect(self, receiver: _Receiver, replies: int, deadline: float) -> list[Status]:
        statuses: list[Status] = []
        while len(statuses) < replies:
            statuses += self._frame(receiver)
            if len(statuses) >= replies:
                break
            if receiver.lost is not None:
                raise BusError(f"{self.port}: {receiver.lost}")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            receiver.arrived.clear()
            try:  # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancel
                async with asyncio.timeout(remaining):
                    await receiver.arrived.wait()
            except TimeoutError:
                statuses += self._frame(receiver)
                break
        return statuses

    def _frame(self, receiver: _Receiver) -> list[Status]:
        """Every whole status packet in the buffer; corrupted ones are counted and dropped."""
        found = []
        while receiver.buffer:
            try:
                packet, used = feetech.split_packet(receiver.buffer)
            except PacketError as exc:
                self.corrupted += 1
                del receiver.buffer[:exc.consumed]
                continue
            del receiver.buffer[:used]
            if packet is None:
                break
            servo_id, error, params = packet
            found.append(Status(servo_id, feetech.ServoError(error), params))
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
        data = {i: feetech.encode_value(register, v, self.protocol) for i, v in values.items()}
        self.send(feetech.sync_write(register.address, register.size, data))

    async def sync_read(self, first: str, length: int, ids: Iterable[int]
                        ) -> dict[int, tuple[dict[str, int], Status]]:
        """SYNC_READ ``length`` bytes from register ``first`` of each servo in ``ids``.

        Returns:
            For each servo that answered with the right size: (its registers,
            its status).  Servos missing from the answer are for the caller to
            retry or report.
        """
        register = feetech.register_of(self.protocol, first)
        wanted = list(ids)
        request = feetech.sync_read(register.address, length, wanted)
        statuses = await self.transact(request, len(wanted), feetech.MIN_PACKET + length)
        answers: dict[int, tuple[dict[str, int], Status]] = {}
        for status in statuses:
            if status.servo_id in wanted and len(status.params) == length:
                answers[status.servo_id] = (
                    feetech.decode_block(register, status.params, self.protocol), status)
        self.timeouts += len(set(wanted) - set(answers))
        return answers

    def _why_closed(self) -> str:
        if self._receiver is None:
            return "the port is not open"
        return self._receiver.lost or "the port is not open"

    def stats(self) -> dict[str, Any]:
        """Counters of failed replies (for state and ``armd scan``)."""
        return {"timeouts": self.timeouts, "corrupted": self.corrupted}
