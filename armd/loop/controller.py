"""The fixed-rate control loop: clock, read, requests, trajectory, check, write, publish.

One tick, on the clock's grid:

1. read the measured state from the backend (a failure puts the loop in fault);
2. apply the goals and stop requests that arrived since the last tick: a
   stop first (it cancels what arrived before it), then the rest in order,
   each planned from the commanded state at this tick, so motion stays
   continuous;
3. compare the reading with the setpoint written last tick (the one it
   answers): a joint that does not follow ends the motion;
4. sample the active motion at the tick's grid time (trajectory time follows
   the wall clock: a missed tick is a longer step, not a lag);
5. check the setpoint (finite, inside position limits) and write it;
6. advance the goal's life cycle and publish state (every ``state_decimation``
   ticks) through the sink.

The loop owns the state machine (:class:`Mode`) and never knows which backend
or transport is on either side.

Requests come from other threads (the API's ingestion): :meth:`ControlLoop.submit`,
:meth:`ControlLoop.stream` and :meth:`ControlLoop.request_stop` are thread-safe and
cheap, and go through the bounded :class:`~armd.loop.inbox.Inbox`, where a stop
is a counter the next tick reads rather than a queued request.  Within a tick a
stream message followed by a newer request is never planned, so a tick's work
for requests is bounded whatever arrives.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from armd.backends.base import Backend, JointState
from armd.clock import PeriodicClock, make_clock
from armd.collision.model import CollisionModel, Nearest
from armd.errors import BackendError, RequestError
from armd.kinematics import Kinematics, Pose
from armd.loop.commands import (
    Goal,
    GoalStatus,
    GripperGoal,
    HoldGoal,
    JointGoal,
    Mode,
    PathGoal,
    StopGoal,
)
from armd.loop.follow import TrackingMotion
from armd.loop.gripper import GripperChannel
from armd.loop.inbox import Inbox
from armd.loop.protection import Protector, temperature_of
from armd.loop.stats import LoopReport, LoopStats
from armd.loop.stream import (
    StreamCommand,
    StreamSession,
    TwistSolver,
    VelocityTracker,
)
from armd.robot import FloatArray, Robot
from armd.trajectory import (
    KinematicLimits,
    Motion,
    PathMotion,
    PlanningError,
    Setpoint,
    TrajectoryPlanner,
)

log = logging.getLogger(__name__)

BoolArray = np.typing.NDArray[np.bool_]

#: Time the backend must work again after a failure before the fault clears [s].
RECOVERY_HOLDOFF = 0.5
#: Messages of one tracked stream a tick puts on its timeline at most (the newest):
#: a burst after a stall fits, a flood cannot starve the loop [-].
TRACKED_PER_TICK = 4
#: After this long [s] of ticks the loop says whether it keeps its rate.
RATE_CHECK = 2.0
#: Share of the grid's ticks missed, and of the period a median tick may cost, beyond
#: which the rate is too high [-].
MISSED_SHARE, BUSY_SHARE = 0.02, 0.8
#: How long a joint at rest may stay beyond the following tolerance before it is a fault [s].
HOLD_DEBOUNCE = 0.25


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
        park_timeout: longest wait for the arm to park on shutdown [s].
    """

    rate: float
    state_decimation: int = 1
    clock: str = "timerfd"
    spin: float = 0.0
    shutdown_timeout: float = 5.0
    park_timeout: float = 30.0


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
        goal: the latest arm goal, or None.
        gripper_goal: the latest gripper goal, or None.
        faults: active fault descriptions.
        loop: timing report.
        backend: the backend's own health report (a servo bus's), or None.
        stream: the stream followed (or the last one), or None.
        stops: stop requests applied so far (a stop shows here even when a
            later goal of the same tick moves the arm again).
        protection: torque limits, released and hot joints, the grasp held.
        collision: the closest pair of bodies at the commanded joints (``bodies``,
            ``distance`` [m], ``margin`` [m]), or None without collision checking.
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
    gripper_goal: GoalRef | None
    faults: tuple[str, ...]
    loop: LoopReport
    backend: dict[str, Any] | None = None
    stream: dict[str, Any] | None = None
    stops: int = 0
    protection: dict[str, Any] | None = None
    collision: dict[str, Any] | None = None


class LoopSink(Protocol):
    """Where the loop's output goes (the API layer implements it)."""

    def state(self, sample: StateSample) -> None:
        """Publish one state sample; must not block."""

    def event(self, event: dict[str, Any]) -> None:
        """Publish one event (goal status, mode change, fault); must not block."""


class _GoalRecord:
    """A goal being tracked through its life cycle."""

    __slots__ = ("goal", "id", "reached_at", "status", "target")

    goal: Goal

    def __init__(self, goal_id: int, goal: Goal) -> None:
        self.id = goal_id
        self.goal = goal
        self.status = GoalStatus.ACCEPTED
        self.target: FloatArray | None = None  # where a motion goal ends [rad]
        self.reached_at: float | None = None  # loop time the motion ended [s]


#: The stream guard plans a stop once the arm is this close to the margin [m] ...
GUARD_ZONE = 0.1
#: ... and holds the stream if that stop would end less than this beyond the margin [m].
GUARD_ALLOWANCE = 0.002
#: A held stream resumes when its heading, followed until no point of the robot moves
#: more than RESUME_LOOKAHEAD [m], takes the nearest pair RESUME_GAIN [m] farther apart.
RESUME_LOOKAHEAD = 0.002
RESUME_GAIN = 0.0002
#: A pair counts as closing in when it comes nearer than this since the last tick [m].
CLOSING_TOLERANCE = 1e-9
#: A velocity or twist stream closing in is slowed over this distance before the
#: margin plus GUARD_ALLOWANCE [m], down to SLOWDOWN_FLOOR of its velocity there.
SLOWDOWN_DISTANCE = 0.05
SLOWDOWN_FLOOR = 0.1
#: Requests (goals, stream messages) waiting for the next tick beyond which new ones
#: are refused (goals) or dropped and counted (stream messages).
MAX_PENDING_GOALS = 64
#: Ended stream sessions remembered (their late messages are ignored).
CLOSED_SESSIONS = 64


