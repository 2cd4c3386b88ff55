"""Kinematics queries answered in a worker process, beside the control loop.

IK restarts can take milliseconds and hold the GIL the whole time; in a thread
they would delay ticks.  A one-process pool keeps them off the loop's
interpreter entirely: the daemon hands over plain arrays and gets plain
results back.  The worker builds its own :class:`Kinematics` and
:class:`IkSolver` from the robot definition once, at start.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from armd.kinematics.ik import IkOptions, IkSolver, IkTarget, Mode
from armd.kinematics.linear import PathError, plan_linear
from armd.kinematics.model import Kinematics
from armd.robot import FloatArray, load_robot


@dataclass(frozen=True)
class IkQuery:
    """One IK target, validated.

    Attributes:
        p: position [m].
        quat_xyzw: orientation, or None (position mode).
        mode: ``pose``, ``axis`` or ``position``.
        seed: start of the search [rad].
        weights: per-row error weights (x, y, z, rx, ry, rz), or None.
    """

    p: tuple[float, ...]
    quat_xyzw: tuple[float, ...] | None
    mode: Mode
    seed: tuple[float, ...]
    weights: tuple[float, ...] | None = None


_solvers: dict[str, IkSolver] = {}  # worker-process state: frame -> solver


def _init_worker(robot_path: str) -> None:
    kinematics = Kinematics(load_robot(robot_path))
    _solvers[""] = IkSolver(kinematics, options=IkOptions())


def _solver(frame: str | None) -> IkSolver:
    default = _solvers[""]
    if frame is None or frame == default.kinematics.tool_frame:
        return default
    if frame not in _solvers:
        _solvers[frame] = IkSolver(default.kinematics, frame=frame)
    return _solvers[frame]


def _solve(queries: list[IkQuery], frame: str | None) -> list[dict[str, Any]]:
    solver = _solver(frame)
    results = []
    for query in queries:
        rotation = None
        if query.quat_xyzw is not None:
            rotation = pin.Quaternion(np.array(query.quat_xyzw)).normalized().matrix()
        weights = None if query.weights is None else np.array(query.weights)
        target = IkTarget(np.array(query.p), rotation, query.mode, weights)
        result = solver.solve(target, np.array(query.seed))
        results.append({
            "q": result.q.tolist(), "success": result.success,
            "position_error": result.position_error,
            "orientation_error": result.orientation_error,
            "reason": result.reason, "iterations": result.iterations,
            "attempts": result.attempts,
        })
    return results


def _fk(qs: list[tuple[float, ...]], frame: str | None) -> list[dict[str, Any]]:
    kinematics = _solvers[""].kinematics
    poses = []
    for q in qs:
        pose = kinematics.fk(np.array(q), frame)
        poses.append({"p": pose.p.tolist(), "quat_xyzw": pose.quat_xyzw.tolist()})
    return poses


def _plan_linear(start_q: tuple[float, ...], p: tuple[float, ...],
                 quat_xyzw: tuple[float, ...] | None, mode: Mode, relative: bool,
                 reference: str, speed: float, rate: float) -> dict[str, Any]:
    kinematics = _solvers[""].kinematics
    robot = kinematics.robot
    q0 = np.array(start_q)
    p0, r0 = kinematics.placement(q0, kinematics.tool_id)
    step = np.array(p)
    turn = np.eye(3) if quat_xyzw is None else _rotation(quat_xyzw)
    if not relative:
        goal_p, goal_r = step, (r0 if quat_xyzw is None else turn)
    elif reference == "tool":
        goal_p, goal_r = p0 + r0 @ step, r0 @ turn
    else:
        goal_p, goal_r = p0 + step, turn @ r0
    try:
        plan = plan_linear(kinematics, q0, goal_p, None if mode == "position" else goal_r, mode,
                           robot.cartesian, speed, rate, robot.workspace)
    except PathError as exc:
        return {"error": str(exc)}
    return {"q": plan.q.tolist(), "dt": plan.dt, "duration": plan.duration,
            "length": plan.length, "angle": plan.angle}


def _rotation(quat_xyzw: tuple[float, ...]) -> FloatArray:
    matrix: FloatArray = pin.Quaternion(np.array(quat_xyzw)).normalized().matrix()
    return matrix


def _ping() -> bool:
    return bool(_solvers)


class KinematicsService:
    """A worker process answering FK and IK for one robot.

    Args:
        robot_path: the robot's ``robot.toml``, loaded again in the worker.
    """

    def __init__(self, robot_path: str) -> None:
        context = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self._pool = ProcessPoolExecutor(1, mp_context=context, initializer=_init_worker,
                                         initargs=(robot_path,))

    def warm_up(self) -> Future[bool]:
        """Start the worker now, so the first query does not pay for its imports."""
        return self._pool.submit(_ping)

    def ik(self, queries: list[IkQuery], frame: str | None = None) -> Future[list[dict[str, Any]]]:
        """Solve IK for each query (in order)."""
        return self._pool.submit(_solve, queries, frame)

    def fk(self, qs: list[tuple[float, ...]], frame: str | None = None
           ) -> Future[list[dict[str, Any]]]:
        """Pose of ``frame`` (default the tool) for each joint vector [rad]."""
        return self._pool.submit(_fk, qs, frame)

    def plan_linear(self, start_q: tuple[float, ...], goal: Any, rate: float
                    ) -> Future[dict[str, Any]]:
        """Plan a straight-line move (a validated ``LinearGoal``) from ``start_q`` [rad]."""
        return self._pool.submit(_plan_linear, start_q, goal.p, goal.quat_xyzw, goal.mode,
                                 goal.relative, goal.reference, goal.speed, rate)

    def close(self) -> None:
        """Stop the worker (pending queries are cancelled)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


