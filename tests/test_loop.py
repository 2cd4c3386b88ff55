"""The control loop in-process on the mock backend: accounting, wall-clock time, faults."""

from __future__ import annotations

import asyncio
import statistics
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import numpy as np
import pytest

from armd.backends.mock import MockBackend
from armd.errors import BackendError, RequestError
from armd.kinematics import Kinematics
from armd.kinematics.linear import plan_linear
from armd.loop import (
    ControlLoop,
    HoldGoal,
    JointGoal,
    LoopConfig,
    Mode,
    PathGoal,
    StateSample,
    StopGoal,
)
from armd.robot import Robot, load_robot
from armd.trajectory import KinematicLimits, Setpoint, TrajectoryPlanner

ROBOT = load_robot("desk6")
KINEMATICS = Kinematics(ROBOT)
TARGET = (0.5, 1.0, -1.2, 1.5, 1.2, 0.3)


class Sink:
    """Records what the loop publishes; can stall the loop once, on demand."""

    def __init__(self) -> None:
        self.states: list[StateSample] = []
        self.events: list[dict[str, Any]] = []
        self.stall_at: int | None = None  # state index at which to block [-]
        self.stall = 0.05  # [s]

    def state(self, sample: StateSample) -> None:
        self.states.append(sample)
        if self.stall_at is not None and len(self.states) == self.stall_at:
            time.sleep(self.stall)  # blocks the event loop, like a GC pause or a busy host

    def event(self, event: dict[str, Any]) -> None:
        self.events.append(event)

    def goal_events(self, goal_id: int) -> list[dict[str, Any]]:
        return [e for e in self.events if e["kind"] == "goal" and e["id"] == goal_id]


def run_loop(
    script: Callable[[ControlLoop, Any, Any], Awaitable[None]], rate: float = 500.0,
    initial_q: Sequence[float] | None = None, robot: Robot = ROBOT,
    backend: MockBackend | None = None, sink: Any = None,
) -> tuple[ControlLoop, Any, Any]:
    """Run a loop of ``robot`` on a mock backend while ``script`` drives it, then shut it down.

    ``backend`` and ``sink`` default to a :class:`MockBackend` at ``initial_q``
    (default home) and a :class:`Sink`.
    """
    sink = Sink() if sink is None else sink
    if backend is None:
        backend = MockBackend(robot.home if initial_q is None else initial_q)
    kinematics = KINEMATICS if robot is ROBOT else Kinematics(robot)
    loop = ControlLoop(robot, backend, kinematics, LoopConfig(rate=rate), sink)

    async def main() -> None:
        runner = asyncio.create_task(loop.run())
        await loop.started.wait()
        try:
            await script(loop, sink, backend)
        finally:
            loop.request_shutdown()
            await asyncio.wait_for(runner, 10)

    asyncio.run(main())
    return loop, sink, backend


def test_ticks_and_misses_add_up_under_a_stall() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        sink.stall_at = 100
        await asyncio.sleep(0.6)

    loop, sink, _ = run_loop(script)
    stats = loop.stats
    assert stats.ticks == len(sink.states)  # decimation 1: every tick published
    # grid times stay on the grid, and every gap in it is a counted miss
    steps = np.diff([s.t for s in sink.states]) * 500
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    gaps = int(np.sum(np.round(steps) - 1))
    first_tick_missed = sink.states[1].loop.missed  # published before tick 1 is recorded
    assert stats.missed == gaps + first_tick_missed
    assert stats.missed >= 20  # the 50 ms stall alone skips about 24 ticks at 500 Hz
    assert statistics.median(np.round(steps)) == 1
    assert stats.report.lateness_us.p50 < 2000  # wide margin: medians only


