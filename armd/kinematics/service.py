"""Kinematics answered in a worker process, beside the control loop.

IK restarts can take milliseconds and hold the GIL the whole time; in a thread
they would delay ticks.  A one-process pool keeps them off the loop's
interpreter entirely: the daemon hands over plain values (bytes, tuples) and
gets plain values or numpy arrays back, which cross the process boundary
cheaply.  The worker builds its own :class:`Kinematics` and :class:`IkSolver`
from the robot definition once, at start; if it dies, the service starts a new
one and the request in flight gets an ``unavailable`` error.

The worker never outlives the daemon, even one killed by SIGKILL: on Linux the
kernel kills it when the daemon's thread that started it ends
(``PR_SET_PDEATHSIG``; the service starts it from the thread that creates or
restarts the service, the daemon's main thread), and everywhere it watches its
parent's pid and exits when it changes.  ``spawn`` also starts multiprocessing's
resource tracker (``popen_spawn_posix`` always does), which unlinks the pool's
named semaphores from ``/dev/shm`` when their owner dies unclean; it holds no
process of its own alive and exits as soon as the daemon and the worker, the
holders of its pipe, are gone.

The functions below the service's class run in the worker.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from multiprocessing.synchronize import Event as EventType
from typing import Any, TypeVar

import numpy as np
import pinocchio as pin

from armd.errors import RequestError
from armd.kinematics.ik import IkOptions, IkSolver, IkTarget, Mode
from armd.kinematics.linear import PathError, plan_linear
from armd.kinematics.model import Kinematics
from armd.robot import FloatArray, Robot, load_robot

log = logging.getLogger(__name__)

#: How much nicer than the daemon the worker runs (CFS weights: about 1/10 of its share).
WORKER_NICENESS = 10
T = TypeVar("T")


@dataclass(frozen=True)
class IkQuery:
    """One IK target, validated.

    Attributes:
        p: position [m].
        quat_xyzw: orientation, or None (position mode).
        mode: ``pose``, ``axis`` or ``position``.
        seed: start of the search [rad].
        weights: per-row error weights (x, y, z, rx, ry, rz), or None.
        position_tolerance: accepted position error [m], or None for the solver's.
        orientation_tolerance: accepted orientation or axis error [rad], or None.
        time_budget: wall time of the solve [s], or None for the solver's.
    """

    p: tuple[float, ...]
    quat_xyzw: tuple[float, ...] | None
    mode: Mode
    seed: tuple[float, ...]
    weights: tuple[float, ...] | None = None
    position_tolerance: float | None = None
    orientation_tolerance: float | None = None
    time_budget: float | None = None

    def limited(self, position_tolerance: float | None = None,
                orientation_tolerance: float | None = None,
                time_budget: float | None = None) -> IkQuery:
        """A copy with these tolerances [m], [rad] and time budget [s] (None: the solver's)."""
        return replace(self, position_tolerance=position_tolerance,
                       orientation_tolerance=orientation_tolerance, time_budget=time_budget)

    def options(self, default: IkOptions) -> IkOptions:
        """``default`` with this query's tolerances and time budget put in."""
        if (self.position_tolerance is None and self.orientation_tolerance is None
                and self.time_budget is None):
            return default
        return replace(
            default,
            position_tolerance=_given(self.position_tolerance, default.position_tolerance),
            orientation_tolerance=_given(self.orientation_tolerance,
                                         default.orientation_tolerance),
            time_budget=_given(self.time_budget, default.time_budget))


def _given(value: float | None, default: float) -> float:
    return default if value is None else value


#: How often a wait for the worker asks whether its answer is still wanted [s].
CHECK_INTERVAL = 0.05


class KinematicsService:
    """A worker process answering kinematics for one robot, restarted if it dies.

    Args:
        robot_path: the robot's ``robot.toml``, loaded again in the worker.
    """

    def __init__(self, robot_path: str) -> None:
        self._robot_path = robot_path
        self._started: Future[bool] = Future()
        self._pool = self._start()
        self.restarts = 0  # times the worker died and was replaced

    def _start(self) -> ProcessPoolExecutor:
        """A new pool whose worker is started now, from this (long-lived) thread.

        The worker is killed when the thread that starts it ends (see the module's
        docstring), so it is started here rather than by whichever thread
        happens to submit first.
        """
        context = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self._abandon = context.Event()
        pool = ProcessPoolExecutor(1, mp_context=context, initializer=_init_worker,
                                   initargs=(self._robot_path, os.getpid(), self._abandon))
        self._started = pool.submit(_ping)
        return pool

    def warm_up(self) -> Future[bool]:
        """The worker's first answer: await it so the first query does not pay for imports."""
        return self._started

    def run(self, function: Callable[..., T], *args: Any,
            check: Callable[[], bool] | None = None) -> T:
        """Run ``function(*args)`` in the worker and wait for its result (blocking).

        ``function`` must be a module-level function (it is pickled by name).
        Called from the daemon's kinematics thread.

        Args:
            function: what to run.
            args: its arguments.
            check: called every :data:`CHECK_INTERVAL` while waiting; True when
                the result is no longer wanted (the caller was answered): the
                worker is then told to abandon the work (:func:`abandoned`;
                a line's planning stops at its next sample).  It must not
                raise.  The wait still lasts until the worker is done, so the
                worker is never handed a second call while busy.

        Raises:
            RequestError: ``unavailable`` when the worker died on the way; a new
                worker is started, so the request may simply be sent again.
        """
        pool = self._pool
        self._abandon.clear()  # the last call is done: this one is wanted
        try:
            future = pool.submit(function, *args)
        except BrokenProcessPool:
            pool = self._restart(pool)
            future = pool.submit(function, *args)
        try:
            while check is not None:
                try:
                    return future.result(timeout=CHECK_INTERVAL)
                except TimeoutError:
                    if check():
                        self._abandon.set()
                        check = None
            return future.result()
        except BrokenProcessPool as exc:
            self._restart(pool)
            raise RequestError("unavailable", "the kinematics worker died while answering; "
                               "a new one has been started: send the request again") from exc

    def _restart(self, broken: ProcessPoolExecutor) -> ProcessPoolExecutor:
        """Replace ``broken`` (once, however many requests saw it break)."""
        if self._pool is broken:
            log.error("the kinematics worker died; starting a new one")
            broken.shutdown(wait=False, cancel_futures=True)
            self._pool = self._start()
            self.restarts += 1
        return self._pool

    def close(self) -> None:
        """Stop the worker (pending queries are cancelled)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


# -- in the worker process ------------------------------------------------------

_solvers: dict[str, IkSolver] = {}  # frame -> solver ("" is the tool's)
_abandon: list[EventType] = []  # set by the daemon when the call running is no longer wanted


#: How often the worker checks that its parent is alive [s].
PARENT_POLL = 0.5
#: ``prctl`` option: the signal this process gets when its parent thread ends.
PR_SET_PDEATHSIG = 1


def _init_worker(robot_path: str, parent: int, abandon: EventType) -> None:
    """Tie the worker's life to the daemon ``parent`` (a pid), yield to it, build the solvers.

    The worker runs at :data:`WORKER_NICENESS`: a batch of hard IK keeps a core
    busy for seconds, and on a machine of few cores the scheduler would
    otherwise share the loop's core with it evenly, a tick late whenever the
    worker's slice runs on.  Niced, it still gets every cycle the loop leaves.
    """
    _end_with_parent(parent)
    try:
        os.nice(WORKER_NICENESS)
    except OSError as exc:  # a seccomp filter without setpriority: run at the daemon's priority
        log.warning("armd: the kinematics worker could not lower its priority: %s", exc)
    kinematics = Kinematics(load_robot(robot_path))
    _solvers[""] = IkSolver(kinematics, options=IkOptions())
    _abandon[:] = [abandon]
    if kinematics.robot.collision.enabled:  # ready before the first goal, not built by it
        from armd.collision.checks import worker_collision  # it imports this module

        worker_collision()


def abandoned() -> bool:
    """True when the daemon no longer wants the call running (call in the worker only)."""
    return bool(_abandon) and _abandon[0].is_set()


def _end_with_parent(parent: int) -> None:
    """End this process when ``parent`` ends, however it ends.

    SIGINT is ignored: a Ctrl-C in the terminal reaches the whole process
    group, and the daemon, not the worker, decides what it means (the daemon
    then closes the pool).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent:  # it died before the signal was asked for
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="armd-parent-watch",
                     daemon=True).start()


