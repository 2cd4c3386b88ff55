"""Feetech SCS/STS serial-bus protocol: packets and registers, bytes in, values out.

Every packet is ``FF FF id length body... checksum``. ``length`` counts the
bytes after it (instruction or error byte, parameters, checksum); the checksum
is the low byte of the inverted sum of id, length and body.  An instruction
packet's first body byte is the instruction; a status packet's is the servo's
error bits.  STS servos (STS3215 of the SO-101) send 16-bit values low byte
first and count 4096 ticks per turn; SCS servos send them high byte first and
count 1024.  Some registers are sign-magnitude: one bit (15 for positions and
speeds, 10 for load, 11 for the homing offset) carries the sign.

Nothing here touches a port: the bus client (:mod:`armd.bus.client`) and the
emulator (:mod:`armd.bus.emulator`) share these codecs.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Literal, NamedTuple

from armd.errors import PacketError

HEADER = b"\xff\xff"
#: Id every servo obeys and none answers (SYNC_WRITE, SYNC_READ requests).
BROADCAST_ID = 0xFE
#: Highest id a servo may have.
MAX_ID = 0xFD
#: Shortest packet: header, id, length, one body byte, checksum.
MIN_PACKET = 6


class Instruction(IntEnum):
    """Instruction byte of a request."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RESET = 0x06
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


class ServoError(IntFlag):
    """Error bits of a status packet."""

    VOLTAGE = 0x01
    ANGLE_SENSOR = 0x02
    OVERHEAT = 0x04
    OVERCURRENT = 0x08
    OVERLOAD = 0x20

    def describe(self) -> str:
        """The set bits as words (``overheat, overload``), or ``none``."""
        if not self:  # the common case, asked of every status packet
            return "none"
        names = [flag.name.lower().replace("_", " ") for flag in ServoError
                 if flag in self and flag.name is not None]
        unknown = int(self) & ~sum(int(flag) for flag in ServoError)
        if unknown:
            names.append(f"unknown bits 0x{unknown:02x}")
        return ", ".join(names) or "none"


#: Every error byte's flags, made once (an enum call per status packet costs a tick's µs).
ERROR_FLAGS = tuple(ServoError(bits) for bits in range(256))


@dataclass(frozen=True)
class Protocol:
    """What differs between the servo families.

    Attributes:
        name: ``sts`` or ``scs``.
        byteorder: of 16-bit values.
        ticks_per_turn: position resolution [ticks/rev].
    """

    name: str
    byteorder: Literal["little", "big"]
    ticks_per_turn: int


STS = Protocol("sts", "little", 4096)
SCS = Protocol("scs", "big", 1024)
PROTOCOLS = {p.name: p for p in (STS, SCS)}


@dataclass(frozen=True)
class Register:
    """One entry of the control table.

    Attributes:
        name: what it holds.
        address: first byte.
        size: 1 or 2 bytes.
        sign_bit: the bit holding the sign of a sign-magnitude value, or None.
        eeprom: kept across power cycles (written only with the lock open).
    """

    name: str
    address: int
    size: int
    sign_bit: int | None = None
    eeprom: bool = False

    @property
    def limits(self) -> tuple[int, int]:
        """Smallest and largest value the register holds."""
        if self.sign_bit is None:
            return 0, (1 << (8 * self.size)) - 1
        largest = (1 << self.sign_bit) - 1
        return -largest, largest


def _table(*registers: Register) -> dict[str, Register]:
    return {r.name: r for r in registers}


