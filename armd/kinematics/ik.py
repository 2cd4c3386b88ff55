"""Inverse kinematics: damped least squares (Levenberg–Marquardt) with restarts.

One solve runs LM from the seed (the current pose, so the answer is the
nearest continuation of the arm), then, if that fails, from other seeds
inside the joint limits until a time budget runs out: first the sampled
configurations whose tool poses lie nearest the target
(:mod:`armd.kinematics.seeds`), then random ones.  Each step solves

    (Jᵀ W J + λ I) Δq = Jᵀ W e,     λ = λ0 · ‖W e‖² + λ_min

with the error-dependent damping of Sugihara's LM: large steps far from the
target, Gauss–Newton speed close to it, and no blow-up at singularities.
Joint limits are an active set: a joint whose step would cross its limit is
put on it and the step of the others is solved again without it.

A chain with a spherical wrist (found in the model, see
:mod:`armd.kinematics.wrist`) solves full poses differently: with a shoulder
whose first two axes meet, every closed-form solution within the limits is
tried, nearest the seed first; otherwise each attempt places the wrist centre
with the arm joints (a 3-D LM) and tries the closed-form wrist solutions.

Modes:
    ``pose`` (6-D): position and full orientation.
    ``axis`` (5-D): position and the direction of the tool's z axis, the
        rotation about it free (what a 5-DOF arm such as the SO-101 can do).
    ``position`` (3-D): position only.

When no solve converges, the result carries the nearest pose found, its
residual and the likely reason: outside the workspace, joint limits, or a
singularity.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, cast

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from armd.kinematics.model import Kinematics
from armd.kinematics.seeds import SeedTable
from armd.kinematics.wrist import SphericalWrist, within_limits
from armd.robot import FloatArray


def _gufunc_solve() -> Callable[[FloatArray, FloatArray], FloatArray]:
    """NumPy's solve gufunc itself: np.linalg.solve's per-call checks cost more than a 6x6 solve.

    It returns NaN instead of raising on a singular matrix; LM's damping keeps
    the matrix regular and :meth:`IkSolver._attempt` stops on a NaN step.
    """
    try:
        from numpy.linalg import _umath_linalg
        solve: Any = _umath_linalg.solve1
    except (ImportError, AttributeError):  # pragma: no cover - another NumPy layout
        solve = np.linalg.solve
    return cast(Callable[[FloatArray, FloatArray], FloatArray], solve)


_solve = _gufunc_solve()

Mode = Literal["pose", "axis", "position"]
MODES: tuple[Mode, ...] = ("pose", "axis", "position")


@dataclass(frozen=True)
class IkOptions:
    """Tolerances and budgets of a solve.

    The tolerances bound the norms of the position error and of the rotation
    vector still to go, so the defaults meet the TRAC-IK benchmark's criterion
    (each of x, y, z within 1e-5 m and each of roll, pitch, yaw within 1e-5 rad).

    Attributes:
        position_tolerance: accepted position error (norm) [m].
        orientation_tolerance: accepted orientation (or axis) error (norm) [rad].
        max_iterations: LM iterations per attempt.
        time_budget: wall time of one solve, all attempts together [s].  It is
            checked at every LM iteration, so a solve returns within it plus
            about one iteration (tens of microseconds).
        max_restarts: random restarts after the seed attempt.
        damping: λ0, the error-proportional damping [-].
        min_damping: λ_min, the floor that keeps steps finite at singularities.
        max_step: longest joint step per iteration [rad] (a trust region).
    """

    position_tolerance: float = 1e-5
    orientation_tolerance: float = 1e-5
    max_iterations: int = 60
    time_budget: float = 0.02
    max_restarts: int = 50
    damping: float = 1e-2
    min_damping: float = 1e-9
    max_step: float = 1.0


class IkTarget(NamedTuple):
    """What the tool frame must reach.

    Attributes:
        p: position [m] in the base frame.
        rotation: orientation (3x3), or None in ``position`` mode. In ``axis``
            mode only its z column (the tool axis) counts.
        mode: ``pose``, ``axis`` or ``position``.
        weights: per-row weights of the error (x, y, z, rx, ry, rz), or None.
    """

    p: FloatArray
    rotation: FloatArray | None = None
    mode: Mode = "pose"
    weights: FloatArray | None = None


class IkResult(NamedTuple):
    """Outcome of a solve.

    Attributes:
        q: the solution, or the nearest pose found [rad].
        success: True when both tolerances are met.
        position_error: remaining position error [m].
        orientation_error: remaining orientation (or axis) error [rad].
        iterations: LM iterations over all attempts.
        attempts: attempts made (1 = the seed attempt alone).
        reason: empty on success, else why (``outside the workspace``,
            ``joint limits``, ``singular``, ``not converged``).
    """

    q: FloatArray
    success: bool
    position_error: float
    orientation_error: float
    iterations: int
    attempts: int
    reason: str


#: One attempt's outcome: (q [rad], position error [m], orientation error [rad], iterations).
_Attempt = tuple[FloatArray, float, float, int]


class _Task:
    """A target turned into the rows LM works on, with what can be computed once per solve."""

    __slots__ = ("counted", "full_pose", "mode", "p", "rotation", "row_weights", "target",
                 "unweighted", "wanted_axis", "weights")

    def __init__(self, target: IkTarget) -> None:
        self.target = target
        self.mode = target.mode
        self.p = np.asarray(target.p, dtype=float)
        self.rotation = None if target.rotation is None else np.asarray(target.rotation,
                                                                          dtype=float)
        if self.mode != "position" and self.rotation is None:
            raise ValueError(f"a {self.mode!r} target needs a rotation")
        self.wanted_axis = None if self.rotation is None else self.rotation[:, 2].copy()
        self.weights = _weights(target)
        self.counted = (self.weights > 0).astype(float)
        default = _weights(IkTarget(self.p, None, self.mode))
        # None: the default weights, whose rows need no scaling.
        self.row_weights = None if np.array_equal(self.weights, default) else self.weights
        self.full_pose = self.mode == "pose" and self.row_weights is None
        #: The rows are the errors themselves: ‖e‖² = position² + orientation².
        self.unweighted = self.row_weights is None

    def rows(self, p: FloatArray, rotation: FloatArray,
             jac: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
        """Weighted error rows and Jacobian rows, and the position and orientation errors.

        The errors are those of the rows that count (weight > 0), unweighted.
        """
        if self.row_weights is None:
            ep = self.p - p
            position_error = math.hypot(*ep.tolist())
            if self.mode == "pose":
                assert self.rotation is not None
                eo = pin.log3(self.rotation.dot(rotation.T))
                return np.concatenate((ep, eo)), jac, position_error, math.hypot(*eo.tolist())
            if self.mode == "position":
                return ep, jac[:3], position_error, 0.0
            assert self.wanted_axis is not None
            axis = rotation[:, 2]
            eo = _rotation_between(axis, self.wanted_axis)
            angular = jac[3:]
            angular = angular - axis[:, None] * axis.dot(angular)  # turning about the axis is free
            return (np.concatenate((ep, eo)), np.concatenate((jac[:3], angular)), position_error,
                    math.hypot(*eo.tolist()))
        e, jac = self.full_rows(p, rotation, jac)
        seen = e * self.counted
        position_error = math.sqrt(seen[:3] @ seen[:3])
        orientation_error = math.sqrt(seen[3:] @ seen[3:])
        return self.weights * e, self.weights[:, None] * jac, position_error, orientation_error

    def errors(self, p: FloatArray, rotation: FloatArray) -> tuple[float, float]:
        """Position [m] and orientation [rad] errors over the rows that count."""
        e, _ = self.full_rows(p, rotation, None)
        return _errors(e, self.weights)

    def full_rows(self, p: FloatArray, rotation: FloatArray,
                  jac: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """All six error rows (target - current) and their Jacobian (empty if ``jac`` is None).

        Rotation rows are world-frame rotation vectors: for ``pose`` the log of
        the rotation still to go; for ``axis`` the shortest rotation turning the
        tool's z axis onto the target's, with the Jacobian's angular rows
        projected off the tool axis (turning about it changes nothing).
        """
        e = np.zeros(6)
        e[:3] = self.p - p
        if self.mode == "pose":
            assert self.rotation is not None
            e[3:] = pin.log3(self.rotation @ rotation.T)
        elif self.mode == "axis":
            assert self.wanted_axis is not None
            e[3:] = _rotation_between(rotation[:, 2], self.wanted_axis)
        if jac is None:
            return e, np.empty((0, 0))
        if self.mode == "position":
            return e, np.vstack((jac[:3], np.zeros_like(jac[3:])))
        if self.mode == "axis":
            axis = rotation[:, 2]
            return e, np.vstack((jac[:3], jac[3:] - np.outer(axis, axis @ jac[3:])))
        return e, jac


class _Center:
    """The wrist centre of a spherical wrist at a point: a 3-D task for the arm joints."""

    __slots__ = ("p", "wrist")

    #: The rows are the errors themselves (see :class:`_Task`).
    unweighted = True

    def __init__(self, wrist: SphericalWrist, p: FloatArray) -> None:
        self.wrist = wrist
        self.p = p

    def rows(self, p: FloatArray, rotation: FloatArray,
             jac: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
        """Error rows and Jacobian rows of the wrist centre, its error [m], and 0."""
        center, rows = self.wrist.center_rows(p, rotation, jac)
        e = self.p - center
        return e, rows, math.sqrt(e @ e), 0.0

    def errors(self, p: FloatArray, rotation: FloatArray) -> tuple[float, float]:
        """The wrist centre's error [m], and 0."""
        e = self.p - self.wrist.center(p, rotation)
        return math.sqrt(e @ e), 0.0


