"""Streamed targets followed as a reference: the timeline, the tracker and its guard."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from armd.loop.follow import TrackingMotion
from armd.loop.stream import StreamCommand, TrackOptions
from armd.loop.tracking import Reference, Tracker
from armd.robot import FloatArray, Robot, load_robot
from armd.trajectory import KinematicLimits, Setpoint

DESK6 = load_robot("desk6")
SO101 = load_robot("so101")
DT = 0.002
OMEGA, AMPLITUDE = np.pi, 0.3  # 0.5 Hz, 0.3 rad
ROWS: list[str] = []


def centre(robot: Robot) -> FloatArray:
    return np.clip(np.array(robot.home), robot.lower + 0.4, robot.upper - 0.4)


def sine(robot: Robot, t: FloatArray | float) -> FloatArray:
    return centre(robot) + AMPLITUDE * np.sin(OMEGA * np.asarray(t))[..., None]


@dataclass
class Run:
    t: FloatArray
    q: FloatArray
    dq: FloatArray
    ddq: FloatArray
    accepted: list[bool]


def simulate(robot: Robot, messages: list[tuple[float, FloatArray]], seconds: float,
             arrivals: list[float] | None = None, start: FloatArray | None = None,
             delay: float | None = None, max_step: float | None = None
             ) -> tuple[Run, TrackingMotion]:
    """Ticks at 500 Hz through the follower; messages (stamp, q) arrive at ``arrivals``.

    Arrivals default to the stamps; every message is sent stamped, with the next
    sequence number in the order of arrival.
    """
    motion = TrackingMotion(("", "test"), KinematicLimits.of(robot), DT,
                            Setpoint.at_rest(centre(robot) if start is None else start), 0.0,
                            delay, max_step)
    arrivals = [m[0] for m in messages] if arrivals is None else arrivals
    order = sorted(range(len(messages)), key=lambda i: arrivals[i])
    ticks = int(seconds / DT)
    out = np.zeros((3, ticks, robot.dof))
    accepted: list[bool] = []
    i = 0
    for k in range(ticks):
        t = (k + 1) * DT
        while i < len(order) and arrivals[order[i]] <= t + 1e-12:
            stamp, q = messages[order[i]]
            command = StreamCommand("test", i + 1, 1.0, "joint", np.asarray(q, dtype=float),
                                    track=TrackOptions("track", stamp, delay, max_step),
                                    received=arrivals[order[i]])
            accepted.append(motion.add(command, t) == 0)
            i += 1
        out[:, k] = motion.sample(t)
    return Run((np.arange(ticks) + 1) * DT, out[0], out[1], out[2], accepted), motion


def stream(robot: Robot, rate: float, seconds: float, noise: float = 0.0,
           seed: int = 0) -> list[tuple[float, FloatArray]]:
    rng = np.random.default_rng(seed)
    stamps = np.arange(0.0, seconds, 1.0 / rate)
    q = sine(robot, stamps) + rng.uniform(-noise, noise, (len(stamps), robot.dof))
    return list(zip(stamps.tolist(), q, strict=True))


def peaks(robot: Robot, run: Run) -> tuple[float, float, float]:
    jerk = np.diff(run.ddq, axis=0) / DT
    return (float(np.max(np.abs(run.dq) / robot.max_velocity)),
            float(np.max(np.abs(run.ddq) / robot.max_acceleration)),
            float(np.max(np.abs(jerk) / robot.max_jerk)))


def assert_within_limits(robot: Robot, run: Run) -> None:
    v, a, j = peaks(robot, run)
    assert v <= 1 + 1e-6 and a <= 1 + 1e-6 and j <= 1 + 1e-6, (v, a, j)
    assert np.all(run.q >= robot.lower) and np.all(run.q <= robot.upper)


def lag_and_error(robot: Robot, run: Run, skip: float = 1.5) -> tuple[float, FloatArray]:
    """Lag [s] best aligning the command with the sent sine; error [rad] without it.

    The lag maximises the cross-correlation over whole periods of the sine.
    """
    keep = (run.t >= skip) & (run.t < skip + 2.0 * np.floor((run.t[-1] - skip) / 2.0))
    t, q = run.t[keep], run.q[keep] - centre(robot)
    lags = np.arange(0.0, 0.2, 0.0002)
    score = [float(np.sum(q * (sine(robot, t - lag) - centre(robot)))) for lag in lags]
    lag = float(lags[int(np.argmax(score))])
    return lag, np.abs(run.q[keep] - sine(robot, t - lag)).ravel()


def report(name: str, robot: Robot, rate: float, noise: float, run: Run,
           motion: TrackingMotion, lag: float, error: FloatArray) -> None:
    v, a, j = peaks(robot, run)
    ROWS.append(f"{name:6} {rate:5.0f} Hz noise {noise * 1e3:3.0f} mrad  delay "
                f"{motion.timeline.delay * 1e3:5.1f} ms  lag {lag * 1e3:5.1f} ms  error p50 "
                f"{np.percentile(error, 50) * 1e3:5.2f} p99 {np.percentile(error, 99) * 1e3:6.2f}"
                f" mrad  peak v {v:.2f} a {a:.2f} j {j:.2f}")
    print("\n" + ROWS[-1])


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
@pytest.mark.parametrize("rate", [10.0, 30.0, 100.0])
def test_a_sine_stream_is_followed_with_the_buffer_lag_only(robot: Robot, rate: float) -> None:
    run, motion = simulate(robot, stream(robot, rate, 3.6), 3.6)
    assert_within_limits(robot, run)
    lag, error = lag_and_error(robot, run)
    report(robot.name, robot, rate, 0.0, run, motion, lag, error)
    assert motion.timeline.delay == pytest.approx(2.0 / rate)  # prompt targets: two periods
    if rate == 30.0:
        assert lag <= motion.timeline.delay + 0.010
    if rate == 100.0:
        assert lag <= 0.030
    assert np.percentile(error, 50) <= 0.005


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
@pytest.mark.parametrize("rate", [10.0, 30.0, 100.0])
def test_noisy_targets_never_break_the_limits(robot: Robot, rate: float) -> None:
    run, motion = simulate(robot, stream(robot, rate, 3.6, noise=0.002, seed=int(rate)), 3.6)
    assert_within_limits(robot, run)
    lag, error = lag_and_error(robot, run)
    report(robot.name, robot, rate, 0.002, run, motion, lag, error)
    assert motion.timeline.delay > 2.0 / rate  # the smoothing widened for the noise
    assert np.percentile(error, 50) <= 0.005


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
def test_a_dropped_and_a_reordered_message_cause_no_spike(robot: Robot) -> None:
    messages = stream(robot, 30.0, 4.0)
    arrivals = [stamp for stamp, _ in messages]
    arrivals[81] = arrivals[82] + 1e-3  # 81 comes after 82
    del messages[60], arrivals[60]  # lost
    run, _ = simulate(robot, messages, 4.0, arrivals=arrivals)
    assert all(run.accepted)
    assert_within_limits(robot, run)
    clean, _ = simulate(robot, stream(robot, 30.0, 4.0), 4.0)
    assert np.max(np.abs(run.q - clean.q)) <= 0.005
    assert np.max(np.abs(run.ddq - clean.ddq)) <= 3.0  # the bridge over the gap


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
def test_a_step_is_followed_at_the_limits_or_dropped(robot: Robot) -> None:
    home = centre(robot)
    far = np.clip(home + 2.0, robot.lower + 0.05, robot.upper - 0.05)
    messages = [(k / 30.0, home if k < 15 else far) for k in range(120)]
    run, _ = simulate(robot, messages, 4.0)  # clamp
    assert_within_limits(robot, run)
    moved = far - home
    assert np.all(np.abs(run.q[-1] - far) <= 1e-3)
    beyond = np.maximum((run.q - far) * np.sign(moved), (home - run.q) * np.sign(moved))
    assert np.max(beyond) <= 0.003  # no overshoot to speak of, no move backwards
    reached = run.t[np.argmax(np.all(np.abs(run.q - far) <= 1e-3, axis=1))]
    assert reached - 0.5 <= 2.0  # 2 rad: about 1.5 s at the offsets' 0.8 of the limits
    assert np.max(np.abs(run.dq) / robot.max_velocity) >= 0.7  # the slowest joint: near it
    dropped, _ = simulate(robot, messages, 3.0, max_step=0.5)
    assert dropped.accepted[:15] == [True] * 15 and not any(dropped.accepted[15:])
    assert np.max(np.abs(dropped.q - home)) <= 1e-9


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
def test_when_the_stream_stops_the_arm_comes_to_rest_on_the_last_target(robot: Robot) -> None:
    messages = stream(robot, 30.0, 2.3)  # stops moving fast
    run, motion = simulate(robot, messages, 4.0)
    assert_within_limits(robot, run)
    last = messages[-1][1]
    assert motion.timeline.ran_out
    assert np.all(np.abs(run.q[-1] - last) <= 1e-6)
    assert np.all(np.abs(run.dq[-1]) <= 1e-6) and np.all(np.abs(run.ddq[-1]) <= 1e-6)


@pytest.mark.parametrize("robot", [DESK6, SO101], ids=lambda r: r.name)
@pytest.mark.parametrize("seed", [1, 2])
def test_garbage_references_never_break_a_limit(robot: Robot, seed: int) -> None:
    rng = np.random.default_rng(seed)
    tracker = Tracker(KinematicLimits.of(robot), DT)
    state = Setpoint.at_rest(rng.uniform(robot.lower, robot.upper))
    span = robot.upper - robot.lower
    ticks = 2000
    out = np.zeros((3, ticks, robot.dof))
    reference = Reference(state.q, state.dq, state.ddq)
    for k in range(ticks):
        if rng.random() < 0.05:  # a new garbage reference, often far outside
            scale = 10.0 ** rng.uniform(-2, 3, 3)
            reference = Reference(robot.lower - span + 3 * span * rng.random(robot.dof),
                                  *(s * rng.normal(size=robot.dof) for s in scale[1:]))
        state = tracker.step(state, reference)
        out[:, k] = state
    run = Run(np.arange(ticks) * DT, out[0], out[1], out[2], [])
    assert_within_limits(robot, run)


def test_the_table() -> None:
    print("\n" + "\n".join(ROWS))
