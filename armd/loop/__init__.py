"""The control loop: state machine, goal life cycle and timing."""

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
from armd.loop.controller import ControlLoop, GoalRef, LoopConfig, LoopSink, StateSample
from armd.loop.stats import Distribution, LoopReport, LoopStats

__all__ = [
    "ControlLoop", "Distribution", "Goal", "GoalRef", "GoalStatus", "GripperGoal", "HoldGoal",
    "JointGoal", "LoopConfig", "LoopReport", "LoopSink", "LoopStats", "Mode", "PathGoal",
    "StateSample", "StopGoal",
]