class IkSolver:
    """IK of one frame of a robot.

    Args:
        kinematics: the robot's kinematics (not shared with the control loop:
            give the solver its own instance).
        frame: frame to place; default the tool frame.
        options: tolerances and budgets.
        seed: random-restart seed, for repeatable results.
    """

    def __init__(
        self, kinematics: Kinematics, frame: str | None = None,
        options: IkOptions | None = None, seed: int = 0,
    ) -> None:
        self.kinematics = kinematics
        self.frame_id = kinematics.tool_id if frame is None else kinematics.frame_id(frame)
        self.options = options or IkOptions()
        self._opts = self.options  # those of the solve under way
        self._deadline = math.inf  # of the solve under way [s, perf_counter]
        robot = kinematics.robot
        self.lower, self.upper = robot.lower, robot.upper
        # A stream of its own: default_rng(seed) would replay any caller's targets.
        self._rng = np.random.default_rng([seed, 0x1C])
        self._reach = self._estimate_reach()
        self._idle = self._joints_that_do_not_move_the_frame()
        self._turns = self._full_turn_joints()
        self._middle = (self.lower + self.upper) / 2
        self._half_range = np.maximum((self.upper - self.lower) / 2, 1e-12)
        # Redundant for a full pose (a 7-joint arm): restarts run smooth (see _attempt).
        self._redundant = int(np.count_nonzero(~self._idle)) > 6
        self._wrist = SphericalWrist.detect(kinematics, self.frame_id, ~self._idle)
        self._diagonal = slice(None, None, len(self.lower) + 1)  # of a flattened dof x dof
        #: Restart seeds near the target (none for a solver that never restarts).
        self._table = (SeedTable(kinematics, self.frame_id, self._reach[1])
                       if self.options.max_restarts > 0 else None)

    def solve(self, target: IkTarget, seed_q: FloatArray,
              options: IkOptions | None = None) -> IkResult:
        """Solve from ``seed_q`` [rad], restarting from new seeds if needed.

        ``options`` replace the solver's own for this solve (a request's
        tolerances and time budget).  The budget is checked at every LM
        iteration, so the solve returns within it plus about one iteration.

        Most failed attempts end with a joint pressed against a limit: the
        attempt went down the wrong branch.  With a spherical wrist and a full
        pose to reach, the first attempt is therefore the closed form (or the
        wrist-centre search from the seed's arm), then if need be LM from the
        seed; restarts place the wrist centre from other arms, with every
        third a plain LM restart, so that a pose out of reach still gets its nearest.
        The first :data:`NEAR_SEEDS` restarts start from the seed table's
        configurations nearest the target.  After them, without a wrist, every
        other restart keeps the last attempt's joints and re-draws only those at
        a limit; the others draw every joint afresh.
        Joints that do not move the frame keep their seed values throughout.
        """
        opts = self._opts = options or self.options
        deadline = self._deadline = time.perf_counter() + opts.time_budget
        task = _Task(target)
        start = np.clip(np.asarray(seed_q, dtype=float), self.lower, self.upper)
        wrist = self._wrist if task.full_pose else None
        arms: list[FloatArray] = []  # arm solutions tried already
        if wrist is not None:
            if wrist.shoulder is not None:
                best = last = self._closed_form_attempt(task, start)
            else:
                best = last = self._wrist_attempt(task, start, start, arms)
            if not self._converged(last):  # LM from the seed, as without a wrist
                lm = self._attempt(task, start)
                last = lm if self._converged(lm) or _cost(lm) < _cost(last) else last
                best = last = (*last[:3], best[3] + lm[3])
        else:
            best = last = self._attempt(task, start)
        iterations, attempts = best[3], 1
        near: FloatArray | None = None  # the table's seeds, looked up at the first restart
        while (not self._converged(last) and attempts <= opts.max_restarts
               and time.perf_counter() < deadline):
            if near is None and self._table is not None:
                near = self._table.nearest(task.mode, task.p, task.rotation, NEAR_SEEDS)
            seed = near[attempts - 1].copy() if near is not None and attempts <= len(near) else None
            if wrist is not None and attempts % 3 != 0:
                arm = self._fresh(start) if seed is None else seed
                arm[self._idle] = start[self._idle]
                last = self._wrist_attempt(task, arm, start, arms)
            else:  # also with a wrist, now and then: a pose out of reach still gets its nearest
                if seed is None:
                    seed = self._restart_seed(last[0], attempts)
                seed[self._idle] = start[self._idle]  # e.g. a gripper stays as it is
                last = self._attempt(task, seed, smooth=self._redundant and task.full_pose)
            iterations += last[3]
            attempts += 1
            if _cost(last) < _cost(best):
                best = last
        found = last if self._converged(last) else best
        return self._result(target, (self._nearest_turn(found[0], start), *found[1:]),
                            iterations, attempts)

    def _nearest_turn(self, q: FloatArray, start: FloatArray) -> FloatArray:
        """``q`` with each full-turn joint a whole number of turns nearer ``start`` (same pose)."""
        if not self._turns.any():
            return q
        fewest = np.ceil((self.lower - q) / TURN - 1e-12)  # whole turns that stay in range
        most = np.floor((self.upper - q) / TURN + 1e-12)
        turns = np.where(self._turns, np.clip(np.round((start - q) / TURN), fewest, most), 0.0)
        nearer: FloatArray = (q + TURN * turns).clip(self.lower, self.upper)
        return nearer

    def _fresh(self, start: FloatArray) -> FloatArray:
        """A random configuration within the limits, idle joints as in ``start``."""
        seed = self._rng.uniform(self.lower, self.upper)
        seed[self._idle] = start[self._idle]
        return seed

    def _restart_seed(self, q: FloatArray, attempts: int) -> FloatArray:
        fresh = self._rng.uniform(self.lower, self.upper)
        at_limit = (q <= self.lower + 1e-6) | (q >= self.upper - 1e-6)
        if attempts % 2 == 0 or not at_limit.any():
            return fresh
        seed = q.copy()
        seed[at_limit] = fresh[at_limit]
        return seed

    def _closed_form_attempt(self, task: _Task, start: FloatArray) -> _Attempt:
        """Every closed-form solution within the limits, nearest ``start`` first, each checked.

        Each is finished by LM (it converges at once unless rounding put it
        just outside a tolerance).
        """
        wrist = self._wrist
        assert wrist is not None and task.rotation is not None
        attempt: _Attempt | None = None
        iterations = 0
        for q in wrist.solutions(task.p, task.rotation, start, self.lower, self.upper):
            polished = self._attempt(task, q, max_iterations=POLISH_ITERATIONS)
            iterations += polished[3]
            if attempt is None or _cost(polished) < _cost(attempt):
                attempt = polished
            if self._converged(polished) or time.perf_counter() >= self._deadline:
                break
        if attempt is None:  # out of reach within the limits
            p, rotation = self.kinematics.placement(start, self.frame_id)
            attempt = (start, *task.errors(p, rotation), 0)
        return attempt[0], attempt[1], attempt[2], iterations

    def _wrist_attempt(self, task: _Task, q: FloatArray, start: FloatArray,
                       arms: list[FloatArray]) -> _Attempt:
        """Place the wrist centre from ``q``'s arm, then try each wrist solution within limits.

        ``arms`` holds the arm solutions already tried (their wrists did not
        fit): one found again is not tried twice.
        """
        wrist = self._wrist
        assert wrist is not None and task.rotation is not None
        opts = self._opts
        center = _Center(wrist, wrist.center(task.p, task.rotation))
        q, error, _, iterations = self._attempt(
            center, q, position_tolerance=CENTER_TOLERANCE * opts.position_tolerance)
        attempt: _Attempt | None = None
        arm = q[wrist.arm]
        if error <= CENTER_TOLERANCE * opts.position_tolerance and not any(
                np.allclose(arm, known, atol=1e-6) for known in arms):
            arms.append(arm)
            near = start[wrist.wrist]
            candidates = []
            for angles in wrist.wrist_solutions(arm, task.rotation, float(near[0])):
                fitted = within_limits(angles, self.lower[wrist.wrist], self.upper[wrist.wrist],
                                       near)
                if fitted is not None:
                    candidates.append(fitted)
            candidates.sort(key=lambda angles: float(np.sum((angles - near) ** 2)))
            for angles in candidates:
                trial = q.copy()
                trial[wrist.wrist] = angles
                polished = self._attempt(task, trial, max_iterations=POLISH_ITERATIONS)
                iterations += polished[3]
                if attempt is None or _cost(polished) < _cost(attempt):
                    attempt = polished
                if self._converged(polished) or time.perf_counter() >= self._deadline:
                    break
        if attempt is None:
            p, rotation = self.kinematics.placement(q, self.frame_id)
            attempt = (q, *task.errors(p, rotation), 0)
        return attempt[0], attempt[1], attempt[2], iterations

    def error(self, q: FloatArray, target: IkTarget) -> tuple[float, float]:
        """Position [m] and orientation [rad] errors of ``q`` against ``target``."""
        p, rotation = self.kinematics.placement(q, self.frame_id)
        return _Task(target).errors(p, rotation)

    # -- one LM run --------------------------------------------------------------

    def _attempt(self, task: _Task | _Center, q: FloatArray,
                 position_tolerance: float | None = None,
                 max_iterations: int | None = None, smooth: bool = False) -> _Attempt:
        """LM from ``q``: returns (q, position error, orientation error, iterations).

        The loop is written for few NumPy calls per iteration (each costs about
        a microsecond, as much as Pinocchio's FK and Jacobian together).  Joint
        limits are an active set: a step that would cross a limit moves that
        joint onto it, and the other joints are solved again for the error
        that remains, instead of losing that part of the step to clipping.

        With ``smooth``, LM runs on θ instead, q = middle + half range · sin θ:
        no limit can be crossed, and a joint slows down smoothly as it nears
        one, so that the others take over (how a redundant arm best slides
        along its limits; a hard stop serves an arm without redundancy better).
        """
        opts = self._opts
        deadline = self._deadline
        kinematics, frame_id = self.kinematics, self.frame_id
        lower, upper = self.lower, self.upper
        if position_tolerance is None:
            position_tolerance = opts.position_tolerance
        orientation_tolerance = opts.orientation_tolerance
        if max_iterations is None:
            max_iterations = opts.max_iterations
        damping, min_damping, max_step = opts.damping, opts.min_damping, opts.max_step
        diagonal = self._diagonal
        unweighted = task.unweighted
        count = np.count_nonzero  # far cheaper than ndarray.any() on a few elements
        middle, half = self._middle, self._half_range
        theta = np.arcsin(np.clip((q - middle) / half, -1.0, 1.0)) if smooth else q
        best = math.inf
        since_best = 0
        for iteration in range(1, max_iterations + 1):
            p, rotation, jac = kinematics.placement_and_jacobian(q, frame_id)
            e, jac, position_error, orientation_error = task.rows(p, rotation, jac)
            if position_error <= position_tolerance and orientation_error <= orientation_tolerance:
                return q, position_error, orientation_error, iteration
            if time.perf_counter() >= deadline:  # the budget holds inside an attempt too
                return q, position_error, orientation_error, iteration
            cost = position_error + 0.1 * orientation_error
            if cost < (1.0 - STALL_PROGRESS) * best:
                best, since_best = cost, 0
            else:
                since_best += 1
                if since_best >= STALL_WINDOW:  # a local minimum or a limit: restart sooner
                    return q, position_error, orientation_error, iteration
            squared = (position_error * position_error + orientation_error * orientation_error
                       if unweighted else float(e.dot(e)))
            lam = damping * squared + min_damping
            if smooth:
                jac = jac * (half * np.cos(theta))  # d q / d θ
            jt = jac.T
            normal = jt.dot(jac)
            normal.ravel()[diagonal] += lam  # a view: normal is contiguous
            step = _solve(normal, jt.dot(e))
            norm = math.hypot(*step.tolist())
            if norm > max_step:  # a trust region: linearisation holds only so far
                step *= max_step / norm
            if not math.isfinite(norm):
                break  # a NaN target or seed: report it as it is
            if smooth:
                theta = theta + step
                q = (middle + half * np.sin(theta)).clip(lower, upper)  # rounding
                continue
            moved = q + step
            if count(moved < lower) or count(moved > upper):
                moved, norm = self._limited_step(q, moved, e, jac, lam, norm)
            q = moved
        p, rotation = kinematics.placement(q, frame_id)
        return (q, *task.errors(p, rotation), max_iterations)

    def _limited_step(self, q: FloatArray, moved: FloatArray, e: FloatArray, jac: FloatArray,
                      lam: float, norm: float) -> tuple[FloatArray, float]:
        """The step from ``q`` when ``moved`` crosses a limit: (where it lands, its norm [rad]).

        A joint with a full turn of range or more goes round instead (a turn
        changes no pose).  The others that crossed are put on their limit, and
        the rest solved again for what is left of the error.
        """
        lower, upper, turns = self.lower, self.upper, self._turns
        out = (moved < lower) | (moved > upper)
        wrap = out & turns
        if np.count_nonzero(wrap):
            turned = (moved + np.where(moved > upper, -TURN, TURN)).clip(lower, upper)
            moved = np.where(wrap, turned, moved)
            out &= ~turns
            if not np.count_nonzero(out):
                return moved, norm
        base = np.where(out, moved.clip(lower, upper), q)
        free = jac * ~out
        jt = free.T
        normal = jt.dot(free)
        normal.ravel()[self._diagonal] += lam
        step = _solve(normal, jt.dot(e - jac.dot(base - q)))
        norm = math.hypot(*step.tolist())
        max_step = self._opts.max_step
        if norm > max_step:
            step *= max_step / norm
        return (base + step).clip(lower, upper), norm

    # -- outcomes ----------------------------------------------------------------

    def _converged(self, attempt: tuple[FloatArray, float, float, int]) -> bool:
        return (attempt[1] <= self._opts.position_tolerance
                and attempt[2] <= self._opts.orientation_tolerance)

    def _result(
        self, target: IkTarget, attempt: tuple[FloatArray, float, float, int],
        iterations: int, attempts: int,
    ) -> IkResult:
        q, position_error, orientation_error, _ = attempt
        success = self._converged(attempt)
        reason = "" if success else self._why(target, q)
        return IkResult(q, success, position_error, orientation_error, iterations, attempts,
                        reason)

    def _why(self, target: IkTarget, q: FloatArray) -> str:
        """The likely reason the best attempt did not reach the target."""
        center, radius = self._reach
        distance = float(np.linalg.norm(target.p - center))
        if distance > radius:
            return (f"outside the workspace: the target is {distance:.3f} m from the first "
                    f"joint, the arm reaches {radius:.3f} m")
        if self._singular(q, target):
            return "singular: the nearest pose found is at a singularity"
        at_limit = np.flatnonzero((q <= self.lower + 1e-6) | (q >= self.upper - 1e-6))
        if at_limit.size:
            names = ", ".join(self.kinematics.robot.joint_names[i] for i in at_limit)
            return (f"joint limits: no attempt within the time budget converged; the nearest "
                    f"pose found has {names} at a limit")
        return "not converged: no attempt within the time budget reached the tolerances"

    def _singular(self, q: FloatArray, target: IkTarget) -> bool:
        """True when the task Jacobian at ``q`` has lost rank.

        The rank expected is the task's (6, 5 or 3) or the number of joints that
        move the frame, whichever is smaller (a gripper joint moves no tool frame).
        """
        p, rotation, jac = self.kinematics.placement_and_jacobian(q, self.frame_id)
        _, jac = _Task(target).full_rows(p, rotation, jac)
        return rank_lost(jac, {"pose": 6, "axis": 5, "position": 3}[target.mode], 1e-3)

    def _joints_that_do_not_move_the_frame(self) -> npt.NDArray[np.bool_]:
        """Joints whose Jacobian column is zero everywhere (a gripper, for the tool)."""
        rng = np.random.default_rng(54321)
        moved = np.zeros(len(self.lower), dtype=bool)
        for q in rng.uniform(self.lower, self.upper, size=(20, len(self.lower))):
            moved |= np.linalg.norm(self.kinematics.jacobian(q, self.frame_id), axis=0) > 1e-12
        idle: npt.NDArray[np.bool_] = ~moved
        return idle

    def _full_turn_joints(self) -> npt.NDArray[np.bool_]:
        """Revolute joints whose range spans a full turn or more (a UR arm's ±2π)."""
        model, robot = self.kinematics.model, self.kinematics.robot
        revolute = np.array([
            model.joints[model.getJointId(name)].shortname().removeprefix("JointModel")[:1] == "R"
            for name in robot.joint_names])
        turns: npt.NDArray[np.bool_] = revolute & (self.upper - self.lower >= TURN)
        return turns

    def _estimate_reach(self) -> tuple[FloatArray, float]:
        """Center (the first joint) and radius of a sphere holding every tool position [m]."""
        rng = np.random.default_rng(12345)
        samples = rng.uniform(self.lower, self.upper, size=(2000, len(self.lower)))
        self.kinematics.placement(samples[0], self.frame_id)
        center = self.kinematics.data.oMi[1].translation.copy()  # does not move with q
        radius = max(float(np.linalg.norm(self.kinematics.placement(q, self.frame_id)[0] - center))
                     for q in samples)
        return center, radius * 1.02


