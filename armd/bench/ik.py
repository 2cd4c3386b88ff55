"""``armd bench ik``: success rate and solve time of armd's IK against ikpy and SciPy.

For each robot, :func:`make_problems` draws configurations uniformly inside the
joint limits (seeded) and takes their FK as targets, so every target is
reachable by construction.  Each target is solved from the seeds asked for
(the home pose, the middle of the joint limits, a random configuration), in
every mode asked for, with armd's default time budget or ``--time-budget``.  A
solve counts as a success only when this module re-checks it with its own FK
(:class:`FkCheck`): position error <= 1e-5 m, orientation error <= 1e-5 rad
(norms; pose: norm of ``log3(R* Rᵀ)``; axis: angle between the tool z axes), and
the joints within their limits.  The ``trac`` column applies the TRAC-IK
benchmark's criterion instead: each component of the position error (x, y, z)
and of the rotation vector still to go (roll, pitch, yaw; world frame) within
1e-5.  A norm within 1e-5 bounds every component, so ``trac`` >= ``success``.
The solver's own success flag is not trusted; a disagreement is counted and shown.

Baselines solve a subset of the same targets in 6-D pose mode from the same
seeds, judged by the same check:

* **ikpy** (``ikpy.chain.Chain.inverse_kinematics``, orientation ``all``, its
  default optimiser and tolerances).  The robot models are MJCF, so the chain is
  built from the Pinocchio model (:func:`build_ikpy_chain`): one ``URDFLink``
  per joint on the path to the tool frame, placed as in the model, plus a fixed
  link for the tool; its FK is compared with armd's before anything is timed.
* **scipy**: ``scipy.optimize.minimize(method="SLSQP")`` over ``q`` within the
  limits, objective ``‖p(q) - p*‖² + ‖log3(R* R(q)ᵀ)‖²`` with a numerical
  gradient and one initial guess: the method beginners write.  Its ``ftol`` is
  tightened to :data:`SLSQP_FTOL`: with the default 1e-6 on a squared error it
  stops around 1e-3 m and no solve would pass the check.

Times are wall time of one solve call (``time.perf_counter``) on shared,
noisy machines: the table is informational and the command exits 0 whatever
the numbers say.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import platform
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, TextIO

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from armd.bench.process import positive_int
from armd.errors import ArmdError
from armd.kinematics import MODES, IkSolver, IkTarget, Kinematics
from armd.kinematics.ik import IkOptions, Mode
from armd.robot import FloatArray, Robot, load_robot

__all__ = [
    "BASELINES", "GOALS", "BenchRow", "FkCheck", "IkBenchOptions", "Problems",
    "add_ik_arguments", "build_ikpy_chain", "format_report", "make_problems", "run_ik_bench",
]

BoolArray = npt.NDArray[np.bool_]

#: Position tolerance of the success check [m].
POSITION_TOLERANCE = 1e-5
#: Orientation (pose) or tool-axis (axis) tolerance of the success check [rad].
ROTATION_TOLERANCE = 1e-5
#: TRAC-IK's per-component bound on x, y, z [m] and roll, pitch, yaw [rad].
TRAC_TOLERANCE = 1e-5
#: Largest FK difference accepted between the ikpy chain and armd [m, and rotation entries].
CHAIN_TOLERANCE = 1e-9
#: Configurations on which the ikpy chain's FK is compared with armd's.
CHAIN_CHECKS = 200
#: SLSQP's ``ftol`` on the squared error [m², rad²] (see the module docstring).
SLSQP_FTOL = 1e-12
#: Salt of the targets' random stream.  ``default_rng(seed)`` would be the very
#: stream of ``IkSolver(seed=seed)``'s restarts, whose k-th restart would then
#: start exactly on the k-th target's configuration: a free answer.
PROBLEM_STREAM = 0x1CB
#: Untimed solves per robot before recording (first-call costs).
WARMUP_SOLVES = 20
#: Baselines that can be run; ``none`` on the command line runs neither.
BASELINES = ("ikpy", "scipy")
#: Seed kinds: the home pose, the middle of the joint limits, or a random
#: configuration within the limits.
SEED_KINDS = ("home", "mid", "random")
#: Seed kinds run when none are named.
DEFAULT_SEEDS = ("home", "random")

#: A solve must return within its time budget plus this [s] (issue 12).
BUDGET_SLACK = 1e-3
#: Goals of issue 3: (robot, mode) -> thresholds.
GOALS: dict[tuple[str, Mode], dict[str, float]] = {
    ("desk6", "pose"): {"success": 0.995, "median_ms": 0.3, "p99_ms": 3.0},
    ("so101", "axis"): {"success": 0.99},
    # issue 12: from the mid-limits seed with a 5 ms budget (TRAC-IK's benchmark)
    ("ur5", "pose"): {"success": 0.999, "mean_ms": 0.4},
    ("panda", "pose"): {"success": 0.999, "mean_ms": 0.4},
}


@dataclass(frozen=True)
class IkBenchOptions:
    """What ``armd bench ik`` runs.

    Attributes:
        robots: robot names under ``robots/`` or ``robot.toml`` paths.
        samples: targets per robot.
        modes: armd IK modes to run.
        seed: seed of the targets, the random seeds and armd's restarts.
        baselines: baselines to run, a subset of :data:`BASELINES`.
        baseline_samples: targets (the first of the set) the baselines solve.
        seed_kinds: seeds each target is solved from (:data:`SEED_KINDS`).
        time_budget: armd's time budget per solve [s], or None for its default.
    """

    robots: tuple[str, ...] = ("desk6",)
    samples: int = 10_000
    modes: tuple[Mode, ...] = MODES
    seed: int = 0
    baselines: tuple[str, ...] = BASELINES
    baseline_samples: int = 1000
    seed_kinds: tuple[str, ...] = DEFAULT_SEEDS
    time_budget: float | None = None

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> IkBenchOptions:
        """Options from the parsed ``armd bench ik`` command line."""
        baselines = tuple(dict.fromkeys(b for b in ns.baselines if b != "none"))
        return cls(robots=tuple(ns.robots), samples=ns.samples,
                   modes=tuple(dict.fromkeys(ns.modes)), seed=ns.seed, baselines=baselines,
                   baseline_samples=min(ns.baseline_samples, ns.samples),
                   seed_kinds=tuple(dict.fromkeys(ns.seeds)), time_budget=ns.time_budget)


def add_ik_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench ik`` flags to ``parser``."""
    parser.add_argument("--robots", "--robot", nargs="+", default=["desk6"], metavar="ROBOT",
                        help="robot names under robots/, or paths of any robot.toml (or its "
                        "folder) (default desk6)")
    parser.add_argument("--samples", type=positive_int, default=10_000, metavar="N",
                        help="random targets per robot, each solved from home and from a "
                        "random seed (default 10000)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES),
                        help="armd IK modes to run (default: all)")
    parser.add_argument("--seeds", nargs="+", choices=SEED_KINDS, default=list(DEFAULT_SEEDS),
                        help="seeds each target is solved from: home, mid (the middle of the "
                        "joint limits, TRAC-IK's), random (default: home random)")
    parser.add_argument("--time-budget", type=_budget, default=None, metavar="S",
                        help="armd's time budget per solve [s] (default: armd's, "
                        f"{IkOptions().time_budget:g} s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the targets, random seeds and restarts (default 0)")
    parser.add_argument("--baselines", nargs="+", choices=[*BASELINES, "none"],
                        default=list(BASELINES),
                        help="baselines solving the same targets in pose mode; 'none' runs "
                        "neither (default: ikpy scipy)")
    parser.add_argument("--baseline-samples", type=positive_int, default=1000, metavar="N",
                        help="targets the (slow) baselines solve, the first N of the set "
                        "(default 1000)")