#: The STS control table entries that matter for an arm (see :func:`table` for SCS).
REGISTERS = _table(
    Register("model_number", 3, 2, eeprom=True),
    Register("id", 5, 1, eeprom=True),
    Register("baud_rate", 6, 1, eeprom=True),
    Register("return_delay", 7, 1, eeprom=True),
    Register("min_position_limit", 9, 2, eeprom=True),
    Register("max_position_limit", 11, 2, eeprom=True),
    Register("max_temperature", 13, 1, eeprom=True),
    Register("max_voltage", 14, 1, eeprom=True),
    Register("min_voltage", 15, 1, eeprom=True),
    Register("max_torque", 16, 2, eeprom=True),
    Register("p_coefficient", 21, 1, eeprom=True),
    Register("d_coefficient", 22, 1, eeprom=True),
    Register("i_coefficient", 23, 1, eeprom=True),
    Register("protection_current", 28, 2, eeprom=True),
    Register("homing_offset", 31, 2, sign_bit=11, eeprom=True),
    Register("operating_mode", 33, 1, eeprom=True),
    Register("protective_torque", 34, 1, eeprom=True),
    Register("protection_time", 35, 1, eeprom=True),
    Register("overload_torque", 36, 1, eeprom=True),
    Register("over_current_protection_time", 38, 1, eeprom=True),
    Register("torque_enable", 40, 1),
    Register("acceleration", 41, 1),
    Register("goal_position", 42, 2, sign_bit=15),
    Register("goal_time", 44, 2),
    Register("goal_speed", 46, 2, sign_bit=15),
    Register("torque_limit", 48, 2),
    Register("lock", 55, 1),
    Register("present_position", 56, 2, sign_bit=15),
    Register("present_speed", 58, 2, sign_bit=15),
    Register("present_load", 60, 2, sign_bit=10),
    Register("present_voltage", 62, 1),
    Register("present_temperature", 63, 1),
    Register("status", 65, 1),
    Register("moving", 66, 1),
    Register("present_current", 69, 2),
    Register("maximum_acceleration", 85, 1),
)

#: Where an SCS servo's table differs from the STS one (Feetech's SCSCL table): the lock
#: at 48 (the STS torque limit's place), the protection settings 3 bytes on...
_SCS_MOVED = {"lock": 48, "protective_torque": 37, "protection_time": 38}
#: ...and what it does not have: no homing offset, torque limit or current protection.
_SCS_ABSENT = frozenset({"homing_offset", "operating_mode", "torque_limit", "protection_current",
                         "overload_torque", "over_current_protection_time",
                         "maximum_acceleration"})


def _scs_table() -> dict[str, Register]:
    """The SCS table: the STS one with :data:`_SCS_MOVED` and without :data:`_SCS_ABSENT`.

    No sign bits either: SCS values are plain unsigned numbers.
    """
    return {name: Register(name, _SCS_MOVED.get(name, r.address), r.size, None, r.eeprom)
            for name, r in REGISTERS.items() if name not in _SCS_ABSENT}


_TABLES = {"sts": REGISTERS, "scs": _scs_table()}


def table(protocol: Protocol) -> dict[str, Register]:
    """The control table of ``protocol``'s servo family, by register name."""
    return _TABLES[protocol.name]


def register_of(protocol: Protocol, name: str) -> Register:
    """Register ``name`` of ``protocol``'s family.

    Raises:
        PacketError: the family has no such register (an SCS servo has no homing offset).
    """
    try:
        return _TABLES[protocol.name][name]
    except KeyError:
        raise PacketError(f"{protocol.name.upper()} servos have no {name!r} register") from None


#: Model numbers of common servos (Feetech's, as LeRobot's tables list them).
MODELS = {777: "STS3215", 2057: "STS3235", 2825: "STS3250", 11272: "SM8512BL",
          1284: "SCS0009"}

#: Baud-rate register value -> baud rate [bit/s], STS and SCS alike, as Feetech's SDK
#: defines them (SMS_STS_* and SCSCL_*: 76,800 at 5; LeRobot's table has 57,600 there).
BAUD_RATES = {0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 76_800,
              6: 57_600, 7: 38_400}


#: Baud rate [bit/s] -> its baud-rate register value.
BAUD_CODES = {rate: code for code, rate in BAUD_RATES.items()}

#: Registers that are not settings: the servo's identity and bus address (written by
#: ``armd setup-servos`` from the bus map), calibration, commands and the lock.
NOT_SETTINGS = frozenset({"model_number", "id", "baud_rate", "homing_offset", "torque_enable",
                          "goal_position", "goal_time", "goal_speed", "lock"})
#: First and last address of the read-only feedback block (present position ... current).
FEEDBACK = (56, 79)


def setting(protocol: Protocol, name: str) -> Register:
    """Register ``name`` as a servo setting ``armd setup-servos`` may write (``return_delay``).

    Raises:
        PacketError: the family has no such register, or it is not a setting
            (an id, a command, feedback), saying which.
    """
    register = register_of(protocol, name)
    if name in NOT_SETTINGS or FEEDBACK[0] <= register.address <= FEEDBACK[1]:
        raise PacketError(f"{name!r} is not a servo setting: ids and baud rates come from the "
                          f"bus map, calibration from armd calibrate, and feedback is read-only")
    return register


# -- values --------------------------------------------------------------------


