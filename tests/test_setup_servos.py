"""``armd setup-servos`` against an emulated new kit: every servo at id 1, as shipped.

The prompts are answered by a script that plugs servos into the emulated bus
as a user would (one at a time, or by mistake two, or the wrong model).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from armd.bus import feetech
from armd.bus.emulator import VirtualBus
from armd.bus.setup import main
from armd.robot import load_robot
from tests.conftest import REPO
from tests.test_protection import assert_refused, write_so101

SO101 = load_robot("so101")
assert SO101.bus is not None
STS3215, STS3250 = 777, 2825
WRONG = 6  # the kit's index of an STS3250 that came in the same box


@pytest.fixture
def kit(tmp_path: Path) -> Iterator[VirtualBus]:
    with VirtualBus.kit([STS3215] * 6 + [STS3250], link=tmp_path / "ttyKIT") as bus:
        yield bus


def scripted(bus: VirtualBus, plugs: list[tuple[int, ...] | str]) -> tuple[
        Callable[[str], asyncio.Future[str]], list[str]]:
    """An ``ask`` that, at each prompt, plugs the next servos of ``plugs`` (or answers a str)."""
    prompts: list[str] = []

    async def ask(prompt: str) -> str:
        prompts.append(prompt)
        if not plugs:
            raise EOFError
        step = plugs.pop(0)
        if isinstance(step, str):
            return step
        bus.plug(*step)
        return ""

    return ask, prompts  # type: ignore[return-value]


def test_a_new_kit_is_set_up_one_servo_at_a_time(kit: VirtualBus) -> None:
    lines: list[str] = []
    everything = tuple(range(6))
    ask, prompts = scripted(kit, [(0,), (1,), (2,), (3,), (4,), (5,), everything])
    assert main(["--robot", "so101", "--port", kit.port], ask, lines.append) == 0, lines
    assert prompts[0].startswith("[1/6] shoulder_pan -> id 1: connect only its servo")
    assert prompts[-1].startswith("connect all 6 servos")
    assert lines[-1].startswith("all 6 servos answer at their ids. Next: armd calibrate")
    kit.power_cycle()  # what was written is in EEPROM, locked again
    for index, joint in enumerate(SO101.joint_names):
        assert kit.register_at(index, "id") == index + 1
        assert kit.register_at(index, "lock") == 1
        for name, value in SO101.bus.settings_of(joint).items():  # type: ignore[union-attr]
            assert kit.register_at(index, name) == value, (joint, name)
    assert kit.register_at(5, "max_torque") == 500  # the gripper's own settings
    assert kit.register_at(0, "max_torque") == 1000
    assert kit.register_at(index, "return_delay") == 0
    assert kit.register_at(WRONG, "id") == 1  # never connected: untouched


def test_no_servo_two_servos_and_the_wrong_model_are_each_named(kit: VirtualBus) -> None:
    lines: list[str] = []
    ask, _ = scripted(kit, [(), (0, 1), (0, WRONG), (WRONG,), (0,), (0,)])
    code = main(["--robot", "so101", "--port", kit.port, "--joint", "shoulder_pan"], ask,
                lines.append)
    assert code == 0, lines
    failures = [line for line in lines if line.endswith("try again")]
    assert len(failures) == 4, lines
    assert "no servo answers on" in failures[0] and "is it powered" in failures[0]
    assert "more than one servo answers at 1000000 baud" in failures[1]
    assert "(their replies collide)" in failures[1]  # both at id 1: garbled
    assert "more than one servo answers" in failures[2]
    assert failures[3].endswith("this servo is STS3250 (model 2825); so101's bus needs "
                                "STS3215: connect the right one; try again")
    assert kit.register_at(WRONG, "id") == 1 and kit.register_at(1, "id") == 1
    assert kit.register_at(0, "id") == 1 and kit.register_at(0, "return_delay") == 0


def test_quitting_or_input_ending_stops_with_exit_1(kit: VirtualBus) -> None:
    lines: list[str] = []
    ask, _ = scripted(kit, [(0,), "q"])
    assert main(["--robot", "so101", "--port", kit.port], ask, lines.append) == 1
    assert lines[-1] == "armd setup-servos: servo set-up stopped"
    assert kit.register_at(0, "return_delay") == 0  # the first one was set up
    ask, _ = scripted(kit, [])
    assert main(["--robot", "so101", "--port", kit.port], ask, lines.append) == 1
    assert lines[-1] == "armd setup-servos: input ended: servo set-up stopped"


def test_a_servo_at_another_baud_rate_is_found_and_moved_to_the_bus_rate(
        tmp_path: Path) -> None:
    with VirtualBus([7], return_delay=250, link=tmp_path / "ttyOLD") as bus:
        bus.write_register(7, "baud_rate", feetech.BAUD_CODES[500_000])
        lines: list[str] = []
        ask, _ = scripted(bus, [(0,), (0,)])
        assert main(["--robot", "so101", "--port", bus.port, "--joint", "shoulder_lift"], ask,
                    lines.append) == 0, lines
        assert "  found: id 7 at 500000 baud, STS3215 (model 777)" in lines
        assert bus.read_register(2, "baud_rate") == feetech.BAUD_CODES[1_000_000]
        with serial.Serial(bus.port, 500_000, timeout=0.05) as old_rate:
            old_rate.write(feetech.ping(2))
            assert old_rate.read(6) == b""  # it no longer listens at 500 kbaud
        with serial.Serial(bus.port, 1_000_000, timeout=0.5) as new_rate:
            new_rate.write(feetech.ping(2))
            assert feetech.split_packet(new_rate.read(6))[0] == (2, 0, b"")


def test_the_command_line_sets_up_one_joint(kit: VirtualBus) -> None:
    kit.plug(5)
    run = subprocess.run(
        [sys.executable, "-m", "armd.cli", "setup-servos", "--robot", "so101", "--port",
         kit.port, "--joint", "gripper"],
        input="\n\n", cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "gripper: id 6 at 1000000 baud, return_delay 0" in run.stdout
    assert "max_torque 500" in run.stdout and "all 1 servos answer" in run.stdout
    assert kit.register_at(5, "id") == 6


def test_a_robot_without_a_bus_is_refused() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "armd.cli", "setup-servos", "--robot", "desk6", "--port",
         "/dev/null"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "desk6 has no sts or scs [bus] table" in run.stderr


def test_bad_bus_settings_are_all_named(tmp_path: Path) -> None:
    path = write_so101(tmp_path, return_delay="-1\nid = 3\ntorque_boost = 1\n"
                       "[bus.settings.elbow]\nmax_torque = 10")
    path.write_text(path.read_text().replace('model = "STS3215"', 'model = "STS9999"'))
    assert_refused(path, "return_delay must be a whole number in [0, 255], got -1",
                   "'id' is not a servo setting: ids and baud rates come from the bus map",
                   "STS servos have no 'torque_boost' register",
                   "'elbow' is not one of the robot's joints",
                   "model must be one of STS3215, STS3235")
