"""A stop cannot fail: ``TrajectoryPlanner.to_rest`` from any finite moving state.

Ruckig's time-synchronised stop fails for some reachable states (two joints
needing the same stop time, one beyond its acceleration limit); the planner
then falls back to an unsynchronised plan, to each joint planned alone, and
last to a closed-form brake.  Every stop is checked against what braking from
its start state physically allows:

- jerk within the limit (finite differences on the 2 ms tick grid, as the loop
  sees it);
- acceleration within the limit, except while an acceleration that starts
  beyond it is ramped back at full jerk: |a(t)| <= max(A, |a0| - J t);
- velocity within max(V, |v0|, |v0 + a0 |a0| / 2J|): the last term is the
  speed reached while a0 is ramped to zero at full jerk, which no stop avoids;
- at rest at the end, and the stop no slower than the fastest stop of its
  slowest joint (computed here in closed form, vectorised).

Position limits are not asserted: a state moving fast at a limit must overshoot
it to stop, by what its brake needs.  The worst overshoot is recorded.

All plans get the cheap checks; a subsample, and every plan that needed a
fallback, is sampled densely.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import ruckig

from armd.robot import load_robot
from armd.trajectory import (
    AnalyticBrake,
    KinematicLimits,
    Motion,
    PlanningError,
    Setpoint,
    TrajectoryPlanner,
)

FloatArray = npt.NDArray[np.float64]

DT = 0.002  #: tick period of the 500 Hz loop [s]
TAIL = 5  #: ticks sampled past a stop's end
REL_TOL = 1e-6  #: relative slack on jerk, acceleration and velocity bounds
ABS_TOL = 1e-9  #: absolute slack on acceleration [rad/s^2] and velocity [rad/s]
JERK_ABS_TOL = 1e-6  #: absolute slack on finite-difference jerk [rad/s^3]
REST_TOL = 1e-9  #: speed [rad/s] and acceleration [rad/s^2] counted as rest
DURATION_TOL = 1e-6  #: a stop's duration against the closed-form fastest [s]
N_FUZZ = 100_000  #: moving states per robot
DENSE_EVERY = 100  #: one plan in this many is sampled densely (and every fallback)
ROBOTS = ("desk6", "so101")


@pytest.fixture(scope="module", params=ROBOTS)
def limits(request: pytest.FixtureRequest) -> KinematicLimits:
    return KinematicLimits.of(load_robot(request.param))


# --- states -------------------------------------------------------------------------------------


def _edge(rng: np.random.Generator, limit: FloatArray, shape: tuple[int, int]) -> FloatArray:
    """Values at the limit, a hair either side of it, tiny, or zero, with random signs."""
    scale = rng.choice([1.0, 1.0 - 1e-9, 1.0 + 1e-9, 0.999, 1.001, 0.5, 1e-3, 1e-6, 0.0], shape)
    signs: FloatArray = rng.choice([-1.0, 1.0], shape)
    values: FloatArray = signs * scale * limit
    return values


def _mirror(rng: np.random.Generator, v: FloatArray, a: FloatArray,
            limits: KinematicLimits) -> None:
    """Copy, in place, some joints' (v, a) onto later joints with the same limits (± sign).

    Joints that need the same stop time are where Ruckig's synchronisation fails.
    """
    n, dof = v.shape
    for j in range(1, dof):
        same = [k for k in range(j) if limits.acceleration[k] == limits.acceleration[j]
                and limits.jerk[k] == limits.jerk[j]]
        if not same:
            continue
        source = rng.choice(same, n)
        copy = rng.random(n) < 0.5
        sign = rng.choice([-1.0, 1.0], n)
        rows = np.flatnonzero(copy)
        v[rows, j] = sign[rows] * v[rows, source[rows]]
        a[rows, j] = sign[rows] * a[rows, source[rows]]


def draw_states(rng: np.random.Generator, limits: KinematicLimits,
                n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``n`` random moving states (q, v, a), each of shape (n, dof).

    Positions inside the limits; four equal families: velocity and acceleration
    within the limits (what the loop reaches), up to 1.5x velocity and 2x
    acceleration, at the edges of the limits, and edges or beyond mirrored across
    joints with the same limits.
    """
    dof = len(limits.lower)
    q = rng.uniform(limits.lower, limits.upper, (n, dof))
    quarter = np.arange(n) % 4
    within = (rng.uniform(-1, 1, (n, dof)) * limits.velocity,
              rng.uniform(-1, 1, (n, dof)) * limits.acceleration)
    beyond = (rng.uniform(-1.5, 1.5, (n, dof)) * limits.velocity,
              rng.uniform(-2, 2, (n, dof)) * limits.acceleration)
    edge = (_edge(rng, limits.velocity, (n, dof)), _edge(rng, limits.acceleration, (n, dof)))
    v = np.where((quarter == 0)[:, None], within[0],
                 np.where((quarter == 1)[:, None], beyond[0], edge[0]))
    a = np.where((quarter == 0)[:, None], within[1],
                 np.where((quarter == 1)[:, None], beyond[1], edge[1]))
    mixed = rng.random((n, dof)) < 0.5
    mirrored = np.flatnonzero(quarter == 3)
    v[mirrored] = np.where(mixed[mirrored], beyond[0][mirrored], v[mirrored])
    a[mirrored] = np.where(mixed[mirrored], beyond[1][mirrored], a[mirrored])
    sub_v, sub_a = v[mirrored], a[mirrored]
    _mirror(rng, sub_v, sub_a, limits)
    v[mirrored], a[mirrored] = sub_v, sub_a
    moving = np.any(v != 0, axis=1) | np.any(a != 0, axis=1)
    v[~moving, 0] = limits.velocity[0]  # a stop needs a moving state
    return q, v, a


