"""The trajectory planner never breaks a limit, as the control loop sees it.

Every test samples motions the way the loop does: ``motion.sample(t)`` on the
500 Hz tick grid, preempting on a tick.  Limits are checked on the samples:
position, velocity, acceleration, and jerk as the finite difference of
acceleration between ticks.  Ruckig's acceleration is piecewise linear, so
that difference is a mean of the true jerk over the tick: bounded by the
limit everywhere, up to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from armd.robot import Robot, load_robot
from armd.trajectory import KinematicLimits, Motion, PlanningError, Setpoint, TrajectoryPlanner

FloatArray = npt.NDArray[np.float64]

DT = 0.002  #: tick period of the 500 Hz loop [s]
TAIL = 0.05  #: sampled past a motion's end [s]
POS_TOL = 1e-6  #: [rad], the planner's own position slack
REL_TOL = 1e-6  #: relative slack on velocity, acceleration and jerk limits
ABS_TOL = 1e-9  #: absolute slack on velocity and acceleration [rad/s, rad/s^2]
JERK_ABS_TOL = 1e-6  #: absolute slack on finite-difference jerk [rad/s^3]
STATE_TOL = 1e-9  #: equality of setpoints (continuity, arrival)
#: Arrival [rad] of a plan that starts moving: Ruckig's own precision is ~1e-8 there
#: (max 8e-9 seen over 3000 random preemptions; rest-to-rest plans land within 1e-14).
ARRIVAL_TOL_MOVING = 1e-7


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("desk6")


@pytest.fixture(scope="module")
def limits(robot: Robot) -> KinematicLimits:
    return KinematicLimits.of(robot)


def test_limits_are_the_robots(robot: Robot, limits: KinematicLimits) -> None:
    for mine, robots in ((limits.lower, robot.lower), (limits.upper, robot.upper),
                         (limits.velocity, robot.max_velocity),
                         (limits.acceleration, robot.max_acceleration),
                         (limits.jerk, robot.max_jerk)):
        np.testing.assert_array_equal(mine, robots)


def _scaled(full: KinematicLimits, speed: float) -> KinematicLimits:
    """What ``speed`` must mean, written out here rather than trusted to the planner."""
    return KinematicLimits(full.lower, full.upper, full.velocity * speed,
                           full.acceleration * speed**2, full.jerk * speed**3)


@pytest.fixture()
def planner(limits: KinematicLimits) -> TrajectoryPlanner:
    return TrajectoryPlanner(limits)


# --- sampling like the loop, and checking samples ------------------------------------------------


@dataclass
class Stream:
    """Setpoints on the tick grid, with the limits in force at each tick (rows = ticks)."""

    t: FloatArray
    q: FloatArray
    dq: FloatArray
    ddq: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray

    def __add__(self, other: Stream) -> Stream:
        return Stream(*(np.concatenate([a, b]) for a, b in zip(self.fields(), other.fields(),
                                                                 strict=True)))

    def fields(self) -> tuple[FloatArray, ...]:
        return (self.t, self.q, self.dq, self.ddq, self.velocity, self.acceleration, self.jerk)


def _ticks(start: float, stop: float) -> FloatArray:
    """Grid times k * DT in [start, stop)."""
    first, stop_k = math.ceil(start / DT - 1e-9), math.ceil(stop / DT - 1e-9)
    return DT * np.arange(first, stop_k, dtype=np.float64)


def _sample(
    motion: Motion, times: FloatArray, segment_limits: Sequence[KinematicLimits]
) -> Stream:
    """Sample ``motion`` at ``times``; ``segment_limits[i]`` are the limits of segment i."""
    assert len(segment_limits) == len(motion.segments)
    points = [motion.sample(float(t)) for t in times]
    active = [_segment_index(motion, float(t)) for t in times]
    return Stream(
        t=times,
        q=np.array([p.q for p in points]),
        dq=np.array([p.dq for p in points]),
        ddq=np.array([p.ddq for p in points]),
        velocity=np.array([segment_limits[i].velocity for i in active]),
        acceleration=np.array([segment_limits[i].acceleration for i in active]),
        jerk=np.array([segment_limits[i].jerk for i in active]),
    )


def _segment_index(motion: Motion, t: float) -> int:
    """The segment ``Motion.sample`` plays at ``t``."""
    for i, segment in enumerate(motion.segments):
        if t < segment.end:
            return i
    return len(motion.segments) - 1


def _violations(stream: Stream, lower: FloatArray, upper: FloatArray) -> list[str]:
    """Descriptions of every kind of limit the stream breaks (empty when none)."""
    found = []
    if np.any(stream.q < lower - POS_TOL) or np.any(stream.q > upper + POS_TOL):
        over = np.maximum(lower - stream.q, stream.q - upper).max()
        found.append(f"position limit exceeded by {over:.3g} rad")
    for name, value, limit in (
        ("velocity", stream.dq, stream.velocity),
        ("acceleration", stream.ddq, stream.acceleration),
    ):
        excess = np.abs(value) - (limit * (1 + REL_TOL) + ABS_TOL)
        if np.any(excess > 0):
            found.append(f"{name} over its limit by {excess.max():.3g}")
    jerk = np.diff(stream.ddq, axis=0) / np.diff(stream.t)[:, None]
    jerk_limit = np.maximum(stream.jerk[:-1], stream.jerk[1:])
    excess = np.abs(jerk) - (jerk_limit * (1 + REL_TOL) + JERK_ABS_TOL)
    if np.any(excess > 0):
        found.append(f"jerk over its limit by {excess.max():.3g}")
    return found


def _assert_within(stream: Stream, robot: Robot, what: str) -> None:
    found = _violations(stream, robot.lower, robot.upper)
    assert not found, f"{what}: {'; '.join(found)}"


def _assert_same(a: Setpoint, b: Setpoint, what: str, q_tol: float = STATE_TOL) -> None:
    for name, x, y, tol in (("q", a.q, b.q, q_tol), ("dq", a.dq, b.dq, STATE_TOL),
                            ("ddq", a.ddq, b.ddq, STATE_TOL)):
        gap = float(np.max(np.abs(x - y)))
        assert gap <= tol, f"{what}: {name} differs by {gap:.3g}"


def _assert_arrives(
    motion: Motion, stream: Stream, target: FloatArray, what: str, q_tol: float = STATE_TOL
) -> None:
    """The last sample (past the end) is the target, at rest."""
    assert stream.t[-1] >= motion.end
    last = Setpoint(stream.q[-1], stream.dq[-1], stream.ddq[-1])
    _assert_same(last, Setpoint.at_rest(target), f"{what}: arrival", q_tol)
    np.testing.assert_allclose(motion.target, target, atol=q_tol)


def _motion_limits(
    motion: Motion, full: KinematicLimits, speed: float
) -> list[KinematicLimits]:
    """Limits each segment may use: a brake (first of two) at full limits, the rest scaled."""
    scaled = _scaled(full, speed)
    if len(motion.segments) == 2:
        return [full, scaled]
    assert len(motion.segments) == 1, f"unexpected {len(motion.segments)} segments"
    return [scaled]


def _near_limits(rng: np.random.Generator, robot: Robot, margin: float) -> FloatArray:
    """A random position within ``margin`` [rad] of a random limit of every joint."""
    at_upper = rng.random(robot.dof) < 0.5
    inset = rng.uniform(0.0, margin, robot.dof)
    return np.where(at_upper, robot.upper - inset, robot.lower + inset)


def _far_from(rng: np.random.Generator, robot: Robot, q: FloatArray) -> FloatArray:
    """A random position on the other half of every joint's range from ``q``."""
    mid = (robot.lower + robot.upper) / 2
    span = robot.upper - robot.lower
    offset = rng.uniform(0.05, 0.45, robot.dof) * span
    return np.where(q > mid, robot.lower + offset, robot.upper - offset)


