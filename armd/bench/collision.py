"""``armd bench collision``: the cost of one collision query per tick, and of checking a goal.

Per robot: the time of one nearest-distance query over every pair checked
(self and floor) at random configurations, p50 and p99, against the same
query over every pair of bodies (no pair left out: the baseline), side by
side with their ratio; and the time to check a random joint goal of about 2 s
as the daemon does (plan the loop's motion, sample it, check it finely enough
for the margin).  Goal: a per-tick query at most 50 µs p50 on desk6 and so101.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from armd.bench.process import positive_int
from armd.collision.model import CollisionModel
from armd.collision.pairs import collision_model
from armd.kinematics import Kinematics
from armd.robot import FloatArray, Robot, load_robot
from armd.trajectory import KinematicLimits, Setpoint, TrajectoryPlanner

#: The per-tick query's goal [µs, p50].
QUERY_GOAL_US = 50.0
#: Checked goals last about this long [s].
GOAL_SECONDS = 2.0
SAMPLE_PERIOD = 0.01


@dataclass(frozen=True)
class CollisionBenchOptions:
    """What ``armd bench collision`` runs.

    Attributes:
        robots: robot names or ``robot.toml`` paths.
        queries: random configurations timed per robot.
        goals: random goals checked per robot.
        seed: seed of the configurations and goals.
    """

    robots: tuple[str, ...] = ("desk6", "so101")
    queries: int = 5000
    goals: int = 50
    seed: int = 0

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> CollisionBenchOptions:
        """The options of a parsed command line."""
        return cls(tuple(ns.robots), ns.queries, ns.goals, ns.seed)


def add_collision_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench collision`` flags to ``parser``."""
    parser.add_argument("--robots", "--robot", nargs="+", default=["desk6", "so101"],
                        metavar="ROBOT", help="robot names or robot.toml paths "
                        "(default desk6 so101)")
    parser.add_argument("--queries", type=positive_int, default=5000, metavar="N",
                        help="configurations timed per robot (default 5000)")
    parser.add_argument("--goals", type=positive_int, default=50, metavar="N",
                        help="random goals checked per robot (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def run_collision_bench(options: CollisionBenchOptions, out: TextIO | None = None) -> None:
    """Time the queries and the goal checks of each robot and print them."""
    stream = sys.stdout if out is None else out
    for name in options.robots:
        robot = load_robot(name)
        kinematics = Kinematics(robot)
        checked = collision_model(robot, kinematics)
        every = CollisionModel(robot, kinematics)  # the baseline: no pair left out
        rng = np.random.default_rng(options.seed)
        configurations = rng.uniform(robot.lower, robot.upper, (options.queries, robot.dof))
        ours = _times(checked.nearest, configurations)
        baseline = _times(every.nearest, configurations)
        print(f"{robot.name}: {len(checked.pairs)} body pairs checked of {len(every.pairs)}, "
              f"{len(checked.shapes)} shapes, margin {1e3 * checked.margin:g} mm", file=stream)
        print(f"  per-tick query   p50 {_us(ours, 50):7.1f} µs   p99 {_us(ours, 99):7.1f} µs",
              file=stream)
        print(f"  every pair       p50 {_us(baseline, 50):7.1f} µs   p99 "
              f"{_us(baseline, 99):7.1f} µs   every/checked p50 "
              f"{np.median(baseline) / np.median(ours):.2f}", file=stream)
        goals, samples = _goal_checks(robot, checked, rng, options.goals)
        print(f"  a {GOAL_SECONDS:g} s goal       p50 {1e3 * np.median(goals):7.2f} ms   "
              f"p99 {1e3 * np.percentile(goals, 99):7.2f} ms   ({np.median(samples):.0f} "
              f"queries each, p50)", file=stream)
        verdict = "PASS" if _us(ours, 50) <= QUERY_GOAL_US else "MISS"
        print(f"  {verdict}  per-tick query p50 {_us(ours, 50):.1f} µs <= {QUERY_GOAL_US:g} µs",
              file=stream, flush=True)
    print("(informational: timing on shared VMs is noisy; the exit code is 0 regardless)",
          file=stream)


def _times(query: Callable[[FloatArray], object], configurations: FloatArray) -> FloatArray:
    """Each query's wall time [s]."""
    query(configurations[0])  # warm
    out = np.empty(len(configurations))
    for k, q in enumerate(configurations):
        start = time.perf_counter()
        query(q)
        out[k] = time.perf_counter() - start
    return out


def _us(seconds: FloatArray, percentile: float) -> float:
    return float(np.percentile(seconds, percentile) * 1e6)


def _goal_checks(robot: Robot, model: CollisionModel, rng: np.random.Generator,
                 count: int) -> tuple[FloatArray, FloatArray]:
    """Times [s] and queries of checking ``count`` clear random goals of about 2 s from home.

    Goals that would collide end their check early; only the ones checked all
    along are counted.
    """
    planner = TrajectoryPlanner(KinematicLimits.of(robot))
    home = Setpoint.at_rest(robot.home)
    times: list[float] = []
    queries: list[int] = []
    while len(times) < count:
        target = rng.uniform(robot.lower, robot.upper)
        start, before = time.perf_counter(), model.queries
        motion = planner.to_position(home, target, 0.0, 1.0)
        speed = min(1.0, motion.duration / GOAL_SECONDS)  # stretched to about 2 s
        motion = planner.to_position(home, target, 0.0, speed)
        steps = np.append(np.arange(0.0, motion.duration, SAMPLE_PERIOD), motion.duration)
        if model.first_contact(np.array([motion.sample(t).q for t in steps])) is None:
            times.append(time.perf_counter() - start)
            queries.append(model.queries - before)
    return np.array(times), np.array(queries)