def fastest_stop_time(v: FloatArray, a: FloatArray, a_max: FloatArray,
                      j_max: FloatArray) -> FloatArray:
    """The time-optimal jerk-limited stop time [s] of each joint, vectorised.

    Ramp |a| beyond ``a_max`` back at full jerk, then brake through a peak of
    sqrt(J v + a^2 / 2) (mirrored so that braking is negative), held at
    ``a_max`` when that is beyond it.
    """
    over = np.abs(a) > a_max
    ramp = np.where(over, (np.abs(a) - a_max) / j_max, 0.0)
    v = np.where(over, v + a * ramp - np.sign(a) * j_max * ramp**2 / 2, v)
    a = np.where(over, np.sign(a) * a_max, a)
    sign = np.where(v + a * np.abs(a) / (2 * j_max) >= 0, 1.0, -1.0)
    v, a = sign * v, sign * a
    peak = np.sqrt(np.maximum(j_max * v + a * a / 2, 0.0))
    hold = np.maximum((v + a * a / (2 * j_max) - a_max**2 / j_max) / a_max, 0.0)
    peak = np.minimum(peak, a_max)
    stop: FloatArray = ramp + np.maximum(a + peak, 0.0) / j_max + hold + peak / j_max
    return stop


# --- checks -------------------------------------------------------------------------------------


def _ticks(motion: Motion) -> FloatArray:
    count = math.ceil(motion.duration / DT - 1e-9) + TAIL
    ticks: FloatArray = motion.start + DT * np.arange(count + 1, dtype=np.float64)
    return ticks


def dense_violations(motion: Motion, start: Setpoint, limits: KinematicLimits) -> list[str]:
    """What a stop from ``start`` breaks, sampled on the tick grid (empty when nothing)."""
    times, q, dq, ddq = dense(motion)
    elapsed = (times - motion.start)[:, None]
    a_bound = np.maximum(limits.acceleration, np.abs(start.ddq) - limits.jerk * elapsed)
    v_zero = start.dq + start.ddq * np.abs(start.ddq) / (2 * limits.jerk)
    v_bound = np.maximum.reduce([limits.velocity, np.abs(start.dq), np.abs(v_zero)])
    jerk = np.diff(ddq, axis=0) / DT
    found = []
    for name, value, bound, slack in (
        ("jerk", jerk, limits.jerk, JERK_ABS_TOL),
        ("acceleration", ddq, a_bound, ABS_TOL),
        ("velocity", dq, v_bound, ABS_TOL),
    ):
        excess = np.abs(value) - (bound * (1 + REL_TOL) + slack)
        if np.any(excess > 0):
            found.append(f"{name} beyond its bound by {excess.max():.3g}")
    gap = max(float(np.max(np.abs(x - y))) for x, y in zip((q[0], dq[0], ddq[0]), start,
                                                              strict=True))
    if gap > 1e-9:
        found.append(f"does not start at the state (off by {gap:.3g})")
    if not Setpoint(q[-1], dq[-1], ddq[-1]).is_at_rest(REST_TOL):
        found.append("not at rest after the end")
    return found