# --- rest to rest -------------------------------------------------------------------------------


N_GOALS = 220


def test_rest_to_rest_goals_hold_every_limit(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner
) -> None:
    rng = np.random.default_rng(1001)
    for case in range(N_GOALS):
        start = rng.uniform(robot.lower, robot.upper)
        target = rng.uniform(robot.lower, robot.upper)
        speed = float(rng.uniform(0.05, 1.0))
        t0 = DT * int(rng.integers(0, 1000))
        motion = planner.to_position(Setpoint.at_rest(start), target, t0, speed)
        what = f"goal {case} (speed {speed:.3f})"
        assert len(motion.segments) == 1, f"{what}: a move from rest needs no brake"
        assert motion.start == t0
        stream = _sample(motion, _ticks(t0, motion.end + TAIL), [_scaled(limits, speed)])
        _assert_same(motion.sample(t0), Setpoint.at_rest(start), what)
        _assert_within(stream, robot, what)
        _assert_arrives(motion, stream, target, what)
        _assert_joints_arrive_together(motion, start, target, what)


def _assert_joints_arrive_together(
    motion: Motion, start: FloatArray, target: FloatArray, what: str
) -> None:
    """Time synchronisation: every joint that moves is still moving one tick before the end."""
    before = motion.sample(motion.end - DT)
    moving = np.abs(target - start) > 1e-3
    still = (np.abs(before.q - target) < 1e-12) & (np.abs(before.dq) < 1e-12)
    assert not np.any(moving & still), f"{what}: joints {np.flatnonzero(moving & still)} done early"