def _budget(text: str) -> float:
    """A time budget [s] from the command line: finite and > 0."""
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} is not a time > 0 [s]")
    return value


# -- problems and the success check ----------------------------------------------


class Problems(NamedTuple):
    """Reachable targets of one robot and the seeds to solve them from.

    Attributes:
        q: the configurations the targets came from [rad], shape (N, dof).
        p: target positions [m], shape (N, 3).
        rotation: target orientations, shape (N, 3, 3).
        seeds: seed configurations by kind (:data:`SEED_KINDS`) [rad], shape (N, dof).
    """

    q: FloatArray
    p: FloatArray
    rotation: FloatArray
    seeds: dict[str, FloatArray]

    def target(self, i: int, mode: Mode) -> IkTarget:
        """Target ``i`` in ``mode`` (no rotation in position mode)."""
        rotation = None if mode == "position" else self.rotation[i]
        return IkTarget(self.p[i], rotation, mode)


def make_problems(kinematics: Kinematics, samples: int, seed: int) -> Problems:
    """Draw ``samples`` configurations uniformly within the limits and take their FK.

    The targets and random seeds come from a stream salted with
    :data:`PROBLEM_STREAM`, independent of the solver's restarts for the same ``seed``.
    """
    robot = kinematics.robot
    rng = np.random.default_rng([PROBLEM_STREAM, seed])  # not the stream of IkSolver(seed=seed)
    q = rng.uniform(robot.lower, robot.upper, size=(samples, robot.dof))
    random_seeds = rng.uniform(robot.lower, robot.upper, size=(samples, robot.dof))
    home = np.tile(np.asarray(robot.home, dtype=float), (samples, 1))
    mid = np.tile((np.asarray(robot.lower) + np.asarray(robot.upper)) / 2, (samples, 1))
    placements = [kinematics.placement(qi, kinematics.tool_id) for qi in q]
    p = np.array([pl[0] for pl in placements])
    rotation = np.array([pl[1] for pl in placements])
    return Problems(q, p, rotation, {"home": home, "mid": mid, "random": random_seeds})