def dense(motion: Motion) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Tick times [s] and q, dq, ddq sampled at them (rows = ticks), up to a little past the end."""
    times = _ticks(motion)
    points = [motion.sample(float(t)) for t in times]
    q, dq, ddq = (np.array([p[k] for p in points]) for k in range(3))
    return times, q, dq, ddq


def overshoot(motion: Motion, limits: KinematicLimits) -> float:
    """How far the sampled stop goes beyond a position limit [rad] (0 when it stays inside).

    Sampled, not from ``position_extrema``: Ruckig 0.19's are wrong for its
    Velocity-interface plans.
    """
    q = dense(motion)[1]
    return float(max(0.0, np.max(limits.lower - q), np.max(q - limits.upper)))


@dataclass
class Ends:
    """Per plan: what the cheap checks need (rows = plans)."""

    start: FloatArray  #: loop time the plan begins [s]
    duration: FloatArray  #: [s]
    first_dq: FloatArray  #: velocity sampled at the start [rad/s]
    end: FloatArray  #: (q, dq, ddq) sampled at the end, shape (plans, 3, dof)
    target: FloatArray  #: [rad]

    @classmethod
    def empty(cls, n: int, dof: int) -> Ends:
        nan = np.full((n, dof), np.nan)
        return cls(np.full(n, np.nan), np.full(n, np.nan), nan.copy(),
                   np.full((n, 3, dof), np.nan), nan.copy())

    def record(self, i: int, motion: Motion, t0: float) -> None:
        self.start[i], self.duration[i] = motion.start, motion.duration
        self.first_dq[i] = motion.sample(t0).dq
        self.end[i] = motion.sample(motion.end)
        self.target[i] = motion.target


def cheap_violations(ends: Ends, t0: FloatArray, v0: FloatArray,
                     fastest: FloatArray) -> dict[int, str]:
    """Plans whose start, end or duration is wrong, vectorised: {plan: what is wrong}."""
    planned = np.isfinite(ends.start)
    checks = {
        "does not begin at its loop time": ends.start != t0,
        "lasts forever": ~np.isfinite(ends.duration),
        "slower than the fastest stop": ends.duration > fastest + DURATION_TOL,
        "does not start at the state's velocity": np.max(np.abs(ends.first_dq - v0), axis=1)
        > 1e-9,
        "not at rest at the end": np.max(np.abs(ends.end[:, 1:]), axis=(1, 2)) > REST_TOL,
        "does not end at its target": np.max(np.abs(ends.end[:, 0] - ends.target), axis=1)
        > 1e-12,
    }
    found: dict[int, str] = {}
    for what, bad in checks.items():
        for i in np.flatnonzero(planned & bad):
            found[int(i)] = found.get(int(i), "") + what + "; "
    return found


@dataclass
class FuzzResult:
    failures: list[str]
    fallbacks: int
    dense: int
    overshoot: float


def fuzz(planner: TrajectoryPlanner, q: FloatArray, v: FloatArray, a: FloatArray) -> FuzzResult:
    """Plan a stop from each state; cheap checks on all, dense on a subsample and fallbacks."""
    limits = planner.limits
    fastest = fastest_stop_time(v, a, limits.acceleration, limits.jerk).max(axis=1)
    t0: FloatArray = DT * (np.arange(len(q)) % 1000).astype(np.float64)
    ends = Ends.empty(*q.shape)
    counter = getattr(planner, "brake_fallbacks", None)  # None: the planner has no fallbacks
    failures: list[str] = []
    result = FuzzResult(failures, 0, 0, 0.0)
    for i in range(len(q)):
        start = Setpoint(q[i], v[i], a[i])
        before = counter.total() if counter is not None else 0
        try:
            motion = planner.to_rest(start, float(t0[i]))
        except PlanningError as exc:
            failures.append(f"state {i} {start}: {str(exc).splitlines()[:2]}")
            continue
        ends.record(i, motion, float(t0[i]))
        fell_back = counter is not None and counter.total() > before
        result.fallbacks += fell_back
        if fell_back or i % DENSE_EVERY == 0:
            result.dense += 1
            found = dense_violations(motion, start, limits)
            if found:
                failures.append(f"state {i} {start}: {'; '.join(found)}")
            result.overshoot = max(result.overshoot, overshoot(motion, limits))
    for i, what in cheap_violations(ends, t0, v, fastest).items():
        failures.append(f"state {i} {Setpoint(q[i], v[i], a[i])}: {what}")
    return result


# --- the fuzz -----------------------------------------------------------------------------------


def test_a_stop_never_fails_and_holds_what_braking_allows(
    limits: KinematicLimits, record_property: Callable[[str, object], None]
) -> None:
    rng = np.random.default_rng(20240611)
    q, v, a = draw_states(rng, limits, N_FUZZ)
    planner = TrajectoryPlanner(limits)
    result = fuzz(planner, q, v, a)
    record_property("fallbacks", result.fallbacks)
    record_property("overshoot_rad", result.overshoot)
    print(f"{N_FUZZ} stops: {len(result.failures)} failures, {result.fallbacks} fallbacks, "
          f"{result.dense} sampled densely, worst overshoot of those {result.overshoot:.4f} rad")
    assert not result.failures, (f"{len(result.failures)} of {N_FUZZ} stops failed; first: "
                                 + "\n".join(result.failures[:5]))
    assert result.dense >= N_FUZZ // DENSE_EVERY


# --- each fallback, forced ----------------------------------------------------------------------


class _Refusing:
    """A Ruckig stand-in that refuses some plans and hands the others to the real one."""

    def __init__(self, real: Any, refuses: Callable[[Any], bool]) -> None:
        self.real = real
        self.refuses = refuses

    def calculate(self, inp: Any, trajectory: Any) -> Any:
        if self.refuses(inp):
            raise RuntimeError("refused by the test")
        return self.real.calculate(inp, trajectory)


def _force(planner: TrajectoryPlanner, level: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make Ruckig fail so that stops take the fallback ``level``."""
    def refuses(inp: Any) -> bool:
        return level == "analytic" or bool(inp.synchronization == ruckig.Synchronization.Time)

    monkeypatch.setattr(planner, "_ruckig", _Refusing(planner._ruckig, refuses))