def test_violation_checker_catches_each_limit(robot: Robot, limits: KinematicLimits) -> None:
    """The checker above is not vacuous: doubling speed breaks each scaled limit."""
    planner = TrajectoryPlanner(limits)
    start, target = robot.lower + 0.1, robot.upper - 0.1
    motion = planner.to_position(Setpoint.at_rest(start), target, 0.0, 1.0)
    stream = _sample(motion, _ticks(0.0, motion.end), [_scaled(limits, 0.5)])
    found = " ".join(_violations(stream, robot.lower, robot.upper))
    for name in ("velocity", "acceleration", "jerk"):
        assert name in found
    shrunk = _violations(stream, robot.lower + 0.2, robot.upper)
    assert any("position" in v for v in shrunk)


# --- preemption ---------------------------------------------------------------------------------


@dataclass
class Preemption:
    """One goal preempted on a tick by another."""

    old: Motion
    new: Motion
    switch: float
    stream: Stream  #: old until the switch tick, new from it


def _preempt(
    planner: TrajectoryPlanner,
    full: KinematicLimits,
    old: Motion,
    old_speed: float,
    switch: float,
    target: FloatArray,
    speed: float,
) -> Preemption:
    before = _sample(old, _ticks(old.start, switch), [_scaled(full, old_speed)])
    state = old.sample(switch)
    new = planner.to_position(state, target, switch, speed)
    after = _sample(new, _ticks(switch, new.end + TAIL), _motion_limits(new, full, speed))
    return Preemption(old, new, switch, before + after)


def _check_preemption(p: Preemption, robot: Robot, target: FloatArray, what: str) -> None:
    assert p.new.start == p.switch
    _assert_same(p.new.sample(p.switch), p.old.sample(p.switch), f"{what}: at the switch")
    _assert_within(p.stream, robot, what)
    _assert_arrives(p.new, p.stream, target, what, ARRIVAL_TOL_MOVING)


def _switch_tick(rng: np.random.Generator, motion: Motion, lo: float, hi: float) -> float:
    """A tick at a random fraction in [lo, hi] of ``motion``."""
    t = motion.start + rng.uniform(lo, hi) * motion.duration
    return DT * max(1, round(t / DT))


N_PREEMPT = 100
N_TOWARD_LIMIT = 60


def test_preemption_is_continuous_and_holds_limits(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner
) -> None:
    rng = np.random.default_rng(2002)
    for case in range(N_PREEMPT):
        start = rng.uniform(robot.lower, robot.upper)
        old_speed = float(rng.uniform(0.2, 1.0))
        old = planner.to_position(
            Setpoint.at_rest(start), rng.uniform(robot.lower, robot.upper), 0.0, old_speed
        )
        switch = _switch_tick(rng, old, 0.05, 0.95)
        target = rng.uniform(robot.lower, robot.upper)
        speed = float(rng.uniform(0.05, 1.0)) if case % 2 else old_speed
        p = _preempt(planner, limits, old, old_speed, switch, target, speed)
        _check_preemption(p, robot, target, f"case {case} (speed {old_speed:.2f}->{speed:.2f})")


