"""The control loop in-process on the mock backend: accounting, wall-clock time, faults."""

from __future__ import annotations

import asyncio
import statistics
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from armd.backends.mock import MockBackend
from armd.errors import BackendError
from armd.kinematics import Kinematics
from armd.loop import ControlLoop, JointGoal, LoopConfig, Mode, StateSample, StopGoal
from armd.robot import load_robot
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
    script: Callable[[ControlLoop, Sink, MockBackend], Awaitable[None]], rate: float = 500.0,
) -> tuple[ControlLoop, Sink, MockBackend]:
    """Run a loop on the mock backend while ``script`` drives it, then shut it down."""
    sink = Sink()
    backend = MockBackend(ROBOT.home)
    loop = ControlLoop(ROBOT, backend, KINEMATICS, LoopConfig(rate=rate), sink)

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
    active = next(e for e in sink.events if e.get("status") == "active")
    done = next(e for e in sink.events if e.get("status") == "succeeded")
    start = active["t"]
    expected = planner.to_position(Setpoint.at_rest(ROBOT.home), np.array(TARGET), start)
    assert loop.stats.missed >= 20
    # the motion ends on schedule despite the stall: no lag
    assert done["t"] - start <= expected.duration + 0.01
    # and every published setpoint is the planned one at its grid time
    for sample in sink.states:
        if start <= sample.t <= expected.end:
            np.testing.assert_allclose(sample.q_cmd, expected.sample(sample.t).q, atol=1e-9)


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
        backend.fail_reads = None
        await asyncio.sleep(0.8)  # recovery waits out the hold-off
        assert loop.mode is Mode.IDLE and loop.faults == ()

    _, sink, _backend = run_loop(script)
    kinds = [e["kind"] for e in sink.events]
    assert kinds.count("fault") == 1 and kinds.count("fault_cleared") == 1
    # after recovery the command starts from where the arm was: no jump
    recovered = next(i for i, s in enumerate(sink.states) if s.mode is Mode.IDLE and i > 10)
    before, after = sink.states[recovered - 1], sink.states[recovered]
    np.testing.assert_allclose(after.q_cmd, before.q, atol=1e-12)


def test_goals_are_refused_in_fault_but_stop_is_taken() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        backend.fail_reads = BackendError("port vanished")
        await asyncio.sleep(0.05)
        try:
            loop.submit(JointGoal(TARGET))
        except Exception as exc:
            assert "fault" in str(exc) and "port vanished" in str(exc)
        else:
            raise AssertionError("goal accepted in fault")
        loop.submit(StopGoal())
        backend.fail_reads = None

    run_loop(script)


def test_shutdown_mid_motion_brakes_to_rest() -> None:
    async def script(loop: ControlLoop, sink: Sink, backend: MockBackend) -> None:
        loop.submit(JointGoal(TARGET))
        await asyncio.sleep(0.3)

    _loop, sink, _ = run_loop(script)
    assert sink.states[-1].mode is Mode.IDLE
    assert np.all(sink.states[-1].dq_cmd == 0)
    assert not np.allclose(sink.states[-1].q_cmd, TARGET)