class FkCheck:
    """The one success criterion every solver is judged by.

    Args:
        kinematics: FK used for the check (its own instance, not a solver's).
        position_tolerance: accepted position error [m].
        rotation_tolerance: accepted orientation or tool-axis error [rad].
    """

    def __init__(self, kinematics: Kinematics, position_tolerance: float = POSITION_TOLERANCE,
                 rotation_tolerance: float = ROTATION_TOLERANCE) -> None:
        self.kinematics = kinematics
        self.position_tolerance = position_tolerance
        self.rotation_tolerance = rotation_tolerance
        self.lower, self.upper = kinematics.robot.lower, kinematics.robot.upper

    def errors(self, q: FloatArray, target: IkTarget) -> tuple[float, float]:
        """Position [m] and orientation or axis [rad] errors of ``q`` (0 rad in position mode)."""
        p, rotation = self.kinematics.placement(q, self.kinematics.tool_id)
        position_error = float(np.linalg.norm(p - target.p))
        if target.mode == "position" or target.rotation is None:
            return position_error, 0.0
        if target.mode == "axis":
            a, b = rotation[:, 2], target.rotation[:, 2]
            return position_error, float(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))
        return position_error, float(np.linalg.norm(pin.log3(target.rotation @ rotation.T)))

    def within_limits(self, q: FloatArray) -> bool:
        """Whether ``q`` [rad] is finite and within the joint limits."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(np.isfinite(q)) and np.all(q >= self.lower)
                    and np.all(q <= self.upper))

    def passes(self, q: FloatArray, target: IkTarget) -> bool:
        """Whether ``q`` [rad] reaches ``target`` within the tolerances and the limits."""
        if not self.within_limits(q):
            return False
        position_error, rotation_error = self.errors(q, target)
        return (position_error <= self.position_tolerance
                and rotation_error <= self.rotation_tolerance)

    def components(self, q: FloatArray, target: IkTarget) -> FloatArray:
        """|dx|, |dy|, |dz| [m] and |droll|, |dpitch|, |dyaw| [rad] of ``q``'s error.

        The rotation components are those of the world-frame rotation vector
        still to go (pose), of the shortest rotation between the tool z axes
        (axis), or zero (position).
        """
        p, rotation = self.kinematics.placement(np.asarray(q, dtype=float),
                                                self.kinematics.tool_id)
        turn = np.zeros(3)
        if target.mode == "pose" and target.rotation is not None:
            turn = pin.log3(target.rotation @ rotation.T)
        elif target.mode == "axis" and target.rotation is not None:
            a, b = rotation[:, 2], target.rotation[:, 2]
            cross = np.cross(a, b)
            sin = float(np.linalg.norm(cross))
            turn = cross * (math.atan2(sin, float(a @ b)) / sin) if sin > 1e-15 else turn
        return np.abs(np.concatenate((p - target.p, turn)))

    def passes_trac(self, q: FloatArray, target: IkTarget) -> bool:
        """TRAC-IK's criterion: every error component <= 1e-5, and ``q`` within the limits."""
        return self.within_limits(q) and bool(np.all(self.components(q, target)
                                                     <= TRAC_TOLERANCE))


