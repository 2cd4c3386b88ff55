"""The fixed-rate control loop: clock, read, requests, trajectory, check, write, publish.

One tick, on the clock's grid:

1. read the measured state from the backend (a failure puts the loop in fault);
2. apply the goals and stop requests that arrived since the last tick, in
   order (each one planned from the commanded state at this tick, so motion
   stays continuous);
3. sample the active motion at the tick's grid time (trajectory time follows
   the wall clock: a missed tick is a longer step, not a lag);
4. check the setpoint (finite, inside position limits) and write it;
5. advance the goal's life cycle and publish state (every ``state_decimation``
   ticks) through the sink.

The loop owns the state machine (:class:`Mode`) and never knows which backend
or transport is on either side.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from armd.backends.base import Backend, JointState
from armd.clock import PeriodicClock, make_clock
from armd.errors import RequestError
from armd.kinematics import Kinematics, Pose
from armd.loop.commands import Goal, GoalStatus, HoldGoal, JointGoal, Mode, StopGoal
from armd.loop.stats import LoopReport, LoopStats
from armd.robot import FloatArray, Robot
from armd.trajectory import KinematicLimits, Motion, PlanningError, Setpoint, TrajectoryPlanner

log = logging.getLogger(__name__)

#: Time the backend must work again after a failure before the fault clears [s].
RECOVERY_HOLDOFF = 0.5


@dataclass(frozen=True)
class LoopConfig:
    """How the loop runs.

    Attributes:
        rate: tick rate [Hz].
        state_decimation: publish state every this many ticks.
        clock: ``timerfd`` (precise) or ``sleep`` (naive baseline).
        spin: busy-wait this long before each tick instead of sleeping [s]
            (timerfd only; costs spin * rate of a core).
        shutdown_timeout: longest wait for the arm to come to rest on shutdown [s].
    """

    rate: float
    state_decimation: int = 1
    clock: str = "timerfd"
    spin: float = 0.0
    shutdown_timeout: float = 5.0


class GoalRef(NamedTuple):
    """The goal shown in state: its id and status."""

    id: int
    status: str


class StateSample(NamedTuple):
    """Everything state reports, in SI units.

    Attributes:
        t: loop time of the tick [s, monotonic].
        seq: publication counter.
        mode: loop mode.
        q, dq: measured positions [rad] and velocities [rad/s].
        q_cmd, dq_cmd, ddq_cmd: commanded positions, velocities, accelerations.
        ee: tool-frame pose of the measured positions.
        goal: the latest goal, or None.
        faults: active fault descriptions.
        loop: timing report.
    """

    t: float
    seq: int
    mode: Mode
    q: FloatArray
    dq: FloatArray
    q_cmd: FloatArray
    dq_cmd: FloatArray
    ddq_cmd: FloatArray
    ee: Pose
    goal: GoalRef | None
    faults: tuple[str, ...]
    loop: LoopReport


class LoopSink(Protocol):
    """Where the loop's output goes (the API layer implements it)."""

    def state(self, sample: StateSample) -> None:
        """Publish one state sample; must not block."""

    def event(self, event: dict[str, Any]) -> None:
        """Publish one event (goal status, mode change, fault); must not block."""


class _GoalRecord:
    """A goal being tracked through its life cycle."""

    __slots__ = ("goal", "id", "reached_at", "status")

    def __init__(self, goal_id: int, goal: Goal) -> None:
        self.id = goal_id
        self.goal = goal
        self.status = GoalStatus.ACCEPTED
        self.reached_at: float | None = None  # loop time the motion ended [s]


_STOP_REQUEST = object()  # marker in the request queue for a stop without a goal