def test_trajectory_time_follows_the_wall_clock_through_a_stall() -> None:
    planner = TrajectoryPlanner(KinematicLimits.of(ROBOT))

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        loop.submit(JointGoal(TARGET))
        sink.stall_at = len(sink.states) + 200  # mid-motion
        while loop.mode is not Mode.IDLE or len(sink.states) < 300:
            await asyncio.sleep(0.01)

    loop, sink, _ = run_loop(script)
    start = next(e for e in sink.events if e.get("status") == "active")["t"]
    expected = planner.to_position(Setpoint.at_rest(ROBOT.home), np.array(TARGET), start)
    assert loop.stats.missed >= 20
    # every published setpoint is the planned one at its grid time: no lag after the stall
    during = [s for s in sink.states if start <= s.t <= expected.end]
    assert len(during) > 100
    for sample in during:
        np.testing.assert_allclose(sample.q_cmd, expected.sample(sample.t).q, atol=1e-9)
    # and the first tick at or past the planned end commands the target, at rest
    first_after = next(s for s in sink.states if s.t >= expected.end)
    np.testing.assert_allclose(first_after.q_cmd, TARGET, atol=1e-9)
    assert np.all(first_after.dq_cmd == 0)


def test_goal_life_cycle_and_preemption_events() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        first = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.2)
        second = loop.submit(JointGoal(ROBOT.home, speed=0.5, type="home"))
        await asyncio.sleep(0.2)
        loop.submit(StopGoal())
        await asyncio.sleep(1.0)
        assert [e["status"] for e in sink.goal_events(first)] == ["active", "preempted"]
        assert [e["status"] for e in sink.goal_events(second)] == ["active", "canceled"]

    _, sink, _ = run_loop(script)
    modes = [e["mode"] for e in sink.events if e["kind"] == "mode"]
    assert modes == ["moving", "stopping", "idle"]


def test_a_host_pause_mid_motion_is_not_a_tracking_failure() -> None:
    """After a pause the setpoint takes a long step; the reading answers the previous one."""
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        sink.stall_at, sink.stall = 150, 0.4  # 0.3 s into a fast move: a 0.4 s pause
        goal = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(3.0)
        assert [e["status"] for e in sink.goal_events(goal)] == ["active", "succeeded"]

    loop, sink, _ = run_loop(script)
    assert loop.stats.missed >= 150  # the pause did skip ticks mid-motion
    assert not any(s.faults for s in sink.states)


PUSHED = (0.2, 0.8, -1.0, 1.2, 1.0, -0.2)  # where the arm ends up while the bus is down


def test_backend_failure_faults_then_recovers_without_a_jump() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        goal = loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.2)
        backend.fail_reads = BackendError("servo 3 did not answer")
        await asyncio.sleep(0.1)
        assert loop.mode is Mode.FAULT
        assert loop.faults == ("backend read failed: servo 3 did not answer",)
        assert sink.goal_events(goal)[-1]["status"] == "aborted"
        frozen = backend.writes
        await asyncio.sleep(0.1)
        assert backend.writes == frozen  # nothing is written while the backend is failing
        backend.displace(PUSHED)
        backend.fail_reads = None
        await asyncio.sleep(0.8)  # recovery waits out the hold-off
        assert loop.mode is Mode.IDLE and loop.faults == ()

    _, sink, _ = run_loop(script)
    kinds = [e["kind"] for e in sink.events]
    assert kinds.count("fault") == 1 and kinds.count("fault_cleared") == 1
    # in fault, state shows the arm held where it was last seen, at rest
    faulted = [s for s in sink.states if s.mode is Mode.FAULT]
    assert all(np.all(s.dq_cmd == 0) for s in faulted)
    # after recovery the command starts from where the arm now is, at rest: no jump
    recovered = next(s for s in sink.states if s.mode is Mode.IDLE and s.t > faulted[-1].t)
    np.testing.assert_allclose(recovered.q_cmd, PUSHED, atol=1e-12)
    assert np.all(recovered.dq_cmd == 0)