def _parent_death_signal(signum: int) -> bool:
    """Ask Linux to send ``signum`` here when the parent thread ends; False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, signum, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int, period: float = PARENT_POLL) -> None:
    """Exit the process once its parent is no longer ``parent`` (checked every ``period`` s).

    The portable backstop to :func:`_parent_death_signal`: an orphan is
    re-parented (to init or a subreaper), which changes ``os.getppid()``.
    """
    while os.getppid() == parent:
        time.sleep(period)
    os._exit(1)


def _ping() -> bool:
    return bool(_solvers)


def worker_kinematics() -> Kinematics:
    """The worker's kinematics (call in the worker only)."""
    return _solvers[""].kinematics


def worker_robot() -> Robot:
    """The worker's robot definition (call in the worker only)."""
    return _solvers[""].kinematics.robot


def _solver(frame: str | None) -> IkSolver:
    default = _solvers[""]
    if frame is None or frame == default.kinematics.tool_frame:
        return default
    if frame not in _solvers:
        _solvers[frame] = IkSolver(default.kinematics, frame=frame)
    return _solvers[frame]


def solve_ik(queries: list[IkQuery], frame: str | None) -> list[dict[str, Any]]:
    """Solve each query for ``frame`` (None: the tool), in order, as wire maps."""
    solver = _solver(frame)
    results = []
    for query in queries:
        rotation = None if query.quat_xyzw is None else _rotation(query.quat_xyzw)
        weights = None if query.weights is None else np.array(query.weights)
        target = IkTarget(np.array(query.p), rotation, query.mode, weights)
        result = solver.solve(target, np.array(query.seed), query.options(solver.options))
        results.append({
            "q": result.q.tolist(), "success": result.success,
            "position_error": result.position_error,
            "orientation_error": result.orientation_error,
            "reason": result.reason, "iterations": result.iterations,
            "attempts": result.attempts,
        })
    return results


