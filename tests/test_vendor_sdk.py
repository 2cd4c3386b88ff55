"""The emulator as Feetech's own Python SDK (``feetech-servo-sdk``, ``scservo_sdk``) sees it.

Software written for real STS3215 servos calls the SDK; each test makes the
SDK's calls the way Feetech's examples and LeRobot's motor set-up do, and
checks that the emulated servo answers and behaves as a real one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import scservo_sdk as scs

from armd.bus import feetech
from armd.bus.emulator import VirtualBus
from armd.bus.feetech import REGISTERS
from armd.bus.scan import model_name
from armd.errors import PacketError

ADDRESS = {name: register.address for name, register in REGISTERS.items()}
START = {1: 1000, 2: 2000, 3: 3000}


@pytest.fixture
def bus(tmp_path: Path) -> Iterator[VirtualBus]:
    with VirtualBus(sorted(START), initial_ticks=START, link=tmp_path / "ttyUSB") as emulated:
        yield emulated


@pytest.fixture
def sdk(bus: VirtualBus) -> Iterator[tuple[Any, Any]]:
    """(port handler, packet handler), opened as the SDK's examples open them."""
    port = scs.PortHandler(bus.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield port, scs.PacketHandler(0)  # 0: the STS byte order
    port.closePort()


def ok(result: tuple[Any, ...]) -> Any:
    """The value of an SDK call that must succeed (its result and error codes checked)."""
    *value, comm, error = result
    assert comm == scs.COMM_SUCCESS and error == 0, (comm, error)
    return value[0] if value else None


def wait_for(check: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_a_sync_write_of_goals_moves_servos_fresh_from_power_on(
        bus: VirtualBus, sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    group = scs.GroupSyncWrite(port, packets, ADDRESS["goal_position"], 2)
    for servo_id, goal in ((1, 1400), (2, 1600), (3, 3300)):  # no torque write first
        assert group.addParam(servo_id, [scs.SCS_LOBYTE(goal), scs.SCS_HIBYTE(goal)])
    assert group.txPacket() == scs.COMM_SUCCESS
    wait_for(lambda: [bus.position(i) for i in (1, 2, 3)] == [1400, 1600, 3300])
    assert ok(packets.read1ByteTxRx(port, 2, ADDRESS["torque_enable"])) == 1


def test_torque_off_frees_the_servo_until_the_next_goal(bus: VirtualBus,
                                                        sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    ok(packets.write2ByteTxRx(port, 1, ADDRESS["goal_position"], 1200))
    wait_for(lambda: bus.position(1) == 1200)
    ok(packets.write1ByteTxRx(port, 1, ADDRESS["torque_enable"], 0))
    bus.push(1, 400)
    time.sleep(0.05)
    assert ok(packets.read2ByteTxRx(port, 1, ADDRESS["present_position"])) == 1600
    ok(packets.write2ByteTxRx(port, 1, ADDRESS["goal_position"], 1300))
    wait_for(lambda: bus.position(1) == 1300)


def test_an_id_write_is_answered_from_the_id_addressed(bus: VirtualBus,
                                                       sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    ok(packets.write1ByteTxRx(port, 1, ADDRESS["lock"], 0))
    ok(packets.write1ByteTxRx(port, 1, ADDRESS["id"], 9))  # LeRobot's set-up step
    assert ok(packets.ping(port, 9)) == 777  # the model number, from the new id
    assert packets.ping(port, 1)[1] != scs.COMM_SUCCESS
    assert bus.servo_ids == (2, 3, 9)


def test_a_write_to_the_locked_eeprom_holds_until_power_off(bus: VirtualBus,
                                                            sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    assert ok(packets.read1ByteTxRx(port, 2, ADDRESS["lock"])) == 1  # locked at power-on
    ok(packets.write2ByteTxRx(port, 2, ADDRESS["homing_offset"], 500))  # a calibration
    assert ok(packets.read2ByteTxRx(port, 2, ADDRESS["present_position"])) == 1500
    bus.power_cycle()
    assert ok(packets.read2ByteTxRx(port, 2, ADDRESS["present_position"])) == 2000
    ok(packets.write1ByteTxRx(port, 2, ADDRESS["lock"], 0))  # unlocked, it is kept
    ok(packets.write2ByteTxRx(port, 2, ADDRESS["homing_offset"], 500))
    ok(packets.write1ByteTxRx(port, 2, ADDRESS["lock"], 1))
    bus.power_cycle()
    assert ok(packets.read2ByteTxRx(port, 2, ADDRESS["present_position"])) == 1500


def test_torque_enable_128_sets_the_middle(bus: VirtualBus, sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    ok(packets.write1ByteTxRx(port, 3, ADDRESS["torque_enable"], 128))
    assert ok(packets.read2ByteTxRx(port, 3, ADDRESS["present_position"])) == 2048
    bus.power_cycle()
    assert ok(packets.read2ByteTxRx(port, 3, ADDRESS["present_position"])) == 2048


def test_registers_of_a_real_sts3215_are_writable(bus: VirtualBus,
                                                  sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    ok(packets.write1ByteTxRx(port, 1, ADDRESS["lock"], 0))
    for name, value in (("acceleration", 30), ("maximum_acceleration", 200),
                        ("torque_limit", 400), ("protection_current", 250),
                        ("overload_torque", 60), ("protective_torque", 20)):
        size = REGISTERS[name].size
        write = packets.write1ByteTxRx if size == 1 else packets.write2ByteTxRx
        read = packets.read1ByteTxRx if size == 1 else packets.read2ByteTxRx
        ok(write(port, 1, ADDRESS[name], value))
        assert ok(read(port, 1, ADDRESS[name])) == value, name


def test_a_servo_as_shipped_answers_after_its_return_delay(tmp_path: Path) -> None:
    # factory settings: id 1 (each servo of a new kit), 500 µs return delay
    with VirtualBus([1, 2, 3], return_delay=250, link=tmp_path / "ttyNEW") as bus:
        port = scs.PortHandler(bus.port)
        assert port.openPort()
        packets = scs.PacketHandler(0)
        try:
            assert ok(packets.read1ByteTxRx(port, 1, ADDRESS["return_delay"])) == 250
            group = scs.GroupSyncRead(port, packets, ADDRESS["present_position"], 2)
            for servo_id in (1, 2, 3):
                assert group.addParam(servo_id)
            took = []
            for _ in range(15):
                started = time.perf_counter()
                assert group.txRxPacket() == scs.COMM_SUCCESS
                took.append(time.perf_counter() - started)
                assert group.getData(3, ADDRESS["present_position"], 2) == 2048
            took.sort()
            assert took[len(took) // 2] >= 3 * 500e-6  # three replies, each 500 µs late
        finally:
            port.closePort()


def test_an_scs_servo_has_its_lock_at_48_and_no_homing_offset(tmp_path: Path) -> None:
    scs_table = feetech.table(feetech.SCS)
    assert scs_table["lock"].address == 48 and "homing_offset" not in scs_table
    assert all(r.sign_bit is None for r in scs_table.values())  # plain unsigned values
    with pytest.raises(PacketError, match="SCS servos have no 'homing_offset' register"):
        feetech.register_of(feetech.SCS, "homing_offset")
    with VirtualBus([4], protocol=feetech.SCS, model=1284, initial_ticks={4: 300},
                    link=tmp_path / "ttySCS") as bus:
        port = scs.PortHandler(bus.port)
        assert port.openPort()
        packets = scs.PacketHandler(1)  # 1: the SCS byte order (big-endian)
        try:
            assert ok(packets.ping(port, 4)) == 1284  # the SCS0009
            limit = ADDRESS["max_position_limit"]
            ok(packets.write1ByteTxRx(port, 4, 55, 0))  # the STS lock's place: nothing here
            ok(packets.write2ByteTxRx(port, 4, limit, 800))
            bus.power_cycle()
            assert ok(packets.read2ByteTxRx(port, 4, limit)) == 1023  # still locked: not kept
            ok(packets.write1ByteTxRx(port, 4, 48, 0))  # the SCS lock
            ok(packets.write2ByteTxRx(port, 4, limit, 800))
            bus.power_cycle()
            assert ok(packets.read2ByteTxRx(port, 4, limit)) == 800
        finally:
            port.closePort()
            scs.PacketHandler(0)  # the SDK's byte order is global: back to STS for the others


def test_model_numbers_name_the_servos_feetech_gives_them() -> None:
    assert [model_name(n) for n in (777, 2825, 1284, 2057)] == [
        "STS3215", "STS3250", "SCS0009", "STS3235"]


def test_a_stalled_servo_trips_its_overload_protection(bus: VirtualBus,
                                                       sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    bus.block(1)  # jammed: the goal 900 ticks away asks for all of the torque
    ok(packets.write2ByteTxRx(port, 1, ADDRESS["goal_position"], 1900))
    current, _, error = packets.read2ByteTxRx(port, 1, ADDRESS["present_current"])
    assert error == 0 and current * 6.5e-3 > 2.0  # [A]: near the stall current
    bus.elapse(1.0)
    assert packets.read1ByteTxRx(port, 1, ADDRESS["torque_enable"])[2] == 0  # not yet: 2 s
    bus.elapse(1.5)  # over 80 % (overload torque) for 2 s (protection time)
    torque, comm, error = packets.read1ByteTxRx(port, 1, ADDRESS["torque_enable"])
    assert comm == scs.COMM_SUCCESS and error & scs.ERRBIT_OVERLOAD
    assert torque == 0  # unloaded: overload is in the unloading condition
    bus.block(1, False)
    restart = packets.write2ByteTxRx(port, 1, ADDRESS["goal_position"], 1100)  # a new start
    assert restart[0] == scs.COMM_SUCCESS
    wait_for(lambda: bus.position(1) == 1100)
    assert packets.read1ByteTxRx(port, 1, ADDRESS["torque_enable"])[2] == 0  # alarm cleared


def test_a_grasp_held_for_a_minute_heats_the_servo_until_it_overheats(
        bus: VirtualBus, sdk: tuple[Any, Any]) -> None:
    port, packets = sdk
    bus.block(2)  # an object in the gripper: 75 % of the torque, under the overload level
    ok(packets.write2ByteTxRx(port, 2, ADDRESS["goal_position"], 2094))  # 94 ticks on, P 32
    temperatures = []
    for _ in range(6):  # ten seconds at a time
        bus.elapse(10.0)
        temperature, _, error = packets.read1ByteTxRx(port, 2, ADDRESS["present_temperature"])
        temperatures.append(temperature)
    assert temperatures == sorted(temperatures) and temperatures[0] > 30  # heating all along
    assert temperatures[-1] < 70 and error == 0  # a minute: hot, not yet over the limit
    bus.elapse(240.0)
    temperature, _, error = packets.read1ByteTxRx(port, 2, ADDRESS["present_temperature"])
    assert temperature > 70 and error & scs.ERRBIT_OVERHEAT
    torque, _, _ = packets.read1ByteTxRx(port, 2, ADDRESS["torque_enable"])
    assert torque == 0  # unloaded: overheat is in the unloading condition