# -- results ---------------------------------------------------------------------


class BenchRow(NamedTuple):
    """One solver on one robot, mode and seed kind.

    Attributes:
        robot: robot name.
        solver: ``armd``, ``ikpy`` or ``scipy``.
        mode: IK mode.
        seed: seed kind (:data:`SEED_KINDS`).
        times: wall time of each solve [s].
        success: each solve's verdict by :class:`FkCheck`.
        trac: each solve's verdict by TRAC-IK's criterion (:meth:`FkCheck.passes_trac`).
        attempts: LM attempts per solve (armd only, else empty).
        failures: armd's reasons for the failed solves, by kind; a solve armd
            called a success that the check rejected counts as ``false success``.
        budget: armd's time budget per solve [s] (0 for a baseline).
    """

    robot: str
    solver: str
    mode: Mode
    seed: str
    times: FloatArray
    success: BoolArray
    trac: BoolArray
    attempts: FloatArray
    failures: dict[str, int]
    budget: float = 0.0

    @property
    def samples(self) -> int:
        """Solves made."""
        return len(self.times)

    @property
    def success_rate(self) -> float:
        """Fraction of solves that passed the check, 0..1."""
        return float(np.mean(self.success)) if self.samples else 0.0

    @property
    def trac_rate(self) -> float:
        """Fraction of solves that passed TRAC-IK's criterion, 0..1."""
        return float(np.mean(self.trac)) if self.samples else 0.0

    @property
    def mean_ms(self) -> float:
        """Mean solve time [ms]."""
        return float(np.mean(self.times) * 1e3) if self.samples else 0.0

    def percentile_ms(self, q: float, first: int | None = None) -> float:
        """Percentile ``q`` of the solve time [ms], over the first ``first`` solves if given."""
        return float(np.percentile(self.times[:first], q) * 1e3) if self.samples else 0.0


# -- armd ------------------------------------------------------------------------


def run_armd(robot: Robot, problems: Problems, check: FkCheck, mode: Mode, seed_kind: str,
             seed: int, time_budget: float | None = None) -> BenchRow:
    """Solve every target in ``mode`` from the ``seed_kind`` seeds with armd's IkSolver.

    ``time_budget`` [s] replaces the solver's default budget when given.
    """
    options = IkOptions() if time_budget is None else IkOptions(time_budget=time_budget)
    solver = IkSolver(Kinematics(robot), options=options, seed=seed)
    n = len(problems.p)
    times, attempts = np.empty(n), np.empty(n)
    success, trac = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    failures: Counter[str] = Counter()
    seeds = problems.seeds[seed_kind]
    for i in range(n):
        target = problems.target(i, mode)
        start = time.perf_counter()
        result = solver.solve(target, seeds[i])
        times[i] = time.perf_counter() - start
        attempts[i] = result.attempts
        success[i] = check.passes(result.q, target)
        trac[i] = check.passes_trac(result.q, target)
        if not success[i]:
            failures["false success" if result.success else result.reason.split(":")[0]] += 1
    return BenchRow(robot.name, "armd", mode, seed_kind, times, success, trac, attempts,
                    dict(failures), options.time_budget)


def _warm_up(robot: Robot, problems: Problems) -> None:
    solver = IkSolver(Kinematics(robot))
    for i in range(min(WARMUP_SOLVES, len(problems.p))):
        solver.solve(problems.target(i, "pose"), problems.seeds["random"][i])


# -- baselines -------------------------------------------------------------------


class BaselineUnavailable(ArmdError):
    """A baseline cannot run here (not installed, or the robot does not fit it)."""


#: A baseline solve: (target, seed [rad]) -> solution [rad].
SolveFn = Callable[[IkTarget, FloatArray], FloatArray]


