"""The kinematics work a request becomes: fk/ik queries and pose/linear goals.

Each job runs in the kinematics worker one slice at a time (the scheduler
chooses whose turn it is) and answers its own query when it is done, or when
it is dropped.  All of this happens on the scheduler's thread: nothing here
ever runs on the control loop's.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import zenoh

from armd.api import worker
from armd.api.codec import ENCODING, show
from armd.api.ingest import Arrival
from armd.api.validate import DEFAULT_PLAN_TIMEOUT, LinearGoal, PoseGoal
from armd.collision.checks import check_motion, check_path, describe
from armd.collision.scene import SceneObject
from armd.errors import RequestError
from armd.kinematics.service import KinematicsService, plan_line, solve_ik
from armd.loop import ControlLoop, Goal, JointGoal, Mode, PathGoal

log = logging.getLogger(__name__)


def pack(message: Any) -> bytes:
    """Pack ``message`` into msgpack bytes (thread-safe, unlike :func:`armd.api.codec.encode`)."""
    return msgpack.packb(message, use_bin_type=True)  # type: ignore[no-any-return]


def reply_error(query: zenoh.Query, error: dict[str, Any]) -> None:
    """Answer ``query`` with an error map (never raises: the caller may be gone)."""
    try:
        query.reply_err(pack(error), encoding=ENCODING)
        query.drop()
    except Exception as exc:  # a query whose caller went away
        log.debug("error reply not sent: %s", exc)


def reply(query: zenoh.Query, key: str, payload: bytes) -> None:
    """Answer ``query`` on ``key`` (never raises)."""
    try:
        query.reply(key, payload, encoding=ENCODING)
        query.drop()
    except Exception as exc:
        log.debug("reply not sent: %s", exc)


class QueryJob:
    """An fk or ik query: decoded, validated, solved and encoded in the worker.

    Args:
        client: whose work it is.
        kind: ``fk`` or ``ik``.
        query: the zenoh query to answer.
        key: the key to answer on.
        service: the kinematics worker.
        seed: the commanded pose [rad] (ik's default seed).
        arrival: when it arrived.
    """

    is_goal = False

    def __init__(self, client: str, kind: str, query: zenoh.Query, key: str,
                 service: KinematicsService, seed: tuple[float, ...], arrival: Arrival) -> None:
        self.client = client
        self.received = arrival.received
        self._kind, self._query, self._key = kind, query, key
        self._service, self._seed = service, seed
        self._job = 0  # the worker's job number once started

    def step(self) -> bool:  # noqa: D102
        try:
            if self._job == 0:
                payload = b"" if self._query.payload is None else self._query.payload.to_bytes()
                result = self._service.run(worker.start, self._kind, payload, self._seed)
            else:
                result = self._service.run(worker.resume, self._job)
        except RequestError as exc:
            reply_error(self._query, exc.to_wire())
            return True
        except Exception as exc:
            log.exception("%s query failed", self._kind)
            reply_error(self._query, {"error": "internal",
                                      "message": f"the {self._kind} query failed: {show(exc)}"})
            return True
        if result.job:
            self._job = result.job
            return False
        if result.ok:
            reply(self._query, self._key, result.reply)
        else:
            reply_error(self._query, msgpack.unpackb(result.reply))
        return True

    def drop(self, why: str) -> None:  # noqa: D102
        reply_error(self._query, {"error": "unavailable",
                                  "message": f"the {self._kind} query was dropped: {why}"})


#: Starts a planned goal: (query, goal, arrival, extra reply fields).
GoalStarter = Callable[[zenoh.Query, Goal, Arrival, dict[str, Any]], None]
#: Other IK seeds a pose goal tries when its first solution's motion would collide.
POSE_SEEDS = 4


class PlanJob:
    """A goal planned or checked in the worker, then started if still wanted.

    A pose goal is solved (IK), a linear goal planned; with collision
    checking on, a joint goal's motion, a pose goal's and a linear goal's path
    are checked for contacts too (:mod:`armd.collision.checks`), and a goal
    that would come within the margin is refused with ``collision``.

    It is not started when a stop or a goal that arrived after it has reached
    the loop meanwhile (the caller changed its mind), nor once its
    ``plan_timeout`` has passed (the caller gave up); either is answered as
    soon as it happens, not once the worker has finished planning.

    Args:
        client: whose work it is.
        goal: the validated goal.
        query: the goal's query.
        service: the kinematics worker.
        control: the control loop (commanded pose, mode, stop epoch).
        newest_goal: the arrival number of the newest goal given to the loop.
        start: hands the planned goal to the loop and replies.
        arrival: when it arrived.
    """

    is_goal = True

    def __init__(self, client: str, goal: PoseGoal | LinearGoal | JointGoal, query: zenoh.Query,
                 service: KinematicsService, control: ControlLoop,
                 newest_goal: Callable[[], int], start: GoalStarter, arrival: Arrival,
                 collisions: bool = False, scene: tuple[SceneObject, ...] = ()) -> None:
        self.client = client
        self._collisions, self._scene = collisions, scene
        self.received = arrival.received
        self._goal, self._query, self._service, self._control = goal, query, service, control
        self._newest_goal, self._start, self._arrival = newest_goal, start, arrival
        self._answered = False  # told it will not start, while the worker still plans it

    def step(self) -> bool:  # noqa: D102
        goal = self._goal
        try:
            if isinstance(goal, PoseGoal):
                planned, extra = self._plan_pose(goal)
                if self._collisions:
                    planned, extra = self._clear_pose(goal, planned, extra)
            elif isinstance(goal, LinearGoal):
                planned, extra = self._plan_line(goal)
            else:
                planned, extra = goal, {}
            if self._collisions and not self._answered:
                self._check_clear(planned)
            if self._answered:
                return True
            self._check_still_wanted()
            self._start(self._query, planned, self._arrival, extra)
        except RequestError as exc:
            if not self._answered:
                reply_error(self._query, {**exc.to_wire(), **exc.details})
        except Exception as exc:
            log.exception("%s goal failed", goal.type)
            if not self._answered:
                reply_error(self._query, {"error": "internal", "message":
                                          f"the daemon failed on this goal: {show(exc)}"})
        return True

    def drop(self, why: str) -> None:  # noqa: D102
        reply_error(self._query, {"error": "unavailable",
                                  "message": f"the {self._goal.type} goal was not planned: {why}"})

    def _answer_if_unwanted(self) -> bool:
        """While the worker plans: answer at once when the goal will not be started.

        Returns:
            True once answered so (the worker may abandon the plan).
        """
        if self._answered:
            return True
        try:
            self._check_still_wanted()
        except RequestError as exc:
            self._answered = True
            reply_error(self._query, {**exc.to_wire(), **exc.details})
        return self._answered

    def _check_still_wanted(self) -> None:
        arrival, control = self._arrival, self._control
        if control.stop_epoch > arrival.epoch or self._newest_goal() > arrival.number:
            raise RequestError("canceled", f"a stop or a newer goal arrived while this "
                               f"{self._goal.type} goal was planned; it was not started")
        took = time.monotonic() - arrival.received
        timeout = getattr(self._goal, "plan_timeout", DEFAULT_PLAN_TIMEOUT)  # a joint goal: none
        if took > timeout:
            raise RequestError("unavailable", f"planning took {took:.2f} s, longer than "
                               f"plan_timeout ({timeout:g} s); the goal was not started")

    def _plan_pose(self, goal: PoseGoal) -> tuple[Goal, dict[str, Any]]:
        """IK from the commanded pose; the joint goal that reaches the pose."""
        [result] = self._service.run(solve_ik, [goal.target], goal.frame,
                                     check=self._answer_if_unwanted)
        if not result["success"]:
            raise RequestError(
                "unreachable",
                f"no joint positions reach the pose: {result['reason']} (nearest: "
                f"{result['position_error']:.4g} m, {result['orientation_error']:.4g} rad away)",
                {key: result[key] for key in ("reason", "q", "position_error",
                                              "orientation_error")})
        return JointGoal(tuple(result["q"]), goal.speed, type="pose"), {"q": result["q"]}

    def _clear_pose(self, goal: PoseGoal, planned: Goal,
                    extra: dict[str, Any]) -> tuple[Goal, dict[str, Any]]:
        """IK prefers a collision-free solution: another from a random seed if the first is not.

        Up to :data:`POSE_SEEDS` other seeds are tried; when none is clear the
        first solution is kept, and :meth:`_check_clear` refuses it, naming its contact.
        """
        try:
            self._check_clear(planned)
            return planned, extra
        except RequestError as exc:
            if exc.code != "collision":
                raise
        robot = self._control.robot
        rng = np.random.default_rng()
        for _ in range(POSE_SEEDS):
            seed = tuple(float(x) for x in rng.uniform(robot.lower, robot.upper))
            [result] = self._service.run(solve_ik, [replace(goal.target, seed=seed)],
                                         goal.frame, check=self._answer_if_unwanted)
            if not result["success"] or self._answered:
                continue
            other = JointGoal(tuple(result["q"]), goal.speed, type="pose")
            try:
                self._check_clear(other)
            except RequestError as exc:
                if exc.code != "collision":
                    raise
                continue
            return other, {"q": result["q"]}
        return planned, extra

    def _check_clear(self, planned: Goal) -> None:
        """Refuse ``planned`` if its motion comes within the collision margin.

        Raises:
            RequestError: ``collision``, naming the bodies, the distance and where.
        """
        if isinstance(planned, PathGoal):
            times = np.arange(len(planned.q)) * planned.dt
            contact = self._service.run(check_path, planned.q, times, self._scene,
                                        check=self._answer_if_unwanted)
        else:
            assert isinstance(planned, JointGoal)
            start = self._control.commanded
            contact = self._service.run(check_motion, tuple(tuple(map(float, x)) for x in start),
                                        planned.q, planned.speed, self._scene,
                                        check=self._answer_if_unwanted)
        if contact is not None:
            raise RequestError("collision", f"{describe(contact)}; the goal was refused",
                               contact)

    def _plan_line(self, goal: LinearGoal) -> tuple[Goal, dict[str, Any]]:
        """The whole line, planned and checked from the commanded pose at rest."""
        control = self._control
        if control.mode not in (Mode.IDLE, Mode.HOLDING):
            raise RequestError("unavailable", f"a linear move starts from rest; the arm is "
                               f"{control.mode.value}: wait for it or stop it first")
        plan = self._service.run(
            plan_line, control.commanded_q, goal.p, goal.quat_xyzw, goal.mode, goal.relative,
            goal.reference, goal.speed, control.config.rate, check=self._answer_if_unwanted)
        if "error" in plan:
            raise RequestError("unreachable", f"the straight line cannot be followed: "
                               f"{plan['error']}", {"reason": plan["error"]})
        extra = {key: plan[key] for key in ("duration", "length", "slowed")}
        return PathGoal(plan["q"], plan["dt"], plan["line"]), extra
