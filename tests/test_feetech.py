"""The Feetech SCS/STS codec: vectors, seeded round trips, corrupted packets."""

from __future__ import annotations

import numpy as np
import pytest

from armd.bus import feetech as ft
from armd.errors import PacketError

RNG_SEED = 11


def test_known_vectors() -> None:
    assert ft.ping(1) == bytes.fromhex("ff ff 01 02 01 fb")
    assert ft.read(1, 56, 2) == bytes.fromhex("ff ff 01 04 02 38 02 be")
    assert ft.write(1, 42, bytes((0x00, 0x08))) == bytes.fromhex("ff ff 01 05 03 2a 00 08 c4")
    assert ft.sync_read(56, 2, [1, 2]) == bytes.fromhex("ff ff fe 06 82 38 02 01 02 3c")
    goal = ft.REGISTERS["goal_position"]
    assert ft.encode_value(goal, 2048, ft.STS) == b"\x00\x08"  # low byte first
    assert ft.encode_value(goal, 2048, ft.SCS) == b"\x08\x00"  # high byte first
    assert ft.encode_value(goal, -10, ft.STS) == bytes((10, 0x80))  # sign in bit 15
    load = ft.REGISTERS["present_load"]
    assert ft.decode_value(load, bytes((0xF4, 0x05))) == -500  # sign in bit 10
    assert ft.parse_status(ft.status(3, ft.ServoError.OVERHEAT | ft.ServoError.OVERLOAD)).error \
        .describe() == "overheat, overload"


@pytest.mark.parametrize("protocol", [ft.STS, ft.SCS], ids=lambda p: p.name)
def test_every_register_round_trips(protocol: ft.Protocol) -> None:
    rng = np.random.default_rng(RNG_SEED)
    for register in ft.REGISTERS.values():
        low, high = register.limits
        for value in [low, high, 0, *rng.integers(low, high + 1, 50).tolist()]:
            data = ft.encode_value(register, int(value), protocol)
            assert len(data) == register.size
            assert ft.decode_value(register, data, protocol) == value
        with pytest.raises(ValueError, match=register.name):
            ft.encode_value(register, high + 1, protocol)


def test_every_instruction_round_trips() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        servo_id = int(rng.integers(0, ft.MAX_ID + 1))
        address, length = int(rng.integers(0, 70)), int(rng.integers(1, 9))
        data = bytes(rng.integers(0, 256, length).tolist())
        ids = sorted({int(i) for i in rng.integers(0, ft.MAX_ID + 1, 6)})
        cases = [
            (ft.ping(servo_id), servo_id, ft.Instruction.PING, b""),
            (ft.read(servo_id, address, length), servo_id, ft.Instruction.READ,
             bytes((address, length))),
            (ft.write(servo_id, address, data), servo_id, ft.Instruction.WRITE,
             bytes((address,)) + data),
            (ft.sync_read(address, length, ids), ft.BROADCAST_ID, ft.Instruction.SYNC_READ,
             bytes((address, length, *ids))),
        ]
        for packet, who, instruction, params in cases:
            assert ft.parse_request(packet) == ft.Request(who, instruction, params)
        chunks = {i: bytes(rng.integers(0, 256, length).tolist()) for i in ids}
        request = ft.parse_request(ft.sync_write(address, length, chunks))
        assert request.instruction is ft.Instruction.SYNC_WRITE
        assert ft.sync_write_items(request.params) == (address, length, chunks)
        answer = ft.parse_status(ft.status(servo_id, int(rng.integers(0, 64)), data))
        assert answer.servo_id == servo_id and answer.params == data


def test_framing_finds_packets_among_noise_and_split_reads() -> None:
    stream = b"\x00\x13" + ft.status(1, 0, b"\x01\x02") + b"\xff" + ft.status(2)
    found, buffer = [], bytearray()
    for byte in stream:  # one byte at a time, as a slow port delivers them
        buffer.append(byte)
        packet, used = ft.split_packet(buffer)
        del buffer[:used]
        if packet is not None:
            found.append(packet)
    assert found == [(1, 0, b"\x01\x02"), (2, 0, b"")]


def test_corrupted_packets_are_rejected_with_a_clear_error() -> None:
    good = ft.status(5, 0, b"\x10\x20")
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    with pytest.raises(PacketError, match=r"bad checksum from id 5: got 0x.., expected 0x..") \
            as caught:
        ft.split_packet(bad)
    assert caught.value.consumed == 2  # past the header only: the next header is searched for
    with pytest.raises(PacketError, match="length byte 1 is too short"):
        ft.split_packet(b"\xff\xff\x01\x01\x00")
    with pytest.raises(PacketError, match="not one whole status packet"):
        ft.parse_status(good[:-1])
    with pytest.raises(PacketError, match="unknown instruction 0x77"):
        ft.parse_request(ft.packet(1, 0x77))
    with pytest.raises(PacketError, match="do not divide"):
        ft.sync_write_items(bytes((42, 2, 1, 0)))


def test_a_false_header_in_noise_does_not_swallow_the_next_packet() -> None:
    noise = b"\xff\xff\x07\x40\x99"  # a header claiming 64 bytes...
    buffer = bytearray(noise + ft.status(4, 0, b"\x01") + bytes(64))  # ...and they came
    while True:
        try:
            packet, used = ft.split_packet(buffer)
        except PacketError as exc:
            del buffer[:exc.consumed]
            continue
        del buffer[:used]
        if packet is not None or not buffer:
            break
    assert packet == (4, 0, b"\x01")