def run_baseline(robot: Robot, problems: Problems, check: FkCheck, name: str, solve: SolveFn,
                 seed_kind: str, samples: int) -> BenchRow:
    """Solve the first ``samples`` targets in pose mode with a baseline's ``solve``."""
    times = np.empty(samples)
    success, trac = np.zeros(samples, dtype=bool), np.zeros(samples, dtype=bool)
    seeds = problems.seeds[seed_kind]
    for i in range(samples):
        target = problems.target(i, "pose")
        start = time.perf_counter()
        q = solve(target, seeds[i])
        times[i] = time.perf_counter() - start
        success[i] = check.passes(q, target)
        trac[i] = check.passes_trac(q, target)
    return BenchRow(robot.name, name, "pose", seed_kind, times, success, trac, np.empty(0), {})


def make_baseline(name: str, kinematics: Kinematics) -> SolveFn:
    """The solve function of baseline ``name``.

    Raises:
        BaselineUnavailable: its library is missing or it cannot model this robot.
    """
    if name == "ikpy":
        return _ikpy_solver(kinematics)
    if name == "scipy":
        return _scipy_solver(kinematics)
    raise BaselineUnavailable(f"unknown baseline {name!r}; baselines: {', '.join(BASELINES)}")


def _import(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BaselineUnavailable(
            f"{module.split('.')[0]} is not importable ({exc}); pip install 'armd[bench]'"
        ) from exc


class IkpyChain(NamedTuple):
    """An ikpy chain of a robot and how its joint vector maps onto armd's.

    Attributes:
        chain: the ``ikpy.chain.Chain``.
        links: index in the chain's joint vector of each driven joint.
        joints: armd joint index of each entry of ``links``.
    """

    chain: Any
    links: npt.NDArray[np.intp]
    joints: npt.NDArray[np.intp]

    def full(self, q: FloatArray) -> FloatArray:
        """The chain's joint vector for armd joint positions ``q`` [rad]."""
        full = np.zeros(len(self.chain.links))
        full[self.links] = q[self.joints]
        return full

    def to_armd(self, full: FloatArray, q: FloatArray) -> FloatArray:
        """Joint positions in armd order from a chain vector; the rest keep ``q`` [rad]."""
        out = np.array(q, dtype=float)
        out[self.joints] = np.asarray(full, dtype=float)[self.links]
        return out


def build_ikpy_chain(kinematics: Kinematics) -> IkpyChain:
    """Build an ikpy chain from the Pinocchio model: base, the joints to the tool, the tool.

    Each joint on the path from the base to the tool frame's parent joint
    becomes a revolute ``URDFLink`` placed as ``model.jointPlacements`` says
    (rpy by Pinocchio's convention, which is ikpy's: R = Rz(yaw) Ry(pitch) Rx(roll)),
    turning about the joint's axis, bounded by the joint limits; joints on the path
    that armd does not drive are fixed at 0.

    Raises:
        BaselineUnavailable: ikpy is missing or a joint on the path is not revolute.
    """
    link_module = _import("ikpy.link")
    chain_module = _import("ikpy.chain")
    model, robot = kinematics.model, kinematics.robot
    tool = model.frames[kinematics.tool_id]
    links = [link_module.URDFLink("base", np.zeros(3), np.zeros(3), joint_type="fixed")]
    link_index, joint_index = [], []
    for joint_id in _path_to(model, int(tool.parentJoint)):
        link, index = _joint_link(link_module, kinematics, joint_id)
        if index is not None:
            link_index.append(len(links))
            joint_index.append(index)
        links.append(link)
    placement = tool.placement
    links.append(link_module.URDFLink(
        "tool", placement.translation.copy(), pin.rpy.matrixToRpy(placement.rotation),
        joint_type="fixed"))
    mask = [i in link_index for i in range(len(links))]
    chain = chain_module.Chain(links, active_links_mask=mask, name=robot.name)
    return IkpyChain(chain, np.array(link_index, dtype=np.intp),
                     np.array(joint_index, dtype=np.intp))


def _joint_link(link_module: Any, kinematics: Kinematics, joint_id: int) -> tuple[Any, int | None]:
    """The ikpy link of a model joint, and its armd joint index (None: not driven, fixed)."""
    model, robot = kinematics.model, kinematics.robot
    name = str(model.names[joint_id])
    origin = model.jointPlacements[joint_id]
    xyz, rpy = origin.translation.copy(), pin.rpy.matrixToRpy(origin.rotation)
    axis = _revolute_axis(model, joint_id)  # also for undriven joints: q = 0 must be no motion
    if name not in robot.joint_names:
        return link_module.URDFLink(name, xyz, rpy, joint_type="fixed"), None
    index = robot.joint_names.index(name)
    bounds = (float(robot.lower[index]), float(robot.upper[index]))
    return link_module.URDFLink(name, xyz, rpy, rotation=axis, bounds=bounds), index


def _path_to(model: Any, joint_id: int) -> list[int]:
    """Joint ids from the base to ``joint_id``, the universe (0) excluded."""
    path = []
    while joint_id > 0:
        path.append(joint_id)
        joint_id = int(model.parents[joint_id])
    return path[::-1]


def _revolute_axis(model: Any, joint_id: int) -> FloatArray:
    """Unit rotation axis of a revolute joint in its own frame.

    Raises:
        BaselineUnavailable: the joint is not a 1-DoF revolute joint.
    """
    joint = model.joints[joint_id]
    kind = str(joint.shortname())
    named = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
             "JointModelRZ": (0.0, 0.0, 1.0)}
    if kind in named:
        return np.array(named[kind])
    if kind == "JointModelRevoluteUnaligned":
        axis = np.asarray(joint.extract().axis, dtype=float)
        unit: FloatArray = axis / np.linalg.norm(axis)
        return unit
    raise BaselineUnavailable(
        f"joint {model.names[joint_id]!r} is a {kind}; the ikpy chain supports revolute joints")