def test_goals_are_refused_in_fault_but_stop_is_answered() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.fail_reads = BackendError("port vanished")
        await asyncio.sleep(0.05)
        with pytest.raises(RequestError, match="fault: backend read failed: port vanished"):
            loop.submit(JointGoal(TARGET))
        stop = loop.submit(StopGoal())
        await asyncio.sleep(0.05)
        assert loop.mode is Mode.FAULT
        assert [e["status"] for e in sink.goal_events(stop)] == ["active", "succeeded"]
        backend.fail_reads = None

    run_loop(script)


def test_a_goal_queued_as_the_fault_begins_is_aborted_not_replayed() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.fail_reads = BackendError("servo 2 timed out")
        goal = loop.submit(JointGoal(TARGET))  # accepted: the fault is not seen yet
        await asyncio.sleep(0.05)
        assert [e["status"] for e in sink.goal_events(goal)] == ["aborted"]
        backend.fail_reads = None
        await asyncio.sleep(0.8)
        assert loop.mode is Mode.IDLE  # recovered, and the old goal did not start

    _, sink, _ = run_loop(script)
    assert "moving" not in [e["mode"] for e in sink.events if e["kind"] == "mode"]


def test_failing_writes_keep_the_fault_until_a_write_succeeds() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.fail_writes = BackendError("bus overload")
        await asyncio.sleep(1.5)  # reads work; recovery would try every 0.5 s
        assert loop.mode is Mode.FAULT
        backend.fail_writes = None
        await asyncio.sleep(0.8)
        assert loop.mode is Mode.IDLE

    _, sink, _ = run_loop(script)
    kinds = [e["kind"] for e in sink.events]
    assert kinds.count("fault") == 1 and kinds.count("fault_cleared") == 1  # no flapping


def test_stop_after_a_hold_leaves_the_arm_idle() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        loop.submit(HoldGoal())
        await asyncio.sleep(0.05)
        assert loop.mode is Mode.HOLDING
        loop.request_stop()
        await asyncio.sleep(0.05)
        assert loop.mode is Mode.IDLE

    run_loop(script)


def test_a_bug_in_a_tick_faults_instead_of_crashing() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        working = sink.state

        def fail_once(sample: StateSample) -> None:
            sink.state = working  # type: ignore[method-assign]
            raise ZeroDivisionError("bug")

        sink.state = fail_once  # type: ignore[method-assign]
        await asyncio.sleep(0.05)
        assert loop.mode is Mode.FAULT and "ZeroDivisionError" in loop.faults[0]
        await asyncio.sleep(0.8)
        assert loop.mode is Mode.IDLE  # the loop kept ticking and recovered

    loop, _, _ = run_loop(script)
    assert loop.internal_errors == 1


def test_an_arm_found_outside_its_limits_is_not_clamped_into_them() -> None:
    outside = list(ROBOT.home)
    outside[1] = float(ROBOT.upper[1]) + 0.2  # j2 past its upper limit

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        await asyncio.sleep(0.05)
        loop.submit(JointGoal(ROBOT.home, speed=0.5))
        while loop.mode is not Mode.IDLE or len(sink.states) < 50:
            await asyncio.sleep(0.01)

    _, sink, _ = run_loop(script, initial_q=outside)
    np.testing.assert_allclose(sink.states[0].q_cmd, outside)  # held where it was found
    j2 = np.array([s.q_cmd[1] for s in sink.states])
    assert np.all(np.diff(j2) <= 1e-12)  # then it only ever moves back in
    np.testing.assert_allclose(sink.states[-1].q_cmd, ROBOT.home, atol=1e-9)


def test_shutdown_mid_motion_brakes_to_rest() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.3)

    _loop, sink, _ = run_loop(script)
    assert sink.states[-1].mode is Mode.IDLE
    assert np.all(sink.states[-1].dq_cmd == 0)
    assert not np.allclose(sink.states[-1].q_cmd, TARGET)