def _first_goal_id() -> int:
    """First goal id of this run: the wall clock [ms] x 1000.

    Ids of one daemon run are then never mistaken for those of an earlier run by a
    client that stayed connected across a restart.
    """
    return time.time_ns() // 1_000_000 * 1000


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
        self.internal_errors = 0
        self.stream_ignored = 0  # stream messages of no known session that were ignored
        #: called with (lateness, compute) [s] right after each tick (e.g. garbage collection)
        self.after_tick: Callable[[float, float], None] | None = None
        #: the collision model whose nearest pair state reports (None: not checked); the
        #: API swaps in another when the scene changes (one reference: no lock)
        self.collision: CollisionModel | None = None
        self._stream_distance: float | None = None  # the nearest pair's, last streamed tick [m]
        #: the stop from the stream's last setpoint, known to end clear (see _guard_stream)
        self._kept_stop: Motion | None = None
        #: every pair's distance at the last streamed tick [m] (which pairs close in)
        self._stream_distances: FloatArray | None = None
        #: (model, q's bytes, its nearest pair, every pair's distance or None when no pair is
        #: within the guard's zone): the guard's query, reused by state in the same tick
        self._nearest_memo: tuple[CollisionModel, bytes, Nearest | None,
                                  FloatArray | None] | None = None
        self._clock: PeriodicClock | None = None
        self._inbox: Inbox[_GoalRecord | StreamCommand] = Inbox(MAX_PENDING_GOALS)
        self._applied_epoch = 0  # stops the ticks have applied
        self._reanchor = False  # an abort: rest where the arm is, not where it was told
        self._ids = itertools.count(_first_goal_id())  # next() is atomic: any thread
        self._goal: _GoalRecord | None = None  # the arm's
        self._motion: Motion | PathMotion | VelocityTracker | TrackingMotion | None = None
        self._gripper = None if robot.gripper is None else GripperChannel(robot)
        self._gripper_goal: _GoalRecord | None = None
        self._protector = Protector(robot, backend, sink.event)
        self._stream: StreamSession | None = None
        self._closed_sessions: deque[tuple[str, str]] = deque(maxlen=CLOSED_SESSIONS)
        self._twist = TwistSolver(kinematics, robot.max_velocity,
                                  np.zeros(robot.dof, dtype=bool) if self._gripper is None
                                  else np.arange(robot.dof) == self._gripper.index)
        self._rest_mode = Mode.IDLE  # where the current stop or hold ends
        self._setpoint = Setpoint.at_rest(np.zeros(robot.dof))
        self._bounds = (robot.lower, robot.upper)  # where a setpoint may go [rad]
        self._outside_limits = False
        self._measured = JointState(np.zeros(robot.dof), np.zeros(robot.dof))
        self._shutdown_at: float | None = None
        self._parking: _GoalRecord | None = None  # the park goal of a shutdown
        self._seq = 0
        self._now = 0.0
        self._last_failure = -math.inf
        self._drifting_since: float | None = None  # a joint at rest beyond tolerance since [s]
        self.started = asyncio.Event()

    @property
    def commanded(self) -> Setpoint:
        """The latest commanded state (positions, velocities, accelerations): a goal's start."""
        return self._setpoint

    @property
    def commanded_q(self) -> tuple[float, ...]:
        """The latest commanded joint positions [rad] (the default IK seed)."""
        return tuple(float(x) for x in self._setpoint.q)

    @property
    def stop_epoch(self) -> int:
        """How many stops were requested so far: stamp a request with it when it arrives."""
        return self._inbox.stop_epoch

    @property
    def stream_dropped(self) -> int:
        """Stream messages dropped or replaced in the inbox before a tick took them."""
        return self._inbox.dropped

    # -- requests (thread-safe: called from the API's threads) ---------------------

    def submit(self, goal: Goal, epoch: int | None = None) -> int:
        """Queue a validated goal for the next tick and return its id.

        Args:
            goal: the goal.
            epoch: the :attr:`stop_epoch` when the request arrived (default: now);
                a stop requested since then cancels the goal.

        Raises:
            RequestError: the arm cannot take goals now (fault, shutting down, flooded).
        """
        if self._shutdown_at is not None:
            raise RequestError("unavailable", "the daemon is shutting down")
        if self.mode is Mode.FAULT and not isinstance(goal, StopGoal | HoldGoal):
            raise RequestError("unavailable", f"the arm is in fault: {'; '.join(self.faults)}")
        record = _GoalRecord(next(self._ids), goal)
        if not self._inbox.add(record, epoch):
            raise RequestError("unavailable", f"{MAX_PENDING_GOALS} requests are already "
                               "waiting for the next tick")
        return record.id

    async def wait_running(self, runner: asyncio.Task[None]) -> None:
        """Wait for the first tick of :meth:`run` (in ``runner``), or re-raise why it failed.

        Raises:
            BackendError: the loop ended before its first tick without an error of its own.
        """
        waiter = asyncio.create_task(self.started.wait())
        await asyncio.wait({waiter, runner}, return_when=asyncio.FIRST_COMPLETED)
        if runner.done():
            waiter.cancel()
            runner.result()  # raises the start-up error
            raise BackendError("the control loop ended before it started")

    def stream(self, command: StreamCommand, epoch: int | None = None) -> None:
        """Follow a stream message from the next tick.

        Of a session's messages waiting for the same tick only the newest
        counts, except for tracked ones (every target goes on the timeline).

        Args:
            command: the validated message.
            epoch: the :attr:`stop_epoch` when it arrived (default: now).
        """
        def compare(last: _GoalRecord | StreamCommand) -> str:
            if not isinstance(last, StreamCommand) or last.key != command.key \
                    or command.tracked:  # a timeline needs every target
                return "add"
            return "replace" if command.seq > last.seq else "drop"

        self._inbox.add_latest(command, epoch, compare)

    def request_stop(self) -> int:
        """Stop at the next tick, jerk-limited; always obeyed, whatever the mode.

        Returns:
            The new :attr:`stop_epoch`.
        """
        return self._inbox.request_stop()

    def _push(self, record: _GoalRecord) -> None:
        """Queue a goal of the loop's own (a park), after any stop already requested."""
        self._inbox.add(record)

    def request_shutdown(self) -> None:
        """Stop (or park, as the robot's ``on_shutdown`` says), then end :meth:`run`.

        Decelerating is bounded by ``shutdown_timeout``, parking by
        ``park_timeout``.  With ``torque_off_when_parked`` the backend's torque
        goes off only once the park goal has succeeded: an arm that could not
        get there keeps holding.
        """
        if self._shutdown_at is not None:
            return
        self._shutdown_at = time.monotonic()
        policies = self.robot.policies
        if policies.on_shutdown == "park" and self.mode is not Mode.FAULT:
            self._parking = self._park_record()
            self._push(self._parking)
            return
        self.request_stop()

    def _park_record(self) -> _GoalRecord:
        """A goal to the robot's park pose, at its park speed, with a fresh id."""
        policies = self.robot.policies
        park = JointGoal(policies.park or self.robot.home, policies.park_speed, type="park")
        record = _GoalRecord(next(self._ids), park)
        return record

    # -- running ---------------------------------------------------------------

    async def run(self) -> None:
        """Connect the backend and tick until shutdown; always leaves the arm stopped."""
        try:
            initial = await self.backend.connect()
            self._measured = initial
            self._setpoint = Setpoint.at_rest(initial.q)  # first setpoint = measured: no jump
            self._set_bounds(initial.q)
            self._warn_outside_limits(initial.q)
            self._protector.start()
            self._clock = make_clock(self.config.rate, self.config.clock, self.config.spin)
            self._clock.start()
            self.started.set()
            while not self._finished():
                tick = await self._clock.wait()
                try:
                    await self._tick(tick.time)
                except Exception as exc:  # a bug must not take the arm down with it
                    self._internal_error(tick.time, exc)
                compute = time.monotonic() - tick.wake
                self.stats.record(tick.lateness, compute, tick.missed)
                if self.stats.ticks == round(RATE_CHECK * self.config.rate):
                    self._check_rate(tick.time)
                if self.after_tick is not None:  # between ticks: never counted as compute
                    self.after_tick(tick.lateness, compute)
        finally:
            self._stop_backend()

    def _check_rate(self, t: float) -> None:
        """Say so, once, when the loop cannot keep its rate (too high for this machine).

        Judged after :data:`RATE_CHECK` seconds of ticks: more than
        :data:`MISSED_SHARE` of the grid's ticks missed, or a median tick
        costing more than :data:`BUSY_SHARE` of the period.
        """
        report = self.stats.report
        grid = report.ticks + report.missed
        missed = report.missed / grid if grid else 0.0
        busy = report.compute_us.p50 * 1e-6 * self.config.rate
        if missed <= MISSED_SHARE and busy <= BUSY_SHARE:
            return
        message = (f"the loop cannot keep {self.config.rate:g} Hz on this machine: "
                   f"{missed:.0%} of the ticks missed, a tick costs "
                   f"{report.compute_us.p50:.0f} us of its {1e6 / self.config.rate:.0f} us "
                   f"(median); lower --rate")
        log.warning("%s", message)
        self.sink.event({"kind": "loop", "t": t, "status": "overloaded", "message": message})

    def _finished(self) -> bool:
        if self._shutdown_at is None:
            return False
        elapsed = time.monotonic() - self._shutdown_at
        parking = self._parking
        if parking is not None:
            if not parking.status.terminal and elapsed <= self.config.park_timeout:
                return False
            self._parking = None
            if parking.status is GoalStatus.SUCCEEDED:
                self._relax_when_parked()
            else:  # not parked: stop where it is and keep torque on
                self._shutdown_at = time.monotonic()
                self.request_stop()
                return False
        gripper_moving = self._gripper is not None and self._gripper.motion is not None
        at_rest = (self._motion is None and not gripper_moving and not len(self._inbox)
                   and self._applied_epoch == self.stop_epoch)
        return at_rest or elapsed > self.config.shutdown_timeout

    def _relax_when_parked(self) -> None:
        """Parked: switch the torque off if the robot asks for it (only now, never before)."""
        if not self.robot.policies.torque_off_when_parked:
            return
        try:
            relaxed = self.backend.relax()
        except Exception:  # the stop path never raises
            log.exception("switching the torque off failed; the arm keeps holding")
            return
        log.info("parked; torque %s", "off" if relaxed else "kept: the backend cannot release")

    def _stop_backend(self) -> None:
        if self._clock is not None:
            self._clock.close()
        try:
            self.backend.stop()
        except Exception:  # the stop path never raises
            log.exception("backend stop failed")
        try:
            self.backend.close()
        except Exception:
            log.exception("backend close failed")

    async def _tick(self, t: float) -> None:
        self._now = t
        measured = await self._read(t)
        if measured is not None and self.mode is Mode.FAULT:
            await self._try_recover(t, measured)
        self._apply_requests(t)  # also in fault: goals get their answer, stops succeed
        if self.mode is not Mode.FAULT:
            self._protect(t)
            self._check_following(t)  # the reading answers the setpoint written last tick
            setpoint = self._current(t)
            if self.mode is Mode.STREAMING:
                setpoint = self._guard_stream(t, setpoint)
            if self._check(setpoint):
                self._setpoint = setpoint
                await self._write(setpoint)
            self._advance_goal(t)
            self._advance_gripper(t)
        self._publish(t)

    async def _read(self, t: float) -> JointState | None:
        try:
            measured = await self.backend.read(t)
        except Exception as exc:  # any backend failure is a fault, never a crash
            self._fault(t, f"backend read failed: {exc}")
            return None
        if not math.isfinite(np.add.reduce(measured.q) + np.add.reduce(measured.dq)):
            self._fault(t, "backend returned non-finite joint state")
            return None
        self._measured = measured
        return measured

    async def _write(self, setpoint: Setpoint) -> bool:
        try:
            await self.backend.write(setpoint.q, setpoint.dq)
        except Exception as exc:
            self._fault(self._now, f"backend write failed: {exc}")
            return False
        return True

    def _check(self, setpoint: Setpoint) -> bool:
        """Last guard before the backend: finite, and never further outside a limit.

        A setpoint is kept inside the position limits, except that an arm found
        outside them (at start-up, after a fault) is commanded where it is and
        may only move back in: clamping it would be a jump.
        """
        q = setpoint.q
        if not math.isfinite(np.add.reduce(q)):
            self._fault(self._now, "trajectory produced a non-finite setpoint")
            return False
        low, high = self._bounds
        np.clip(q, low, high, out=q)
        if self._outside_limits:  # the bounds follow the arm back inside the limits
            self._set_bounds(q)
        return True

    def _set_bounds(self, q: FloatArray) -> None:
        """Setpoint bounds: the position limits, widened to include ``q`` where it is outside."""
        lower, upper = self.robot.lower, self.robot.upper
        self._outside_limits = bool(np.any((q < lower) | (q > upper)))
        self._bounds = (np.minimum(lower, q), np.maximum(upper, q))

    def _warn_outside_limits(self, q: FloatArray) -> None:
        outside = (q < self.robot.lower) | (q > self.robot.upper)
        for i in np.flatnonzero(outside):
            joint = self.robot.joints[i]
            log.warning("joint %s starts at %.4f rad, outside its limits [%g, %g] rad: it is "
                        "held there; the next goal brings it back", joint.name, q[i],
                        *joint.position)

    # -- state machine ---------------------------------------------------------

    def _apply_requests(self, t: float) -> None:
        """Apply what arrived since the last tick: a stop first, then the rest in order.

        What arrived before the latest stop is canceled (goals) or ignored
        (stream messages).  A joint goal or a stream message followed by a
        request that replaces it in the same batch is never planned: planning
        it only to replace it within the tick would waste the tick.
        """
        batch, epoch = self._inbox.take()
        if epoch != self._applied_epoch:
            self._applied_epoch = epoch
            for arrived, request in batch:
                if arrived < epoch:
                    self._drop_before_stop(request)
            batch = [entry for entry in batch if entry[0] >= epoch]
            self._begin_stop(t, None, "stop requested")
        requests = [request for _, request in batch]
        for i, request in enumerate(requests):
            later = _superseding(request, requests[i + 1:])
            if isinstance(request, StreamCommand):
                if later is None:
                    self._apply_stream(t, request)
                else:
                    self._count_ignored(request.key)
            elif later is None:
                self._apply_goal(t, request)
            else:
                self._set_status(request, GoalStatus.PREEMPTED,
                                 reason=f"preempted by goal {later.id}")

    def _drop_before_stop(self, request: _GoalRecord | StreamCommand) -> None:
        """A request that arrived before a stop: never followed."""
        if isinstance(request, StreamCommand):
            self._count_ignored(request.key)
        elif isinstance(request.goal, StopGoal):  # the stop that followed does what it asked
            self._set_status(request, GoalStatus.SUCCEEDED)
        else:
            self._set_status(request, GoalStatus.CANCELED, reason="a stop arrived after it")

    def _apply_goal(self, t: float, record: _GoalRecord) -> None:
        goal = record.goal
        if isinstance(goal, JointGoal | PathGoal | GripperGoal) and self.mode is Mode.FAULT:
            self._set_status(record, GoalStatus.ABORTED, reason="the arm is in fault: "
                             + "; ".join(self.faults))
        elif isinstance(goal, JointGoal | PathGoal | GripperGoal) and (
                hot := self._protector.too_hot(gripper=isinstance(goal, GripperGoal))):
            self._set_status(record, GoalStatus.ABORTED, reason=f"refused: {hot}")
        elif isinstance(goal, GripperGoal):
            self._begin_gripper(t, record, goal)
        elif isinstance(goal, JointGoal):
            self._begin_joint_motion(t, record, goal)
        elif isinstance(goal, PathGoal):
            self._begin_path(t, record, goal)
        else:
            self._begin_stop(t, record, f"{goal.type} requested (goal {record.id})")

    def _begin_joint_motion(self, t: float, record: _GoalRecord, goal: JointGoal) -> None:
        try:
            motion = self.planner.to_position(self._current(t), np.array(goal.q), t, goal.speed)
        except PlanningError as exc:
            self._set_status(record, GoalStatus.ABORTED, reason=str(exc))
            return
        if goal.type != "pose":  # it names every joint: the gripper's too
            self._release_gripper(f"preempted by goal {record.id}")
        self._activate(t, record, motion)

    def _begin_gripper(self, t: float, record: _GoalRecord, goal: GripperGoal) -> None:
        """Move the gripper on its own trajectory; the arm's motion goes on."""
        assert self._gripper is not None  # the API refuses gripper goals without one
        try:
            motion = self._gripper.move(self._current(t), goal.position, t, goal.speed)
        except PlanningError as exc:
            self._set_status(record, GoalStatus.ABORTED, reason=str(exc))
            return
        previous = self._gripper_goal
        if previous is not None and not previous.status.terminal:
            self._set_status(previous, GoalStatus.PREEMPTED,
                             reason=f"preempted by goal {record.id}")
        self._gripper_goal = record
        self._protector.gripper_moves()
        record.target = motion.target
        self._set_status(record, GoalStatus.ACTIVE, duration=round(motion.duration, 6))

    def _release_gripper(self, reason: str, status: GoalStatus = GoalStatus.PREEMPTED) -> None:
        """The arm's motion drives the gripper joint again; a gripper goal still on ends."""
        if self._gripper is not None:
            self._gripper.release()
        record = self._gripper_goal
        if record is not None and not record.status.terminal:
            self._set_status(record, status, reason=reason)

    def _begin_path(self, t: float, record: _GoalRecord, goal: PathGoal) -> None:
        """Play a precomputed path; it was planned from the commanded pose at rest."""
        current, arm = self._current(t), self._arm_joints()
        start = goal.q[0]
        at_rest = Setpoint(current.q[arm], current.dq[arm], current.ddq[arm]).is_at_rest()
        if not at_rest or np.max(np.abs(current.q[arm] - start[arm])) > 1e-6:
            self._set_status(record, GoalStatus.ABORTED, reason="the arm moved while the path "
                             "was planned; send the move again from rest")
            return
        self._activate(t, record, PathMotion(goal.q, t, goal.dt))

    def _activate(self, t: float, record: _GoalRecord, motion: Motion | PathMotion) -> None:
        self._end_stream(t, f"preempted by goal {record.id}")
        self._protector.arm_moves()
        self._replace_goal(record, GoalStatus.PREEMPTED, f"preempted by goal {record.id}")
        self._motion = motion
        record.target = motion.target
        self._set_status(record, GoalStatus.ACTIVE, duration=round(motion.duration, 6),
                         target=[round(float(x), 6) for x in motion.target])
        self._set_mode(t, Mode.MOVING)

    def _begin_stop(self, t: float, record: _GoalRecord | None, reason: str,
                    close_stream: bool = True, anchor: BoolArray | None = None) -> None:
        """Stop or hold: decelerate from the commanded state, then rest.

        Args:
            t: loop time [s].
            record: the stop or hold goal, or None for a stop request.
            reason: why, for the goal it ends.
            close_stream: end the stream session for good (not after the watchdog).
            anchor: joints (a mask) that did not follow their command: they stop
                where they are measured, at rest, and the rest re-anchors at the
                end, so releasing a blocked joint never makes it lunge.
        """
        if record is None:
            if self._goal is not None and not self._goal.status.terminal:
                self._set_status(self._goal, GoalStatus.CANCELED, reason=reason)
        else:
            self._replace_goal(record, GoalStatus.CANCELED, reason)
            self._set_status(record, GoalStatus.ACTIVE)
        self._stop_gripper(t, reason)
        self._end_stream(t, reason, close=close_stream)
        holding = record is not None and isinstance(record.goal, HoldGoal)
        self._rest_mode = Mode.HOLDING if holding else Mode.IDLE
        if self.mode is Mode.FAULT:  # the backend already holds the arm where it is
            if record is not None:
                self._set_status(record, GoalStatus.SUCCEEDED, reason="the arm is in fault; "
                                 "the backend holds it")
            return
        current = self._current(t)
        if anchor is not None:
            current = self._anchored(current, anchor)
            self._reanchor = True
        if current.is_at_rest():
            self._motion = None
            self._setpoint = Setpoint.at_rest(current.q)
            self._come_to_rest(t)
            return
        self._motion = self.planner.to_rest(current, t)
        self._set_mode(t, Mode.STOPPING)

    def _anchored(self, setpoint: Setpoint, joints: BoolArray) -> Setpoint:
        """``setpoint`` with ``joints`` (a mask) moved to where they are measured, at rest.

        Never beyond the setpoint bounds: a joint pushed past its limit is
        commanded at the limit.
        """
        q, dq, ddq = setpoint.q.copy(), setpoint.dq.copy(), setpoint.ddq.copy()
        low, high = self._bounds
        q[joints] = np.clip(self._measured.q[joints], low[joints], high[joints])
        dq[joints] = 0.0
        ddq[joints] = 0.0
        return Setpoint(q, dq, ddq)

    def _reanchor_at_rest(self) -> None:
        """After an abort, at rest: a joint still away from its command is commanded where it is.

        Only joints further than the goal tolerance move their command: the
        others keep theirs (re-anchoring a joint that merely sags under load
        would let it sag further).
        """
        self._reanchor = False
        away = np.abs(self._measured.q - self._setpoint.q) > self.robot.goal_tolerance
        if self._gripper is not None:
            away[self._gripper.index] = False  # its grasp is held on purpose
        if np.any(away):
            self._setpoint = self._anchored(self._setpoint, away)
            names = [self.robot.joint_names[i] for i in np.flatnonzero(away)]
            log.info("re-anchored %s where measured after the abort", ", ".join(names))

    def _stop_gripper(self, t: float, reason: str) -> None:
        if self._gripper is not None:
            self._gripper.stop(t)
        record = self._gripper_goal
        if record is not None and not record.status.terminal:
            self._set_status(record, GoalStatus.CANCELED, reason=reason)

    def _protect(self, t: float) -> None:
        """Stall and heat protection (:mod:`armd.loop.protection`) on this tick's reading."""
        protector, measured = self._protector, self._measured
        for joint in protector.heat(t, measured):
            self._overheated(t, joint)
        for joint in protector.stalled(t, measured):
            self._release_stalled(t, joint)
        protector.settle(t, measured)

    def _arm_in_motion(self) -> bool:
        """Whether a goal (moving or settling) or a stream drives the arm."""
        record = self._goal
        return self.mode is Mode.STREAMING or (
            self.mode is Mode.MOVING and record is not None and not record.status.terminal)

    def _end_arm_motion(self, t: float, reason: str, anchor: BoolArray | None = None) -> None:
        """Abort the goal or end the stream driving the arm; stop, jerk-limited."""
        record = self._goal
        if self.mode is Mode.MOVING and record is not None and not record.status.terminal:
            log.warning("goal %d aborted: %s", record.id, reason)
            self._set_status(record, GoalStatus.ABORTED, reason=reason)
        self._begin_stop(t, None, reason, anchor=anchor)

    def _release_stalled(self, t: float, joint: int) -> None:
        """A stalled joint is commanded where it is (the push ends); its motion ends."""
        measured = self._measured
        reason = self._protector.stall_reason(joint, measured)
        log.warning("%s", reason)
        assert measured.load is not None
        self.sink.event({"kind": "protection", "t": t, "status": "stalled",
                         "joint": self.robot.joint_names[joint],
                         "load": round(abs(float(measured.load[joint])), 3),
                         "temperature": temperature_of(measured, joint), "message": reason})
        mask: BoolArray = np.arange(self.robot.dof) == joint
        if self._arm_in_motion():
            self._end_arm_motion(t, reason, anchor=mask)
        elif self.mode is Mode.STOPPING:
            self._reanchor = True  # at rest it is commanded where it is
        else:
            self._setpoint = self._anchored(self._setpoint, mask)

    def _overheated(self, t: float, joint: int) -> None:
        """A servo at its temperature limit: the goals that drive it end."""
        degrees = temperature_of(self._measured, joint) or math.nan
        name = self.robot.joint_names[joint]
        reason = (f"joint {name}'s servo is at {degrees:.0f} °C, at or over max_temperature "
                  f"{self.robot.protection.max_temperature:g} °C")
        log.warning("%s", reason)
        channel = self._gripper
        gripper = channel is not None and joint == channel.index
        released = ""
        if channel is not None and gripper:
            record = self._gripper_goal
            if record is not None and not record.status.terminal:
                self._set_status(record, GoalStatus.ABORTED, reason=reason)
            if self._protector.holding or channel.motion is not None:
                channel.hold_at(self._measured.q[joint])  # the squeeze ends
                self._protector.holding = False
                released = "; the gripper is commanded where it is, its grasp loosened"
        elif self._arm_in_motion():
            self._end_arm_motion(t, reason)
        self.sink.event({"kind": "protection", "t": t, "status": "hot", "joint": name,
                         "temperature": degrees, "message": reason + released})

    def _check_following(self, t: float) -> None:
        """Stop a motion the arm does not follow (blocked, overloaded, a collision).

        The measured pose lagging the command by more than the robot's
        ``following_tolerance`` ends the goal or the stream with a jerk-limited
        stop.  The gripper joint is not watched: an object it closes on stops
        it by design.
        """
        if not self._arm_in_motion():
            self._check_holding(t)
            return
        self._drifting_since = None
        reason = self._lagging_joint()
        record = self._goal
        if not reason and self.mode is Mode.MOVING and record is not None \
                and isinstance(record.goal, PathGoal):
            line = record.goal.line
            reason = "" if line is None else self._off_the_line(line)
        if reason:
            self._end_arm_motion(t, reason, anchor=self._lagging_mask())

    def _check_holding(self, t: float) -> None:
        """Fault when the arm at rest stays away from its command (it cannot hold itself).

        A joint further than ``following_tolerance`` from its command for
        :data:`HOLD_DEBOUNCE` while no motion is commanded (servos too weak for
        the load, a joint blocked or pushed away) is a fault naming the joint:
        the state must not say ``idle`` over an arm that is falling.
        """
        if self.mode is Mode.STOPPING or self.mode is Mode.FAULT:
            self._drifting_since = None
            return
        reason = self._lagging_joint()
        if not reason:
            self._drifting_since = None
            return
        if self._drifting_since is None:
            self._drifting_since = t
        elif t - self._drifting_since >= HOLD_DEBOUNCE:
            self._drifting_since = None
            self._fault(t, reason.replace("tracking failed", "holding failed", 1)
                        + f" at rest for {HOLD_DEBOUNCE:g} s: the servos cannot hold it "
                          "(too weak for the load?), or it is blocked or pushed")

    def _following_error(self) -> FloatArray:
        """|measured - commanded| per joint [rad], the gripper's counted as 0."""
        error: FloatArray = np.abs(self._measured.q - self._setpoint.q)
        if self._gripper is not None:
            error[self._gripper.index] = 0.0
        return error

    def _lagging_mask(self) -> BoolArray:
        """Joints that do not follow: further from their command than half the tolerance.

        A joint that merely lags a fast motion stays well inside that and is
        braked from its command as usual (anchoring it would be a jump).
        """
        mask: BoolArray = self._following_error() > 0.5 * self.robot.following_tolerance
        return mask

    def _lagging_joint(self) -> str:
        """Why a joint is too far from its command, or ''."""
        error = self._following_error()
        i = int(np.argmax(error))
        if error[i] <= self.robot.following_tolerance:
            return ""
        return (f"tracking failed: joint {self.robot.joint_names[i]} is {error[i]:.3f} "
                f"rad from its command (tolerance {self.robot.following_tolerance} rad)")

    def _off_the_line(self, line: FloatArray) -> str:
        """Why the measured tool is too far from a straight line's segment, or ''."""
        p = self.kinematics.fk(self._measured.q).p
        start, direction = line[0], line[1] - line[0]
        squared = float(direction @ direction)
        along = 0.0 if squared < 1e-18 else min(max((p - start) @ direction / squared, 0.0), 1.0)
        off = float(np.linalg.norm(p - start - along * direction))
        tolerance = self.robot.cartesian.path_tolerance
        if off <= tolerance:
            return ""
        return (f"tracking failed: the tool is {1000 * off:.1f} mm off the line "
                f"(path_tolerance {1000 * tolerance:g} mm)")

    def _advance_goal(self, t: float) -> None:
        motion = self._motion
        if self.mode is Mode.STREAMING:
            self._watch_stream(t)
            if self.mode is Mode.STREAMING and motion is not None and motion.done(t):
                self._motion = None  # at the streamed target: stay there, streaming
                self._setpoint = Setpoint.at_rest(motion.target)
                if self._gripper is not None:
                    self._gripper.apply(self._setpoint, t)
            return
        if motion is None:
            record = self._goal
            if record is not None and record.reached_at is not None and not record.status.terminal:
                self._settle(t, record)
            return
        if not motion.done(t):
            return
        self._motion = None
        self._setpoint = Setpoint.at_rest(motion.target)
        if self._gripper is not None:  # a gripper on its own channel may still be moving
            self._gripper.apply(self._setpoint, t)
        if self.mode is Mode.STOPPING:
            self._come_to_rest(t)
            return
        record = self._goal
        if record is None or record.status.terminal or record.target is None:
            self._set_mode(t, Mode.IDLE)
            return
        record.reached_at = t
        self._settle(t, record)

    def _settle(self, t: float, record: _GoalRecord) -> None:
        """After a joint motion: succeed once measured positions are within tolerance."""
        assert record.target is not None and record.reached_at is not None
        error = np.abs(self._measured.q - record.target)
        if self._gripper is not None and self._gripper.driving:
            error[self._gripper.index] = 0.0  # the gripper's own goal settles it
        if np.all(error <= self.robot.goal_tolerance):
            self._set_status(record, GoalStatus.SUCCEEDED)
            self._set_mode(t, Mode.IDLE)
        elif t - record.reached_at > self.robot.settle_time:
            i = int(np.argmax(error))
            self._set_status(
                record, GoalStatus.ABORTED,
                reason=f"joint {self.robot.joint_names[i]} is {error[i]:.4f} rad from its target "
                f"{self.robot.settle_time} s after the motion ended "
                f"(tolerance {self.robot.goal_tolerance} rad)",
            )
            self._set_mode(t, Mode.IDLE)

    def _advance_gripper(self, t: float) -> None:
        """A gripper goal succeeds within tolerance; stopped short, it grasped or was blocked.

        A ``close`` stopped by an object is a grasp as soon as the gripper is
        still and pressing (where the backend measures load), else once its
        motion has ended and ``settle_time`` passed; the grasp is then held at
        the gripper's holding torque.  Any other gripper goal stopped short is
        blocked: the gripper is commanded where it stopped.
        """
        channel, record = self._gripper, self._gripper_goal
        if channel is None:
            return
        if channel.advance(t) and record is not None and not record.status.terminal:
            record.reached_at = t
        if record is None or record.status.terminal:
            return
        assert record.target is not None and isinstance(record.goal, GripperGoal)
        closing = record.goal.command == "close"
        if closing and self._protector.grasped(t, self._measured):
            self._grasp(record, channel)
            return
        if record.reached_at is None:
            return
        error = float(abs(self._measured.q[channel.index] - record.target[0]))
        if error <= self.robot.goal_tolerance:
            self._set_status(record, GoalStatus.SUCCEEDED)
        elif t - record.reached_at > self.robot.settle_time:
            if closing:
                self._grasp(record, channel)
            else:
                self._set_status(record, GoalStatus.ABORTED,
                                 reason=f"blocked: {self._short_of(record, channel)}")
                channel.hold_at(self._measured.q[channel.index])

    def _grasp(self, record: _GoalRecord, channel: GripperChannel) -> None:
        """A close stopped by an object: it succeeds, and the grasp is held at less torque."""
        self._protector.hold_grasp()
        held = self.robot.gripper.hold_torque if self.robot.gripper is not None else 1.0
        self._set_status(record, GoalStatus.SUCCEEDED, grasped=True,
                         reason=f"grasped: {self._short_of(record, channel)}; held at "
                                f"{held:.0%} torque")

    def _short_of(self, record: _GoalRecord, channel: GripperChannel) -> str:
        """Where the gripper stopped, short of its goal's target."""
        assert record.target is not None
        q = self._measured.q[channel.index]
        return (f"stopped at {q:.3f} rad, {abs(q - record.target[0]):.3f} rad short of "
                f"{record.target[0]:.3f} rad")

    # -- streaming -------------------------------------------------------------

    def _apply_stream(self, t: float, command: StreamCommand) -> None:
        """Follow one stream message, or ignore it (and count it) when it is stale."""
        stream = self._stream
        if command.key in self._closed_sessions or self.mode is Mode.FAULT \
                or self._shutdown_at is not None or self._protector.too_hot(gripper=False):
            self._count_ignored(command.key)
            return
        if stream is not None and stream.key == command.key:
            if command.seq <= stream.seq and not (stream.active and _placed_by_stamp(command)):
                stream.ignored += 1  # older, even after a watchdog stop: never followed
                return
            if not stream.active:
                self._start_stream(t, command)
        else:
            self._start_stream(t, command)
        stream = self._stream
        assert stream is not None
        stream.seq, stream.last_at = max(stream.seq, command.seq), t
        stream.timeout = command.timeout
        stream.type = command.type
        stream.received += 1
        self._follow(t, command)

    def _start_stream(self, t: float, command: StreamCommand) -> None:
        reason = f"preempted by stream {command.session!r}"
        self._end_stream(t, f"superseded by stream {command.session!r}", close=False)
        if self._goal is not None and not self._goal.status.terminal:
            self._set_status(self._goal, GoalStatus.PREEMPTED, reason=reason)
        if command.type != "twist":  # it names every joint: the gripper's too
            self._release_gripper(reason)
        self._stream = StreamSession(command, t)
        self._stream_distance = self._stream_distances = None  # measured from its first tick
        self._kept_stop = None
        self._protector.arm_moves()
        self.sink.event({"kind": "stream", "t": t, "status": "started",
                         "session": command.session, "type": command.type})
        self._set_mode(t, Mode.STREAMING)

    def _follow(self, t: float, command: StreamCommand) -> None:
        if command.type in ("joint", "chunk") and command.track.follow == "track":
            self._track(t, command)
            return
        current = self._current(t)
        limits = self.planner.limits.scaled(command.speed)
        if command.type == "joint":
            try:
                self._set_follower(
                    t, self.planner.to_position(current, command.values, t, command.speed))
            except PlanningError as exc:
                self._end_stream(t, f"cannot follow the stream: {exc}")
                self._begin_stop(t, None, f"cannot follow the stream: {exc}")
            return
        values, frame = command.values, command.frame
        if command.type == "velocity":
            def wanted(state: Setpoint) -> FloatArray:
                return values
        else:
            def wanted(state: Setpoint) -> FloatArray:
                return self._twist(values, frame, state.q)
        tracker = self._follower()
        if isinstance(tracker, VelocityTracker):
            tracker.wanted, tracker.limits = wanted, limits
        else:
            self._set_follower(t, VelocityTracker(limits, current, t, wanted,
                                                  self.planner.limits))

    def _track(self, t: float, command: StreamCommand) -> None:
        """Put a joint or chunk message on its stream's timeline (a new tracker if need be)."""
        motion = self._follower()
        if not (isinstance(motion, TrackingMotion) and motion.key == command.key):
            motion = TrackingMotion(command.key, self.planner.limits, 1.0 / self.config.rate,
                                    self._current(t), t, command.track.delay,
                                    command.track.max_step, command.speed)
            self._set_follower(t, motion)
        refused = motion.add(command, t)
        stream = self._stream
        if stream is not None:
            stream.delay = motion.timeline.delay
            if command.type == "chunk":
                stream.covered_until = max(stream.covered_until, motion.covered_until)
        if refused and stream is not None:
            stream.dropped_targets += refused
            if t - stream.reported_at >= 1.0:  # one event a second at most
                stream.reported_at = t
                self.sink.event({"kind": "stream", "t": t, "status": "target_dropped",
                                 "session": stream.session,
                                 "dropped_targets": stream.dropped_targets,
                                 "reason": "beyond max_step from the reference, late or "
                                           "repeated"})

    def _follower(self) -> Motion | PathMotion | VelocityTracker | TrackingMotion | None:
        """What the stream's messages feed: a held stream's trial, else the arm's motion."""
        stream = self._stream
        return stream.trial if stream is not None and stream.held else self._motion

    def _set_follower(self, t: float,
                      motion: Motion | VelocityTracker | TrackingMotion) -> None:
        """Follow the stream with ``motion``, or, while the stream is held, try it."""
        stream = self._stream
        if stream is None or not stream.held:
            self._motion = motion
        elif stream.trial is not motion:
            stream.trial, stream.trial_at = motion, t

    def _watch_stream(self, t: float) -> None:
        """The watchdog: no message within the sender's timeout brings the arm to rest."""
        stream = self._stream
        if stream is None or not stream.active \
                or t - max(stream.last_at, stream.covered_until) <= stream.timeout:
            return
        reason = (f"watchdog: no stream message for {t - stream.last_at:.3f} s "
                  f"(timeout {stream.timeout:g} s"
                  + (", counted from the last chunk row" if stream.covered_until > stream.last_at
                     else "") + ")")
        log.warning("stream %r ended: %s", stream.session, reason)
        self._end_stream(t, reason, close=False)  # the sender may start again
        self._begin_stop(t, None, reason, close_stream=False)

    def _end_stream(self, t: float, reason: str, close: bool = True) -> None:
        """End the stream; ``close``: for good, its later messages are ignored.

        A session the watchdog ended (not closed) is closed by the next stop or
        goal all the same: a stop ends the session whatever state it is in.
        """
        stream = self._stream
        if stream is None:
            return
        if close and stream.key not in self._closed_sessions:
            self._closed_sessions.append(stream.key)
        if not stream.active:
            return
        stream.active, stream.reason = False, reason
        self.sink.event({"kind": "stream", "t": t, "status": "ended",
                         "session": stream.session, "reason": reason})
        if self.mode is Mode.STREAMING:
            self._set_mode(t, Mode.IDLE)

    def _count_ignored(self, key: tuple[str, str]) -> None:
        if self._stream is not None and self._stream.key == key:
            self._stream.ignored += 1
        else:
            self.stream_ignored += 1

    def _come_to_rest(self, t: float) -> None:
        if self._reanchor:
            self._reanchor_at_rest()
        record = self._goal
        if (record is not None and isinstance(record.goal, StopGoal | HoldGoal)
                and not record.status.terminal):
            self._set_status(record, GoalStatus.SUCCEEDED)
        self._set_mode(t, self._rest_mode)

    def _current(self, t: float) -> Setpoint:
        """The commanded state at loop time ``t``: where a new plan must start."""
        gripper = self._gripper
        if self._motion is not None:
            setpoint = self._motion.sample(t)
        elif gripper is not None and gripper.driving:  # written into below: a copy
            setpoint = Setpoint(self._setpoint.q.copy(), self._setpoint.dq.copy(),
                                self._setpoint.ddq.copy())
        else:
            return self._setpoint  # at rest: nothing to sample (no copy every tick)
        if gripper is not None:
            gripper.apply(setpoint, t)
        return setpoint

    def _arm_joints(self) -> npt.NDArray[np.bool_]:
        """Mask of the joints the arm's motion drives (not a gripper on its own channel)."""
        mask = np.ones(self.robot.dof, dtype=bool)
        if self._gripper is not None and self._gripper.driving:
            mask[self._gripper.index] = False
        return mask

    # -- faults ----------------------------------------------------------------

    def _fault(self, t: float, reason: str) -> None:
        """Enter fault: abort the goal, hold the arm where it is, refuse motion."""
        self._last_failure = t
        if self.mode is Mode.FAULT:
            return
        log.error("fault: %s", reason)
        self.faults = (reason,)
        self._motion = None
        self._release_gripper(reason, GoalStatus.ABORTED)
        self._setpoint = Setpoint.at_rest(self._measured.q)  # what backend.stop() commands
        self._set_bounds(self._setpoint.q)
        if self._goal is not None and not self._goal.status.terminal:
            self._set_status(self._goal, GoalStatus.ABORTED, reason=reason)
        self._set_mode(t, Mode.FAULT)
        self.sink.event({"kind": "fault", "t": t, "fault": reason})
        try:
            self.backend.stop()
        except Exception:
            log.exception("backend stop failed during fault")

    async def _try_recover(self, t: float, measured: JointState) -> None:
        """Clear the fault once the backend read for :data:`RECOVERY_HOLDOFF` and takes a command.

        The arm restarts from where it is, at rest.
        """
        if t - self._last_failure < RECOVERY_HOLDOFF:
            return
        rest = Setpoint.at_rest(measured.q)
        try:
            await self.backend.write(rest.q, rest.dq)
        except Exception as exc:
            self._last_failure = t
            log.warning("backend still failing, fault kept: %s", exc)
            return
        self._setpoint = rest
        self._set_bounds(rest.q)
        self._motion = None
        cleared, self.faults = self.faults, ()
        self.sink.event({"kind": "fault_cleared", "t": t, "faults": list(cleared)})
        self._set_mode(t, Mode.IDLE)
        if self.robot.policies.on_fault == "park" and self._shutdown_at is None:
            self._push(self._park_record())  # from where it is, jerk-limited

    def _internal_error(self, t: float, exc: Exception) -> None:
        """A bug in a tick: log it, fault (the backend holds the arm), keep ticking."""
        self.internal_errors += 1
        log.error("internal error in a tick", exc_info=exc)
        try:
            self._fault(t, f"internal error: {exc!r}")
        except Exception:
            log.exception("fault handling failed")
            self.backend.stop()

    # -- bookkeeping -----------------------------------------------------------

    def _replace_goal(self, record: _GoalRecord, status: GoalStatus, reason: str) -> None:
        """Make ``record`` the goal in state, ending the previous one with ``status``."""
        previous = self._goal
        if previous is not None and not previous.status.terminal:
            self._set_status(previous, status, reason=reason)
        self._goal = record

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
        goal, gripper_goal = _goal_ref(self._goal), _goal_ref(self._gripper_goal)
        setpoint = self._setpoint
        self.sink.state(StateSample(
            t=t, seq=self._seq, mode=self.mode,
            q=self._measured.q, dq=self._measured.dq,
            q_cmd=setpoint.q, dq_cmd=setpoint.dq, ddq_cmd=setpoint.ddq,
            ee=self.kinematics.fk(self._measured.q), goal=goal, gripper_goal=gripper_goal,
            faults=self.faults, loop=self.stats.report, backend=self.backend.report(),
            stream=None if self._stream is None else self._stream.to_wire(
                t, self._twist.dropped),
            stops=self._applied_epoch, protection=self._protector.report(),
            collision=self._nearest(setpoint.q),
        ))

    def _guard_stream(self, t: float, setpoint: Setpoint) -> Setpoint:
        """Hold a stream before it brings the arm within the collision margin; resume on turning.

        Every checked pair counts: the arm's own bodies, the floor and the scene.
        Each tick in which a pair within :data:`GUARD_ZONE` of the margin closes
        in plans the stop the arm would make from the stream's setpoint
        (jerk-limited, at full limits).  A setpoint is followed when that stop ends no closer than
        the margin plus :data:`GUARD_ALLOWANCE`, or no closer than the arm is
        now; its stop is then kept.  Otherwise the arm brakes along the stop
        kept from the last tick (so the stop it makes is one already known to
        end clear) and the stream is held: it stays active (its watchdog runs
        on), and its messages feed a trial follower instead of the arm.  A
        trial heading away from the nearest pair (see :meth:`_heads_away`)
        whose own stop ends clear is followed from its first tick: the stream
        resumes.  So a sender that keeps pushing leaves the arm at rest at the
        margin, one held event, and one that turns away resumes at once.
        """
        model, stream = self.collision, self._stream
        if model is None or stream is None:
            return setpoint
        if stream.held:
            setpoint = self._try_resume(t, stream, setpoint)
        else:
            closing = self._closing_distance(setpoint.q)
            setpoint = self._follow_or_hold(t, stream, setpoint, closing)
            self._slow_approach(closing)
        nearest = self._nearest_at(setpoint.q)
        self._stream_distance = None if nearest is None else nearest.distance
        self._stream_distances = None if self._nearest_memo is None else self._nearest_memo[3]
        return setpoint

    def _closing_distance(self, q: FloatArray) -> float | None:
        """The least distance [m] at ``q`` of the pairs closing in; None when none is.

        A pair closes in when it is within :data:`GUARD_ZONE` of the margin
        and came closer since the last tick.  A pair whose distance does not
        change (two bodies turning about one axis) or grows costs the tick no
        stop to plan.  On a stream's first tick, on the first in the zone (or
        with a new scene) every pair in the zone counts.
        """
        model, before = self.collision, self._stream_distances
        if model is None or self._nearest_at(q) is None or self._nearest_memo is None:
            return None
        now = self._nearest_memo[3]
        if now is None:  # no pair within the zone: their distances are not even read
            return None
        closing = now - model.margin <= GUARD_ZONE
        if before is not None and before.shape == now.shape:
            closing &= now < before - CLOSING_TOLERANCE
        return float(now[closing].min()) if closing.any() else None

    def _slow_approach(self, closing: float | None) -> None:
        """Scale a velocity or twist stream down as a pair closes in on the margin.

        The share of the wanted velocity falls linearly from 1 at
        :data:`SLOWDOWN_DISTANCE` beyond the margin plus :data:`GUARD_ALLOWANCE`
        to :data:`SLOWDOWN_FLOOR` there, where the stop takes over; moving
        away (no pair closing in) is followed at the full velocity.

        Args:
            closing: the least distance [m] of the pairs closing in, or None
                (see :meth:`_closing_distance`).
        """
        motion, model = self._motion, self.collision
        if not isinstance(motion, VelocityTracker) or model is None:
            return
        room = math.inf if closing is None else closing - model.margin - GUARD_ALLOWANCE
        motion.scale = min(1.0, max(SLOWDOWN_FLOOR, room / SLOWDOWN_DISTANCE))

    def _stop_from(self, t: float, setpoint: Setpoint) -> tuple[Motion, Nearest] | None:
        """The stop from ``setpoint`` and the nearest pair where it ends; None when not needed.

        Not needed: the arm is more than :data:`GUARD_ZONE` from the margin.

        Raises:
            PlanningError: ``setpoint`` is not finite (never one from a follower).
        """
        model, nearest = self.collision, self._nearest_at(setpoint.q)
        if model is None or nearest is None or nearest.distance - model.margin > GUARD_ZONE:
            return None
        stop = self.planner.to_rest(setpoint, t)
        end = model.nearest(stop.target)
        return None if end is None else (stop, end)

    def _ends_clear(self, end: Nearest) -> bool:
        """Whether a stop ending with ``end`` the nearest pair may be made (see _guard_stream)."""
        model, now = self.collision, self._stream_distance
        assert model is not None
        return now is None or end.distance >= min(model.margin + GUARD_ALLOWANCE, now)

    def _follow_or_hold(self, t: float, stream: StreamSession, setpoint: Setpoint,
                        closing: float | None) -> Setpoint:
        """The stream's setpoint if its stop ends clear, else the kept stop's (the stream held).

        ``closing`` is the least distance [m] of the pairs closing in at the
        setpoint, or None (see :meth:`_closing_distance`).
        """
        kept = self._kept_stop
        if closing is None:
            self._kept_stop = None
            return setpoint
        try:
            judged = self._stop_from(t, setpoint)
        except PlanningError as exc:
            return self._hold(t, stream, kept, f"collision guard: no stop can be planned: {exc}")
        if judged is None:  # far from anything
            self._kept_stop = None
            return setpoint
        stop, end = judged
        if self._ends_clear(end):
            self._kept_stop = stop
            return setpoint
        margin = self.collision.margin if self.collision is not None else 0.0
        a, b = end.bodies
        reason = (f"collision guard: a stop from the stream's next setpoint would end with {a} "
                  f"and {b} {1e3 * end.distance:.1f} mm apart; margin {1e3 * margin:g} mm")
        return self._hold(t, stream, stop if kept is None else kept, reason)

    def _hold(self, t: float, stream: StreamSession, stop: Motion | None,
              reason: str) -> Setpoint:
        """Brake along ``stop`` and hold the stream; without a stop, end it and stop."""
        self._kept_stop = None
        if stop is None:
            self._end_stream(t, reason, close=False)  # the sender may go on, away from it
            self._begin_stop(t, None, reason, close_stream=False)
            return self._current(t)
        self._motion = stop
        stream.held, stream.trial = reason, None
        self.sink.event({"kind": "stream", "t": t, "status": "held",
                         "session": stream.session, "reason": reason})
        return stop.sample(t)

    def _try_resume(self, t: float, stream: StreamSession, braking: Setpoint) -> Setpoint:
        """While held: the trial's first tick if it may be followed, else ``braking``.

        ``braking`` is the held arm's own setpoint.  A trial followed resumes the stream.
        """
        trial = stream.trial
        if trial is None or stream.trial_at >= t:  # a trial begun this tick moves next tick
            return braking
        stream.trial = None
        if not self._heads_away(trial, braking):
            return braking
        candidate = trial.sample(t)
        try:
            judged = self._stop_from(t, candidate)
        except PlanningError:
            return braking
        if judged is not None and not self._ends_clear(judged[1]):
            return braking
        self._kept_stop = None if judged is None else judged[0]
        self._motion = trial
        stream.held = ""
        self.sink.event({"kind": "stream", "t": t, "status": "resumed",
                         "session": stream.session})
        return candidate

    def _heads_away(self, trial: Motion | VelocityTracker | TrackingMotion,
                    state: Setpoint) -> bool:
        """Whether ``trial`` heads away from the nearest pair, seen from ``state``.

        Its heading (toward its target, or its wanted velocity) is followed
        from ``state`` until no point of the robot moves more than
        :data:`RESUME_LOOKAHEAD`; the nearest pair must then be at least
        :data:`RESUME_GAIN` farther apart than now.
        """
        model, now = self.collision, self._stream_distance
        if isinstance(trial, TrackingMotion):
            target = trial.timeline.last_target
            heading = None if target is None else target - state.q
        elif isinstance(trial, VelocityTracker):
            heading = trial.wanted(state)
        else:
            heading = trial.target - state.q
        if model is None or now is None or heading is None:
            return False
        size = float(np.abs(heading).sum())
        if not math.isfinite(size) or size <= 0.0:
            return False
        ahead = model.nearest(state.q + heading * (RESUME_LOOKAHEAD / model.reach / size))
        return ahead is not None and ahead.distance >= now + RESUME_GAIN

    def _nearest_at(self, q: FloatArray) -> Nearest | None:
        """The collision model's closest pair at joints ``q`` [rad], computed once per ``q``."""
        model, memo = self.collision, self._nearest_memo
        if model is None:
            return None
        key = q.tobytes()  # compared in a fraction of np.array_equal's time
        if memo is not None and memo[0] is model and memo[1] == key:
            return memo[2]
        nearest = model.nearest(q)
        near = nearest is not None and nearest.distance - model.margin <= GUARD_ZONE
        self._nearest_memo = (model, key, nearest, model.last_distances() if near else None)
        return nearest

    def _nearest(self, q: FloatArray) -> dict[str, Any] | None:
        """State's ``collision``: the closest pair of bodies at the commanded joints ``q``."""
        model = self.collision
        nearest = self._nearest_at(q)
        if model is None or nearest is None:
            return None
        return {"bodies": list(nearest.bodies), "distance": round(nearest.distance, 6),
                "points": [[round(float(x), 5) for x in point] for point in nearest.points],
                "margin": model.margin}