N_FORCED = 300


@pytest.mark.parametrize("level", ["unsynchronized", "analytic"])
def test_each_fallback_holds_what_braking_allows(
    limits: KinematicLimits, level: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(7007)
    q, v, a = draw_states(rng, limits, N_FORCED)
    planner = TrajectoryPlanner(limits)
    _force(planner, level, monkeypatch)
    result = fuzz(planner, q, v, a)
    assert not result.failures, "\n".join(result.failures[:5])
    assert planner.brake_fallbacks[level] >= N_FORCED
    assert result.dense == N_FORCED


@pytest.mark.parametrize("level", ["unsynchronized", "analytic"])
def test_a_fallback_stop_goes_exactly_as_far_as_the_fastest_stop(
    limits: KinematicLimits, level: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every joint stops on its own, time-optimally: no further than braking needs.

    (A synchronised stop may go further: a joint stretched to the slowest
    joint's stop time brakes more gently.  That is recorded by the fuzz, not
    asserted.)
    """
    rng = np.random.default_rng(9009)
    q, v, a = draw_states(rng, limits, 100)
    planner = TrajectoryPlanner(limits)
    _force(planner, level, monkeypatch)
    for k in range(len(q)):
        motion = planner.to_rest(Setpoint(q[k], v[k], a[k]), 0.0)
        sampled = dense(motion)[1]
        for i in range(len(limits.lower)):
            fastest = AnalyticBrake(q[k, i], v[k, i], a[k, i], limits.acceleration[i],
                                    limits.jerk[i])
            what = f"state {k} joint {i}"
            assert sampled[:, i].min() >= fastest.extrema.min - 1e-9, what
            assert sampled[:, i].max() <= fastest.extrema.max + 1e-9, what
            assert motion.target[i] == pytest.approx(fastest.at_time(fastest.duration)[0],
                                                     abs=1e-8), what


def test_every_joint_of_a_fallback_stop_is_at_rest_after_its_own_end(
    limits: KinematicLimits, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A joint that stops early stays put while the others still brake."""
    planner = TrajectoryPlanner(limits)
    _force(planner, "analytic", monkeypatch)
    dof = len(limits.lower)
    v = np.zeros(dof)
    v[0], v[1] = limits.velocity[0], 1e-3
    start = Setpoint(np.zeros(dof), v, np.zeros(dof))
    motion = planner.to_rest(start, 0.0)
    later = motion.sample(0.5 * motion.duration)
    assert later.dq[1] == 0.0 and later.ddq[1] == 0.0
    assert abs(later.dq[0]) > 0.0


# --- the closed-form brake ----------------------------------------------------------------------


def _ruckig_stop(v: float, a: float, a_max: float, j_max: float) -> Any:
    inp = ruckig.InputParameter(1)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v], [a]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0], [a_max], [j_max]
    trajectory = ruckig.Trajectory(1)
    result = ruckig.Ruckig(1).calculate(inp, trajectory)
    assert result in (ruckig.Result.Working, ruckig.Result.Finished)
    return trajectory


