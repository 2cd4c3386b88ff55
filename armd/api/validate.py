"""Turn a decoded goal map into a checked command, or say exactly what is wrong.

Every message names the field, the value and what is allowed, so a user who
mistyped a goal can fix it from the error alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from armd.errors import RequestError
from armd.loop.commands import Goal, HoldGoal, JointGoal, StopGoal
from armd.robot import Robot


def parse_goal(message: dict[str, Any], robot: Robot) -> Goal:
    """Validate a goal request against the robot's limits.

    Raises:
        RequestError: ``unknown_type``, ``invalid`` or ``out_of_range``.
    """
    kind = message.get("type")
    parser = _GOAL_PARSERS.get(kind) if isinstance(kind, str) else None
    if parser is None:
        valid = ", ".join(_GOAL_PARSERS)
        if "type" not in message:
            raise RequestError("invalid", f"goal has no 'type'; valid types: {valid}")
        raise RequestError("unknown_type", f"unknown goal type {kind!r}; valid types: {valid}")
    return parser(message, robot)


def _joint_goal(message: dict[str, Any], robot: Robot) -> Goal:
    _only_fields(message, "joint", {"type", "q", "speed"})
    if "q" not in message:
        raise RequestError(
            "invalid", f"joint goal needs 'q': a list of {robot.dof} positions [rad]"
        )
    q = joint_vector(message["q"], "q", robot)
    return JointGoal(q=q, speed=_speed(message))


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
    if not 0.0 < speed <= 1.0:
        raise RequestError(
            "out_of_range", f"speed = {speed:g} is outside (0, 1] (fraction of the joint limits)"
        )
    return speed


def _only_fields(message: dict[str, Any], kind: str, allowed: set[str]) -> None:
    extra = sorted(set(message) - allowed)
    if extra:
        raise RequestError(
            "invalid", f"unknown field {extra[0]!r} in a {kind} goal; "
            f"fields: {', '.join(sorted(allowed))}"
        )