def rank_lost(jacobian: FloatArray, task_rows: int, threshold: float) -> bool:
    """True when ``jacobian`` has (nearly) lost the rank a task needs.

    The rank needed is ``task_rows`` or the number of joints that move the
    frame, whichever is smaller (a gripper joint moves no tool frame).
    """
    moving = int(np.count_nonzero(np.linalg.norm(jacobian, axis=0) > 1e-9))
    rank = min(task_rows, moving)
    sigma = np.linalg.svd(jacobian, compute_uv=False)
    return rank > 0 and bool(sigma[rank - 1] < threshold)


def _errors(e: FloatArray, weights: FloatArray) -> tuple[float, float]:
    """Position [m] and orientation [rad] error norms over the rows that count (weight > 0)."""
    counted = np.where(weights > 0, e, 0.0)
    return float(np.linalg.norm(counted[:3])), float(np.linalg.norm(counted[3:]))


def _weights(target: IkTarget) -> FloatArray:
    if target.weights is not None:
        return np.asarray(target.weights, dtype=float)
    if target.mode == "position":
        return np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    return np.ones(6)


#: Restarts from the seed table's configurations nearest the target, before random ones.
NEAR_SEEDS = 8
#: One full turn [rad].
TURN = 2 * math.pi
#: A restart places the wrist centre this much closer than the position tolerance [-].
CENTER_TOLERANCE = 0.01
#: LM iterations that finish a closed-form wrist solution.
POLISH_ITERATIONS = 10

#: An attempt is abandoned when its error (position + 0.1 m/rad x orientation)
#: has not fallen below this fraction of its best for :data:`STALL_WINDOW` iterations.
STALL_PROGRESS = 0.05  # [-]
STALL_WINDOW = 3


def _cost(attempt: tuple[FloatArray, float, float, int]) -> float:
    return attempt[1] + 0.1 * attempt[2]


def _rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotation vector [rad] of the shortest rotation turning unit vector ``a`` onto ``b``.

    In plain floats: ``np.cross`` alone costs more than a whole FK.
    """
    ax, ay, az = a.tolist()
    bx, by, bz = b.tolist()
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    sin, cos = math.sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz
    if sin < 1e-12:
        if cos > 0:
            return np.zeros(3)
        other = np.array([1.0, 0.0, 0.0]) if abs(ax) < 0.9 else np.array([0.0, 1.0, 0.0])
        perpendicular = np.cross(a, other)
        half_turn: FloatArray = np.pi * perpendicular / np.linalg.norm(perpendicular)
        return half_turn
    scale = math.atan2(sin, cos) / sin
    return np.array((cx * scale, cy * scale, cz * scale))
