"""The gripper's own channel, in the control loop on the mock backend (so101)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from armd.backends.mock import MockBackend
from armd.loop import ControlLoop, GripperGoal, JointGoal, Mode
from armd.robot import load_robot
from tests.test_loop import Sink, run_loop

SO101 = load_robot("so101")
assert SO101.gripper is not None
GRIPPER = SO101.joint_names.index(SO101.gripper.joint)
OPEN, CLOSED = SO101.gripper.open, SO101.gripper.closed
ARM_TARGET = tuple(np.array(SO101.home) + np.array([0.4, -0.3, 0.3, 0.2, -0.5, 0.0]))


def run(script: Callable[[ControlLoop, Sink, MockBackend], Awaitable[None]]) -> Sink:
    """Run an so101 loop on the mock backend while ``script`` drives it."""
    sink: Sink = run_loop(script, rate=250.0, robot=SO101)[1]
    return sink


async def until_done(sink: Sink, *goals: int) -> dict[int, dict[str, Any]]:
    """Wait for each goal's terminal event; return them by goal id."""
    terminal = {"succeeded", "aborted", "preempted", "canceled"}
    for _ in range(2000):
        ends = {g: [e for e in sink.goal_events(g) if e["status"] in terminal] for g in goals}
        if all(ends.values()):
            return {g: ends[g][0] for g in goals}
        await asyncio.sleep(0.01)
    raise AssertionError(f"goals {goals} did not end: {sink.events[-5:]}")


def assert_continuous(sink: Sink) -> None:
    """Commanded velocity never changes faster than the acceleration limits allow."""
    times = np.array([s.t for s in sink.states])
    velocities = np.array([s.dq_cmd for s in sink.states])
    steps = np.abs(np.diff(velocities, axis=0))
    assert np.all(steps <= SO101.max_acceleration * np.diff(times)[:, None] * (1 + 1e-6) + 1e-9)


def test_the_gripper_opens_while_the_arm_moves_and_neither_stops_the_other() -> None:
    ids: list[int] = []

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        ids.append(loop.submit(JointGoal(ARM_TARGET, speed=0.5)))
        await asyncio.sleep(0.2)
        ids.append(loop.submit(GripperGoal(OPEN, command="open")))
        ends = await until_done(sink, *ids)
        assert [ends[i]["status"] for i in ids] == ["succeeded", "succeeded"]

    sink = run(script)
    both_moving = [s for s in sink.states
                   if abs(s.dq_cmd[GRIPPER]) > 0.1 and np.abs(s.dq_cmd[:GRIPPER]).max() > 0.1]
    assert both_moving  # they really moved at the same time
    final = sink.states[-1]
    np.testing.assert_allclose(final.q_cmd[:GRIPPER], ARM_TARGET[:GRIPPER], atol=1e-9)
    assert abs(final.q_cmd[GRIPPER] - OPEN) < 1e-9
    assert all(s.mode is not Mode.FAULT for s in sink.states)
    assert_continuous(sink)


def test_a_joint_goal_takes_the_gripper_back_a_pose_goal_does_not() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        grip = loop.submit(GripperGoal(OPEN, speed=0.3))
        await asyncio.sleep(0.1)
        pose_like = loop.submit(JointGoal(ARM_TARGET, speed=0.8, type="pose"))
        ends = await until_done(sink, grip, pose_like)
        assert ends[grip]["status"] == "succeeded"  # the pose goal left it alone
        assert abs(sink.states[-1].q_cmd[GRIPPER] - OPEN) < 1e-9
        grip = loop.submit(GripperGoal(CLOSED, speed=0.3))
        await asyncio.sleep(0.1)
        joint = loop.submit(JointGoal(tuple(SO101.home)))
        ends = await until_done(sink, grip, joint)
        assert ends[grip]["status"] == "preempted"
        assert ends[grip]["reason"] == f"preempted by goal {joint}"
        assert ends[joint]["status"] == "succeeded"
        np.testing.assert_allclose(sink.states[-1].q_cmd, SO101.home, atol=1e-9)

    assert_continuous(run(script))


def test_closing_on_an_object_is_a_grasp_and_a_blocked_open_is_aborted() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        opened = loop.submit(GripperGoal(OPEN, command="open"))
        assert (await until_done(sink, opened))[opened]["status"] == "succeeded"
        arm = loop.submit(JointGoal(ARM_TARGET, speed=0.5, type="pose"))
        object_at = 0.5 * (OPEN + CLOSED)
        backend.stuck = {GRIPPER: object_at}  # the jaws meet an object half-way
        close = loop.submit(GripperGoal(CLOSED, command="close"))
        ends = await until_done(sink, arm, close)
        assert ends[arm]["status"] == "succeeded"  # no following-error abort of the arm
        assert ends[close]["status"] == "succeeded" and ends[close]["grasped"] is True
        assert ends[close]["reason"].startswith(f"grasped: stopped at {object_at:.3f} rad")
        move = loop.submit(GripperGoal(OPEN))
        ends = await until_done(sink, move)
        assert ends[move]["status"] == "aborted"
        assert ends[move]["reason"].startswith("blocked: stopped at")
        assert loop.mode is not Mode.FAULT

    run(script)


def test_a_stop_brakes_the_gripper_too() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        grip = loop.submit(GripperGoal(OPEN, speed=0.2))
        await asyncio.sleep(0.3)
        loop.request_stop()
        ends = await until_done(sink, grip)
        assert ends[grip]["status"] == "canceled"
        for _ in range(200):
            if sink.states[-1].dq_cmd[GRIPPER] == 0.0:
                break
            await asyncio.sleep(0.01)
        position = sink.states[-1].q_cmd[GRIPPER]
        assert SO101.home[GRIPPER] < position < OPEN  # it stopped on the way
        await asyncio.sleep(0.2)
        assert sink.states[-1].q_cmd[GRIPPER] == position  # and stays

    assert_continuous(run(script))