def check_ikpy_chain(chain: IkpyChain, kinematics: Kinematics, checks: int = CHAIN_CHECKS,
                     seed: int = 1) -> float:
    """Largest FK difference between the chain and armd on random configurations.

    Returns:
        The largest difference of position [m] or rotation-matrix entry [-].

    Raises:
        BaselineUnavailable: the difference exceeds :data:`CHAIN_TOLERANCE`.
    """
    robot = kinematics.robot
    rng = np.random.default_rng(seed)
    worst = 0.0
    for q in rng.uniform(robot.lower, robot.upper, size=(checks, robot.dof)):
        p, rotation = kinematics.placement(q, kinematics.tool_id)
        frame = np.asarray(chain.chain.forward_kinematics(chain.full(q)), dtype=float)
        worst = max(worst, float(np.abs(frame[:3, 3] - p).max()),
                    float(np.abs(frame[:3, :3] - rotation).max()))
    if not worst <= CHAIN_TOLERANCE:
        raise BaselineUnavailable(
            f"the ikpy chain's FK differs from armd's by {worst:.3g} (> {CHAIN_TOLERANCE:g}); "
            "not timing a wrong model")
    return worst


def _ikpy_solver(kinematics: Kinematics) -> SolveFn:
    chain = build_ikpy_chain(kinematics)
    check_ikpy_chain(chain, kinematics)

    def solve(target: IkTarget, seed_q: FloatArray) -> FloatArray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a seed on a limit is clipped, with a warning
            full = chain.chain.inverse_kinematics(
                target.p, target.rotation, orientation_mode="all",
                initial_position=chain.full(seed_q))
        return chain.to_armd(full, seed_q)

    return solve


def _scipy_solver(kinematics: Kinematics) -> SolveFn:
    optimize = _import("scipy.optimize")
    robot = kinematics.robot
    bounds = list(zip(robot.lower, robot.upper, strict=True))
    tool = kinematics.tool_id

    def solve(target: IkTarget, seed_q: FloatArray) -> FloatArray:
        assert target.rotation is not None
        wanted_p, wanted_r = target.p, target.rotation

        def cost(q: FloatArray) -> float:
            p, rotation = kinematics.placement(q, tool)
            e, w = p - wanted_p, pin.log3(wanted_r @ rotation.T)
            return float(e @ e + w @ w)

        result = optimize.minimize(cost, seed_q, method="SLSQP", bounds=bounds,
                                   options={"ftol": SLSQP_FTOL})
        q: FloatArray = np.asarray(result.x, dtype=float)
        return q

    return solve


# -- the run ---------------------------------------------------------------------