def encode_value(register: Register, value: int, protocol: Protocol = STS) -> bytes:
    """The register's bytes for ``value`` (sign-magnitude where the register is).

    Raises:
        ValueError: ``value`` does not fit the register.
    """
    low, high = register.limits
    if not low <= value <= high:
        raise ValueError(f"{register.name} = {value} does not fit [{low}, {high}]")
    return to_sign_magnitude(value, register.sign_bit).to_bytes(
        register.size, _order(protocol, register.size))


def to_sign_magnitude(value: int, sign_bit: int | None) -> int:
    """A register's raw bits for ``value``: a negative one sets bit ``sign_bit`` (if any)."""
    return -value | (1 << sign_bit) if sign_bit is not None and value < 0 else value


def decode_value(register: Register, data: bytes, protocol: Protocol = STS) -> int:
    """The value held in the register's ``data`` bytes."""
    if len(data) != register.size:
        raise PacketError(f"{register.name} takes {register.size} bytes, got {len(data)}")
    return from_sign_magnitude(int.from_bytes(data, _order(protocol, register.size)),
                               register.sign_bit)


def from_sign_magnitude(raw: int, sign_bit: int | None) -> int:
    """A register's value from its raw bits: bit ``sign_bit`` (if any) is the sign."""
    if sign_bit is None:
        return raw
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw >> sign_bit & 1 else magnitude


def decode_block(first: Register, data: bytes, protocol: Protocol = STS) -> dict[str, int]:
    """Every register of ``protocol``'s table wholly inside ``data``, read from ``first``.

    One precompiled unpack per block (a bus cycle decodes the same block for
    every servo, every tick), then the sign-magnitude registers' signs.
    """
    layout, names, signs = _layout(protocol.name, first.address, len(data))
    values = list(layout.unpack_from(data))
    for i, bit in signs:
        values[i] = from_sign_magnitude(values[i], bit)
    return dict(zip(names, values, strict=True))


class Block(NamedTuple):
    """One SYNC_READ's answers by register, each in the order of the servos asked.

    Attributes:
        values: {register name: one value per servo}.
        errors: each servo's error byte.
    """

    values: dict[str, list[int]]
    errors: list[int]


def unpack_block(data: bytes | bytearray, first: Register, length: int,
                 ids: tuple[int, ...], protocol: Protocol = STS) -> Block | None:
    """A SYNC_READ's answers when ``data`` is exactly them: one valid status per id, in order.

    The case of every bus cycle but a bad one, decoded with one precompiled
    unpack of the whole block: framing and decoding each packet on its own
    costs 55 µs for six servos, this 6 µs.

    Args:
        data: the bytes received.
        first: the first register read.
        length: bytes read from it per servo.
        ids: the servos asked, in the order they answer.
        protocol: the servos' family.

    Returns:
        The registers wholly inside the bytes read, or None when ``data`` is
        anything else (a servo missing, noise, a bad checksum): frame it packet
        by packet then.
    """
    size, n = MIN_PACKET + length, len(ids)
    if len(data) != size * n:
        return None
    layout, names, signs = _layout(protocol.name, first.address, length, n)
    fields = layout.unpack(data)
    step = len(names) + MIN_PACKET
    if (fields[0::step].count(0xFF) + fields[1::step].count(0xFF) != 2 * n
            or fields[2::step] != ids or fields[3::step].count(length + 2) != n):
        return None
    for k, expected in enumerate(fields[step - 1::step]):
        if checksum(data[k * size + 2:(k + 1) * size - 1]) != expected:
            return None
    values = {name: list(fields[5 + i::step]) for i, name in enumerate(names)}
    for i, bit in signs:
        column = values[names[i]]
        if max(column) >> bit:  # a sign bit set somewhere (else every value is its raw bits)
            values[names[i]] = [from_sign_magnitude(v, bit) for v in column]
    return Block(values, list(fields[4::step]))


#: struct's format of a register of each size [bytes].
_FORMATS = {1: "B", 2: "H"}


def _endian(family: str) -> str:
    """The byte-order mark of ``struct`` formats for ``family``'s two-byte registers."""
    return "<" if PROTOCOLS[family].byteorder == "little" else ">"


