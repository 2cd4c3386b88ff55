"""Stall, grasp and heat protection in the control loop, on a mock arm that measures load.

The mock servo pushes in proportion to how far it is held from its command
(full torque 0.05 rad off), capped by the torque limit the loop sets: what a
position servo against an obstacle does.  The same protection on the emulated
STS bus is tested in ``test_serial.py``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from armd.backends.mock import MockBackend
from armd.errors import ConfigError
from armd.loop import ControlLoop, GripperGoal, JointGoal, Mode
from armd.robot import BUILTIN_ROBOTS, Protection, load_robot
from tests.test_gripper import CLOSED, GRIPPER, OPEN, SO101, until_done
from tests.test_loop import Sink, run_loop

SHOULDER = SO101.joint_names.index("shoulder_lift")
ELBOW = SO101.joint_names.index("elbow_flex")
HOME = np.array(SO101.home)


def protection_events(sink: Sink, status: str) -> list[dict[str, Any]]:
    return [e for e in sink.events if e["kind"] == "protection" and e["status"] == status]


async def until_event(sink: Sink, status: str, timeout: float = 5.0) -> dict[str, Any]:
    for _ in range(int(timeout / 0.01)):
        events = protection_events(sink, status)
        if events:
            return events[0]
        await asyncio.sleep(0.01)
    raise AssertionError(f"no {status!r} protection event: {sink.events[-5:]}")


def run(script: Any, robot: Any = SO101) -> tuple[ControlLoop, Sink, MockBackend]:
    backend = MockBackend(robot.home, measure_load=True)
    loop, sink, _ = run_loop(script, rate=250.0, robot=robot, backend=backend)
    return loop, sink, backend


def test_a_joint_pressing_at_rest_is_released_then_torque_limited() -> None:
    blocked_at = HOME[SHOULDER] - 0.045  # held 0.045 rad off its command: 90 % load

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        assert list(backend.torque_limits) == [1, 1, 1, 1, 1, 0.5]  # the gripper's grasp torque
        backend.stuck = {SHOULDER: blocked_at}
        stalled = await until_event(sink, "stalled")
        assert stalled["joint"] == "shoulder_lift" and stalled["load"] == pytest.approx(0.9)
        assert stalled["temperature"] == 30.0
        assert "shoulder_lift stalled: held still at 90% load, 30 °C for 0.5 s" \
            in stalled["message"]
        assert stalled["t"] - sink.states[0].t >= SO101.protection.stall_time
        limited = await until_event(sink, "limited")
        assert limited["torque_limit"] == 0.5 and limited["load"] == 0.0  # nothing pushes now
        assert backend.torque_limits[SHOULDER] == 0.5
        state = sink.states[-1]
        assert state.q_cmd[SHOULDER] == pytest.approx(blocked_at)  # commanded where it is
        assert state.protection is not None and state.protection["released"] == ["shoulder_lift"]
        assert loop.mode is Mode.IDLE and not loop.faults
        backend.stuck = {}
        goal = loop.submit(JointGoal(HOME + 0.2))
        assert (await until_done(sink, goal))[goal]["status"] == "succeeded"
        assert backend.torque_limits[SHOULDER] == 1.0  # the next motion: full torque again
        assert sink.states[-1].protection["released"] == []  # type: ignore[index]

    _, sink, _ = run(script)
    assert len(protection_events(sink, "stalled")) == 1  # released once, not every tick


def test_a_goal_pushing_into_a_blocked_joint_is_aborted_and_the_joint_anchored() -> None:
    target = HOME.copy()
    target[SHOULDER] += 0.15  # within following_tolerance: only the load tells

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.stuck = {SHOULDER: HOME[SHOULDER]}
        goal = loop.submit(JointGoal(target, speed=0.5))
        end = (await until_done(sink, goal))[goal]
        assert end["status"] == "aborted"
        assert end["reason"].startswith("joint shoulder_lift stalled: held still at 100% load")
        for _ in range(200):
            if loop.mode is Mode.IDLE:
                break
            await asyncio.sleep(0.01)
        assert loop.mode is Mode.IDLE and not loop.faults
        assert sink.states[-1].q_cmd[SHOULDER] == pytest.approx(HOME[SHOULDER], abs=1e-6)

    run(script)


def test_a_joint_pushed_past_its_limit_is_commanded_at_the_limit() -> None:
    upper = SO101.upper[SHOULDER]
    at_limit = HOME.copy()
    at_limit[SHOULDER] = upper

    elbow_away = at_limit.copy()
    elbow_away[ELBOW] -= 1.5

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        goal = loop.submit(JointGoal(at_limit))
        assert (await until_done(sink, goal))[goal]["status"] == "succeeded"
        loop.submit(JointGoal(elbow_away, speed=0.1))  # the elbow moves on, slowly
        backend.stuck = {SHOULDER: upper + 0.045}  # something forces the shoulder past its limit
        await until_event(sink, "stalled")  # the elbow's goal is aborted, braked to rest...
        for _ in range(300):
            if loop.mode is Mode.IDLE:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)  # ...and at rest the shoulder is commanded where it is

    _, sink, _ = run(script)
    assert max(s.q_cmd[SHOULDER] for s in sink.states) == pytest.approx(upper)  # never beyond


def test_a_grasp_is_held_at_the_holding_torque_and_opening_restores_the_grasp_torque() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        opened = loop.submit(GripperGoal(OPEN, command="open"))
        assert (await until_done(sink, opened))[opened]["status"] == "succeeded"
        backend.stuck = {GRIPPER: 0.5 * (OPEN + CLOSED)}  # an object between the jaws
        close = loop.submit(GripperGoal(CLOSED, command="close"))
        end = (await until_done(sink, close))[close]
        assert end["status"] == "succeeded" and end["grasped"] is True
        assert end["reason"].endswith("held at 25% torque")
        assert backend.torque_limits[GRIPPER] == 0.25
        await asyncio.sleep(0.1)
        state = sink.states[-1]
        assert state.protection is not None and state.protection["holding"] is True
        assert abs(state.q[GRIPPER] - state.q_cmd[GRIPPER]) > 0.1  # it still squeezes...
        backend.stuck = {}
        again = loop.submit(GripperGoal(OPEN, command="open"))
        assert backend.torque_limits[GRIPPER] == 0.25  # ...until the next tick applies it
        assert (await until_done(sink, again))[again]["status"] == "succeeded"
        assert backend.torque_limits[GRIPPER] == 0.5
        assert sink.states[-1].protection["holding"] is False  # type: ignore[index]

    _, sink, _ = run(script)
    assert not protection_events(sink, "stalled")  # a grasp is not a stall


def test_a_hot_servo_ends_its_goal_and_refuses_new_ones_until_cooler() -> None:
    target = tuple(HOME + np.array([0.5, -0.3, 0.3, 0.2, -0.5, 0.0]))

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        goal = loop.submit(JointGoal(target, speed=0.3))
        await asyncio.sleep(0.3)
        backend.temperature[ELBOW] = 66.0
        end = (await until_done(sink, goal))[goal]
        assert end["status"] == "aborted"
        assert end["reason"] == ("joint elbow_flex's servo is at 66 °C, at or over "
                                 "max_temperature 65 °C")
        hot = await until_event(sink, "hot")
        assert hot["joint"] == "elbow_flex" and hot["temperature"] == 66.0
        backend.temperature[ELBOW] = 62.0  # cooler, but not by 5 °C
        refused = loop.submit(JointGoal(SO101.home))
        end = (await until_done(sink, refused))[refused]
        assert end["status"] == "aborted" and end["reason"].startswith(
            "refused: the servo of elbow_flex is at or over max_temperature 65 °C")
        gripper = loop.submit(GripperGoal(OPEN, command="open"))  # another servo: allowed
        assert (await until_done(sink, gripper))[gripper]["status"] == "succeeded"
        backend.temperature[ELBOW] = 59.0
        await until_event(sink, "cooled")
        again = loop.submit(JointGoal(SO101.home))
        assert (await until_done(sink, again))[again]["status"] == "succeeded"

    _, sink, _ = run(script)
    assert not [s for s in sink.states if s.faults]


def test_a_hot_gripper_loosens_its_grasp() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        opened = loop.submit(GripperGoal(OPEN, command="open"))
        assert (await until_done(sink, opened))[opened]["status"] == "succeeded"
        backend.stuck = {GRIPPER: 0.3}
        close = loop.submit(GripperGoal(CLOSED, command="close"))
        assert (await until_done(sink, close))[close]["grasped"] is True
        backend.temperature[GRIPPER] = 70.0
        hot = await until_event(sink, "hot")
        assert hot["message"].endswith("its grasp loosened")
        await asyncio.sleep(0.05)
        state = sink.states[-1]
        assert state.q_cmd[GRIPPER] == pytest.approx(0.3)  # no squeeze left
        assert state.protection["holding"] is False  # type: ignore[index]

    run(script)


def test_protection_off_never_releases() -> None:
    robot = dataclasses.replace(SO101, protection=Protection(enabled=False))

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.stuck = {SHOULDER: HOME[SHOULDER] - 0.045}
        backend.temperature[ELBOW] = 80.0
        await asyncio.sleep(1.0)

    _, sink, _ = run(script, robot)
    assert not [e for e in sink.events if e["kind"] == "protection"]


def write_so101(tmp_path: Path, **changes: str) -> Path:
    """so101's robot.toml with each ``key = value`` line of ``changes`` rewritten."""
    source = BUILTIN_ROBOTS / "so101"
    text = (source / "robot.toml").read_text().replace(
        'model = "so101.urdf"', f'model = "{source / "so101.urdf"}"')
    for key, value in changes.items():
        text, count = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert count == 1, key
    (tmp_path / "robot.toml").write_text(text)
    return tmp_path / "robot.toml"


