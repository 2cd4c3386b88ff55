"""Turn a decoded goal map into a checked command, or say exactly what is wrong.

Every message names the field, the value and what is allowed, so a user who
mistyped a goal can fix it from the error alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from armd.api.codec import show
from armd.errors import RequestError
from armd.kinematics.ik import MODES
from armd.kinematics.service import IkQuery
from armd.loop.commands import Goal, GripperGoal, HoldGoal, JointGoal, StopGoal
from armd.loop.stream import (
    DEFAULT_TIMEOUT,
    FOLLOW_MODES,
    MAX_TIMEOUT,
    StreamCommand,
    TrackOptions,
)
from armd.robot import Robot

#: How long a pose or linear goal may take to plan and start, unless it says [s];
#: under the client's default reply timeout (5 s).
DEFAULT_PLAN_TIMEOUT = 4.0


@dataclass(frozen=True)
class PoseGoal:
    """A tool pose to move to: solved by IK from the commanded pose, then a joint goal.

    Attributes:
        target: the IK target (its seed is the commanded pose).
        speed: fraction of the joint limits, in (0, 1].
        frame: frame to place, or None for the tool.
        plan_timeout: longest the daemon may take to solve and start it [s];
            past it the goal is refused (the caller has given up waiting).
    """

    target: IkQuery
    speed: float = 1.0
    frame: str | None = None
    plan_timeout: float = DEFAULT_PLAN_TIMEOUT
    type: str = "pose"


@dataclass(frozen=True)
class LinearGoal:
    """A straight-line tool move, planned beside the loop before it starts.

    Attributes:
        p: goal position [m] (base frame), or a displacement when ``relative``.
        quat_xyzw: goal orientation, a rotation increment when ``relative``, or
            None: keep the present orientation.
        mode: ``pose`` (orientation interpolated) or ``position`` (free).
        relative: ``p`` and ``quat_xyzw`` are relative to the present pose.
        reference: frame of a relative move: ``base`` or ``tool``.
        speed: fraction of the robot's Cartesian limits, in (0, 1].
        plan_timeout: longest the daemon may take to plan and start it [s].
    """

    p: tuple[float, ...]
    quat_xyzw: tuple[float, ...] | None
    mode: str = "pose"
    relative: bool = False
    reference: str = "base"
    speed: float = 1.0
    plan_timeout: float = DEFAULT_PLAN_TIMEOUT
    type: str = "linear"


def parse_goal(
    message: dict[str, Any], robot: Robot, current_q: tuple[float, ...] = (),
    frames: list[str] | None = None,
) -> Goal | PoseGoal | LinearGoal:
    """Validate a goal request against the robot's limits and workspace.

    Args:
        message: the decoded request.
        robot: the robot (limits, home, workspace).
        current_q: the commanded pose [rad], the IK seed of pose goals.
        frames: the robot's frames (pose goals may name one).

    Raises:
        RequestError: ``unknown_type``, ``invalid`` or ``out_of_range``.
    """
    if message.get("type") == "pose":
        return _pose_goal(message, robot, current_q, frames or [])
    if message.get("type") == "linear":
        return _linear_goal(message, robot)
    if message.get("type") == "gripper":
        return _gripper_goal(message, robot)
    kind = message.get("type")
    parser = _GOAL_PARSERS.get(kind) if isinstance(kind, str) else None
    if parser is None:
        valid = ", ".join([*_GOAL_PARSERS, "pose", "linear", "gripper"])
        if "type" not in message:
            raise RequestError("invalid", f"goal has no 'type'; valid types: {valid}")
        raise RequestError("unknown_type", f"unknown goal type {show(kind)}; valid types: {valid}")
    return parser(message, robot)


def _joint_goal(message: dict[str, Any], robot: Robot) -> Goal:
    _only_fields(message, "joint", {"type", "q", "speed"})
    if "q" not in message:
        raise RequestError(
            "invalid", f"joint goal needs 'q': a list of {robot.dof} positions [rad]"
        )
    q = joint_vector(message["q"], "q", robot)
    return JointGoal(q=q, speed=_speed(message))


def _pose_goal(message: dict[str, Any], robot: Robot, current_q: tuple[float, ...],
               frames: list[str]) -> PoseGoal:
    _only_fields(message, "pose", {"type", "p", "quat_xyzw", "mode", "weights", "speed",
                                   "frame", "plan_timeout"})
    target_fields = {k: v for k, v in message.items() if k in ("p", "quat_xyzw", "mode",
                                                                  "weights")}
    target = _ik_target(target_fields, {}, robot, current_q, "")
    outside = robot.workspace.violation(target.p)
    if outside:
        raise RequestError("out_of_range", outside)
    return PoseGoal(target, _speed(message), _frame(message, frames), _plan_timeout(message))


def _linear_goal(message: dict[str, Any], robot: Robot) -> LinearGoal:
    _only_fields(message, "linear", {"type", "p", "quat_xyzw", "mode", "relative", "reference",
                                     "speed", "plan_timeout"})
    if "p" not in message:
        raise RequestError("invalid", "linear goal needs 'p': a position [m] "
                           "(or a displacement with \"relative\": true)")
    p = _vector(message["p"], "p", 3)
    quat = message.get("quat_xyzw")
    quat_xyzw = None if quat is None else _unit_quaternion(quat, "quat_xyzw")
    mode = message.get("mode", "pose")
    if mode not in ("pose", "position"):
        raise RequestError("unknown_type", f"mode {show(mode)} of a linear goal is not one of "
                           "pose, position")
    relative = message.get("relative", False)
    if not isinstance(relative, bool):
        raise RequestError("invalid", f"relative must be true or false, got {show(relative)}")
    reference = message.get("reference", "base")
    if reference not in ("base", "tool"):
        raise RequestError("invalid", f"reference {show(reference)} is not one of base, tool")
    if not relative:
        outside = robot.workspace.violation(p)
        if outside:
            raise RequestError("out_of_range", outside)
    elif math.sqrt(sum(x * x for x in p)) > MAX_DISPLACEMENT:
        raise RequestError("out_of_range", f"a relative move of {show(p)} m is longer than "
                           f"{MAX_DISPLACEMENT:g} m: no arm reaches that far")
    return LinearGoal(p, quat_xyzw, mode, relative, reference, _speed(message),
                      _plan_timeout(message))


def _gripper_goal(message: dict[str, Any], robot: Robot) -> Goal:
    """Move the gripper joint on its own, whatever the arm is doing."""
    _only_fields(message, "gripper", {"type", "position", "command", "speed"})
    gripper = robot.gripper
    if gripper is None:
        raise RequestError("unknown_type", f"{robot.name} has no gripper")
    if ("position" in message) == ("command" in message):
        raise RequestError("invalid", "a gripper goal needs either 'position' [rad] or "
                           "'command': open or close")
    command = message.get("command", "")
    if "command" in message:
        if command not in ("open", "close"):
            raise RequestError("invalid", f"command {show(command)} is not one of open, close")
        position = gripper.open if command == "open" else gripper.closed
    else:
        position = finite_number(message["position"], "position")
    index = robot.joint_names.index(gripper.joint)
    low, high = robot.joints[index].position
    if not low <= position <= high:
        raise RequestError("out_of_range", f"position = {position:.6g} rad is outside the "
                           f"limits of the gripper ({gripper.joint}): [{low:.6g}, {high:.6g}] rad")
    return GripperGoal(position, _speed(message), command)


def _home_goal(message: dict[str, Any], robot: Robot) -> Goal:
    _only_fields(message, "home", {"type", "speed"})
    return JointGoal(q=robot.home, speed=_speed(message), type="home")


def _stop_goal(message: dict[str, Any], robot: Robot) -> Goal:
    _only_fields(message, "stop", {"type"})
    return StopGoal()


def _hold_goal(message: dict[str, Any], robot: Robot) -> Goal:
    _only_fields(message, "hold", {"type"})
    return HoldGoal()


_GOAL_PARSERS: dict[str, Callable[[dict[str, Any], Robot], Goal]] = {
    "joint": _joint_goal,
    "home": _home_goal,
    "stop": _stop_goal,
    "hold": _hold_goal,
}


def joint_vector(value: Any, field: str, robot: Robot) -> tuple[float, ...]:
    """A list of ``robot.dof`` finite numbers inside the position limits [rad].

    Raises:
        RequestError: ``invalid`` (not a list, wrong length, not numbers, NaN/inf) or
            ``out_of_range`` (outside a joint's limits).
    """
    if not isinstance(value, list | tuple):
        raise RequestError(
            "invalid", f"{field} must be a list of {robot.dof} numbers [rad], "
            f"got {type(value).__name__}"
        )
    if len(value) != robot.dof:
        raise RequestError(
            "invalid", f"{field} has {len(value)} values; {robot.name} has {robot.dof} joints "
            f"({', '.join(robot.joint_names)})"
        )
    q = tuple(finite_number(x, f"{field}[{i}]") for i, x in enumerate(value))
    for i, (x, joint) in enumerate(zip(q, robot.joints, strict=True)):
        low, high = joint.position
        if not low <= x <= high:
            raise RequestError(
                "out_of_range",
                f"{field}[{i}] = {x:.6g} rad is outside the limits of joint {joint.name}: "
                f"[{low:.6g}, {high:.6g}] rad",
            )
    return q


def finite_number(value: Any, field: str) -> float:
    """A real, finite number (bools are not numbers here).

    Raises:
        RequestError: ``invalid``.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RequestError("invalid", f"{field} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise RequestError("invalid", f"{field} must be finite, got {value}")
    return float(value)


def _speed(message: dict[str, Any]) -> float:
    if "speed" not in message:
        return 1.0
    speed = finite_number(message["speed"], "speed")
    if not MIN_SPEED <= speed <= 1.0:
        raise RequestError(
            "out_of_range", f"speed = {speed:g} is outside [{MIN_SPEED:g}, 1] (fraction of the "
            f"joint limits)"
        )
    return speed


#: Slowest ``speed`` a goal or stream may ask for: 1 % of the limits (a 100 times
#: longer motion; slower ones would take hours and overflow the planner).
MIN_SPEED = 0.01
#: Longest relative straight-line move [m].
MAX_DISPLACEMENT = 5.0
#: Longest ``plan_timeout`` a goal may ask for [s].
MAX_PLAN_TIMEOUT = 120.0


def _plan_timeout(message: dict[str, Any]) -> float:
    if "plan_timeout" not in message:
        return DEFAULT_PLAN_TIMEOUT
    timeout = finite_number(message["plan_timeout"], "plan_timeout")
    if not 0.0 < timeout <= MAX_PLAN_TIMEOUT:
        raise RequestError("out_of_range", f"plan_timeout = {timeout:g} s is outside "
                           f"(0, {MAX_PLAN_TIMEOUT:g}] s")
    return timeout


def _only_fields(
    message: dict[str, Any], kind: str, allowed: set[str], what: str = "goal"
) -> None:
    extra = sorted(set(message) - allowed)
    if extra:
        raise RequestError(
            "invalid", f"unknown field {show(extra[0])} in a {kind} {what}; "
            f"fields: {', '.join(sorted(allowed))}"
        )


#: Most poses or targets one fk/ik query may carry.
MAX_BATCH = 10_000


def parse_fk(message: dict[str, Any], robot: Robot, frames: list[str]
             ) -> tuple[list[tuple[float, ...]], str | None, bool]:
    """Validate an fk query: ``{"q": [...] | [[...], ...], "frame"?}``.

    Returns:
        (joint vectors, frame or None for the tool, whether it was a batch).

    Raises:
        RequestError: ``invalid`` or ``out_of_range``.
    """
    _only_fields(message, "fk", {"q", "frame"}, what="query")
    if "q" not in message:
        raise RequestError(
            "invalid", f"fk needs 'q': {robot.dof} positions [rad], or a list of them"
        )
    frame = _frame(message, frames)
    value = message["q"]
    batch = isinstance(value, list) and bool(value) and isinstance(value[0], list | tuple)
    if not batch:
        return [joint_vector(value, "q", robot)], frame, False
    _batch_size(value, "q")
    return [joint_vector(v, f"q[{i}]", robot) for i, v in enumerate(value)], frame, True


def parse_ik(message: dict[str, Any], robot: Robot, frames: list[str],
             current_q: tuple[float, ...]) -> tuple[list[IkQuery], str | None, bool]:
    """Validate an ik query: one target at the top level, or ``{"targets": [...]}``.

    A target is ``{"p", "quat_xyzw"?, "mode"?, "seed"?, "weights"?, "tolerance"?,
    "time_budget"?}``; in a batch, ``mode``, ``seed``, ``weights``, ``tolerance`` and
    ``time_budget`` at the top level are defaults for every target.  The seed
    defaults to the arm's commanded pose.  ``tolerance`` is ``{"position"?: m,
    "orientation"?: rad}`` within (0, :data:`MAX_IK_TOLERANCE`]; ``time_budget`` [s]
    is within (0, :data:`MAX_IK_TIME_BUDGET`].

    Returns:
        (queries, frame or None for the tool, whether it was a batch).

    Raises:
        RequestError: ``invalid``, ``unknown_type`` or ``out_of_range``.
    """
    target_fields = {"p", "quat_xyzw", "mode", "seed", "weights", "tolerance", "time_budget"}
    frame = _frame(message, frames)
    if "targets" not in message:
        _only_fields(message, "ik", target_fields | {"frame"}, what="query")
        return [_ik_limits(message, {}, _ik_target(message, {}, robot, current_q, ""), "")
                ], frame, False
    _only_fields(message, "ik", {"targets", "frame", "mode", "seed", "weights", "tolerance",
                                 "time_budget"}, what="query")
    targets = message["targets"]
    if not isinstance(targets, list) or not targets:
        raise RequestError("invalid", "targets must be a non-empty list of target maps")
    _batch_size(targets, "targets")
    queries = []
    for i, target in enumerate(targets):
        where = f"targets[{i}]."
        if not isinstance(target, dict):
            raise RequestError("invalid", f"targets[{i}] must be a map with 'p'")
        _only_fields(target, "ik target", target_fields, what="map")
        query = _ik_target(target, message, robot, current_q, where)
        queries.append(_ik_limits(target, message, query, where))
    return queries, frame, True


#: Largest tolerance an ik request may ask for: position [m] and orientation [rad].
MAX_IK_TOLERANCE = {"position": 0.01, "orientation": 0.1}
#: Longest time budget an ik request may ask for [s] (two of the worker's slices).
MAX_IK_TIME_BUDGET = 0.1


def _ik_limits(target: dict[str, Any], defaults: dict[str, Any], query: IkQuery,
               where: str) -> IkQuery:
    """``query`` with the target's (or the batch's) ``tolerance`` and ``time_budget``."""
    tolerance = target.get("tolerance", defaults.get("tolerance"))
    budget = target.get("time_budget", defaults.get("time_budget"))
    limits: dict[str, float | None] = dict.fromkeys(
        ("position_tolerance", "orientation_tolerance", "time_budget"))
    if tolerance is not None:
        if not isinstance(tolerance, dict) or not tolerance:
            raise RequestError("invalid", f"{where}tolerance must be a map "
                               "{'position'?: m, 'orientation'?: rad}")
        extra = sorted(set(tolerance) - set(MAX_IK_TOLERANCE), key=str)
        if extra:
            raise RequestError("invalid", f"unknown field {show(extra[0])} in "
                               f"{where}tolerance; fields: orientation, position")
        for name, value in tolerance.items():
            limits[f"{name}_tolerance"] = _bounded(value, f"{where}tolerance.{name}",
                                                   MAX_IK_TOLERANCE[name])
    if budget is not None:
        limits["time_budget"] = _bounded(budget, f"{where}time_budget", MAX_IK_TIME_BUDGET)
    return query.limited(limits["position_tolerance"], limits["orientation_tolerance"],
                         limits["time_budget"])


def _bounded(value: Any, field: str, maximum: float) -> float:
    """A finite number in (0, ``maximum``]; ``out_of_range`` naming ``field`` otherwise."""
    number = finite_number(value, field)
    if not 0 < number <= maximum:
        raise RequestError("out_of_range", f"{field} must be > 0 and at most {maximum:g}, "
                           f"got {number:g}")
    return number


def _ik_target(target: dict[str, Any], defaults: dict[str, Any], robot: Robot,
               current_q: tuple[float, ...], where: str) -> IkQuery:
    def field(name: str) -> Any:
        return target.get(name, defaults.get(name))

    if "p" not in target:
        raise RequestError("invalid", f"{where}p is missing: the position [m], 3 numbers")
    p = _vector(target["p"], f"{where}p", 3)
    quat = field("quat_xyzw")
    quat_xyzw = None if quat is None else _unit_quaternion(quat, f"{where}quat_xyzw")
    mode = field("mode") or ("position" if quat_xyzw is None else "pose")
    if mode not in MODES:
        raise RequestError("unknown_type",
                           f"{where}mode {show(mode)} is not one of {', '.join(MODES)}")
    if mode != "position" and quat_xyzw is None:
        raise RequestError("invalid", f"{where}quat_xyzw is needed in {mode} mode")
    seed = field("seed")
    seed_q = current_q if seed is None else joint_vector(seed, f"{where}seed", robot)
    weights = field("weights")
    if weights is not None:
        weights = _vector(weights, f"{where}weights", 6)
        if min(weights) < 0 or max(weights) == 0:
            raise RequestError("out_of_range",
                               f"{where}weights must be >= 0 with at least one > 0")
    return IkQuery(p, quat_xyzw, mode, seed_q, weights)


def _vector(value: Any, field: str, length: int) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != length:
        raise RequestError("invalid", f"{field} must be a list of {length} numbers")
    return tuple(finite_number(x, f"{field}[{i}]") for i, x in enumerate(value))


def _unit_quaternion(value: Any, field: str) -> tuple[float, ...]:
    quat = _vector(value, field, 4)
    norm = math.sqrt(sum(x * x for x in quat))
    if abs(norm - 1.0) > 1e-3:
        raise RequestError("invalid", f"{field} must be a unit quaternion (x, y, z, w); "
                           f"its norm is {norm:.6g}")
    return tuple(x / norm for x in quat)


def _frame(message: dict[str, Any], frames: list[str]) -> str | None:
    frame = message.get("frame")
    if frame is None:
        return None
    if not isinstance(frame, str) or frame not in frames:
        raise RequestError("invalid", f"frame {show(frame)} is not a frame of the robot; "
                           f"frames: {', '.join(frames)}")
    return frame


def _batch_size(items: list[Any], field: str) -> None:
    if len(items) > MAX_BATCH:
        raise RequestError("out_of_range",
                           f"{field} has {len(items)} entries; the limit is {MAX_BATCH}")


#: Stream message kinds.
STREAM_TYPES = ("joint", "chunk", "velocity", "twist")
#: Longest jitter buffer a stream may ask for [s].
MAX_DELAY = 0.5
#: Most rows of an action chunk, and its row spacing range [s].
MAX_CHUNK, MIN_CHUNK_DT, MAX_CHUNK_DT = 200, 0.001, 1.0
#: Longest session id [characters].
MAX_SESSION = 64


def parse_stream(message: dict[str, Any], robot: Robot) -> StreamCommand:
    """Validate a stream message.

    ``{"session", "seq", "timeout"?, "type": "joint", "q", "speed"?, "follow"?, "stamp"?,
    "delay"?, "max_step"?}``, ``{..., "type": "chunk", "q": [[...], ...], "dt", "t0"?,
    "delay"?, "max_step"?}``, ``{..., "type": "velocity", "dq", "speed"?}`` or
    ``{..., "type": "twist", "v", "w", "frame"?: "base"|"tool", "speed"?}``.

    Raises:
        RequestError: ``invalid``, ``unknown_type`` or ``out_of_range``.
    """
    kind = message.get("type")
    if kind not in STREAM_TYPES:
        raise RequestError("unknown_type", f"stream type {show(kind)} is not one of "
                           f"{', '.join(STREAM_TYPES)}")
    fields = {"joint": {"q", *TRACK_FIELDS}, "chunk": {"q", "dt", "t0", "delay", "max_step"},
              "velocity": {"dq"}, "twist": {"v", "w", "frame"}}[kind]
    _only_fields(message, kind, {"type", "session", "seq", "timeout", "speed", *fields},
                 what="stream message")
    session = message.get("session")
    if not isinstance(session, str) or not 0 < len(session) <= MAX_SESSION:
        raise RequestError("invalid", f"session must be a string of 1..{MAX_SESSION} "
                           f"characters naming the stream, got {show(session)}")
    seq = message.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise RequestError("invalid", f"seq must be an integer >= 0, got {show(seq)}")
    timeout = DEFAULT_TIMEOUT
    if "timeout" in message:
        timeout = finite_number(message["timeout"], "timeout")
        if not 0.0 < timeout <= MAX_TIMEOUT:
            raise RequestError("out_of_range", f"timeout = {timeout:g} s is outside "
                               f"(0, {MAX_TIMEOUT:g}] s")
    values, frame = _stream_values(message, kind, robot)
    track = _track_options(message, kind) if kind in ("joint", "chunk") else TrackOptions()
    return StreamCommand(session, seq, timeout, kind, values, frame, _speed(message),
                         track=track)


#: Fields of a joint stream message that say how it is followed.
TRACK_FIELDS = ("follow", "stamp", "delay", "max_step")


def _track_options(message: dict[str, Any], kind: str) -> TrackOptions:
    """``follow``, ``stamp``, ``delay``, ``max_step`` (and a chunk's ``dt``, ``t0``)."""
    follow = message.get("follow", "track") if kind == "joint" else "track"
    if follow not in FOLLOW_MODES:
        raise RequestError("invalid", f"follow {show(follow)} is not one of "
                           f"{', '.join(FOLLOW_MODES)}")
    delay = _optional(message, "delay", 0.0, MAX_DELAY, "s")
    max_step = _optional(message, "max_step", 0.0, math.inf, "rad")
    if max_step == 0.0:
        raise RequestError("out_of_range", "max_step must be > 0 rad (omit it to clamp)")
    if kind == "joint":
        stamp = None if "stamp" not in message else finite_number(message["stamp"], "stamp")
        return TrackOptions(follow, stamp, delay, max_step)
    if "dt" not in message:
        raise RequestError("invalid", "a chunk needs 'dt': the spacing of its rows [s]")
    dt = finite_number(message["dt"], "dt")
    if not MIN_CHUNK_DT <= dt <= MAX_CHUNK_DT:
        raise RequestError("out_of_range", f"dt = {dt:g} s is outside [{MIN_CHUNK_DT:g}, "
                           f"{MAX_CHUNK_DT:g}] s")
    t0 = None if "t0" not in message else finite_number(message["t0"], "t0")
    return TrackOptions("track", None, delay, max_step, dt, t0)


def _optional(message: dict[str, Any], name: str, low: float, high: float,
              unit: str) -> float | None:
    """An optional number field within [low, high], or None when absent."""
    if name not in message:
        return None
    value = finite_number(message[name], name)
    if not low <= value <= high:
        raise RequestError("out_of_range", f"{name} = {value:g} {unit} is outside "
                           f"[{low:g}, {high:g}] {unit}")
    return value


def _stream_values(message: dict[str, Any], kind: str, robot: Robot) -> tuple[Any, str]:
    if kind == "chunk":
        rows = message.get("q")
        if not isinstance(rows, list) or not 1 <= len(rows) <= MAX_CHUNK:
            raise RequestError("invalid", f"a chunk's 'q' must be a list of 1..{MAX_CHUNK} "
                               f"rows of {robot.dof} positions [rad]")
        return np.array([joint_vector(row, f"q[{i}]", robot) for i, row in enumerate(rows)]), \
            "base"
    if kind == "joint":
        if "q" not in message:
            raise RequestError("invalid", f"a joint stream message needs 'q': {robot.dof} "
                               f"positions [rad]")
        return np.array(joint_vector(message["q"], "q", robot)), "base"
    if kind == "velocity":
        if "dq" not in message:
            raise RequestError("invalid", f"a velocity stream message needs 'dq': {robot.dof} "
                               f"velocities [rad/s]")
        dq = _vector(message["dq"], "dq", robot.dof)
        for i, (x, joint) in enumerate(zip(dq, robot.joints, strict=True)):
            if abs(x) > joint.velocity:
                raise RequestError("out_of_range", f"dq[{i}] = {x:.6g} rad/s is beyond the "
                                   f"velocity limit of joint {joint.name}: {joint.velocity:g} "
                                   f"rad/s")
        return np.array(dq), "base"
    if "v" not in message or "w" not in message:
        raise RequestError("invalid", "a twist stream message needs 'v' [m/s] and 'w' [rad/s], "
                           "3 numbers each")
    frame = message.get("frame", "base")
    if frame not in ("base", "tool"):
        raise RequestError("invalid", f"frame {show(frame)} is not one of base, tool")
    v, w = _vector(message["v"], "v", 3), _vector(message["w"], "w", 3)
    for name, vector, limit, unit in (("v", v, robot.cartesian.speed, "m/s"),
                                      ("w", w, robot.cartesian.angular_speed, "rad/s")):
        norm = math.sqrt(sum(x * x for x in vector))
        if norm > limit:
            raise RequestError("out_of_range", f"|{name}| = {norm:.4g} {unit} is beyond the "
                               f"robot's Cartesian limit of {limit:g} {unit}")
    return np.array((*v, *w)), frame