def test_the_closed_form_brake_is_ruckigs_one_joint_stop(limits: KinematicLimits) -> None:
    """Same duration, end position and position extrema as Ruckig's own one-joint stop."""
    rng = np.random.default_rng(8008)
    _, v, a = draw_states(rng, limits, 3000)
    for k in range(len(v)):
        i = k % len(limits.lower)
        a_max, j_max = float(limits.acceleration[i]), float(limits.jerk[i])
        brake = AnalyticBrake(0.0, float(v[k, i]), float(a[k, i]), a_max, j_max)
        theirs = _ruckig_stop(float(v[k, i]), float(a[k, i]), a_max, j_max)
        what = f"v {v[k, i]!r}, a {a[k, i]!r}"
        assert brake.duration == pytest.approx(theirs.duration, rel=1e-9, abs=1e-12), what
        end = float(theirs.at_time(theirs.duration)[0][0])
        assert brake.at_time(brake.duration)[0] == pytest.approx(end, rel=1e-9, abs=1e-12), what
        if k % 10 == 0:  # extrema against Ruckig's samples (its position_extrema are wrong)
            times = np.linspace(0.0, theirs.duration, 1001)
            sampled = [theirs.at_time(t)[0][0] for t in times]
            speed = max(abs(brake.knots[0][1]), 1.0)
            assert min(sampled) >= brake.extrema.min - 1e-9, what
            assert max(sampled) <= brake.extrema.max + 1e-9, what
            assert min(sampled) <= brake.extrema.min + 1e-5 * speed, what
            assert max(sampled) >= brake.extrema.max - 1e-5 * speed, what


def test_the_closed_form_brake_holds_from_far_beyond_the_limits() -> None:
    """100x the velocity and acceleration limits: still jerk-limited, ramped back, at rest."""
    a_max, j_max = 8.0, 60.0
    for v, a in ((200.0, 800.0), (-200.0, 800.0), (1e-12, -8.000001), (0.0, 8.0), (2.0, 0.0)):
        brake = AnalyticBrake(0.3, v, a, a_max, j_max)
        for jerk, _ in brake.phases:
            assert abs(jerk) <= j_max
        accelerations = [abs(knot[2]) for knot in brake.knots]
        assert accelerations[0] == abs(a)
        assert max(accelerations[1:]) <= a_max * (1 + 1e-12)
        assert brake.at_time(brake.duration)[1:] == (0.0, 0.0)
        assert abs(brake.knots[-1][1]) <= 1e-9 * max(1.0, abs(v))


# --- states Ruckig 0.19 could not stop from, and errors -----------------------------------------


#: (robot, v, a) of stops the synchronised plan failed on (positions do not matter).
KNOWN = [
    ("desk6", [-0.0, 2e-06, -2e-06, 0.003, -2.997, 3e-06],
     [-8.008, 8.008, -8.008, -1.2e-05, 12.012, -6.0]),
    ("desk6", [-2e-06, 2e-06, 0.0, -0.0, 3e-06, -3e-06],
     [-0.0, -0.0, -0.0, 11.988, -12.012, 12.012]),
    ("so101", [-3e-06, 3e-06, 0.0, -0.0, 4e-06, -4e-06],
     [-0.0, -0.0, -0.0, 15.984, -16.016, 16.016]),
    ("so101", [-0.003, 0.003, 0.003, -0.0, 0.004, -0.0],
     [1.2e-05, -12.012, -12.012, 1.6e-05, -16.0, 15.984]),
    ("desk6", [1.8304474726545266, -1.8304474726545266, 0, 0, 0, 0],
     [-15.978705574517434, 15.978705574517434, 0, 0, 0, 0]),
]


@pytest.mark.parametrize(("name", "v", "a"), KNOWN)
def test_known_failures_stop_and_go(name: str, v: list[float], a: list[float]) -> None:
    robot = load_robot(name)
    limits = KinematicLimits.of(robot)
    planner = TrajectoryPlanner(limits)
    start = Setpoint(np.array(robot.home, dtype=float), np.array(v), np.array(a))
    stop = planner.to_rest(start, 1.0)
    assert not dense_violations(stop, start, limits)
    go = planner.to_position(start, np.array(robot.home, dtype=float), 1.0)
    assert len(go.segments) == 2, "beyond the acceleration limit: brake first"
    brake = Motion(go.segments[:1])
    assert not dense_violations(brake, start, limits)
    np.testing.assert_allclose(go.sample(go.end + 1.0).q, robot.home, atol=1e-7)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_start_is_a_planning_error(bad: float) -> None:
    limits = KinematicLimits.of(load_robot("desk6"))
    dq = np.ones(6)
    dq[3] = bad
    with pytest.raises(PlanningError, match=r"dq\[3\]"):
        TrajectoryPlanner(limits).to_rest(Setpoint(np.zeros(6), dq, np.zeros(6)), 0.0)