def _goal_ref(record: _GoalRecord | None) -> GoalRef | None:
    return None if record is None else GoalRef(record.id, record.status.value)


def _placed_by_stamp(command: StreamCommand) -> bool:
    """Whether a late message (an older ``seq``) still counts: a stamped tracked target.

    Its stamp places it, and the timeline refuses it if that time is already
    played.  Not a chunk: a late chunk would replace the rows of the newer one.
    """
    return command.tracked and command.type == "joint" and command.track.stamp is not None


def _superseding(request: _GoalRecord | StreamCommand,
                 later: list[_GoalRecord | StreamCommand]) -> Any:
    """The first later request of the same tick that replaces ``request``, or None.

    Planning a motion only to replace it within the tick would waste the tick:
    an arm motion or a stream message gives way to any later arm goal (or, for
    a stream message, a later one of any stream but a tracked message's own),
    a gripper goal to a later gripper goal, a stop or hold goal, or a goal
    naming every joint.
    """
    if isinstance(request, StreamCommand):
        own = [o for o in later if isinstance(o, StreamCommand) and o.key == request.key]
        if request.tracked and len(own) >= TRACKED_PER_TICK:
            return own[0]  # a flood: the newest few of a tick are enough
        for other in later:
            if isinstance(other, StreamCommand) and other.key == request.key and request.tracked:
                continue  # a timeline needs every target of its stream
            if isinstance(other, StreamCommand) or not isinstance(other.goal, GripperGoal):
                return other
        return None
    goal = request.goal
    if not isinstance(goal, JointGoal | PathGoal | GripperGoal):
        return None
    for other_request in later:
        if isinstance(other_request, StreamCommand):
            continue  # it may be ignored: the goal is applied, then preempted if need be
        other_goal = other_request.goal
        if isinstance(goal, GripperGoal):
            takes_gripper = (isinstance(other_goal, GripperGoal | StopGoal | HoldGoal)
                             or (isinstance(other_goal, JointGoal) and other_goal.type != "pose"))
            if takes_gripper:
                return other_request
        elif not isinstance(other_goal, GripperGoal):
            return other_request
    return None
