"""The daemon's zenoh side: declares the arm's keys and bridges them to the loop.

zenoh runs callbacks on its own threads.  Each callback does one thing: hand
the query or sample to the asyncio loop with ``call_soon_threadsafe``.  All
decoding, validation, loop calls and replies then happen on the loop's thread,
between ticks, so the control loop needs no locks.  Publishing uses
``CongestionControl.DROP``: a slow subscriber loses samples, it never blocks a
tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

import zenoh

from armd import __version__
from armd.api import worker
from armd.api.codec import ENCODING, MAX_COMMAND_BYTES, decode_map, encode, show
from armd.api.control import Arbiter, Client, Lease, parse_client
from armd.api.keys import PROTOCOL, Keys
from armd.api.validate import STREAM_TYPES, LinearGoal, PoseGoal, parse_goal, parse_stream
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.kinematics.service import KinematicsService, plan_line, solve_ik
from armd.loop import (
    ControlLoop,
    Goal,
    GoalRef,
    HoldGoal,
    JointGoal,
    Mode,
    PathGoal,
    StateSample,
    StopGoal,
)
from armd.robot import Robot

log = logging.getLogger(__name__)

#: fk/ik queries answered at once, beyond which new ones are refused.
MAX_QUERIES_IN_FLIGHT = 32


def state_to_wire(sample: StateSample) -> dict[str, Any]:
    """The state map of DESIGN.md (lists of floats, SI units, µs for timing)."""
    loop = sample.loop
    return {
        "t": sample.t,
        "seq": sample.seq,
        "mode": sample.mode.value,
        "q": sample.q.tolist(),
        "dq": sample.dq.tolist(),
        "q_cmd": sample.q_cmd.tolist(),
        "dq_cmd": sample.dq_cmd.tolist(),
        "ddq_cmd": sample.ddq_cmd.tolist(),
        "ee": {"p": sample.ee.p.tolist(), "quat_xyzw": sample.ee.quat_xyzw.tolist()},
        "goal": _goal_to_wire(sample.goal),
        "gripper_goal": _goal_to_wire(sample.gripper_goal),
        "faults": list(sample.faults),
        "backend": sample.backend,
        "stream": sample.stream,
        "loop": {
            "rate": loop.rate, "ticks": loop.ticks, "missed": loop.missed,
            "overruns": loop.overruns,
            "lateness_us": {"p50": loop.lateness_us.p50, "p99": loop.lateness_us.p99,
                            "max": loop.lateness_us.max},
            "compute_us": {"p50": loop.compute_us.p50, "p99": loop.compute_us.p99,
                           "max": loop.compute_us.max},
        },
    }


def _goal_to_wire(goal: GoalRef | None) -> dict[str, Any] | None:
    return None if goal is None else {"id": goal.id, "status": goal.status}


def info_to_wire(
    keys: Keys, robot: Robot, kinematics: Kinematics, backend: str, rate: float,
    state_rate: float,
) -> dict[str, Any]:
    """The info map of DESIGN.md."""
    return {
        "protocol": PROTOCOL,
        "version": __version__,
        "arm": keys.arm,
        "robot": robot.name,
        "backend": backend,
        "rate": rate,
        "state_rate": state_rate,
        "joints": [
            {"name": j.name, "position": list(j.position), "velocity": j.velocity,
             "acceleration": j.acceleration, "jerk": j.jerk}
            for j in robot.joints
        ],
        "home": list(robot.home),
        "tool_frame": robot.tool_frame,
        "frames": kinematics.frames,
        "goal_tolerance": robot.goal_tolerance,
        "goal_types": ["joint", "home", "stop", "hold", "pose", "linear", "gripper"],
        "stream_types": list(STREAM_TYPES),
        "gripper": None if robot.gripper is None else {
            "joint": robot.gripper.joint, "open": robot.gripper.open,
            "closed": robot.gripper.closed},
        "ik_modes": ["pose", "axis", "position"],
    }


class ApiServer:
    """Declares ``armd/<arm>/*`` on a session and serves them from the loop.

    Implements the loop's sink (``state`` and ``event``).

    Args:
        session: an open zenoh session.
        keys: the arm's key expressions.
        info: the ``info`` reply.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, info: dict[str, Any]) -> None:
        self.session = session
        self.keys = keys
        self._info = encode(info)
        self._robot: Robot | None = None
        self._control: ControlLoop | None = None
        self._kinematics: KinematicsService | None = None
        self._frames: list[str] = []
        self._aio: asyncio.AbstractEventLoop | None = None
        self._declared: list[Any] = []
        self._state_pub = session.declare_publisher(
            keys.state, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP)
        self._event_pub = session.declare_publisher(
            keys.event, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP)
        self._arrivals = 0  # goals and stops received, numbered in order
        self._latest_command = 0  # arrival number of the latest goal or stop given to the loop
        self._queries_in_flight = 0  # fk/ik queries handed to the worker, not yet answered
        self.arbiter = Arbiter()
        self._lease_wire: dict[str, Any] | None = None  # the lease as state shows it
        self.requests = 0  # requests handled (goal, info, stop)
        self.stream_messages = 0  # stream messages received
        self.stream_rejected = 0  # ... that were not valid
        self._last_stream_error = -1e9  # loop time of the last stream-error event [s]
        self.rejected = 0  # requests answered with an error
        self.publish_errors = 0  # state or event samples zenoh refused

    # -- the loop's sink ---------------------------------------------------------

    def state(self, sample: StateSample) -> None:  # noqa: D102
        wire = state_to_wire(sample)
        wire["control"] = self._lease_wire
        self._put(self._state_pub, encode(wire))

    def event(self, event: dict[str, Any]) -> None:  # noqa: D102
        self._put(self._event_pub, encode(event))

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Publish without ever raising into the tick (a closing session, say)."""
        try:
            publisher.put(payload)
        except zenoh.ZError:
            self.publish_errors += 1

    # -- serving ---------------------------------------------------------------

    def serve(
        self, control: ControlLoop, robot: Robot, kinematics: KinematicsService, frames: list[str]
    ) -> None:
        """Declare the queryables, the stop subscriber and the liveliness token.

        Call on the event loop's thread once the control loop is running.
        """
        self._control = control
        self._robot = robot
        self._kinematics = kinematics
        self._frames = frames
        self._aio = asyncio.get_running_loop()
        keys, session = self.keys, self.session
        self._declared += [
            session.declare_queryable(keys.info, self._handoff(self._on_info)),
            session.declare_queryable(keys.goal, self._handoff(self._on_goal)),
            session.declare_queryable(keys.fk, self._handoff(self._on_fk)),
            session.declare_queryable(keys.ik, self._handoff(self._on_ik)),
            session.declare_subscriber(keys.stop, self._handoff(self._on_stop)),
            session.declare_subscriber(keys.stream, self._handoff(self._on_stream)),
            session.declare_queryable(keys.control, self._handoff(self._on_control)),
            session.liveliness().declare_subscriber(
                f"{keys.clients}/*", self._handoff(self._on_client_token), history=True),
            session.liveliness().declare_token(keys.alive),
        ]

    def close(self) -> None:
        """Undeclare everything; call before the event loop closes."""
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # closing never raises
                log.exception("undeclare failed")
        self._declared.clear()
        for publisher in (self._state_pub, self._event_pub):
            publisher.undeclare()

    def _handoff(self, handler: Callable[[Any], None]) -> Callable[[Any], None]:
        """A zenoh callback that only passes its argument to the event loop."""
        aio = self._aio
        assert aio is not None

        def callback(item: Any) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is closing: drop it
                aio.call_soon_threadsafe(handler, item)

        return callback

    def _on_info(self, query: zenoh.Query) -> None:
        self.requests += 1
        query.reply(self.keys.info, self._info, encoding=ENCODING)
        query.drop()

    def _on_goal(self, query: zenoh.Query) -> None:
        self.requests += 1
        assert self._control is not None and self._robot is not None
        assert self._aio is not None
        arrival = self._arrive()
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            message = decode_map(payload, "goal", MAX_COMMAND_BYTES)
            client = parse_client(message.pop("client", None))
            goal = parse_goal(message, self._robot, self._control.commanded_q, self._frames)
            if not isinstance(goal, StopGoal | HoldGoal):  # stopping is never arbitrated
                self.arbiter.check(client, f"a {goal.type} goal")
            if isinstance(goal, PoseGoal | LinearGoal):  # planned in the worker; the task replies
                self._aio.create_task(self._answer_planned_goal(query, goal, arrival))
                return
            self._start(query, goal, arrival)
        except RequestError as exc:
            self._reply_error(query, exc.to_wire())
        except Exception as exc:  # a bug must not leave the caller without an answer
            log.exception("goal request failed")
            self._reply_error(query, {"error": "internal",
                                      "message": f"the daemon failed on this goal: {show(exc)}"})

    def _arrive(self) -> int:
        """Number the goal or stop just received (arrival order)."""
        self._arrivals += 1
        return self._arrivals

    def _start(self, query: zenoh.Query, goal: Goal, arrival: int, **extra: Any) -> None:
        """Hand a goal to the loop and reply with its id."""
        assert self._control is not None
        goal_id = self._control.submit(goal)
        self._latest_command = max(self._latest_command, arrival)
        self._reply_accepted(query, goal_id, goal.type, **extra)

    async def _answer_planned_goal(self, query: zenoh.Query, goal: PoseGoal | LinearGoal,
                                   arrival: int) -> None:
        """Plan a pose or linear goal in the worker, then start it, if still wanted.

        It is not started when a stop or a goal that arrived after it has
        already reached the loop (the caller changed its mind while it was
        planned), nor once its ``plan_timeout`` has passed (the caller gave up).
        """
        assert self._aio is not None
        received = self._aio.time()
        try:
            if isinstance(goal, PoseGoal):
                joint_goal, extra = await self._plan_pose(goal)
            else:
                joint_goal, extra = await self._plan_line(goal)
            if self._latest_command > arrival:
                raise RequestError("canceled", f"a stop or a newer goal arrived while this "
                                   f"{goal.type} goal was planned; it was not started")
            took = self._aio.time() - received
            if took > goal.plan_timeout:
                raise RequestError("unavailable", f"planning took {took:.2f} s, longer than "
                                   f"plan_timeout ({goal.plan_timeout:g} s); the goal was not "
                                   f"started")
            self._start(query, joint_goal, arrival, **extra)
        except RequestError as exc:
            self._reply_error(query, {**exc.to_wire(), **exc.details})
        except Exception as exc:
            log.exception("%s goal failed", goal.type)
            self._reply_error(query, {"error": "internal",
                                      "message": f"the daemon failed on this goal: {show(exc)}"})

    async def _plan_pose(self, goal: PoseGoal) -> tuple[Goal, dict[str, Any]]:
        """IK from the commanded pose; the joint goal that reaches the pose."""
        assert self._kinematics is not None
        [result] = await self._kinematics.call(solve_ik, [goal.target], goal.frame)
        if not result["success"]:
            raise RequestError(
                "unreachable",
                f"no joint positions reach the pose: {result['reason']} (nearest: "
                f"{result['position_error']:.4g} m, {result['orientation_error']:.4g} rad away)",
                {key: result[key] for key in ("reason", "q", "position_error",
                                              "orientation_error")})
        return JointGoal(tuple(result["q"]), goal.speed, type="pose"), {"q": result["q"]}

    async def _plan_line(self, goal: LinearGoal) -> tuple[Goal, dict[str, Any]]:
        """The whole line, planned and checked from the commanded pose at rest."""
        assert self._kinematics is not None and self._control is not None
        control = self._control
        if control.mode not in (Mode.IDLE, Mode.HOLDING):
            raise RequestError("unavailable", f"a linear move starts from rest; the arm is "
                               f"{control.mode.value}: wait for it or stop it first")
        plan = await self._kinematics.call(
            plan_line, control.commanded_q, goal.p, goal.quat_xyzw, goal.mode, goal.relative,
            goal.reference, goal.speed, control.config.rate)
        if "error" in plan:
            raise RequestError("unreachable", f"the straight line cannot be followed: "
                               f"{plan['error']}", {"reason": plan["error"]})
        extra = {key: plan[key] for key in ("duration", "length", "slowed")}
        return PathGoal(plan["q"], plan["dt"], plan["line"]), extra

    def _reply_accepted(self, query: zenoh.Query, goal_id: int, kind: str, **extra: Any) -> None:
        reply = {"id": goal_id, "status": "accepted", "type": kind, **extra}
        query.reply(self.keys.goal, encode(reply), encoding=ENCODING)
        query.drop()

    def _reply_error(self, query: zenoh.Query, error: dict[str, Any]) -> None:
        self.rejected += 1
        query.reply_err(encode(error), encoding=ENCODING)
        query.drop()

    def _on_fk(self, query: zenoh.Query) -> None:
        self._answer_kinematics(query, "fk")

    def _on_ik(self, query: zenoh.Query) -> None:
        self._answer_kinematics(query, "ik")

    def _answer_kinematics(self, query: zenoh.Query, kind: str) -> None:
        """Hand the request's bytes to the worker, which does everything else."""
        self.requests += 1
        assert self._aio is not None
        if self._queries_in_flight >= MAX_QUERIES_IN_FLIGHT:
            self._reply_error(query, {"error": "unavailable", "message": (
                f"{MAX_QUERIES_IN_FLIGHT} fk/ik queries are already being answered; "
                f"send this one again later")})
            return
        self._aio.create_task(self._reply_when_done(query, kind))

    async def _reply_when_done(self, query: zenoh.Query, kind: str) -> None:
        """Run the query's slices in the worker (goals may go in between), then reply."""
        assert self._kinematics is not None and self._control is not None
        self._queries_in_flight += 1
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            step = await self._kinematics.call(worker.start, kind, payload,
                                               self._control.commanded_q)
            while step.job:
                step = await self._kinematics.call(worker.resume, step.job)
        except RequestError as exc:
            step = worker.Step(0, encode(exc.to_wire()), ok=False)
        except Exception as exc:
            log.exception("%s query failed", kind)
            step = worker.Step(0, encode({"error": "internal",
                                          "message": f"the {kind} query failed: {show(exc)}"}),
                               ok=False)
        finally:
            self._queries_in_flight -= 1
        if step.ok:
            query.reply(self.keys.fk if kind == "fk" else self.keys.ik, step.reply,
                        encoding=ENCODING)
            query.drop()
        else:
            self.rejected += 1
            query.reply_err(step.reply, encoding=ENCODING)
            query.drop()

    def _on_stream(self, sample: zenoh.Sample) -> None:
        """A stream message: validated here (a few numbers), followed from the next tick.

        A stream has no reply; a bad message is counted and reported in an
        event (at most one per second), and the stream goes on.
        """
        assert self._control is not None and self._robot is not None
        self.stream_messages += 1
        try:
            message = decode_map(sample.payload.to_bytes(), "stream message", MAX_COMMAND_BYTES)
            client = parse_client(message.pop("client", None))
            command = parse_stream(message, self._robot)
            self.arbiter.check(client, "a stream")
        except RequestError as exc:
            self.stream_rejected += 1
            assert self._aio is not None
            now = self._aio.time()
            if now - self._last_stream_error >= 1.0:
                self._last_stream_error = now
                self.event({"kind": "stream", "status": "rejected", "error": exc.code,
                            "message": exc.message, "rejected": self.stream_rejected})
            return
        self._control.stream(command)

    def _on_control(self, query: zenoh.Query) -> None:
        """``{"take": CLIENT, "name"?}``, ``{"release": CLIENT}`` or ``{}``: the lease after it."""
        self.requests += 1
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            message = decode_map(payload, "control request", MAX_COMMAND_BYTES) if payload else {}
            unknown = sorted(set(message) - {"take", "release", "name"})
            if unknown:
                raise RequestError("invalid", f"unknown field {show(unknown[0])} in a control "
                                   "request; fields: take, release, name")
            if "take" in message:
                name = message.get("name", "")
                if not isinstance(name, str) or len(name) > 120:
                    raise RequestError("invalid", "name must be a string of at most 120 "
                                       "characters")
                self._lease_changed("taken", self.arbiter.take(self._client(message["take"]),
                                                               name))
            elif "release" in message:
                held = self.arbiter.lease
                if self.arbiter.release(self._client(message["release"])) and held is not None:
                    self._lease_changed("released", held)
        except RequestError as exc:
            self._reply_error(query, exc.to_wire())
            return
        current = self.arbiter.lease
        reply = {"lease": None if current is None else current.to_wire()}
        query.reply(self.keys.control, encode(reply), encoding=ENCODING)
        query.drop()

    @staticmethod
    def _client(value: Any) -> Client:
        client = parse_client(value)
        if client is None:
            raise RequestError("invalid", "take and release need the client: "
                               "{\"id\": str, \"priority\"?: int}")
        return client

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        """A client's liveliness token came or went; its going ends its lease."""
        client_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.arbiter.appeared(client_id)
            return
        lease = self.arbiter.vanished(client_id)
        if lease is not None:
            self._lease_changed("lost", lease)
            self._apply_loss_policy()

    def _lease_changed(self, status: str, lease: Lease) -> None:
        current = self.arbiter.lease
        self._lease_wire = None if current is None else current.to_wire()
        policy = self._robot.policies.on_client_loss if self._robot is not None else ""
        event = {"kind": "control", "status": status, **lease.to_wire()}
        if status == "lost":
            event["policy"] = policy
        self.event(event)
        log.info("control %s: %s", status, lease.to_wire())

    def _apply_loss_policy(self) -> None:
        """The controlling client vanished: hold, decelerate or park, as the robot says."""
        assert self._control is not None and self._robot is not None
        policies = self._robot.policies
        try:
            if policies.on_client_loss == "hold":
                self._control.submit(HoldGoal())
            elif policies.on_client_loss == "park":
                park = policies.park or self._robot.home
                self._control.submit(JointGoal(park, policies.park_speed, type="park"))
            else:
                self._control.request_stop()
        except RequestError as exc:  # in fault, shutting down: the loop already holds
            log.warning("client-loss policy not applied: %s", exc)
            self._control.request_stop()

    def _on_stop(self, sample: zenoh.Sample) -> None:
        self.requests += 1
        assert self._control is not None
        self._latest_command = self._arrive()  # cancels goals still being planned
        self._control.request_stop()