def test_preemption_moving_fast_toward_a_limit(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner
) -> None:
    """Fast toward a limit, then a slower goal: brake at full limits, then go (two segments)."""
    rng = np.random.default_rng(3003)
    two_segments = 0
    for case in range(N_TOWARD_LIMIT):
        goal = _near_limits(rng, robot, margin=0.02)
        old = planner.to_position(Setpoint.at_rest(_far_from(rng, robot, goal)), goal, 0.0, 1.0)
        late = case % 3 == 0  # decelerating into the limit rather than at full speed
        switch = _switch_tick(rng, old, *((0.75, 0.97) if late else (0.3, 0.7)))
        target = _far_from(rng, robot, goal) if case % 2 else _near_limits(rng, robot, 0.02)
        speed = float(rng.uniform(0.05, 0.6))
        p = _preempt(planner, limits, old, 1.0, switch, target, speed)
        _check_preemption(p, robot, target, f"case {case} (speed 1->{speed:.2f})")
        if len(p.new.segments) == 2:
            two_segments += 1
            brake_end = p.new.segments[0].end
            _assert_same(p.new.sample(brake_end), Setpoint.at_rest(p.new.sample(brake_end).q),
                         f"case {case}: brake ends at rest")
    assert two_segments > N_TOWARD_LIMIT // 2, f"only {two_segments} two-segment plans"


@pytest.mark.parametrize(("room", "segments"), [(0.08, 2), (0.25, 1)])
def test_brake_first_only_when_a_slow_stop_would_overshoot(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner, room: float,
    segments: int
) -> None:
    """j1 at 0.5 rad/s, ``room`` [rad] short of its upper limit, new goal behind it at half speed.

    Within the half-speed limits (1 rad/s, 2 rad/s^2, 7.5 rad/s^3) stopping takes about
    0.13 rad, at full limits about 0.05 rad: with 0.08 rad of room only a full-limit brake
    keeps the limit, with 0.25 rad the direct plan does.
    """
    q = np.array(robot.home)
    q[0] = robot.upper[0] - room
    dq = np.zeros(robot.dof)
    dq[0] = 0.5
    state = Setpoint(q, dq, np.zeros(robot.dof))
    target = np.array(robot.home)
    speed, switch = 0.5, 1.0
    motion = planner.to_position(state, target, switch, speed)
    assert len(motion.segments) == segments
    _assert_same(motion.sample(switch), state, "start")
    times = _ticks(switch, motion.end + TAIL)
    stream = _sample(motion, times, _motion_limits(motion, limits, speed))
    _assert_within(stream, robot, f"room {room}")
    _assert_arrives(motion, stream, target, f"room {room}", ARRIVAL_TOL_MOVING)
    assert stream.q[:, 0].max() > q[0] + 0.02, "j1 should run on before turning back"


def test_preemption_at_full_speed_near_limits(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner
) -> None:
    rng = np.random.default_rng(4004)
    for case in range(40):
        goal = _near_limits(rng, robot, margin=0.02)
        old = planner.to_position(Setpoint.at_rest(_far_from(rng, robot, goal)), goal, 0.0, 1.0)
        switch = _switch_tick(rng, old, 0.2, 0.9)
        target = rng.uniform(robot.lower, robot.upper)
        p = _preempt(planner, limits, old, 1.0, switch, target, 1.0)
        _check_preemption(p, robot, target, f"case {case}")


def test_stop_from_a_moving_state(
    robot: Robot, limits: KinematicLimits, planner: TrajectoryPlanner
) -> None:
    rng = np.random.default_rng(5005)
    for case in range(60):
        goal = _near_limits(rng, robot, 0.02) if case % 2 else rng.uniform(robot.lower, robot.upper)
        old_speed = float(rng.uniform(0.3, 1.0))
        old = planner.to_position(Setpoint.at_rest(_far_from(rng, robot, goal)), goal, 0.0,
                                  old_speed)
        switch = _switch_tick(rng, old, 0.1, 0.9)
        state = old.sample(switch)
        assert not state.is_at_rest()
        stop = planner.to_rest(state, switch)
        what = f"stop {case}"
        assert stop.start == switch
        _assert_same(stop.sample(switch), state, what)
        before = _sample(old, _ticks(0.0, switch), [_scaled(limits, old_speed)])
        after = _sample(stop, _ticks(switch, stop.end + TAIL), [limits])
        _assert_within(before + after, robot, what)
        assert after.t[-1] >= stop.end
        last = Setpoint(after.q[-1], after.dq[-1], after.ddq[-1])
        assert last.is_at_rest(STATE_TOL), f"{what}: not at rest"
        _assert_same(last, Setpoint.at_rest(stop.target), what)
        assert stop.sample(stop.end + 1.0).is_at_rest(STATE_TOL)