def test_protection_and_grasp_settings_come_from_robot_toml(tmp_path: Path) -> None:
    path = write_so101(tmp_path, stall_load="0.6", stall_torque="0.7", grasp_torque="0.4",
                       hold_torque="0.1")
    robot = load_robot(str(path))
    assert robot.protection == Protection(stall_load=0.6, stall_torque=0.7)
    assert robot.gripper is not None
    assert (robot.gripper.grasp_torque, robot.gripper.hold_torque) == (0.4, 0.1)


def test_bad_protection_settings_are_all_named(tmp_path: Path) -> None:
    path = write_so101(tmp_path, stall_load="1.5", stall_time="-1",
                       stall_torque="0.5\nenabled = 'yes'\nsqueeze = 1", hold_torque="nan")
    assert_refused(path, "[protection]: stall_load must be a fraction in (0, 1], got 1.5",
                   "'stall_time' must be a finite number > 0, got -1",
                   "enabled must be true or false, got 'yes'",
                   "[protection]: unknown key(s) 'squeeze'",
                   "[gripper]: hold_torque must be a fraction in (0, 1], got nan")


def assert_refused(path: Path, *problems: str) -> None:
    """Loading ``path`` fails with one error naming every one of ``problems``."""
    with pytest.raises(ConfigError) as caught:
        load_robot(str(path))
    for problem in problems:
        assert problem in str(caught.value), str(caught.value)