def solve_fk(qs: list[tuple[float, ...]], frame: str | None) -> list[dict[str, Any]]:
    """Pose of ``frame`` (None: the tool) for each joint vector [rad], as wire maps."""
    kinematics = worker_kinematics()
    poses = []
    for q in qs:
        pose = kinematics.fk(np.array(q), frame)
        poses.append({"p": pose.p.tolist(), "quat_xyzw": pose.quat_xyzw.tolist()})
    return poses


def plan_line(start_q: tuple[float, ...], p: tuple[float, ...],
              quat_xyzw: tuple[float, ...] | None, mode: Mode, relative: bool,
              reference: str, speed: float, rate: float) -> dict[str, Any]:
    """Plan a straight-line tool move (the fields of a validated ``LinearGoal``).

    Returns:
        ``{"error": why}``, or the plan: ``q`` (a numpy array, one row per
        period: it crosses the process boundary as one buffer), ``dt``,
        ``duration``, ``length``, ``angle``, ``slowed`` and ``line`` (the
        tool's start and end positions [m]).
    """
    kinematics = worker_kinematics()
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
                           robot.cartesian, speed, rate, robot.workspace, abandoned=abandoned)
    except PathError as exc:
        return {"error": str(exc)}
    return {"q": plan.q, "dt": plan.dt, "duration": plan.duration, "length": plan.length,
            "angle": plan.angle, "slowed": plan.slowed,
            "line": np.array([p0, goal_p])}


def _rotation(quat_xyzw: tuple[float, ...]) -> FloatArray:
    matrix: FloatArray = pin.Quaternion(np.array(quat_xyzw)).normalized().matrix()
    return matrix
