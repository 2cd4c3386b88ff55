"""The virtual STS bus, driven through a real serial port with the Feetech codecs.

Nothing here asserts timing beyond lower bounds (a delayed reply is not early)
and generous deadlines: the machines are shared and noisy.
"""

from __future__ import annotations

import asyncio
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from armd.bus import feetech
from armd.bus.client import BusClient
from armd.bus.emulator import VirtualBus
from armd.bus.feetech import REGISTERS, ServoError
from armd.errors import PacketError
from tests.conftest import REPO

Reply = tuple[int, int, bytes]
DEADLINE = 3.0  # [s] to wait for something that should come much sooner


@pytest.fixture
def bus(tmp_path: Path) -> Iterator[VirtualBus]:
    with VirtualBus([1, 2, 3], initial_ticks={1: 1000, 2: 2000, 3: 3000},
                    link=tmp_path / "ttyARM") as emulated:
        yield emulated


@pytest.fixture
def port(bus: VirtualBus) -> Iterator[serial.Serial]:
    with serial.Serial(bus.port, 1_000_000, timeout=0.02) as opened:
        yield opened


def receive(port: serial.Serial, count: int = 1, timeout: float = DEADLINE) -> list[Reply]:
    """Read ``count`` status packets (PacketError from split_packet propagates)."""
    buffer = bytearray()
    replies: list[Reply] = []
    deadline = time.monotonic() + timeout
    while len(replies) < count:
        found, used = feetech.split_packet(buffer)
        del buffer[:used]
        if found is not None:
            replies.append(found)
            continue
        if time.monotonic() > deadline:
            raise TimeoutError(f"got {len(replies)} of {count} replies: {replies}")
        buffer += port.read(64)
    return replies


def silent(port: serial.Serial, wait: float = 0.15) -> bool:
    """Whether nothing at all arrives for ``wait`` [s]."""
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        if port.read(64):
            return False
    return True


def ask(port: serial.Serial, request: bytes, count: int = 1) -> list[Reply]:
    port.write(request)
    return receive(port, count)


def read_value(port: serial.Serial, servo_id: int, name: str) -> int:
    register = REGISTERS[name]
    [(_, _, data)] = ask(port, feetech.read(servo_id, register.address, register.size))
    return feetech.decode_value(register, data)


def write_value(port: serial.Serial, servo_id: int, name: str, value: int) -> Reply:
    register = REGISTERS[name]
    data = feetech.encode_value(register, value)
    [reply] = ask(port, feetech.write(servo_id, register.address, data))
    return reply