def run_ik_bench(options: IkBenchOptions, out: TextIO | None = None) -> list[BenchRow]:
    """Run every robot, armd then the baselines, and print the report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.

    Returns:
        The rows, per robot: armd's (mode by mode, home then random), then the baselines'.
    """
    stream = sys.stdout if out is None else out
    robots = [load_robot(name) for name in options.robots]
    print(_environment(options), file=stream, flush=True)
    rows: list[BenchRow] = []
    notes: list[str] = []
    for robot in robots:
        robot_rows, robot_notes = _run_robot(robot, options)
        rows += robot_rows
        notes += robot_notes
    print(format_report(rows, notes), file=stream, flush=True)
    return rows


def _run_robot(robot: Robot, options: IkBenchOptions) -> tuple[list[BenchRow], list[str]]:
    kinematics = Kinematics(robot)
    check = FkCheck(kinematics)
    problems = make_problems(kinematics, options.samples, options.seed)
    _warm_up(robot, problems)
    rows = []
    for mode in options.modes:
        for seed_kind in options.seed_kinds:
            _progress(f"  {robot.name} armd {mode} from {seed_kind}: {options.samples} solves ...")
            rows.append(run_armd(robot, problems, check, mode, seed_kind, options.seed,
                                 options.time_budget))
    notes = []
    for name in options.baselines:
        try:
            solve = make_baseline(name, Kinematics(robot))
        except BaselineUnavailable as exc:
            notes.append(f"{name} baseline skipped on {robot.name}: {exc}")
            continue
        for seed_kind in options.seed_kinds:
            _progress(f"  {robot.name} {name} pose from {seed_kind}: "
                      f"{options.baseline_samples} solves ...")
            rows.append(run_baseline(robot, problems, check, name, solve, seed_kind,
                                     options.baseline_samples))
    return rows, notes


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _environment(options: IkBenchOptions) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    budget = f"{options.time_budget or IkOptions().time_budget:g} s"
    baselines = (f"baselines {', '.join(options.baselines)} on the first "
                 f"{options.baseline_samples} targets (pose mode)" if options.baselines
                 else "no baselines")
    return (f"python {platform.python_version()}, {os.cpu_count()} cpus, load {load}\n"
            f"armd bench ik: robots {', '.join(options.robots)}; {options.samples} random "
            f"reachable targets per robot (seed {options.seed}), modes {', '.join(options.modes)}, "
            f"each from {', '.join(options.seed_kinds)}; armd time budget {budget}; {baselines}\n"
            f"success = own FK check: position <= {POSITION_TOLERANCE:g} m, orientation/axis <= "
            f"{ROTATION_TOLERANCE:g} rad (norms), q within limits; trac = TRAC-IK's criterion, "
            f"|dx|,|dy|,|dz| <= {TRAC_TOLERANCE:g} m and |droll|,|dpitch|,|dyaw| <= "
            f"{TRAC_TOLERANCE:g} rad, q within limits; scipy = SLSQP, numerical gradient, "
            f"ftol {SLSQP_FTOL:g}; ikpy = its defaults")


# -- report ----------------------------------------------------------------------


def format_report(rows: Sequence[BenchRow], notes: Sequence[str] = ()) -> str:
    """Format the table, the baseline comparisons, armd's failure reasons and the goals."""
    header = (f"{'robot':<8}{'solver':<7}{'mode':<9}{'seed':<7}{'n':>6}{'success':>9}"
              f"{'trac':>8}{'mean':>8}{'median':>8}{'p90':>8}{'p99':>8}{'attempts':>9}")
    units = (f"{'':<37}{'[%]':>9}{'[%]':>8}{'[ms]':>8}{'[ms]':>8}{'[ms]':>8}{'[ms]':>8}"
             f"{'mean':>9}")
    lines = ["", header, units, "-" * len(header)]
    lines += [_format_row(r) for r in rows]
    lines += ["", *notes] if notes else []
    lines += _comparisons(rows)
    lines += _failure_lines(rows)
    lines += _budget_lines(rows)
    lines += ["", *_verdicts(rows)]
    return "\n".join(lines)