@functools.cache
def _layout(family: str, address: int, length: int, packets: int = 0
            ) -> tuple[struct.Struct, tuple[str, ...], tuple[tuple[int, int], ...]]:
    """How to unpack ``length`` bytes read from ``address``.

    Args:
        family: the protocol's name (a str hashes faster than the protocol, per tick).
        address: the block's first register.
        length: the block's bytes.
        packets: 0: the block alone; else that many whole status packets, each
            header (2), id, length, error, the block, checksum.

    Returns:
        The struct, the registers' names, and (index among the names, sign bit)
        of each sign-magnitude register.
    """
    fields, signs, at = [], [], 0
    names: list[str] = []
    for register, offset in sorted(_inside(family, address, length),
                                   key=lambda entry: entry[1]):
        fields.append("x" * (offset - at) + _FORMATS[register.size])
        if register.sign_bit is not None:
            signs.append((len(names), register.sign_bit))
        names.append(register.name)
        at = offset + register.size
    block = "".join(fields)
    if packets:
        block = ("5B" + block + "x" * (length - at) + "B") * packets
    return struct.Struct(_endian(family) + block), tuple(names), tuple(signs)


@functools.cache
def _inside(family: str, address: int, length: int) -> tuple[tuple[Register, int], ...]:
    """The registers of ``family``'s table within ``length`` bytes from ``address``.

    Each comes with its offset; cached, as a bus cycle decodes the same block every tick.
    """
    return tuple((r, r.address - address) for r in _TABLES[family].values()
                 if r.address >= address and r.address + r.size <= address + length)


def _order(protocol: Protocol, size: int) -> Literal["little", "big"]:
    return protocol.byteorder if size > 1 else "little"


# -- packets -------------------------------------------------------------------


def checksum(body: bytes | bytearray) -> int:
    """Low byte of the inverted sum of id, length, instruction/error and parameters."""
    return ~sum(body) & 0xFF


def packet(servo_id: int, first: int, params: bytes = b"") -> bytes:
    """A whole packet: header, id, length, ``first`` (instruction or error), params, checksum."""
    if not 0 <= servo_id <= BROADCAST_ID:
        raise ValueError(f"servo id {servo_id} is outside 0..{BROADCAST_ID}")
    if len(params) > 250:
        raise ValueError(f"{len(params)} parameter bytes do not fit a packet (250 at most)")
    body = bytes((servo_id, len(params) + 2, first)) + params
    return HEADER + body + bytes((checksum(body),))


def ping(servo_id: int) -> bytes:
    """PING: the servo answers with an empty status."""
    return packet(servo_id, Instruction.PING)


def read(servo_id: int, address: int, length: int) -> bytes:
    """READ ``length`` bytes from ``address``."""
    return packet(servo_id, Instruction.READ, bytes((address, length)))


def write(servo_id: int, address: int, data: bytes) -> bytes:
    """WRITE ``data`` at ``address`` (a status follows unless broadcast)."""
    return packet(servo_id, Instruction.WRITE, bytes((address,)) + data)


def sync_write(address: int, length: int, data: Mapping[int, bytes]) -> bytes:
    """SYNC_WRITE: ``length`` bytes at ``address`` for each id in ``data``; no reply."""
    params = bytearray((address, length))
    for servo_id, chunk in data.items():
        if len(chunk) != length:
            raise ValueError(f"servo {servo_id}: {len(chunk)} bytes, expected {length}")
        params.append(servo_id)
        params += chunk
    return packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def sync_write_values(register: Register, ids: Sequence[int], values: Sequence[int],
                      protocol: Protocol = STS) -> bytes:
    """SYNC_WRITE of one register: ``values[k]`` to servo ``ids[k]``, encoded in one pack.

    Raises:
        ValueError: a value does not fit the register.
    """
    low, high = register.limits
    if values and not (low <= min(values) and max(values) <= high):
        bad = next(v for v in values if not low <= v <= high)
        raise ValueError(f"{register.name} = {bad} does not fit [{low}, {high}]")
    bit = register.sign_bit
    raw = values if bit is None or min(values, default=0) >= 0 else \
        [to_sign_magnitude(v, bit) for v in values]
    layout = _sync_write_layout(protocol.name, register.size, len(ids))
    interleaved = [x for pair in zip(ids, raw, strict=True) for x in pair]
    body = layout.pack(BROADCAST_ID, 4 + len(ids) * (1 + register.size), Instruction.SYNC_WRITE,
                       register.address, register.size, *interleaved)
    return HEADER + body + bytes((checksum(body),))


@functools.cache
def _sync_write_layout(family: str, size: int, servos: int) -> struct.Struct:
    """A SYNC_WRITE's body (id to the last parameter) for ``servos`` values of ``size`` bytes."""
    return struct.Struct(_endian(family) + "5B" + ("B" + _FORMATS[size]) * servos)



def sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """SYNC_READ: each servo in ``ids`` answers in turn with ``length`` bytes from ``address``."""
    return _sync_read(address, length, tuple(ids))


@functools.lru_cache(maxsize=64)
def _sync_read(address: int, length: int, ids: tuple[int, ...]) -> bytes:
    """:func:`sync_read`, made once: a bus cycle sends the same request every tick."""
    return packet(BROADCAST_ID, Instruction.SYNC_READ, bytes((address, length, *ids)))


@dataclass(frozen=True)
class Request:
    """A decoded instruction packet (what a servo, or the emulator, receives).

    Attributes:
        servo_id: addressee (or :data:`BROADCAST_ID`).
        instruction: what to do.
        params: its parameters.
    """

    servo_id: int
    instruction: Instruction
    params: bytes


@dataclass(frozen=True)
class Status:
    """A decoded status packet (a servo's answer).

    Attributes:
        servo_id: who answered.
        error: its error bits.
        params: the data read (empty for PING and WRITE).
    """

    servo_id: int
    error: ServoError
    params: bytes


def status(servo_id: int, error: ServoError | int = 0, params: bytes = b"") -> bytes:
    """Encode a status packet (the emulator's answer)."""
    return packet(servo_id, int(error), params)


def split_packet(buffer: bytes | bytearray) -> tuple[tuple[int, int, bytes] | None, int]:
    """Find the first whole packet in ``buffer``.

    Returns:
        ((id, first body byte, params) or None if no whole packet yet, bytes
        consumed).  Bytes before a header are consumed as noise.

    Raises:
        PacketError: a packet with a bad checksum or an impossible length.
            ``exc.consumed`` reaches just past its header, so a reader skips
            it and looks for the next header inside it: a false ``FF FF`` in
            noise never swallows the real packets after it.
    """
    start = buffer.find(HEADER)
    if start < 0:  # keep a trailing FF: it may start the next header
        keep = 1 if buffer[-1:] == b"\xff" else 0
        return None, len(buffer) - keep
    while start + 2 < len(buffer) and buffer[start + 2] == 0xFF:
        start += 1  # FF FF FF...: the header is the last two
    if len(buffer) < start + 4:
        return None, start
    servo_id, length = buffer[start + 2], buffer[start + 3]
    if length < 2:
        raise PacketError(f"length byte {length} is too short (2 at least)", start + 2)
    end = start + 4 + length
    if len(buffer) < end:
        return None, start
    body = bytes(buffer[start + 2:end - 1])
    expected = checksum(body)
    if buffer[end - 1] != expected:
        raise PacketError(f"bad checksum from id {servo_id}: got 0x{buffer[end - 1]:02x}, "
                          f"expected 0x{expected:02x}", start + 2)
    return (servo_id, body[2], body[3:]), end


def parse_status(data: bytes) -> Status:
    """Decode exactly one status packet.

    Raises:
        PacketError: not exactly one whole, valid packet.
    """
    found, used = split_packet(data)
    if found is None or used != len(data) or not data.startswith(HEADER):
        raise PacketError(f"not one whole status packet: {data.hex(' ')}")
    servo_id, error, params = found
    return Status(servo_id, ServoError(error), params)


def parse_request(data: bytes) -> Request:
    """Decode exactly one instruction packet.

    Raises:
        PacketError: not exactly one whole, valid packet, or an unknown instruction.
    """
    found, used = split_packet(data)
    if found is None or used != len(data) or not data.startswith(HEADER):
        raise PacketError(f"not one whole instruction packet: {data.hex(' ')}")
    servo_id, instruction, params = found
    try:
        return Request(servo_id, Instruction(instruction), params)
    except ValueError:
        raise PacketError(f"unknown instruction 0x{instruction:02x} for id {servo_id}") from None


def sync_write_items(params: bytes) -> tuple[int, int, dict[int, bytes]]:
    """Split SYNC_WRITE parameters into (address, length, {id: data}).

    Raises:
        PacketError: the parameters do not divide into whole entries.
    """
    if len(params) < 2:
        raise PacketError("SYNC_WRITE needs an address and a length")
    address, length = params[0], params[1]
    entries = params[2:]
    if length == 0 or len(entries) % (length + 1):
        raise PacketError(f"SYNC_WRITE entries of {length} bytes do not divide "
                          f"{len(entries)} bytes")
    items = {entries[i]: bytes(entries[i + 1:i + 1 + length])
             for i in range(0, len(entries), length + 1)}
    return address, length, items