# --- speed, errors ------------------------------------------------------------------------------


def test_speed_is_a_pure_time_scaling(robot: Robot, planner: TrajectoryPlanner) -> None:
    rng = np.random.default_rng(6006)
    for _ in range(10):
        start = Setpoint.at_rest(rng.uniform(robot.lower, robot.upper))
        target = rng.uniform(robot.lower, robot.upper)
        fast = planner.to_position(start, target, 0.0, 1.0)
        slow = planner.to_position(start, target, 0.0, 0.5)
        assert slow.duration == pytest.approx(2.0 * fast.duration, rel=1e-6)
        for t in np.linspace(0.0, fast.duration, 25):
            f, s = fast.sample(float(t)), slow.sample(2.0 * float(t))
            np.testing.assert_allclose(s.q, f.q, atol=1e-7)
            np.testing.assert_allclose(2.0 * s.dq, f.dq, atol=1e-7)
            np.testing.assert_allclose(4.0 * s.ddq, f.ddq, atol=1e-6)


def test_motion_to_where_it_is_is_immediate(robot: Robot, planner: TrajectoryPlanner) -> None:
    q = np.array(robot.home)
    motion = planner.to_position(Setpoint.at_rest(q), q, 1.0)
    assert motion.duration == pytest.approx(0.0, abs=1e-9)
    assert motion.done(1.0)
    _assert_same(motion.sample(1.5), Setpoint.at_rest(q), "no-op motion")


@pytest.mark.parametrize(("joint", "side"), [(0, "lower"), (3, "upper"), (5, "upper")])
def test_target_outside_limits_names_the_joint(
    robot: Robot, planner: TrajectoryPlanner, joint: int, side: str
) -> None:
    target = np.array(robot.home)
    target[joint] = robot.lower[joint] - 0.01 if side == "lower" else robot.upper[joint] + 0.01
    with pytest.raises(PlanningError, match=rf"\[{joint}\]"):
        planner.to_position(Setpoint.at_rest(robot.home), target, 0.0)


def test_target_just_inside_the_slack_is_accepted(robot: Robot, planner: TrajectoryPlanner) -> None:
    target = robot.upper + 0.5 * POS_TOL
    motion = planner.to_position(Setpoint.at_rest(robot.home), target, 0.0)
    assert motion.end > 0.0


def test_nan_target_is_a_planning_error(robot: Robot, planner: TrajectoryPlanner) -> None:
    target = np.array(robot.home)
    target[2] = math.nan
    with pytest.raises(PlanningError, match=r"DoF 2|\[2\]"):
        planner.to_position(Setpoint.at_rest(robot.home), target, 0.0)


def test_the_streamed_target_ruckig_failed_on_is_planned_within_limits() -> None:
    # the state of a stream that Ruckig failed "in step 2" on (armd bench abuse, small-stream),
    # as its message printed it: these rounded digits plan, the exact ones did not; the
    # joint-by-joint fallback of TrajectoryPlanner._plan is for such states
    robot = load_robot("desk6")
    planner = TrajectoryPlanner(KinematicLimits.of(robot))
    start = Setpoint(
        np.array([9.399415670932422e-05, 1.200093993744231, -1.499906005924836,
                  1.870956656657174, 1.570956656037513, 0.0001566560375185386]),
        np.array([-0.01336149818634254, -0.01336145904845392, -0.01336149041417698,
                  -0.0222691379669715, -0.02226907918652236, -0.02226907918650273]),
        np.array([1.266246336728031, 1.266244482267886, 1.26624596846169, 2.110409344570396,
                  2.110406559391338, 2.110406559390407]))
    target = np.array([0, 1.2, -1.5, 1.8708, 1.5708, 0])
    motion = planner.to_position(start, target, 0.0)
    times = np.arange(0.0, motion.duration + 0.002, 0.002)
    samples = [motion.sample(t) for t in times]
    np.testing.assert_allclose(samples[-1].q, target, atol=1e-9)
    assert all(np.all(np.abs(s.dq) <= robot.max_velocity + 1e-9) for s in samples)
    assert all(np.all(np.abs(s.ddq) <= robot.max_acceleration + 1e-9) for s in samples)
