"""The serial backend through the daemon, against the STS bus emulator on a pty.

The daemon runs as a subprocess exactly as on a real arm (``--backend serial
--port <pty>``); the emulator runs in this process and injects the faults.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from armd.backends.serial import MIN_LEAD, BusBackend, nominal_calibration
from armd.bus.emulator import VirtualBus
from armd.bus.feetech import ServoError
from armd.client import Arm, ArmState
from armd.errors import GoalFailed, NotConnected
from armd.robot import load_robot
from tests.conftest import REPO, free_port, wait_for_state

SO101 = load_robot("so101")
IDS = list(SO101.bus.ids)  # type: ignore[union-attr]
#: Where the arm is at power-on: away from home, in ticks (nominal: 2048 = 0 rad).
START_TICKS = {1: 2300, 2: 1700, 3: 2600, 4: 2048, 5: 1900, 6: 2100}
TICK = 2 * np.pi / 4096
GOAL = [0.3, -0.2, 0.4, 0.2, -0.3, 0.5]


class SerialDaemon:
    """An emulated so101 bus and a daemon driving it."""

    def __init__(self, tmp: Path) -> None:
        self.bus = VirtualBus(IDS, initial_ticks=START_TICKS, link=tmp / "ttyARM").start()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        command = [sys.executable, "-m", "armd.cli", "--robot", "so101", "--backend", "serial",
                   "--port", self.bus.port, "--calibration", "nominal", "--listen", self.endpoint]
        self.process = subprocess.Popen(command, cwd=REPO, text=True, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.arm = self._connect()

    def _connect(self) -> Arm:
        deadline = time.monotonic() + 30
        while True:
            if self.process.poll() is not None:
                raise RuntimeError(f"armd exited: {self.process.communicate()[1]}")
            try:
                return Arm("so101", self.endpoint, timeout=5.0)
            except NotConnected:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.1)

    def close(self) -> tuple[int, str]:
        self.arm.close()
        self.process.send_signal(signal.SIGTERM)
        _, err = self.process.communicate(timeout=15)
        self.bus.stop()
        return self.process.returncode, err


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SerialDaemon]:
    daemon = SerialDaemon(tmp_path_factory.mktemp("bus"))
    yield daemon
    code, err = daemon.close()
    assert code == 0, err


def recovered(serial: SerialDaemon) -> None:
    """Clear every injected fault and wait until the loop is out of fault."""
    serial.bus.clear_faults()
    wait_for_state(serial.arm, lambda s: s.mode != "fault", timeout=15)


def test_start_up_holds_the_arm_where_it_is_then_goals_are_reached(
        serial: SerialDaemon) -> None:
    state = serial.arm.state()
    expected = np.array([START_TICKS[i] - 2048 for i in IDS]) * TICK
    np.testing.assert_allclose(state.q, expected, atol=2 * TICK)  # read, not assumed
    np.testing.assert_allclose(state.q_cmd, state.q, atol=2 * TICK)  # commanded where it is
    time.sleep(0.3)
    for servo in IDS:
        assert abs(serial.bus.position(servo) - START_TICKS[servo]) <= 2  # nothing moved
    assert serial.arm.move_joints(GOAL, speed=0.6, timeout=20).status == "succeeded"
    state = serial.arm.state()
    np.testing.assert_allclose(state.q, GOAL, atol=SO101.goal_tolerance)
    for servo, q in zip(IDS, GOAL, strict=True):
        assert abs(serial.bus.position(servo) - (2048 + q / TICK)) <= 30
    servos = state.raw["backend"]["servos"]
    assert [s["id"] for s in servos] == IDS
    assert all(s["errors"] == "none" and s["voltage"] == pytest.approx(12.0, abs=1)
               for s in servos)


def test_a_lost_reply_or_a_corrupted_one_is_retried_within_the_tick(
        serial: SerialDaemon) -> None:
    before = serial.arm.state().raw["backend"]
    serial.bus.drop_replies(3, count=1)
    serial.bus.corrupt_replies(4, count=1)
    time.sleep(0.5)
    after = serial.arm.state()
    assert after.mode != "fault" and not after.faults
    assert after.raw["backend"]["corrupted"] > before["corrupted"]
    assert after.raw["backend"]["timeouts"] > before["timeouts"]


def fault_of(serial: SerialDaemon, inject: Callable[[], Any]) -> ArmState:
    """Inject a fault; return the first state in fault; check the other joints held."""
    arm = serial.arm
    arm.move_joints(SO101.home, speed=0.3, wait=False)  # in motion when it strikes
    time.sleep(0.3)
    inject()
    state = wait_for_state(arm, lambda s: s.mode == "fault")
    held = arm.state().q_cmd
    time.sleep(0.3)
    np.testing.assert_allclose(arm.state().q_cmd, held, atol=1e-9)  # holding, not moving
    return state


@pytest.mark.parametrize(("inject", "words"), [
    (lambda bus: bus.remove(3), ["servo 3 (elbow_flex) did not answer"]),
    (lambda bus: bus.set_error(2, ServoError.OVERHEAT), ["servo 2 (shoulder_lift)", "overheat"]),
    (lambda bus: bus.reply_delay(0.05), ["did not answer"]),
])
def test_a_servo_fault_names_the_servo_holds_and_recovers_without_moving(
        serial: SerialDaemon, inject: Callable[[VirtualBus], Any], words: list[str]) -> None:
    state = fault_of(serial, lambda: inject(serial.bus))
    assert all(word in state.faults[0] for word in words), state.faults
    recovered(serial)
    after = wait_for_state(serial.arm, lambda s: s.mode == "idle")
    np.testing.assert_allclose(after.q_cmd, after.q, atol=3 * TICK)  # restarts where it is
    assert serial.arm.move_joints(GOAL, speed=0.8, timeout=20).status == "succeeded"


def test_the_port_vanishing_and_returning(serial: SerialDaemon) -> None:
    state = fault_of(serial, serial.bus.vanish)
    assert "gone" in state.faults[0] or "closed" in state.faults[0], state.faults
    time.sleep(1.0)
    assert serial.arm.state().mode == "fault"  # nothing to talk to: still in fault
    serial.bus.reappear()
    after = wait_for_state(serial.arm, lambda s: s.mode == "idle", timeout=15)
    np.testing.assert_allclose(after.q_cmd, after.q, atol=3 * TICK)
    assert serial.arm.move_joints(GOAL, speed=0.8, timeout=20).status == "succeeded"


def test_no_port_and_no_calibration_are_clear_errors(tmp_path: Path) -> None:
    base = [sys.executable, "-m", "armd.cli", "--robot", "so101", "--backend", "serial",
            "--name", "no-port", "--listen", f"tcp/127.0.0.1:{free_port()}"]
    cases = [
        ([], "--backend serial needs --port"),
        (["--port", str(tmp_path / "nothing"), "--calibration", "nominal"], "cannot open"),
        (["--port", "/dev/null", "--calibration", str(tmp_path / "none.json")],
         "no calibration at"),
    ]
    for extra, words in cases:
        run = subprocess.run([*base, *extra], cwd=REPO, capture_output=True, text=True,
                             timeout=60)
        assert run.returncode == 2, run.stderr
        assert words in run.stderr
    pwm = [*base, "--port", "/dev/null", "--calibration", str(tmp_path / "none.json")]
    pwm[pwm.index("so101")] = "desk6"  # a PWM arm: armd calibrate cannot measure it
    run = subprocess.run(pwm, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "--calibration nominal" in run.stderr and "bus servos only" in run.stderr


def test_a_bus_slower_than_the_loop_runs_every_other_tick_and_says_so(
        serial: SerialDaemon) -> None:
    assert serial.arm.state().raw["backend"]["every"] == 1
    serial.bus.reply_delay(0.004)  # a tick is 4 ms at 250 Hz: replies now take all of it
    slow = wait_for_state(serial.arm, lambda s: s.raw["backend"]["every"] >= 2)
    assert slow.mode != "fault"  # slower, not broken
    assert slow.raw["backend"]["rate"] <= 0.6 * 250
    assert serial.arm.move_joints(SO101.home, speed=0.5, timeout=30).status == "succeeded"
    serial.bus.clear_faults()
    fast = wait_for_state(serial.arm, lambda s: s.raw["backend"]["every"] == 1, timeout=15)
    assert fast.raw["backend"]["rate"] > 0.8 * 250


def wait_until(check: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "not within the time"
        time.sleep(0.02)


def test_a_blocked_joint_is_released_and_stays_cool_for_a_minute(serial: SerialDaemon) -> None:
    bus, arm = serial.bus, serial.arm
    assert arm.move_joints(GOAL, speed=0.8, timeout=20).status == "succeeded"
    events: list[dict[str, Any]] = []
    unsubscribe = arm.on_event(events.append)
    bus.block(2)  # shoulder_lift jammed: a goal 0.18 rad on pushes at full torque
    target = list(GOAL)
    target[1] += 0.18  # within following_tolerance (0.2 rad): only the load tells
    with pytest.raises(GoalFailed) as failed:
        arm.move_joints(target, speed=0.5, timeout=20)
    assert failed.value.reason.startswith("joint shoulder_lift stalled: held still at")
    wait_until(lambda: bus.read_register(2, "torque_limit") == 500)  # stall_torque, 50 %
    state = wait_for_state(arm, lambda s: s.mode == "idle")
    assert state.protection is not None and state.protection["released"] == ["shoulder_lift"]
    assert abs(bus.read_register(2, "present_load")) <= 20  # commanded where it is: no push
    bus.elapse(60.0)  # a minute of emulated time, blocked
    assert bus.read_register(2, "present_temperature") < 35  # at full torque: about 80 °C
    assert bus.read_register(2, "status") == 0  # no overload, no overheat
    assert arm.state().mode == "idle" and not arm.state().faults
    stalled = [e for e in events if e["kind"] == "protection" and e["status"] == "stalled"]
    assert stalled[0]["joint"] == "shoulder_lift" and stalled[0]["load"] >= 0.8
    assert stalled[0]["temperature"] is not None
    unsubscribe()
    bus.block(2, False)
    assert arm.move_joints(GOAL, speed=0.8, timeout=20).status == "succeeded"
    assert bus.read_register(2, "torque_limit") == 1000  # full torque for the next motion


def test_a_grasp_is_held_at_a_quarter_torque_for_a_minute_without_heating(
        serial: SerialDaemon) -> None:
    bus, arm = serial.bus, serial.arm
    assert bus.read_register(6, "torque_limit") == 500  # the gripper grasps at 50 %
    assert arm.gripper("open", timeout=10).status == "succeeded"
    closing = arm.gripper("close", speed=0.5, wait=False)
    wait_until(lambda: arm.state().q[5] < 0.8)
    bus.block(6)  # the jaws meet an object
    assert closing.wait(10) == "succeeded"
    wait_until(lambda: bus.read_register(6, "torque_limit") == 250)  # held at 25 %
    state = arm.state()
    assert state.protection is not None and state.protection["holding"] is True
    bus.elapse(60.0)  # a minute of emulated time, holding
    assert 100 <= abs(bus.read_register(6, "present_load")) <= 250  # it still squeezes
    assert bus.read_register(6, "present_temperature") < 35  # at 50 %: about 40 °C
    assert arm.state().mode != "fault"
    bus.block(6, False)
    assert arm.gripper("open", timeout=10).status == "succeeded"
    assert bus.read_register(6, "torque_limit") == 500


def test_a_hot_servo_ends_the_goal_driving_it(serial: SerialDaemon) -> None:
    bus, arm = serial.bus, serial.arm
    moving = arm.move_joints(SO101.home, speed=0.3, wait=False)
    time.sleep(0.3)
    bus.set_temperature(3, 68.0)  # elbow_flex, after hard use
    with pytest.raises(GoalFailed) as failed:
        moving.wait(10)
    assert failed.value.reason.startswith("joint elbow_flex's servo is at 68 °C")
    with pytest.raises(GoalFailed) as refused:
        arm.move_joints(GOAL, timeout=10)
    assert refused.value.reason.startswith("refused: the servo of elbow_flex is at or over")
    bus.set_temperature(3, 45.0)
    wait_until(lambda: arm.state().protection["hot"] == [])  # type: ignore[index]
    assert arm.move_joints(GOAL, speed=0.8, timeout=20).status == "succeeded"


def test_read_ahead_readings_are_the_answers_to_the_request_sent_with_the_goals(
        tmp_path: Path) -> None:
    robot = dataclasses.replace(SO101, bus=dataclasses.replace(SO101.bus, read_ahead="tick"))
    zero = np.zeros(robot.dof)

    async def cycles(bus: VirtualBus) -> None:
        backend = BusBackend(robot, bus.port, nominal_calibration(robot))
        state = await backend.connect()
        goal = state.q + 0.1
        try:
            for k in range(100):
                state = await backend.read(k * 0.004)
                await backend.write(goal, zero)
                await asyncio.sleep(0.004)
            np.testing.assert_allclose(state.q, goal, atol=2 * TICK)  # it got there, and says so
            requests = bus.requests
            await backend.read(0.4)
            assert bus.requests == requests  # the reading was asked with the last goals
            bus.drop_replies(3, count=1)  # the reply about to be asked ahead is lost...
            await backend.write(goal, zero)
            await asyncio.sleep(0.004)
            timeouts = backend.client.timeouts
            state = await backend.read(0.404)  # ...so servo 3 is asked again within the tick
            assert backend.client.timeouts == timeouts + 1
            np.testing.assert_allclose(state.q, goal, atol=2 * TICK)
        finally:
            backend.close()

    with VirtualBus(IDS, initial_ticks=START_TICKS, link=tmp_path / "ttyAHEAD") as bus:
        asyncio.run(cycles(bus))


def test_read_ahead_lead_asks_before_each_tick_and_the_tick_takes_answers_already_in(
        tmp_path: Path) -> None:
    """The default: each cycle's SYNC_READ goes out shortly before its tick, by a timer."""
    assert SO101.bus is not None and SO101.bus.read_ahead == "lead"
    zero = np.zeros(SO101.dof)
    period = 0.004

    async def cycles(bus: VirtualBus) -> None:
        backend = BusBackend(SO101, bus.port, nominal_calibration(SO101))
        state = await backend.connect()
        goal = state.q + 0.1
        grid = time.monotonic()
        asked_in_tick, ages = 0, []
        try:
            for k in range(1, 151):
                await asyncio.sleep(max(0.0, grid + k * period - time.monotonic()))
                pending, requests = backend.asked_ahead, bus.requests
                state = await backend.read(grid + k * period)
                asked_in_tick += bus.requests != requests
                if pending is not None:
                    ages.append(time.monotonic() - pending.sent)
                await backend.write(goal, zero)
            np.testing.assert_allclose(state.q, goal, atol=2 * TICK)  # it got there, and says so
            # the first (its period unknown yet), and late ticks: a busy VM makes many late
            # (23 of 150 in one CI run); without the lead every tick would ask for itself
            assert asked_in_tick <= 50
            assert len(ages) >= 100
            lead = backend.report()["lead_us"] * 1e-6
            assert MIN_LEAD <= lead <= period / 2
            assert float(np.median(ages)) < period  # fresher than a tick ahead
            bus.drop_replies(3, count=1)  # the reply to the request asked next is lost...
            await asyncio.sleep(max(0.0, grid + 151 * period - time.monotonic()) + 0.001)
            assert backend.asked_ahead is not None
            timeouts = backend.client.timeouts
            state = await backend.read(grid + 151 * period)  # ...so servo 3 is asked again
            assert backend.client.timeouts == timeouts + 1
            np.testing.assert_allclose(state.q, goal, atol=2 * TICK)
        finally:
            backend.close()
        assert backend.asked_ahead is None or backend._asking is None  # no timer left behind

    with VirtualBus(IDS, initial_ticks=START_TICKS, link=tmp_path / "ttyLEAD") as bus:
        asyncio.run(cycles(bus))


def test_a_write_while_servos_answer_a_read_asked_ahead_waits_for_their_answers(
        tmp_path: Path) -> None:
    """The bus is half duplex: bytes sent over the servos' answers would garble both."""

    async def run(bus: VirtualBus) -> None:
        backend = BusBackend(SO101, bus.port, nominal_calibration(SO101))
        await backend.connect()
        try:
            bus.reply_delay(0.003)  # the servos take 3 ms to answer (within the latency allowed)
            pending = backend.client.sync_read_request("present_position", 6, IDS)
            started = time.monotonic()
            backend.stop()  # a SYNC_WRITE of where the arm is
            assert time.monotonic() - started >= 0.002  # it waited for the answers...
            block = await backend.client.sync_read_block(pending)
            assert block is not None and len(block.errors) == len(IDS)  # ...which are whole
        finally:
            backend.close()

    with VirtualBus(IDS, initial_ticks=START_TICKS, link=tmp_path / "ttyDUPLEX") as bus:
        asyncio.run(run(bus))
