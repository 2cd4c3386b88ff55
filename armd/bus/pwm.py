"""PWM-serial servo controllers: the write-only packet of hobby 6-DOF kits.

A microcontroller drives hobby servos and takes one packet per servo:
``FF id pulse_hi pulse_lo checksum``, with checksum = (id + hi + lo) & 0xFF and
the pulse width in µs (500 µs at 0°, 2500 µs at 180°).  Nothing comes back, so
the state of such an arm is the state commanded.
"""

from __future__ import annotations

import math

from armd.errors import PacketError

START = 0xFF
PACKET_SIZE = 5
#: Pulse width at 0 and at 180 degrees [µs].
MIN_PULSE, MAX_PULSE = 500, 2500
#: Servo travel from MIN_PULSE to MAX_PULSE [rad].
TRAVEL = math.pi


def encode(servo_id: int, pulse_us: int) -> bytes:
    """The packet commanding ``pulse_us`` [µs] to servo ``servo_id``.

    Raises:
        ValueError: the id is not 0..254 or the pulse is outside 500..2500 µs.
    """
    if not 0 <= servo_id < START:
        raise ValueError(f"servo id {servo_id} is outside 0..{START - 1}")
    if not MIN_PULSE <= pulse_us <= MAX_PULSE:
        raise ValueError(f"pulse {pulse_us} µs is outside {MIN_PULSE}..{MAX_PULSE} µs")
    hi, lo = pulse_us >> 8, pulse_us & 0xFF
    return bytes((START, servo_id, hi, lo, (servo_id + hi + lo) & 0xFF))


def decode(packet: bytes) -> tuple[int, int]:
    """(servo id, pulse [µs]) of one packet.

    Raises:
        PacketError: wrong size, start byte, checksum, or a pulse out of range.
    """
    if len(packet) != PACKET_SIZE or packet[0] != START:
        raise PacketError(f"not a PWM-serial packet: {packet.hex(' ')}")
    servo_id, hi, lo, check = packet[1:]
    if (servo_id + hi + lo) & 0xFF != check:
        raise PacketError(f"bad checksum for servo {servo_id}: got 0x{check:02x}, "
                          f"expected 0x{(servo_id + hi + lo) & 0xFF:02x}")
    pulse = hi << 8 | lo
    if not MIN_PULSE <= pulse <= MAX_PULSE:
        raise PacketError(f"pulse {pulse} µs for servo {servo_id} is outside "
                          f"{MIN_PULSE}..{MAX_PULSE} µs")
    return servo_id, pulse


def angle_to_pulse(angle: float) -> int:
    """Pulse width [µs] for a servo angle [rad] in [0, π], rounded to the µs."""
    if not 0.0 <= angle <= TRAVEL:
        raise ValueError(f"servo angle {angle:.4f} rad is outside [0, {TRAVEL:.4f}] rad")
    return round(MIN_PULSE + (MAX_PULSE - MIN_PULSE) * angle / TRAVEL)


def pulse_to_angle(pulse_us: int) -> float:
    """Servo angle [rad] of a pulse width [µs]."""
    return (pulse_us - MIN_PULSE) * TRAVEL / (MAX_PULSE - MIN_PULSE)