def _format_row(r: BenchRow) -> str:
    attempts = f"{np.mean(r.attempts):9.2f}" if len(r.attempts) else f"{'-':>9}"
    return (f"{r.robot:<8}{r.solver:<7}{r.mode:<9}{r.seed:<7}{r.samples:>6}"
            f"{r.success_rate * 100:>9.2f}{r.trac_rate * 100:>8.2f}{r.mean_ms:>8.3f}"
            f"{r.percentile_ms(50):>8.3f}{r.percentile_ms(90):>8.3f}"
            f"{r.percentile_ms(99):>8.3f}{attempts}")


def _comparisons(rows: Sequence[BenchRow]) -> list[str]:
    """Each baseline row against armd's pose row on the same targets and seeds."""
    armd = {(r.robot, r.seed): r for r in rows if r.solver == "armd" and r.mode == "pose"}
    lines = []
    for row in rows:
        ref = armd.get((row.robot, row.seed))
        if row.solver == "armd" or ref is None:
            continue
        n = row.samples
        ref_median = ref.percentile_ms(50, first=n)
        ref_success = float(np.mean(ref.success[:n]))
        ratio = row.percentile_ms(50) / max(ref_median, 1e-6)
        lines.append(
            f"{row.solver}/armd {row.robot} pose from {row.seed} (same {n} targets): median "
            f"{row.percentile_ms(50):.3f} / {ref_median:.3f} ms = {ratio:.1f}x; success "
            f"{row.success_rate:.1%} vs {ref_success:.1%} "
            f"({(row.success_rate - ref_success) * 100:+.1f} pts)")
    return ["", *lines] if lines else []


def _failure_lines(rows: Sequence[BenchRow]) -> list[str]:
    lines = []
    for r in rows:
        if r.failures:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.failures.items(),
                                                               key=lambda kv: -kv[1]))
            lines.append(f"armd failures {r.robot} {r.mode} from {r.seed}: {reasons}")
    return ["", *lines] if lines else []


def _budget_lines(rows: Sequence[BenchRow]) -> list[str]:
    """How armd's solves kept their time budget: those that used it all, and any past it + 1 ms."""
    lines = []
    for r in rows:
        if not r.budget:
            continue
        used = r.times >= r.budget
        over = r.times - r.budget
        late = np.flatnonzero(over > BUDGET_SLACK)
        line = (f"armd budget {r.robot} {r.mode} from {r.seed}: {int(np.count_nonzero(used))} "
                f"solves used all {r.budget * 1e3:g} ms")
        if used.any():
            line += (f", returning after it by p50 {np.median(over[used]) * 1e3:.3f} / max "
                     f"{np.max(over[used]) * 1e3:.3f} ms")
        line += (f"; {len(late)} of {r.samples} returned more than {BUDGET_SLACK * 1e3:g} ms "
                 f"after it")
        if len(late):
            line += f" ({', '.join(f'{r.times[i] * 1e3:.1f}' for i in late[:5])} ms)"
        lines.append(line)
    return ["", *lines] if lines else []


def _verdicts(rows: Sequence[BenchRow]) -> list[str]:
    lines = []
    for r in rows:
        goal = GOALS.get((r.robot, r.mode))
        if r.solver != "armd" or goal is None:
            continue
        where = f"{r.robot} {r.mode} from {r.seed}:"
        checks = [(f"{where} success {r.success_rate:.2%} >= {goal['success']:.1%}",
                   r.success_rate >= goal["success"])]
        if "mean_ms" in goal:
            checks += [(f"{where} trac {r.trac_rate:.2%} >= {goal['success']:.1%}",
                        r.trac_rate >= goal["success"]),
                       (f"{where} mean {r.mean_ms:.3f} ms < {goal['mean_ms']:g} ms",
                        r.mean_ms < goal["mean_ms"])]
        if "median_ms" in goal:
            median, p99 = r.percentile_ms(50), r.percentile_ms(99)
            checks += [(f"{where} median {median:.3f} ms <= {goal['median_ms']:g} ms",
                        median <= goal["median_ms"]),
                       (f"{where} p99 {p99:.3f} ms <= {goal['p99_ms']:g} ms",
                        p99 <= goal["p99_ms"])]
        lines += [f"{'PASS' if ok else 'MISS'}  {text}" for text, ok in checks]
    if not lines:
        lines.append("goals: n/a (they are set for desk6 and ur5/panda in pose mode, so101 in "
                     "axis mode)")
    return [*lines, "(informational: timing on shared VMs is noisy; the exit code is 0 regardless)"]