def wait_for(condition: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


# -- the protocol ----------------------------------------------------------------


def test_ping_gets_an_empty_status(port: serial.Serial) -> None:
    assert ask(port, feetech.ping(2)) == [(2, 0, b"")]


def test_power_on_control_table_is_an_sts3215(port: serial.Serial) -> None:
    assert read_value(port, 1, "model_number") == 777
    assert feetech.MODELS[read_value(port, 1, "model_number")] == "STS3215"
    assert read_value(port, 3, "id") == 3
    assert read_value(port, 1, "baud_rate") == 0
    assert read_value(port, 1, "max_position_limit") == 4095
    assert read_value(port, 1, "max_torque") == 1000
    assert read_value(port, 1, "torque_limit") == 1000
    assert read_value(port, 1, "torque_enable") == 0
    assert read_value(port, 1, "present_voltage") == 120
    assert read_value(port, 1, "present_temperature") == 30
    assert read_value(port, 2, "present_position") == 2000
    assert read_value(port, 2, "goal_position") == 2000  # torque on would hold still


def test_a_block_read_decodes_with_the_codec(port: serial.Serial) -> None:
    first = REGISTERS["present_position"]
    [(_, _, data)] = ask(port, feetech.read(3, first.address, 8))
    values = feetech.decode_block(first, data)
    assert values["present_position"] == 3000
    assert values["present_speed"] == 0
    assert values["present_voltage"] == 120


def test_goal_with_torque_on_is_reached(bus: VirtualBus, port: serial.Serial) -> None:
    assert write_value(port, 1, "torque_enable", 1) == (1, 0, b"")
    write_value(port, 1, "goal_position", 2500)
    assert read_value(port, 1, "moving") == 1
    wait_for(lambda: read_value(port, 1, "present_position") == 2500)
    assert read_value(port, 1, "moving") == 0
    assert read_value(port, 1, "present_speed") == 0
    assert bus.position(1) == 2500


def test_a_goal_switches_the_torque_on_and_zero_frees_the_servo(bus: VirtualBus,
                                                                port: serial.Serial) -> None:
    assert read_value(port, 1, "torque_enable") == 0  # fresh from power-on
    write_value(port, 1, "goal_position", 1500)  # as the vendor's examples do: no torque write
    assert read_value(port, 1, "torque_enable") == 1
    wait_for(lambda: bus.position(1) == 1500)
    write_value(port, 1, "torque_enable", 0)
    bus.push(1, 300)  # free: the hand moves it and it stays
    time.sleep(0.05)
    assert read_value(port, 1, "present_position") == 1800
    write_value(port, 1, "goal_position", 1200)  # the next goal engages it again
    wait_for(lambda: bus.position(1) == 1200)


def test_torque_enable_128_makes_the_present_position_the_middle(bus: VirtualBus,
                                                                port: serial.Serial) -> None:
    write_value(port, 1, "torque_enable", 128)  # locked EEPROM or not: a calibration
    assert read_value(port, 1, "present_position") == 2048
    assert read_value(port, 1, "homing_offset") == 1000 - 2048
    assert read_value(port, 1, "torque_enable") == 0  # as it was
    bus.power_cycle()
    assert read_value(port, 1, "present_position") == 2048  # kept in EEPROM


def test_speed_and_load_while_moving(bus: VirtualBus, port: serial.Serial) -> None:
    write_value(port, 2, "goal_speed", 600)  # [ticks/s]
    write_value(port, 2, "acceleration", 20)  # 2000 ticks/s^2
    write_value(port, 2, "torque_enable", 1)
    write_value(port, 2, "goal_position", 1700)  # 300 ticks down
    speeds, loads = [], []
    while read_value(port, 2, "moving"):
        speeds.append(read_value(port, 2, "present_speed"))
        loads.append(read_value(port, 2, "present_load"))
    assert bus.position(2) == 1700
    assert min(speeds) >= -600 and max(speeds) <= 0  # moving down, never beyond goal_speed
    assert min(loads) >= -1000 and max(loads) <= 0  # pushing down, capped


def test_sync_write_and_sync_read(bus: VirtualBus, port: serial.Serial) -> None:
    torque = REGISTERS["torque_enable"]
    port.write(feetech.sync_write(torque.address, 1, {1: b"\x01", 2: b"\x01", 3: b"\x01"}))
    goal = REGISTERS["goal_position"]
    goals = {1: 1200, 2: 1800, 3: 3300}
    port.write(feetech.sync_write(goal.address, 2, {
        i: feetech.encode_value(goal, g) for i, g in goals.items()}))
    assert silent(port)  # SYNC_WRITE has no reply
    present = REGISTERS["present_position"]

    def positions() -> dict[int, int]:
        replies = ask(port, feetech.sync_read(present.address, 2, [1, 2, 3]), 3)
        assert [r[0] for r in replies] == [1, 2, 3]
        return {i: feetech.decode_value(present, data) for i, _, data in replies}

    wait_for(lambda: positions() == goals)


def test_sync_read_answers_in_request_order(port: serial.Serial) -> None:
    replies = ask(port, feetech.sync_read(REGISTERS["id"].address, 1, [3, 1]), 2)
    assert replies == [(3, 0, b"\x03"), (1, 0, b"\x01")]


def test_broadcast_write_is_obeyed_silently(bus: VirtualBus, port: serial.Serial) -> None:
    port.write(feetech.write(feetech.BROADCAST_ID, REGISTERS["acceleration"].address, b"\x07"))
    assert silent(port)
    assert [bus.read_register(i, "acceleration") for i in (1, 2, 3)] == [7, 7, 7]


def test_broadcast_ping_is_answered_by_all(bus: VirtualBus, port: serial.Serial) -> None:
    bus.remove(2)
    assert ask(port, feetech.ping(feetech.BROADCAST_ID), 2) == [(1, 0, b""), (3, 0, b"")]


def test_response_level_zero_silences_writes(port: serial.Serial) -> None:
    write_value(port, 1, "lock", 0)
    port.write(feetech.write(1, 8, b"\x00"))  # response status level 0: PING and READ only
    assert silent(port)  # executed first, so even this write goes unanswered
    port.write(feetech.write(1, REGISTERS["acceleration"].address, b"\x03"))
    assert silent(port)
    assert read_value(port, 1, "acceleration") == 3


def test_scs_servos_are_big_endian_with_1024_ticks() -> None:
    with VirtualBus([1], protocol=feetech.SCS, model=5, initial_ticks={1: 700}) as bus, \
            serial.Serial(bus.port, 1_000_000, timeout=0.02) as port:
        first = REGISTERS["model_number"]
        [(_, _, data)] = ask(port, feetech.read(1, first.address, 2))
        assert data == b"\x00\x05"
        register = REGISTERS["present_position"]
        [(_, _, data)] = ask(port, feetech.read(1, register.address, 2))
        assert feetech.decode_value(register, data, feetech.SCS) == 700
        assert bus.read_register(1, "max_position_limit") == 1023


def test_reg_write_waits_for_action(bus: VirtualBus, port: serial.Serial) -> None:
    address = REGISTERS["acceleration"].address
    assert ask(port, feetech.packet(2, feetech.Instruction.REG_WRITE, bytes((address, 9)))) == [
        (2, 0, b"")]
    assert bus.read_register(2, "acceleration") == 0
    port.write(feetech.packet(feetech.BROADCAST_ID, feetech.Instruction.ACTION))
    assert silent(port)
    assert bus.read_register(2, "acceleration") == 9


def test_eeprom_keeps_only_unlocked_writes_across_a_power_cycle(bus: VirtualBus,
                                                                port: serial.Serial) -> None:
    assert read_value(port, 1, "lock") == 1
    assert write_value(port, 1, "max_position_limit", 3000) == (1, 0, b"")
    assert read_value(port, 1, "max_position_limit") == 3000  # in effect, in RAM...
    bus.power_cycle()
    assert read_value(port, 1, "max_position_limit") == 4095  # ...until the power goes
    write_value(port, 1, "lock", 0)
    write_value(port, 1, "max_position_limit", 3000)
    bus.power_cycle()
    assert read_value(port, 1, "max_position_limit") == 3000
    assert read_value(port, 1, "lock") == 1  # locked again at power-on
    write_value(port, 1, "model_number", 1)  # read-only, even unlocked
    assert read_value(port, 1, "model_number") == 777


def test_position_limits_clamp_the_goal(bus: VirtualBus, port: serial.Serial) -> None:
    write_value(port, 1, "lock", 0)
    write_value(port, 1, "max_position_limit", 1100)
    write_value(port, 1, "torque_enable", 1)
    write_value(port, 1, "goal_position", 4000)
    wait_for(lambda: read_value(port, 1, "moving") == 0)
    assert bus.position(1) == 1100


def test_id_change_moves_the_servo(bus: VirtualBus, port: serial.Serial) -> None:
    write_value(port, 1, "lock", 0)
    assert write_value(port, 1, "id", 7) == (1, 0, b"")  # answered from the old id
    assert ask(port, feetech.ping(7)) == [(7, 0, b"")]
    port.write(feetech.ping(1))
    assert silent(port)
    assert bus.servo_ids == (2, 3, 7)
    assert bus.position(7) == 1000


def test_homing_offset_shifts_present_position(bus: VirtualBus, port: serial.Serial) -> None:
    write_value(port, 2, "lock", 0)
    write_value(port, 2, "homing_offset", 300)
    assert read_value(port, 2, "present_position") == 1700  # raw 2000 - 300
    write_value(port, 2, "homing_offset", -2047)
    assert read_value(port, 2, "present_position") == (2000 + 2047) % 4096
    write_value(port, 1, "lock", 0)
    write_value(port, 1, "homing_offset", 1500)
    assert read_value(port, 1, "present_position") == 4096 - 500  # wraps: raw 1000 - 1500
    write_value(port, 2, "homing_offset", 300)
    write_value(port, 2, "torque_enable", 1)
    write_value(port, 2, "goal_position", 2048)
    wait_for(lambda: read_value(port, 2, "present_position") == 2048)  # goal in offset frame
    assert bus.position(2) == 2048


def test_push_moves_a_limp_servo_and_torque_brings_it_back(bus: VirtualBus,
                                                             port: serial.Serial) -> None:
    bus.push(3, -500)
    assert read_value(port, 3, "present_position") == 2500
    time.sleep(0.05)
    assert bus.position(3) == 2500  # stays where the hand left it
    bus.push(3, 1700)
    assert bus.position(3) == (4200 % 4096)  # a full turn wraps
    bus.push(3, -1200)
    write_value(port, 3, "goal_position", 3000)
    write_value(port, 3, "torque_enable", 1)
    bus.push(3, 200)
    wait_for(lambda: bus.position(3) == 3000)


def test_blocked_servo_loads_up(bus: VirtualBus, port: serial.Serial) -> None:
    bus.block(1)
    write_value(port, 1, "torque_enable", 1)
    write_value(port, 1, "goal_position", 3000)
    time.sleep(0.05)
    assert read_value(port, 1, "present_position") == 1000
    assert read_value(port, 1, "present_load") == 1000
    bus.block(1, False)
    wait_for(lambda: bus.position(1) == 3000)


# -- framing ---------------------------------------------------------------------


def test_split_request_is_reassembled(port: serial.Serial) -> None:
    request = feetech.read(2, REGISTERS["model_number"].address, 2)
    for byte in request:
        port.write(bytes((byte,)))
        port.flush()
        time.sleep(0.005)
    [(servo_id, _, data)] = receive(port)
    assert servo_id == 2 and feetech.decode_value(REGISTERS["model_number"], data) == 777


def test_concatenated_requests_and_garbage(port: serial.Serial) -> None:
    port.write(b"\x00\x13\xff" + feetech.ping(1) + b"\xaa" + feetech.ping(3)
               + feetech.read(2, REGISTERS["id"].address, 1))
    assert receive(port, 3) == [(1, 0, b""), (3, 0, b""), (2, 0, b"\x02")]


def test_bad_checksum_request_is_ignored(port: serial.Serial) -> None:
    bad = bytearray(feetech.ping(1))
    bad[-1] ^= 0xFF
    port.write(bytes(bad) + feetech.ping(2))
    assert receive(port) == [(2, 0, b"")]
    assert silent(port)


def test_absent_ids_get_no_answer(port: serial.Serial) -> None:
    port.write(feetech.ping(9) + feetech.read(9, 3, 2))
    assert silent(port)


def test_no_echo(port: serial.Serial) -> None:
    port.write(feetech.sync_write(REGISTERS["acceleration"].address, 1, {1: b"\x01"}))
    assert silent(port)  # the request does not come back


def test_stale_partial_request_is_dropped(port: serial.Serial) -> None:
    port.write(b"\xff\xff\x01\x30")  # a header promising 48 bytes that never come
    time.sleep(0.5)
    assert ask(port, feetech.ping(1)) == [(1, 0, b"")]


# -- faults ----------------------------------------------------------------------


def test_dropped_replies_still_execute(bus: VirtualBus, port: serial.Serial) -> None:
    bus.drop_replies(1, 2)
    port.write(feetech.write(1, REGISTERS["acceleration"].address, b"\x05"))
    assert silent(port)
    port.write(feetech.ping(1))
    assert silent(port)
    assert ask(port, feetech.ping(2)) == [(2, 0, b"")]  # other servos unaffected
    assert ask(port, feetech.ping(1)) == [(1, 0, b"")]  # the count is used up
    assert bus.read_register(1, "acceleration") == 5


def test_drop_every_reply_until_cleared(bus: VirtualBus, port: serial.Serial) -> None:
    bus.drop_replies()
    port.write(feetech.ping(1) + feetech.ping(2))
    assert silent(port)
    bus.clear_faults()
    assert ask(port, feetech.ping(2)) == [(2, 0, b"")]


def test_corrupted_reply_fails_its_checksum(bus: VirtualBus, port: serial.Serial) -> None:
    bus.corrupt_replies(2, 1)
    with pytest.raises(PacketError, match="bad checksum"):
        ask(port, feetech.ping(2))
    assert ask(port, feetech.ping(2)) == [(2, 0, b"")]


def test_removed_servo_leaves_a_gap(bus: VirtualBus, port: serial.Serial) -> None:
    bus.remove(2)
    replies = ask(port, feetech.sync_read(REGISTERS["id"].address, 1, [1, 2, 3]), 2)
    assert [r[0] for r in replies] == [1, 3]
    port.write(feetech.write(2, REGISTERS["acceleration"].address, b"\x05"))
    assert silent(port)
    assert bus.read_register(2, "acceleration") == 0  # an absent servo does not obey
    bus.restore(2)
    assert ask(port, feetech.ping(2)) == [(2, 0, b"")]


def test_error_bits_in_every_reply(bus: VirtualBus, port: serial.Serial) -> None:
    bus.set_error(3, ServoError.OVERHEAT | ServoError.OVERLOAD)
    [(_, error, _)] = ask(port, feetech.ping(3))
    assert ServoError(error) == ServoError.OVERHEAT | ServoError.OVERLOAD
    assert read_value(port, 3, "present_temperature") > read_value(port, 3, "max_temperature")
    [(_, error, _)] = ask(port, feetech.read(3, REGISTERS["status"].address, 1))
    assert error == ServoError.OVERHEAT | ServoError.OVERLOAD
    assert ask(port, feetech.ping(1)) == [(1, 0, b"")]
    bus.set_error(3, 0)
    assert ask(port, feetech.ping(3)) == [(3, 0, b"")]
    assert read_value(port, 3, "present_temperature") == 30


def test_slow_replies(bus: VirtualBus, port: serial.Serial) -> None:
    bus.reply_delay(0.3)
    port.write(feetech.ping(1))
    assert silent(port, 0.1)  # not before the delay...
    assert receive(port) == [(1, 0, b"")]  # ...but it comes
    bus.reply_delay(0)
    assert ask(port, feetech.ping(1)) == [(1, 0, b"")]


def test_vanish_and_reappear(bus: VirtualBus, port: serial.Serial) -> None:
    write_value(port, 1, "torque_enable", 1)
    write_value(port, 1, "goal_position", 1500)
    bus.vanish()
    assert not Path(bus.port).exists()
    with pytest.raises(serial.SerialException):
        port.write(feetech.ping(1))
        port.read(1)
    with pytest.raises(serial.SerialException):
        serial.Serial(bus.port, 1_000_000)
    wait_for(lambda: bus.position(1) == 1500)  # the servo is powered: it moves on
    bus.reappear()
    with serial.Serial(bus.port, 1_000_000, timeout=0.02) as again:
        assert read_value(again, 1, "present_position") == 1500
        assert read_value(again, 1, "torque_enable") == 1


def test_port_without_link_is_the_pty() -> None:
    with VirtualBus([5]) as bus:
        assert bus.port.startswith("/dev/")
        with serial.Serial(bus.port, 1_000_000, timeout=0.02) as port:
            assert ask(port, feetech.ping(5)) == [(5, 0, b"")]
    assert bus.link is None


def test_bad_construction() -> None:
    with pytest.raises(ValueError, match="distinct"):
        VirtualBus([1, 1])
    with pytest.raises(ValueError, match="initial_ticks"):
        VirtualBus([1], initial_ticks={2: 0})
    with VirtualBus([1]) as bus, pytest.raises(LookupError, match="ids are"):
        bus.position(4)


# -- the command line --------------------------------------------------------------


def start_emulator(*args: str) -> tuple[subprocess.Popen[str], str]:
    """``python -m armd.bus.emulator ARGS`` and its start-up line."""
    process = subprocess.Popen([sys.executable, "-m", "armd.bus.emulator", *args], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stdout is not None
    ready, _, _ = select.select([process.stdout], [], [], 30)
    assert ready, "no start-up line"
    return process, process.stdout.readline().strip()


def test_module_runs_until_sigterm(tmp_path: Path) -> None:
    link = tmp_path / "ttyEMU"
    process, line = start_emulator("--robot", "so101", "--link", str(link))
    try:
        assert line == f"armd emulate: STS bus with servos [1, 2, 3, 4, 5, 6] on {link}"
        with serial.Serial(str(link), 1_000_000, timeout=0.02) as port:
            assert ask(port, feetech.ping(6)) == [(6, 0, b"")]
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert not os.path.lexists(link)


def test_the_command_line_sets_the_return_delay_of_servos_as_shipped(tmp_path: Path) -> None:
    link = tmp_path / "ttyNEW"
    process, line = start_emulator("--ids", "1", "--return-delay", "500", "--link", str(link))
    try:
        assert line == f"armd emulate: STS bus with servos [1] on {link}, return delay 500 us"
        with serial.Serial(str(link), 1_000_000, timeout=0.02) as port:
            assert read_value(port, 1, "return_delay") == 250  # 2 us units
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=10)
    bad = subprocess.run([sys.executable, "-m", "armd.bus.emulator", "--return-delay", "900"],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "900 us is outside 0..508 us" in bad.stderr


def test_factory_registers_are_writable_and_feedback_is_not(bus: VirtualBus,
                                                            port: serial.Serial) -> None:
    write_value(port, 1, "maximum_acceleration", 150)  # address 85, beyond the feedback area
    assert read_value(port, 1, "maximum_acceleration") == 150
    write_value(port, 1, "present_position", 7)  # feedback: ignored
    assert read_value(port, 1, "present_position") == 1000


def test_the_p_coefficient_sets_how_hard_a_held_servo_pushes(bus: VirtualBus,
                                                            port: serial.Serial) -> None:
    bus.block(1)
    write_value(port, 1, "goal_position", 1050)  # 50 ticks on: at P 32, 8 per tick
    assert read_value(port, 1, "present_load") == 400
    write_value(port, 1, "lock", 0)
    write_value(port, 1, "p_coefficient", 16)  # softer, as LeRobot sets its arms
    assert read_value(port, 1, "present_load") == 200
    write_value(port, 1, "torque_limit", 150)
    assert read_value(port, 1, "present_load") == 150  # capped by the torque limit


def test_a_late_reply_to_an_earlier_request_is_not_taken_for_the_answer(
        bus: VirtualBus) -> None:
    async def exchange() -> int:
        client = BusClient(bus.port, latency=0.05, retries=2)
        await client.open()
        try:
            client.send(feetech.ping(1))  # its answer arrives during the read below
            values, _ = await client.read(1, "max_torque", 2)
            return values["max_torque"]
        finally:
            client.close()

    bus.reply_delay(0.005)
    assert asyncio.run(exchange()) == 1000
