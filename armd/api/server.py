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
from armd.api.codec import ENCODING, decode_map, encode
from armd.api.keys import PROTOCOL, Keys
from armd.api.validate import LinearGoal, PoseGoal, parse_fk, parse_goal, parse_ik
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.kinematics.service import KinematicsService
from armd.loop import ControlLoop, JointGoal, Mode, PathGoal, StateSample
from armd.robot import Robot

log = logging.getLogger(__name__)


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
        "goal": None if sample.goal is None else {"id": sample.goal.id,
                                                  "status": sample.goal.status},
        "faults": list(sample.faults),
        "loop": {
            "rate": loop.rate, "ticks": loop.ticks, "missed": loop.missed,
            "overruns": loop.overruns,
            "lateness_us": {"p50": loop.lateness_us.p50, "p99": loop.lateness_us.p99,
                            "max": loop.lateness_us.max},
            "compute_us": {"p50": loop.compute_us.p50, "p99": loop.compute_us.p99,
                           "max": loop.compute_us.max},
        },
    }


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
        self.requests = 0  # requests handled (goal, info, stop)
        self.rejected = 0  # requests answered with an error
        self.publish_errors = 0  # state or event samples zenoh refused

    # -- the loop's sink ---------------------------------------------------------

    def state(self, sample: StateSample) -> None:  # noqa: D102
        self._put(self._state_pub, encode(state_to_wire(sample)))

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
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            goal = parse_goal(decode_map(payload, "goal"), self._robot,
                              self._control.commanded_q, self._frames)
            if isinstance(goal, PoseGoal):  # IK first, in the worker; the task replies
                self._aio.create_task(self._answer_pose_goal(query, goal))
                return
            if isinstance(goal, LinearGoal):  # the whole path first, in the worker
                self._aio.create_task(self._answer_linear_goal(query, goal))
                return
            if goal.type == "gripper" and self._control.mode not in (Mode.IDLE, Mode.HOLDING):
                raise RequestError("unavailable", "the gripper moves while the arm is at rest; "
                                   f"the arm is {self._control.mode.value}")
            self._reply_accepted(query, self._control.submit(goal), goal.type)
        except RequestError as exc:
            self._reply_error(query, exc.to_wire())
        except Exception as exc:  # a bug must not leave the caller without an answer
            log.exception("goal request failed")
            self._reply_error(query, {"error": "internal",
                                      "message": f"the daemon failed on this goal: {exc}"})

    async def _answer_pose_goal(self, query: zenoh.Query, goal: PoseGoal) -> None:
        """Solve the pose by IK from the commanded pose, then submit the joint motion."""
        assert self._kinematics is not None and self._control is not None
        try:
            [result] = await asyncio.wrap_future(self._kinematics.ik([goal.target], goal.frame))
            if not result["success"]:
                self._reply_error(query, {
                    "error": "unreachable",
                    "message": f"no joint positions reach the pose: {result['reason']} "
                               f"(nearest: {result['position_error']:.4g} m, "
                               f"{result['orientation_error']:.4g} rad away)",
                    "reason": result["reason"], "q": result["q"],
                    "position_error": result["position_error"],
                    "orientation_error": result["orientation_error"],
                })
                return
            joint_goal = JointGoal(tuple(result["q"]), goal.speed, type="pose")
            self._reply_accepted(query, self._control.submit(joint_goal), "pose",
                                 q=result["q"])
        except RequestError as exc:
            self._reply_error(query, exc.to_wire())
        except Exception as exc:
            log.exception("pose goal failed")
            self._reply_error(query, {"error": "internal",
                                      "message": f"the daemon failed on this goal: {exc!r}"})

    async def _answer_linear_goal(self, query: zenoh.Query, goal: LinearGoal) -> None:
        """Plan and check the whole line from the commanded pose, then submit its joint path."""
        assert self._kinematics is not None and self._control is not None
        control = self._control
        try:
            if control.mode not in (Mode.IDLE, Mode.HOLDING):
                raise RequestError("unavailable", f"a linear move starts from rest; the arm is "
                                   f"{control.mode.value}: wait for it or stop it first")
            future = self._kinematics.plan_linear(control.commanded_q, goal, control.config.rate)
            plan = await asyncio.wrap_future(future)
            if "error" in plan:
                raise RequestError("unreachable", f"the straight line cannot be followed: "
                                   f"{plan['error']}", {"reason": plan["error"]})
            path = PathGoal(tuple(tuple(row) for row in plan["q"]), plan["dt"])
            self._reply_accepted(query, control.submit(path), "linear",
                                 duration=plan["duration"], length=plan["length"])
        except RequestError as exc:
            self._reply_error(query, {**exc.to_wire(), **exc.details})
        except Exception as exc:
            log.exception("linear goal failed")
            self._reply_error(query, {"error": "internal",
                                      "message": f"the daemon failed on this goal: {exc!r}"})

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
        """Validate now; solve in the worker process; reply when it is done."""
        self.requests += 1
        assert self._control is not None and self._robot is not None
        assert self._kinematics is not None and self._aio is not None
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            message = decode_map(payload, f"{kind} query")
            if kind == "fk":
                qs, frame, batch = parse_fk(message, self._robot, self._frames)
                future = self._kinematics.fk(qs, frame)
            else:
                targets, frame, batch = parse_ik(message, self._robot, self._frames,
                                                 self._control.commanded_q)
                future = self._kinematics.ik(targets, frame)
        except RequestError as exc:
            self._reply_error(query, exc.to_wire())
            return
        frame_name = frame or self._robot.tool_frame
        self._aio.create_task(self._reply_when_done(query, kind, future, frame_name, batch))

    async def _reply_when_done(self, query: zenoh.Query, kind: str, future: Any,
                               frame: str, batch: bool) -> None:
        try:
            results = await asyncio.wrap_future(future)
        except Exception as exc:
            log.exception("%s query failed", kind)
            self.rejected += 1
            error = {"error": "internal", "message": f"the {kind} worker failed: {exc!r}"}
            query.reply_err(encode(error), encoding=ENCODING)
        else:
            key = self.keys.fk if kind == "fk" else self.keys.ik
            many = "poses" if kind == "fk" else "results"
            reply = {"frame": frame, many: results} if batch else {"frame": frame, **results[0]}
            query.reply(key, encode(reply), encoding=ENCODING)
        finally:
            query.drop()

    def _on_stop(self, sample: zenoh.Sample) -> None:
        self.requests += 1
        assert self._control is not None
        self._control.request_stop()
