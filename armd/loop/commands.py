"""What the control loop can be asked to do, and what it reports.

Commands are frozen dataclasses in SI units, already validated by the API
layer; the loop trusts their shape and checks only what depends on its state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from armd.robot import FloatArray


class Mode(StrEnum):
    """The loop's state machine.

    idle: at rest, no goal; holding: at rest, asked to hold; moving: following a
    joint motion (and settling after it); streaming: following a target stream;
    stopping: decelerating to rest; fault: the backend failed, commands refused.
    """

    IDLE = "idle"
    MOVING = "moving"
    HOLDING = "holding"
    STREAMING = "streaming"
    STOPPING = "stopping"
    FAULT = "fault"


class GoalStatus(StrEnum):
    """Goal life cycle: accepted -> active -> one of the terminal states."""

    ACCEPTED = "accepted"
    ACTIVE = "active"
    SUCCEEDED = "succeeded"
    ABORTED = "aborted"
    PREEMPTED = "preempted"
    CANCELED = "canceled"

    @property
    def terminal(self) -> bool:
        """True for the statuses a goal never leaves."""
        return self not in (GoalStatus.ACCEPTED, GoalStatus.ACTIVE)


@dataclass(frozen=True)
class JointGoal:
    """Move to joint positions with a jerk-limited, time-synchronised motion.

    Attributes:
        q: target positions [rad], in joint order, inside the limits.
        speed: fraction of the joint limits to use, in (0, 1].
        type: wire name of the request (``joint`` or ``home``).
    """

    q: tuple[float, ...]
    speed: float = 1.0
    type: str = "joint"


@dataclass(frozen=True)
class PathGoal:
    """Play back a joint path planned and checked beside the loop (a straight-line move).

    Attributes:
        q: joint positions [rad], shape (rows, dof), one row per control period;
            the first row must be the commanded pose when the goal starts (the
            arm at rest).  Not to be modified once submitted.
        dt: period of the rows [s].
        line: start and end of the tool's straight line [m], shape (2, 3), or
            None; the measured tool straying further from it than the robot's
            ``path_tolerance`` aborts the goal.
        type: wire name of the request (``linear``).
    """

    q: FloatArray = field(repr=False)
    dt: float
    line: FloatArray | None = None
    type: str = "linear"


@dataclass(frozen=True)
class GripperGoal:
    """Move the gripper joint on its own trajectory, whatever the arm is doing.

    Attributes:
        position: target [rad], inside the gripper joint's limits.
        speed: fraction of the gripper joint's limits, in (0, 1].
        command: ``open`` or ``close`` when the request named one, else empty.
            A ``close`` stopped short by an object succeeds (a grasp); any
            other gripper goal stopped short is aborted.
        type: wire name of the request.
    """

    position: float
    speed: float = 1.0
    command: str = ""
    type: str = "gripper"


@dataclass(frozen=True)
class StopGoal:
    """Decelerate to rest (jerk-limited, at full limits), then stay idle."""

    type: str = "stop"


@dataclass(frozen=True)
class HoldGoal:
    """Keep the present pose: decelerate to rest if moving, then hold there."""

    type: str = "hold"


Goal = JointGoal | PathGoal | GripperGoal | StopGoal | HoldGoal
