"""The daemon's zenoh side: declares the arm's keys and bridges them to the loop.

Nothing a client sends runs on the control loop's thread.  zenoh's callbacks
only stamp and file what arrives (:mod:`armd.api.ingest`); the ingestion thread
decodes, validates and arbitrates it, then hands commands to the loop through
its thread-safe, bounded inbox and answers the queries; fk/ik queries and
pose/linear planning go to the kinematics worker through a fair scheduler
(:mod:`armd.api.scheduler`).  A stop raises the loop's stop flag straight from
its callback.  The loop's thread only publishes state and events, with
``CongestionControl.DROP``: a slow subscriber loses samples, it never blocks a
tick.

Commands act only on requests addressed to their own key: a goal or control
query reaching ``armd/<arm>/goal`` through a wildcard (``armd/**``) is refused
with ``wildcard``, and a stream message put on a wildcard is dropped.  A stop is
the exception: a put on ``armd/*/stop`` stops every arm it reaches, because
stopping more arms than meant is safe and the reverse is not.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
import logging
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from armd import __version__
from armd.api.codec import (
    ENCODING,
    MAX_COMMAND_BYTES,
    MAX_COMMAND_ITEMS,
    MAX_STREAM_BYTES,
    decode_map,
    encode,
    show,
)
from armd.api.control import Arbiter, Client, Lease, parse_client
from armd.api.ingest import DOORSTEP, PEEK_BYTES, Arrival, Intake, peek_stop, sender_of
from armd.api.jobs import PlanJob, QueryJob, pack, reply, reply_error
from armd.api.keys import PROTOCOL, Keys
from armd.api.scheduler import KinematicsScheduler, describe
from armd.api.validate import STREAM_TYPES, LinearGoal, PoseGoal, parse_goal, parse_stream
from armd.collision.scene import Scene, parse_request, scene_path
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.kinematics.service import KinematicsService
from armd.loop import (
    ControlLoop,
    Goal,
    GoalRef,
    HoldGoal,
    JointGoal,
    StateSample,
    StopGoal,
)
from armd.robot import Robot

log = logging.getLogger(__name__)

#: Shortest time between two events reporting dropped or bad input [s].
EVENT_INTERVAL = 1.0
#: Goal outcomes the ``status`` queryable remembers [-].
OUTCOMES = 1024
#: How often state's ``intake`` counters are brought up to date [s].
INTAKE_REFRESH = 0.1


def state_to_wire(sample: StateSample) -> dict[str, Any]:
    """The state map of docs/api.md (lists of floats, SI units, µs for timing)."""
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
        "stops": sample.stops,
        "protection": sample.protection,
        "collision": sample.collision,
        "loop": {
            "rate": loop.rate, "ticks": loop.ticks, "missed": loop.missed,
            "overruns": loop.overruns,
            "lateness_us": {"p50": loop.lateness_us.p50, "p99": loop.lateness_us.p99,
                            "max": loop.lateness_us.max},
            "compute_us": {"p50": loop.compute_us.p50, "p99": loop.compute_us.p99,
                           "max": loop.compute_us.max},
        },
    }


def wall_time(t: float) -> float:
    """Wall-clock time [s since the epoch] of the monotonic instant ``t`` [s].

    Read from both clocks now, so a wall clock stepped by NTP is followed at
    the next sample; two clock reads (under a microsecond) per call.
    """
    return time.time() - (time.monotonic() - t)


def _goal_to_wire(goal: GoalRef | None) -> dict[str, Any] | None:
    return None if goal is None else {"id": goal.id, "status": goal.status}


def info_to_wire(
    keys: Keys, robot: Robot, kinematics: Kinematics, backend: str, rate: float,
    state_rate: float, endpoints: Sequence[str] = (),
) -> dict[str, Any]:
    """The info map of docs/api.md.

    Args:
        keys: the arm's keys.
        robot: its definition.
        kinematics: its kinematics (the frames).
        backend: the backend's kind (``sim``, ``mock``, ``serial``).
        rate: the loop rate [Hz].
        state_rate: the state publication rate [Hz].
        endpoints: the zenoh endpoints the daemon listens on, as configured.
    """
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
        "endpoints": list(endpoints),
    }


def direct(callback: Any) -> Any:
    """A zenoh callback run on zenoh's own receiving thread, in the order things arrive.

    zenoh-python otherwise runs each subscriber's and queryable's callbacks on
    a thread of their own, so a goal sent right after a stop could be seen
    first, and canceled by the very stop that preceded it.  Every callback
    here does well under a microsecond of work, so running them inline costs
    zenoh's thread nothing.
    """
    return zenoh.handlers.Callback(callback, indirect=False)


def _sender(query: zenoh.Query) -> str:
    return sender_of(query.source_info)


class ApiServer:
    """Declares ``armd/<arm>/*`` on a session and serves them beside the loop.

    Implements the loop's sink (``state`` and ``event``).

    Args:
        session: an open zenoh session.
        keys: the arm's key expressions.
        info: the ``info`` reply.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, info: dict[str, Any]) -> None:
        self.session = session
        self.keys = keys
        self._info = encode({**info, "zid": str(session.zid())})  # clients check replies by it
        self._robot: Robot | None = None
        self._control: ControlLoop | None = None
        self._kinematics: KinematicsService | None = None
        self._frames: list[str] = []
        self._scene: Scene | None = None  # the objects collisions are checked against
        self._intake: Intake | None = None
        self._scheduler: KinematicsScheduler | None = None
        self._declared: list[Any] = []
        self._state_pub = session.declare_publisher(
            keys.state, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP)
        self._event_pub = session.declare_publisher(
            keys.event, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP)
        self._published = itertools.count(1)  # sequence numbers of the samples' source info
        self._outcomes: collections.OrderedDict[int, dict[str, Any]] = collections.OrderedDict()
        self._newest_goal = 0  # arrival number of the newest goal given to the loop
        self.arbiter = Arbiter()
        self._lease_wire: dict[str, Any] | None = None  # the lease as state shows it
        self._owner_linked = False  # the lease's session was seen linked to this daemon
        self.stream_rejected = 0  # stream messages that were not valid
        self.wildcards = 0  # commands refused or dropped for naming no arm
        self._last_report = -1e9  # monotonic time of the last input event [s]
        self._reported_losses: tuple[int, ...] = ()  # the drop counts the last event showed
        self._intake_cache: dict[str, Any] | None = None  # state's intake map, and its time [s]
        self._intake_at = -1e9
        self.publish_errors = 0  # state or event samples zenoh refused
        self._latest_state: bytes | None = None  # the newest state sample, for ``get``

    # -- the loop's sink (the loop's thread; events also from the ingestion thread) --

    def state(self, sample: StateSample) -> None:  # noqa: D102
        wire = state_to_wire(sample)
        wire["wall"] = wall_time(sample.t)
        wire["control"] = self._lease_wire
        if sample.t - self._intake_at >= INTAKE_REFRESH:  # counters: fresh enough at 10 Hz
            self._intake_at, self._intake_cache = sample.t, self._intake_wire()
        wire["intake"] = self._intake_cache
        payload = encode(wire)
        self._latest_state = payload  # one reference swap: the ingestion thread reads it
        self._put(self._state_pub, payload)

    def event(self, event: dict[str, Any]) -> None:
        """Publish an event, stamped: ``t`` (loop clock, if the caller gave none) and ``wall``.

        Called from the loop's thread and the ingestion thread.
        """
        t = event.get("t")
        stamped = {**event, "t": time.monotonic() if t is None else t}
        stamped["wall"] = wall_time(stamped["t"])
        if event.get("kind") == "goal":
            self._remember(stamped)
        self._put(self._event_pub, pack(stamped))

    def _remember(self, event: dict[str, Any]) -> None:
        """Keep a goal's latest status for the ``status`` queryable (the newest 1024 goals)."""
        kept = ("id", "type", "status", "reason", "grasped")
        outcome: dict[str, Any] = {key: event[key] for key in kept if key in event}
        self._outcomes[event["id"]] = outcome
        while len(self._outcomes) > OUTCOMES:
            self._outcomes.popitem(last=False)

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Publish without ever raising into the tick (a closing session, say).

        The sample names the daemon's publisher in its source info, so a client
        can tell the daemon's samples from another process's on the same key.
        """
        try:
            publisher.put(payload, source_info=zenoh.SourceInfo(publisher.id,
                                                                 next(self._published)))
        except zenoh.ZError:
            self.publish_errors += 1

    def _intake_wire(self) -> dict[str, Any] | None:
        """What ingestion and the kinematics scheduler dropped or refused, for state."""
        intake, scheduler, control = self._intake, self._scheduler, self._control
        if intake is None or scheduler is None or control is None:
            return None
        return {"dropped": intake.dropped_at_door, **intake.counters.to_wire(),
                "streams_dropped": control.stream_dropped, "stream_rejected": self.stream_rejected,
                "wildcards": self.wildcards,
                "kinematics": describe(scheduler.counters)}

    # -- serving ---------------------------------------------------------------

    def serve(
        self, control: ControlLoop, robot: Robot, kinematics: KinematicsService, frames: list[str]
    ) -> None:
        """Start ingestion and declare the queryables, subscribers and liveliness token.

        Call once the control loop is running.
        """
        self._control = control
        self._robot = robot
        self._kinematics = kinematics
        self._frames = frames
        self._scene = Scene(scene_path(self.keys.arm)) if robot.collision.enabled else None
        self._scene_to_loop()
        self._scheduler = KinematicsScheduler()
        self._intake = Intake(lambda: control.stop_epoch, {
            "stream": self._handle_stream, "goal": self._handle_goal,
            "control": self._handle_control, "info": self._handle_info,
            "fk": functools.partial(self._handle_kinematics, "fk"),
            "ik": functools.partial(self._handle_kinematics, "ik"),
            "token": self._handle_token, "status": self._handle_status,
            "time": self._handle_time, "state": self._handle_state,
            "scene": self._handle_scene,
        }, {"stream": self._screen_stream, "goal": self._screen_goal, "control": _sender,
            "info": _sender, "fk": _sender, "ik": _sender, "status": _sender,
            "time": _sender, "state": _sender, "scene": _sender}, self._refuse,
            self._keep_house)
        keys, session, intake = self.keys, self.session, self._intake

        def knock(kind: str) -> Any:
            return direct(functools.partial(intake.knock, kind))

        # the newest stream samples wait in zenoh's ring: a flood never enters Python
        streams = session.declare_subscriber(keys.stream, zenoh.handlers.RingChannel(DOORSTEP))
        self._declared += [
            session.declare_queryable(keys.info, knock("info")),
            session.declare_queryable(keys.goal, knock("goal")),
            session.declare_queryable(keys.fk, knock("fk")),
            session.declare_queryable(keys.ik, knock("ik")),
            session.declare_subscriber(keys.stop, direct(self._on_stop)),
            streams,
            session.declare_queryable(keys.control, knock("control")),
            session.declare_queryable(keys.status, knock("status")),
            session.declare_queryable(keys.time, knock("time")),
            session.declare_queryable(keys.state, knock("state")),
            session.declare_queryable(keys.scene, knock("scene")),
            session.liveliness().declare_subscriber(
                f"{keys.clients}/*", direct(self._on_client_token), history=True),
            session.liveliness().declare_token(keys.alive),
        ]
        intake.attach_streams(streams)

    def close(self) -> None:
        """Undeclare everything and stop the threads; call before the event loop closes."""
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # closing never raises
                log.exception("undeclare failed")
        self._declared.clear()
        for service in (self._intake, self._scheduler):
            if service is not None:
                service.close()
        for publisher in (self._state_pub, self._event_pub):
            publisher.undeclare()

    # -- zenoh's callbacks: under a microsecond each, nothing decoded --------------

    def _on_stop(self, sample: zenoh.Sample) -> None:
        """Any payload, on this arm's stop key or a wildcard: the next tick stops."""
        assert self._control is not None and self._intake is not None
        self._intake.stop(self._control.request_stop)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        """A client's liveliness token came or went (filed like a request, never refused)."""
        assert self._intake is not None
        client_id = str(sample.key_expr).rsplit("/", 1)[-1]
        self._intake.offer_token(client_id, sample.kind == zenoh.SampleKind.PUT)

    # -- the ingestion thread --------------------------------------------------

    def _screen_stream(self, sample: zenoh.Sample) -> str | None:
        """A stream sample's sender; None (dropped) when oversized or put on a wildcard."""
        if str(sample.key_expr) != self.keys.stream:
            self.wildcards += 1
            return None
        if len(sample.payload) > MAX_STREAM_BYTES:
            assert self._intake is not None
            self._intake.counters.oversized += 1
            return None
        return sender_of(sample.source_info)

    def _screen_goal(self, query: zenoh.Query) -> str | None:
        """A goal's sender; a valid stop or hold goal raises the stop flag before it is queued.

        Its own arrival epoch is from before the stop it raised, so the record
        that follows would be canceled by it: the stop's record must come after.
        """
        assert self._control is not None
        payload = query.payload
        if payload is not None and len(payload) <= PEEK_BYTES \
                and str(query.key_expr) == self.keys.goal and peek_stop(payload.to_bytes()):
            self._control.request_stop()
        return sender_of(query.source_info)

    def _refuse(self, kind: str, item: Any, why: str) -> None:
        if isinstance(item, zenoh.Query):
            reply_error(item, {"error": "unavailable", "message": f"{kind} refused: {why}"})

    def _handle_info(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        reply(query, self.keys.info, self._info)

    def _handle_state(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        """The newest state sample, as published (``unavailable`` before the first)."""
        latest = self._latest_state
        if latest is None:
            reply_error(query, {"error": "unavailable", "message": "no state yet"})
            return
        reply(query, self.keys.state, latest)

    def _handle_time(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        """The daemon's clock now: ``{"t": loop time [s]}`` (the clock of state's ``t``)."""
        reply(query, self.keys.time, pack({"t": time.monotonic()}))

    def _handle_status(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        """``{"id": GOAL}`` -> that goal's latest ``{"id", "type", "status", "reason"?}``."""
        try:
            message = self._decode(query, "status query") if query.payload else {}
            goal_id = message.get("id")
            if set(message) != {"id"} or isinstance(goal_id, bool) \
                    or not isinstance(goal_id, int):
                raise RequestError("invalid", "a status query is {\"id\": GOAL_ID}")
            outcome = self._outcomes.get(goal_id)
            if outcome is None:
                raise RequestError("unknown_goal", f"goal {goal_id} is not one of the "
                                   f"{OUTCOMES} latest goals of this daemon")
        except RequestError as exc:
            reply_error(query, exc.to_wire())
            return
        reply(query, self.keys.status, pack(outcome))

    def _handle_goal(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        assert self._control is not None and self._robot is not None
        try:
            self._exact(query, self.keys.goal, "goal")
            message = self._decode(query, "goal")
            client = parse_client(message.pop("client", None))
            goal = parse_goal(message, self._robot, self._control.commanded_q, self._frames)
            if isinstance(goal, StopGoal | HoldGoal):  # stopping is never arbitrated; its
                # screen raised the stop after the arrival was stamped: it follows that stop
                arrival = dataclasses.replace(arrival, epoch=self._control.stop_epoch)
            else:
                self.arbiter.check(client, f"a {goal.type} goal", sender)
            if isinstance(goal, PoseGoal | LinearGoal) or (  # planned or checked in the worker
                    isinstance(goal, JointGoal) and self._robot.collision.enabled):
                self._plan(sender, goal, query, arrival)  # the job replies
                return
            self._start(query, goal, arrival, {})
        except RequestError as exc:
            reply_error(query, exc.to_wire())
        except Exception as exc:  # a bug must not leave the caller without an answer
            log.exception("goal request failed")
            reply_error(query, {"error": "internal",
                                "message": f"the daemon failed on this goal: {show(exc)}"})

    def _plan(self, sender: str, goal: PoseGoal | LinearGoal | JointGoal, query: zenoh.Query,
              arrival: Arrival) -> None:
        assert self._scheduler is not None and self._kinematics is not None
        assert self._control is not None and self._robot is not None
        scene = () if self._scene is None else tuple(self._scene.objects.values())
        self._scheduler.add(PlanJob(sender, goal, query, self._kinematics, self._control,
                                    lambda: self._newest_goal, self._start, arrival,
                                    collisions=self._robot.collision.enabled, scene=scene))

    def _start(self, query: zenoh.Query, goal: Goal, arrival: Arrival,
               extra: dict[str, Any]) -> None:
        """Hand a goal to the loop and reply with its id (the ingestion or scheduler thread)."""
        assert self._control is not None
        goal_id = self._control.submit(goal, arrival.epoch)
        self._newest_goal = max(self._newest_goal, arrival.number)
        reply(query, self.keys.goal,
              pack({"id": goal_id, "status": "accepted", "type": goal.type, **extra}))

    def _exact(self, query: zenoh.Query, key: str, what: str) -> None:
        """Refuse a command that reached ``key`` through a wildcard key expression."""
        asked = str(query.key_expr)
        if asked != key:
            self.wildcards += 1
            raise RequestError("wildcard", f"a {what} must name its arm: send it to {key}, "
                               f"not {asked} (a wildcard would start it on every arm)")

    @staticmethod
    def _decode(query: zenoh.Query, what: str) -> dict[str, Any]:
        payload = b"" if query.payload is None else query.payload.to_bytes()
        return decode_map(payload, what, MAX_COMMAND_BYTES, MAX_COMMAND_ITEMS)

    def _handle_kinematics(self, kind: str, sender: str, query: zenoh.Query,
                           arrival: Arrival) -> None:
        assert self._scheduler is not None and self._kinematics is not None
        assert self._control is not None
        key = self.keys.fk if kind == "fk" else self.keys.ik
        try:
            self._scheduler.add(QueryJob(sender, kind, query, key, self._kinematics,
                                         self._control.commanded_q, arrival))
        except RequestError as exc:
            reply_error(query, exc.to_wire())

    def _handle_stream(self, sender: str, sample: zenoh.Sample, arrival: Arrival) -> None:
        """A stream message: validated here (a few numbers), followed from the next tick.

        A stream has no reply; a bad message is counted and reported in an
        event (at most one per second), and the stream goes on.
        """
        assert self._control is not None and self._robot is not None
        try:
            message = decode_map(sample.payload.to_bytes(), "stream message", MAX_STREAM_BYTES,
                                 MAX_COMMAND_ITEMS)
            client = parse_client(message.pop("client", None))
            command = parse_stream(message, self._robot)
            self.arbiter.check(client, "a stream", sender)
        except RequestError as exc:
            self.stream_rejected += 1
            self._report({"kind": "stream", "status": "rejected", "error": exc.code,
                          "message": exc.message, "rejected": self.stream_rejected})
            return
        self._control.stream(dataclasses.replace(command, sender=sender,
                                                 received=arrival.received), arrival.epoch)

    def _report(self, event: dict[str, Any]) -> bool:
        """An event about bad or dropped input, at most one per :data:`EVENT_INTERVAL`.

        Returns:
            True when it was sent.
        """
        now = time.monotonic()
        if now - self._last_report < EVENT_INTERVAL:
            return False
        self._last_report = now
        intake = self._intake_wire()
        self.event({**event, **({} if intake is None else {"intake": intake})})
        return True

    def _handle_control(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        """``{"take": CLIENT, "name"?}``, ``{"release": CLIENT}`` or ``{}``: the lease after it."""
        try:
            self._exact(query, self.keys.control, "control request")
            message = self._decode(query, "control request") if query.payload else {}
            unknown = sorted(set(message) - {"take", "release", "name"})
            if unknown:
                raise RequestError("invalid", f"unknown field {show(unknown[0])} in a control "
                                   "request; fields: take, release, name")
            if "take" in message:
                name = message.get("name", "")
                if not isinstance(name, str) or len(name) > 120:
                    raise RequestError("invalid", "name must be a string of at most 120 "
                                       "characters")
                lease = self.arbiter.take(self._client(message["take"]), name, sender)
                self._owner_linked = self._linked(sender)  # alive now: it is asking
                self._lease_changed("taken", lease)
            elif "release" in message:
                held = self.arbiter.lease
                if self.arbiter.release(self._client(message["release"]), sender) \
                        and held is not None:
                    self._lease_changed("released", held)
        except RequestError as exc:
            reply_error(query, exc.to_wire())
            return
        current = self.arbiter.lease
        reply(query, self.keys.control,
              pack({"lease": None if current is None else current.to_wire()}))

    def _handle_scene(self, sender: str, query: zenoh.Query, arrival: Arrival) -> None:
        """``{"add": OBJECT}``, ``{"remove": ID}``, ``{"clear": true}`` or ``{}``: the scene.

        Changing it is arbitrated like a goal (the control lease) and refused
        through a wildcard; listing it is not.
        """
        try:
            if self._scene is None:
                raise RequestError("unavailable", f"collision checking is off for "
                                   f"{self.keys.arm} ([collision] enabled = false): no scene")
            message = self._decode(query, "scene request") if query.payload else {}
            client = parse_client(message.pop("client", None))
            verb, value = parse_request(message)
            if verb != "list":
                self._exact(query, self.keys.scene, "scene change")
                self.arbiter.check(client, "a scene change", sender)
            answer = self._scene.apply(verb, value)
        except RequestError as exc:
            reply_error(query, exc.to_wire())
            return
        if verb != "list":
            self._scene_to_loop()
            self.event({"kind": "scene", "status": verb, "objects": len(answer["objects"])})
        reply(query, self.keys.scene, pack(answer))

    def _scene_to_loop(self) -> None:
        """Give the loop a collision model with the scene's objects (its nearest pair in state)."""
        control, scene = self._control, self._scene
        if control is None or scene is None or control.collision is None:
            return
        control.collision = control.collision.with_scene(
            [found.shape_of() for found in scene.objects.values()])

    @staticmethod
    def _client(value: Any) -> Client:
        client = parse_client(value)
        if client is None:
            raise RequestError("invalid", "take and release need the client: "
                               "{\"id\": str, \"priority\"?: int}")
        return client

    def _keep_house(self) -> None:
        """The ingestion thread's periodic chores: the lease's link, dropped input."""
        self._watch_lease()
        self._report_drops()

    def _report_drops(self) -> None:
        """An event when input was dropped or refused since the last one (rate-limited)."""
        intake = self._intake_wire()
        if intake is None:
            return
        losses = tuple(intake[key] for key in ("dropped", "streams_replaced", "streams_dropped",
                                                "oversized", "refused", "unanswered",
                                                "wildcards"))
        if losses != self._reported_losses and any(losses) \
                and self._report({"kind": "intake", "status": "dropped"}):
            self._reported_losses = losses

    def _watch_lease(self) -> None:
        """End the lease once its session's link to this daemon is gone.

        A liveliness token can be duplicated by another process, which hides the
        owner's going; the owner's own zenoh link cannot.  This watches sessions
        linked to the daemon directly (peers on one machine, the usual case);
        through a router only the owner's token tells.
        """
        lease = self.arbiter.lease
        if lease is None or not lease.session:
            self._owner_linked = False
            return
        if self._linked(lease.session):
            self._owner_linked = True
        elif self._owner_linked:
            self._owner_linked = False
            if self.arbiter.release(lease.owner, lease.session):
                log.warning("control: the session of %r is gone", lease.owner.id)
                self._lease_changed("lost", lease)
                self._apply_loss_policy()

    def _linked(self, session: str) -> bool:
        """True when the zenoh session ``session`` has a link to this daemon's session."""
        return bool(session) and session in {str(zid) for zid in self.session.info.peers_zid()}

    def _handle_token(self, client_id: str, present: bool, arrival: Arrival) -> None:
        """A client's liveliness token came or went; its going ends its lease and its work."""
        if present:
            self.arbiter.appeared(client_id)
            return
        if self._scheduler is not None:
            self._scheduler.forget(client_id)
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