def test_a_motion_the_arm_does_not_follow_is_aborted_with_a_stop() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.stuck = {2: ROBOT.home[2]}  # j3 blocked where it is
        goal = loop.submit(JointGoal(TARGET))
        while loop.mode is not Mode.IDLE or len(sink.goal_events(goal)) < 2:
            await asyncio.sleep(0.01)
        [_, aborted] = sink.goal_events(goal)
        assert aborted["status"] == "aborted"
        assert aborted["reason"].startswith("tracking failed: joint j3 is")

    _, sink, _ = run_loop(script)
    modes = [e["mode"] for e in sink.events if e["kind"] == "mode"]
    assert modes == ["moving", "stopping", "idle"]  # a jerk-limited stop, not a freeze
    # the joints that follow: velocity continuous, it changes by at most a_max per elapsed time
    times = np.array([s.t for s in sink.states])
    velocities = np.array([s.dq_cmd for s in sink.states])
    steps = np.abs(np.diff(velocities, axis=0))
    free = [0, 1, 3, 4, 5]
    assert np.all(steps[:, free] <= ROBOT.max_acceleration[free] * np.diff(times)[:, None]
                  * (1 + 1e-6) + 1e-9)
    # the blocked one is commanded where it is, at rest: released, it does not lunge
    assert sink.states[-1].q_cmd[2] == pytest.approx(ROBOT.home[2], abs=1e-9)
    assert sink.states[-1].dq_cmd[2] == 0.0


def test_a_blocked_joint_released_after_the_abort_does_not_move() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.stuck = {2: ROBOT.home[2]}
        goal = loop.submit(JointGoal(TARGET))
        while loop.mode is not Mode.IDLE or len(sink.goal_events(goal)) < 2:
            await asyncio.sleep(0.01)
        backend.stuck = {}  # the obstacle is gone
        await asyncio.sleep(0.3)

    _, sink, _ = run_loop(script)
    idle_at = max(i for i, s in enumerate(sink.states) if s.mode is not Mode.IDLE) + 1
    after = np.array([s.q for s in sink.states[idle_at:]])
    assert len(after) > 50
    assert np.max(np.abs(after - after[0])) < 1e-6  # nothing moves without a new goal


def test_a_line_the_tool_strays_from_is_aborted_with_a_stop() -> None:
    start = np.array(ROBOT.home)
    p0, rotation = KINEMATICS.placement(start, KINEMATICS.tool_id)
    p1 = p0 + np.array([0.0, 0.0, -0.1])
    plan = plan_linear(KINEMATICS, start, p1, rotation, "pose", ROBOT.cartesian, 0.5, 500.0,
                       ROBOT.workspace)

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.stuck = {2: ROBOT.home[2]}  # the elbow blocked: the others carry on
        goal = loop.submit(PathGoal(plan.q, plan.dt, np.array([p0, p1])))
        while loop.mode is not Mode.IDLE or len(sink.goal_events(goal)) < 2:
            await asyncio.sleep(0.01)
        [_, aborted] = sink.goal_events(goal)
        assert aborted["status"] == "aborted"
        assert aborted["reason"].startswith("tracking failed: the tool is")
        assert "mm off the line (path_tolerance 10 mm)" in aborted["reason"]

    _, sink, _ = run_loop(script)
    modes = [e["mode"] for e in sink.events if e["kind"] == "mode"]
    assert modes == ["moving", "stopping", "idle"]
    worst = max(abs(s.q[2] - s.q_cmd[2]) for s in sink.states)
    assert worst < ROBOT.following_tolerance  # caught before a joint's own limit would


def test_the_after_tick_hook_runs_between_ticks_once_each() -> None:
    calls: list[tuple[float, float]] = []

    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        loop.after_tick = lambda lateness, compute: calls.append((lateness, compute))
        await asyncio.sleep(0.3)
        loop.after_tick = None

    loop, _, _ = run_loop(script)
    assert 0.5 * 0.3 * 500 < len(calls) <= loop.stats.ticks  # once per tick it ran for
    assert all(compute > 0 for _, compute in calls)