class ControlLoop:
    """Runs one arm.

    Args:
        robot: robot definition (limits, home, tolerances).
        backend: the arm to drive.
        kinematics: FK for the tool pose in state.
        config: rate, decimation, clock.
        sink: receives state samples and events.
    """

    def __init__(
        self, robot: Robot, backend: Backend, kinematics: Kinematics,
        config: LoopConfig, sink: LoopSink,
    ) -> None:
        self.robot = robot
        self.backend = backend
        self.kinematics = kinematics
        self.config = config
        self.sink = sink
        self.planner = TrajectoryPlanner(KinematicLimits.of(robot))
        self.stats = LoopStats(config.rate)
        self.mode = Mode.IDLE
        self.faults: tuple[str, ...] = ()
        self._clock: PeriodicClock | None = None
        self._requests: deque[Any] = deque()
        self._next_id = 1
        self._goal: _GoalRecord | None = None
        self._motion: Motion | None = None
        self._setpoint = Setpoint.at_rest(np.zeros(robot.dof))
        self._measured = JointState(np.zeros(robot.dof), np.zeros(robot.dof))
        self._shutdown_at: float | None = None
        self._seq = 0
        self._now = 0.0
        self._last_failure = -np.inf
        self.started = asyncio.Event()

    # -- requests (called on the event loop's thread) ------------------------------

    def submit(self, goal: Goal) -> int:
        """Queue a validated goal for the next tick and return its id.

        Raises:
            RequestError: the arm cannot take goals now (fault, shutting down).
        """
        if self._shutdown_at is not None:
            raise RequestError("unavailable", "the daemon is shutting down")
        if self.mode is Mode.FAULT and not isinstance(goal, StopGoal | HoldGoal):
            raise RequestError("unavailable", f"the arm is in fault: {'; '.join(self.faults)}")
        record = _GoalRecord(self._next_id, goal)
        self._next_id += 1
        self._requests.append(record)
        return record.id

    def request_stop(self) -> None:
        """Stop now, jerk-limited; always obeyed, whatever the mode."""
        self._requests.append(_STOP_REQUEST)

    def request_shutdown(self) -> None:
        """Stop, wait for rest (bounded by ``shutdown_timeout``), then end :meth:`run`."""
        if self._shutdown_at is None:
            self._shutdown_at = time.monotonic()
            self._requests.append(_STOP_REQUEST)

    # -- running ---------------------------------------------------------------

    async def run(self) -> None:
        """Connect the backend and tick until shutdown; always leaves the arm stopped."""
        try:
            initial = await self.backend.connect()
            self._measured = initial
            self._setpoint = Setpoint.at_rest(initial.q)  # first setpoint = measured: no jump
            self._clock = make_clock(self.config.rate, self.config.clock, self.config.spin)
            self._clock.start()
            self.started.set()
            while not self._finished():
                tick = await self._clock.wait()
                await self._tick(tick.time, tick.wake)
                self.stats.record(tick.lateness, time.monotonic() - tick.wake, tick.missed)
        finally:
            self._stop_backend()

    def _finished(self) -> bool:
        if self._shutdown_at is None:
            return False
        at_rest = self._motion is None and not self._requests
        timed_out = time.monotonic() - self._shutdown_at > self.config.shutdown_timeout
        return at_rest or timed_out

    def _stop_backend(self) -> None:
        if self._clock is not None:
            self._clock.close()
        try:
            self.backend.stop()
        finally:
            try:
                self.backend.close()
            except Exception:  # the stop path never raises
                log.exception("backend close failed")

    async def _tick(self, t: float, wake: float) -> None:
        self._now = t
        if not await self._read(t):
            self._publish(t)
            return
        self._apply_requests(t)
        setpoint = self._motion.sample(t) if self._motion is not None else self._setpoint
        if self._check(setpoint):
            self._setpoint = setpoint
            await self._write(setpoint)
        self._advance_goal(t)
        self._publish(t)

    async def _read(self, t: float) -> bool:
        try:
            measured = await self.backend.read(t)
        except Exception as exc:  # any backend failure is a fault, never a crash
            self._fault(t, f"backend read failed: {exc}")
            return False
        if not math.isfinite(np.add.reduce(measured.q) + np.add.reduce(measured.dq)):
            self._fault(t, "backend returned non-finite joint state")
            return False
        self._measured = measured
        if self.mode is Mode.FAULT:
            self._recover(t, measured)
        return self.mode is not Mode.FAULT

    async def _write(self, setpoint: Setpoint) -> None:
        try:
            await self.backend.write(setpoint.q, setpoint.dq)
        except Exception as exc:
            self._fault(self._now, f"backend write failed: {exc}")

    def _check(self, setpoint: Setpoint) -> bool:
        """Last guard before the backend: finite and inside the position limits."""
        q = setpoint.q
        if not math.isfinite(np.add.reduce(q)):
            self._fault(self._now, "trajectory produced a non-finite setpoint")
            return False
        np.minimum(np.maximum(q, self.robot.lower, out=q), self.robot.upper, out=q)
        return True

    # -- state machine ---------------------------------------------------------

    def _apply_requests(self, t: float) -> None:
        while self._requests:
            request = self._requests.popleft()
            if request is _STOP_REQUEST:
                self._begin_stop(t, None, "stop requested")
            else:
                self._apply_goal(t, request)

    def _apply_goal(self, t: float, record: _GoalRecord) -> None:
        goal = record.goal
        if self.mode is Mode.FAULT and isinstance(goal, JointGoal):
            self._finish_goal(record, GoalStatus.ABORTED, "the arm is in fault")
            return
        if isinstance(goal, JointGoal):
            self._begin_joint_motion(t, record, goal)
        else:
            self._begin_stop(t, record, f"{goal.type} requested (goal {record.id})")

    def _begin_joint_motion(self, t: float, record: _GoalRecord, goal: JointGoal) -> None:
        try:
            motion = self.planner.to_position(self._current(t), np.array(goal.q), t, goal.speed)
        except PlanningError as exc:
            self._finish_goal(record, GoalStatus.ABORTED, str(exc))
            return
        self._replace_goal(record, GoalStatus.PREEMPTED, f"preempted by goal {record.id}")
        self._motion = motion
        self._set_status(record, GoalStatus.ACTIVE, duration=round(motion.duration, 6))
        self._set_mode(t, Mode.MOVING)

    def _begin_stop(self, t: float, record: _GoalRecord | None, reason: str) -> None:
        """Stop or hold: decelerate from the commanded state, then rest."""
        if record is None:
            if self._goal is not None and not self._goal.status.terminal:
                self._finish_goal(self._goal, GoalStatus.CANCELED, reason)
        else:
            self._replace_goal(record, GoalStatus.CANCELED, reason)
            self._set_status(record, GoalStatus.ACTIVE)
        current = self._current(t)
        if self.mode is Mode.FAULT:
            if record is not None:
                self._finish_goal(record, GoalStatus.SUCCEEDED, "the arm is in fault and holds")
            return
        if current.is_at_rest():
            self._motion = None
            self._setpoint = Setpoint.at_rest(current.q)
            self._come_to_rest(t)
            return
        self._motion = self.planner.to_rest(current, t)
        self._set_mode(t, Mode.STOPPING)

    def _advance_goal(self, t: float) -> None:
        motion = self._motion
        if motion is None:
            record = self._goal
            if record is not None and record.reached_at is not None and not record.status.terminal:
                self._settle(t, record)
            return
        if not motion.done(t):
            return
        self._motion = None
        self._setpoint = Setpoint.at_rest(motion.target)
        if self.mode is Mode.STOPPING:
            self._come_to_rest(t)
            return
        record = self._goal
        if record is None or record.status.terminal or not isinstance(record.goal, JointGoal):
            self._set_mode(t, Mode.IDLE)
            return
        record.reached_at = t
        self._settle(t, record)

    def _settle(self, t: float, record: _GoalRecord) -> None:
        """After a joint motion: succeed once measured positions are within tolerance."""
        goal = record.goal
        assert isinstance(goal, JointGoal) and record.reached_at is not None
        error = np.abs(self._measured.q - np.array(goal.q))
        if np.all(error <= self.robot.goal_tolerance):
            self._finish_goal(record, GoalStatus.SUCCEEDED)
            self._set_mode(t, Mode.IDLE)
        elif t - record.reached_at > self.robot.settle_time:
            i = int(np.argmax(error))
            self._finish_goal(
                record, GoalStatus.ABORTED,
                f"joint {self.robot.joint_names[i]} is {error[i]:.4f} rad from its target "
                f"{self.robot.settle_time} s after the motion ended "
                f"(tolerance {self.robot.goal_tolerance} rad)",
            )
            self._set_mode(t, Mode.IDLE)

    def _come_to_rest(self, t: float) -> None:
        record = self._goal
        holding = record is not None and isinstance(record.goal, HoldGoal)
        stopping = record is not None and isinstance(record.goal, StopGoal | HoldGoal)
        if stopping and record is not None and not record.status.terminal:
            self._finish_goal(record, GoalStatus.SUCCEEDED)
        self._set_mode(t, Mode.HOLDING if holding else Mode.IDLE)

    def _current(self, t: float) -> Setpoint:
        """The commanded state at loop time ``t``: where a new plan must start."""
        return self._motion.sample(t) if self._motion is not None else self._setpoint

    def _fault(self, t: float, reason: str) -> None:
        self._last_failure = t
        if self.mode is Mode.FAULT:
            return
        log.error("fault: %s", reason)
        self.faults = (reason,)
        self._motion = None
        if self._goal is not None and not self._goal.status.terminal:
            self._finish_goal(self._goal, GoalStatus.ABORTED, reason)
        self._set_mode(t, Mode.FAULT)
        self.sink.event({"kind": "fault", "t": t, "fault": reason})
        try:
            self.backend.stop()
        except Exception:
            log.exception("backend stop failed during fault")

    def _recover(self, t: float, measured: JointState) -> None:
        """The backend answers again: restart from where the arm is, at rest.

        Recovery waits :data:`RECOVERY_HOLDOFF` after the last failure so a
        flapping backend does not flood events.
        """
        if t - self._last_failure < RECOVERY_HOLDOFF:
            return
        self._setpoint = Setpoint.at_rest(measured.q)
        self._motion = None
        cleared = self.faults
        self.faults = ()
        self.sink.event({"kind": "fault_cleared", "t": t, "faults": list(cleared)})
        self._set_mode(t, Mode.IDLE)

    # -- bookkeeping -----------------------------------------------------------

    def _replace_goal(self, record: _GoalRecord, status: GoalStatus, reason: str) -> None:
        """Make ``record`` the goal in state, ending the previous one with ``status``."""
        previous = self._goal
        if previous is not None and not previous.status.terminal:
            self._finish_goal(previous, status, reason)
        self._goal = record

    def _finish_goal(self, record: _GoalRecord, status: GoalStatus, reason: str = "") -> None:
        self._set_status(record, status, reason=reason)

    def _set_status(self, record: _GoalRecord, status: GoalStatus, **extra: Any) -> None:
        record.status = status
        event: dict[str, Any] = {"kind": "goal", "t": self._now, "id": record.id,
                                 "type": record.goal.type, "status": status.value}
        event.update((k, v) for k, v in extra.items() if v != "")
        self.sink.event(event)

    def _set_mode(self, t: float, mode: Mode) -> None:
        if mode is not self.mode:
            previous, self.mode = self.mode, mode
            self.sink.event({"kind": "mode", "t": t, "mode": mode.value,
                             "previous": previous.value})

    def _publish(self, t: float) -> None:
        if self.stats.ticks % self.config.state_decimation:
            return
        self._seq += 1
        goal = None if self._goal is None else GoalRef(self._goal.id, self._goal.status.value)
        setpoint = self._setpoint
        self.sink.state(StateSample(
            t=t, seq=self._seq, mode=self.mode,
            q=self._measured.q, dq=self._measured.dq,
            q_cmd=setpoint.q, dq_cmd=setpoint.dq, ddq_cmd=setpoint.ddq,
            ee=self.kinematics.fk(self._measured.q), goal=goal,
            faults=self.faults, loop=self.stats.report,
        ))
