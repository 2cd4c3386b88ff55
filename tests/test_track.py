"""Joint streams followed as a reference (``follow: track``) and chunks, through the daemon.

Issue 11's list, each over zenoh against the sim daemon the way a user streams:
every tick within the velocity, acceleration, jerk and position limits; a
stamped 30 Hz and 100 Hz sine followed with about the buffer delay as its lag
(cross-correlation of the commanded against the sent) and a small error once
the lag is removed; a dropped and a reordered target without a spike; a 2 rad
step clamped (at the limits) or dropped (``max_step``: counted, one event); the
switches of overlapping chunks without a jerk; a sender whose clock is seconds
off, through :meth:`Arm.clock_offset`, and one that stamps on a wrong clock;
the watchdog and a stop.  Timing bounds are medians with wide margins: the
machine may be a loaded 2-core one (``follow: rest`` lags 140-240 ms).
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import msgpack
import numpy as np
import pytest

from armd import client as client_module
from armd.bench.tracking_metrics import lag_by_xcorr
from armd.client import Arm, ArmState, Streamer
from armd.robot import FloatArray, load_robot
from tests.conftest import Recorder, assert_within_limits, intake_losses, wait_for_state

ROBOT = load_robot("desk6")
HOME = np.array(ROBOT.home)
SIGNS = np.array([1, -1, 1, 1, 1, 1])


@pytest.fixture
def recorder(arm: Arm) -> Iterator[Recorder]:
    rec = Recorder(arm)
    yield rec
    rec.close()


def sine(t: float) -> np.ndarray:
    return HOME + 0.3 * math.sin(2 * math.pi * 0.5 * t) * SIGNS


def test_a_tracked_joint_stream_holds_the_limits_and_reaches_its_target(
        arm: Arm, recorder: Recorder) -> None:
    with arm.stream(timeout=1.0, follow="track") as stream:
        start = time.monotonic()
        for _ in stream.ticks(30.0):
            now = time.monotonic() - start
            if now > 2.5:
                break
            stream.joints(sine(now))
        last = sine(now)
        stream.joints(last)
        state = wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - last))) < 1e-3
                               and float(np.max(np.abs(s.dq_cmd))) < 1e-3, timeout=5)
        assert state.mode == "streaming"
    states, _ = recorder.snapshot()
    assert len([s for s in states if s.mode == "streaming"]) > 1000
    assert_within_limits(states, ROBOT)


def test_overlapping_chunks_are_blended_within_the_limits(arm: Arm, recorder: Recorder) -> None:
    dt = 1 / 30
    with arm.stream(timeout=2.0, follow="track") as stream:  # the last chunk lasts 1.7 s
        start = time.monotonic()
        for k in range(6):  # a 50-row chunk every 10 rows: 40 rows of overlap each time
            t0 = k * 10 * dt
            offset = 0.02 * (k % 2)  # successive chunks disagree a little, as policies do
            rows = [sine(t0 + i * dt) + offset for i in range(50)]
            stream.chunk(np.array(rows), dt)
            time.sleep(max(0.0, start + (k + 1) * 10 * dt - time.monotonic()))
        final = rows[-1]
        assert arm.state().raw["stream"]["type"] == "chunk"
        time.sleep(max(0.0, start + 105 * dt - time.monotonic()))  # past the last row (99)
        stream.joints(final)  # the sender holds: the watchdog stays away
        wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - final))) < 1e-3, timeout=5)
    states, _ = recorder.snapshot()
    assert_within_limits(states, ROBOT)


@pytest.mark.parametrize(("fields", "text"), [
    ({"type": "joint", "q": HOME.tolist(), "follow": "fast"}, "follow 'fast' is not one of"),
    ({"type": "joint", "q": HOME.tolist(), "delay": 2.0}, "delay = 2 s is outside"),
    ({"type": "joint", "q": HOME.tolist(), "max_step": 0}, "max_step must be > 0"),
    ({"type": "chunk", "q": [HOME.tolist()]}, "a chunk needs 'dt'"),
    ({"type": "chunk", "q": [HOME.tolist()], "dt": 5.0}, "dt = 5 s is outside"),
    ({"type": "chunk", "q": [[0.0] * 5], "dt": 0.1}, "q[0] has 5 values"),
    ({"type": "chunk", "q": [], "dt": 0.1}, "a chunk's 'q' must be a list of 1..200"),
])
def test_bad_tracking_fields_are_refused_by_name(arm: Arm, recorder: Recorder,
                                                  fields: dict[str, object], text: str) -> None:
    time.sleep(1.1)  # rejections are reported by at most one event a second
    before = arm.state().raw["intake"]["stream_rejected"]
    arm.session.put(arm.keys.stream, msgpack.packb({"session": f"bad-{text[:8]}", "seq": 1,
                                                    **fields}))
    state = wait_for_state(arm, lambda s: s.raw["intake"]["stream_rejected"] > before,
                           timeout=5)
    assert state.mode == "idle"
    deadline = time.monotonic() + 3
    while not any(text in e.get("message", "") for e in recorder.snapshot()[1]):
        assert time.monotonic() < deadline, recorder.snapshot()[1][-3:]
        time.sleep(0.05)


# -- tracking quality, faults, steps, chunks, clocks, watchdog and stop (issue 11) ----------

#: Grid the commanded motion is resampled on for the lag and error [s].
GRID = 0.002
#: Largest lag the cross-correlation searches [s].
MAX_LAG = 0.25
#: The sine's first seconds, where the arm starts from rest, are left out of the metrics [s].
SETTLE = 0.6


def daemon_offset(arm: Arm) -> float:
    """The daemon's clock minus this process's real ``time.monotonic()`` [s] (the truth)."""
    return arm.clock_offset()


def send_sine(stream: Streamer, rate: float, duration: float,
              clock: Callable[[], float] = time.monotonic, skip: Sequence[int] = (),
              swap: Sequence[int] = ()) -> tuple[float, FloatArray]:
    """Send ``sine(k / rate)`` stamped ``at`` a fixed grid of the sender's ``clock``.

    Target ``k`` carries ``seq`` ``base + k + 1``; ``skip`` lists targets never
    sent, ``swap`` targets sent after the next one (which then arrives first).
    A sender that wakes late sends at once, but never two targets within 40 %
    of a period: a stall here is not turned into a burst (of a burst, a daemon
    that keeps only a sender's newest unread message would lose all but one).
    The garbage collector waits meanwhile: a full collection of this process,
    with the states it records, takes 30-100 ms.

    Returns:
        The grid's start on the sender's clock [s] (where ``sine(0)`` is
        stamped), and how late after its slot each target was sent [s] (NaN:
        not sent).
    """
    period = 1.0 / rate
    n = round(duration * rate)
    order = list(range(n))
    for k in swap:
        order[k], order[k + 1] = order[k + 1], order[k]
    base = stream.seq
    gc.collect()
    gc.disable()
    start = clock() + 0.01
    sent, late = -math.inf, np.full(n, np.nan)
    try:
        for slot, k in enumerate(order):
            time.sleep(max(0.0, start + slot * period - clock(), sent + 0.4 * period - clock()))
            if k in skip:
                continue
            stream.seq = base + k  # _send adds one
            stream.joints(sine(k * period), at=start + k * period)
            sent = clock()
            late[k] = sent - start - slot * period
    finally:
        gc.enable()
    stream.seq = base + n
    return start, late


def session_states(recorder: Recorder, session: str) -> list[ArmState]:
    """The states recorded since ``session`` started."""
    return [s for s in recorder.snapshot()[0]
            if s.raw.get("stream") and s.raw["stream"]["session"] == session]


def resample(states: list[ArmState], origin: float, start: float,
             end: float) -> tuple[FloatArray, FloatArray]:
    """``q_cmd`` on a uniform grid of times since ``origin`` [s, daemon clock], start..end."""
    t = np.array([s.t for s in states]) - origin
    q = np.array([s.q_cmd for s in states])
    assert t[0] <= start and t[-1] >= end, (t[0], t[-1], start, end)
    grid = np.arange(start, end, GRID)
    return grid, np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])


def sines(times: FloatArray) -> FloatArray:
    return np.array([sine(float(x)) for x in times])


def lag_and_error(states: list[ArmState], origin: float, duration: float) -> tuple[float, float]:
    """Lag [s] of the commanded motion behind the sent sine (median over the joints) and
    the tracking error with that lag removed (p50 over the ticks of the max over joints) [rad].
    """
    grid, q = resample(states, origin, SETTLE, duration)
    reference = sines(grid)
    lag = float(np.median([lag_by_xcorr(q[:, j], reference[:, j], GRID, MAX_LAG)
                           for j in range(q.shape[1])]))
    error = np.abs(q - sines(grid - lag)).max(axis=1)
    return lag, float(np.median(error))


def assert_inside_position_limits(states: list[ArmState]) -> None:
    q = np.array([s.q_cmd for s in states])
    assert np.all(q >= ROBOT.lower) and np.all(q <= ROBOT.upper)


def assert_no_jump(states: list[ArmState]) -> None:
    """No commanded position moves further in a tick than the velocity limit allows."""
    t = np.array([s.t for s in states])
    q = np.array([s.q_cmd for s in states])
    step = np.abs(np.diff(q, axis=0))
    allowed = ROBOT.max_velocity * np.diff(t)[:, None] * (1 + 1e-6) + 1e-9
    assert np.all(step <= allowed), float(np.max(step - allowed))


def assert_smooth(states: list[ArmState]) -> None:
    assert_within_limits(states, ROBOT)
    assert_inside_position_limits(states)
    assert_no_jump(states)


def stream_events(recorder: Recorder, session: str, status: str) -> list[dict[str, Any]]:
    return [e for e in recorder.snapshot()[1] if e["kind"] == "stream"
            and e.get("session") == session and e["status"] == status]


def wait_for_event(recorder: Recorder, session: str, status: str,
                   timeout: float = 3.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while not stream_events(recorder, session, status):
        assert time.monotonic() < deadline, f"no {status} event: {recorder.snapshot()[1][-3:]}"
        time.sleep(0.01)
    return stream_events(recorder, session, status)[0]


class ShiftedTime:
    """The ``time`` module as seen by a process whose monotonic clock reads ``shift`` ahead."""

    def __init__(self, shift: float) -> None:
        self.shift = shift

    def monotonic(self) -> float:
        return time.monotonic() + self.shift

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


def largest_gap(states: list[ArmState]) -> float:
    """The longest time between two recorded states [s]: a stall of the loop (or of us)."""
    return float(np.max(np.diff([s.t for s in states])))


def tracked_sine(arm: Arm, recorder: Recorder, rate: float, duration: float,
                 delay: float | None, truth: float, clock: Callable[[], float] = time.monotonic,
                 shift: float = 0.0) -> tuple[float, float, list[ArmState], str]:
    """Stream the sine stamped at ``rate`` for ``duration``; (lag, error p50, states, notes).

    ``clock`` is the sender's clock, ``shift`` how far ahead of the real one it
    reads [s], ``truth`` the daemon's clock minus the real one [s]: the analysis
    maps the grid to the daemon's clock with these, not with the client's offset,
    so a wrong offset in the client shows as a wrong lag.  The notes say what a
    loaded machine did to the run (for a failure's message).
    """
    with arm.stream(timeout=0.5, follow="track", delay=delay, stamped=True) as stream:
        start, late = send_sine(stream, rate, duration, clock)
        time.sleep(0.15)  # the last targets played
        session, sent = stream.session, stream.seq
    states = session_states(recorder, session)
    lag, error = lag_and_error(states, start - shift + truth, duration)
    final = states[-1].raw["stream"]
    notes = (f"{sent} sent (up to {1000 * np.nanmax(late):.0f} ms late), "
             f"{final['received']} followed, {final['dropped_targets']} refused; states up "
             f"to {1000 * largest_gap(states):.0f} ms apart; loop {states[-1].loop}")
    return lag, error, states, notes


@pytest.mark.parametrize(("rate", "delay", "max_lag"), [
    (30.0, 0.05, 0.05 + 0.04),  # goal: the delay + 10 ms
    (100.0, None, 0.06),  # goal: 30 ms (default delay: two periods, 20 ms)
])
def test_a_stamped_sine_is_followed_with_the_buffer_delay_as_its_lag(
        arm: Arm, recorder: Recorder, rate: float, delay: float | None, max_lag: float) -> None:
    for _ in range(3):  # again only when the machine stalled the run (notes say how)
        lag, error, states, notes = tracked_sine(arm, recorder, rate, 3.0, delay,
                                                 daemon_offset(arm))
        print(f"{rate:g} Hz: lag {1000 * lag:.1f} ms, error p50 {1000 * error:.2f} mrad")
        stalled = largest_gap(states) > 0.02 or states[-1].raw["stream"]["dropped_targets"] > 0
        if not stalled:
            break
        arm.home(timeout=20)
    assert lag <= max_lag, notes  # follow: rest lags 140-160 ms here
    assert error <= 0.015, notes  # goal 5 mrad
    assert_smooth(states)


def test_a_dropped_and_a_reordered_target_cause_no_spike(arm: Arm, recorder: Recorder) -> None:
    """The same 30 Hz stream with and without target 30 (never sent) and 40 (overtaken by 41).

    Compared around the faults (0.8..1.8 s), only for a pair of runs where
    nothing else happened to the stream there (the sender on time, every other
    target followed, the daemon not stalled): on a loaded machine another pair
    is tried, up to three.
    """
    truth = daemon_offset(arm)
    for _ in range(3):
        runs, noise = [], []
        for skip, swap in (([], []), ([30], [40])):
            losses = intake_losses(arm)
            with arm.stream(timeout=0.5, follow="track", delay=0.05, stamped=True) as stream:
                start, lateness = send_sine(stream, 30.0, 2.0, skip=skip, swap=swap)
                time.sleep(0.15)
                session = stream.session
                final = arm.state().raw["stream"]
            states = session_states(recorder, session)
            assert_smooth(states)
            runs.append(resample(states, start + truth, 0.8, 1.8)[1])
            counts = (final["received"], final["ignored"], final["dropped_targets"])
            lost = intake_losses(arm) - losses
            late = float(np.nanmax(lateness[18:]))  # what the window's reference reads
            stall = largest_gap([s for s in states if 0.6 <= s.t - start - truth <= 1.8])
            # every target sent was followed, but for 40 when it is ignored as older than 41
            # (or placed at its stamp all the same)
            whole = counts[0] + counts[1] == 60 - len(skip) and counts[1] <= len(swap) \
                and counts[2] == 0
            # a target up to delay - smoothing (25 ms) late is only extrapolated for a while;
            # a stall of the daemon holds its intake too: what comes after it arrives late
            if not whole or late > 0.025 or stall > 0.02 or lost:
                noise.append(f"followed, ignored, refused {counts}, sent up to "
                             f"{1000 * late:.0f} ms late, a {1000 * stall:.0f} ms stall, "
                             f"{lost} lost in intake")
            arm.home(timeout=20)
        if not noise:
            break
        print(f"dropped and reordered: tried again: {noise}")
    else:
        pytest.fail(f"no pair of runs without other losses: {noise}")
    difference = float(np.max(np.abs(runs[1] - runs[0])))
    print(f"dropped and reordered: at most {1000 * difference:.2f} mrad from the clean run")
    assert difference <= 0.01


@pytest.mark.parametrize("max_step", [None, 0.5])
def test_a_2_rad_step_is_followed_at_the_limits_or_dropped(
        arm: Arm, recorder: Recorder, max_step: float | None) -> None:
    truth = daemon_offset(arm)
    step = HOME.copy()
    step[0] += 2.0  # j1: 0 -> 2 rad, inside its +-2.356 rad
    aside = HOME.copy()
    aside[0] += 0.1
    aside_at = math.inf  # when the first target within max_step was sent [s, daemon clock]
    step_at = math.inf  # when the first step target was sent [s, daemon clock]
    with arm.stream(timeout=0.5, follow="track", max_step=max_step) as stream:
        for k in stream.ticks(30.0):
            if max_step is None:  # clamped: the arm goes there at the limits
                if k >= 75:
                    break
                if k == 10:
                    step_at = time.monotonic() + truth
                stream.joints(HOME if k < 10 else step)
            else:  # dropped: 20 targets 2 rad off, then some within max_step
                if k >= 45:
                    break
                if k == 30:
                    aside_at = time.monotonic() + truth
                stream.joints(HOME if k < 10 else step if k < 30 else aside)
        wanted = step if max_step is None else aside
        state = wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - wanted))) < 1e-3
                               and float(np.max(np.abs(s.dq_cmd))) < 1e-3, timeout=3)
        session = stream.session
    states = session_states(recorder, session)
    assert_smooth(states)
    q = np.array([s.q_cmd for s in states])
    dropped = state.raw["stream"]["dropped_targets"]
    if max_step is None:
        assert dropped == 0
        peak = float(np.max(np.abs([s.dq_cmd[0] for s in states])))
        reached = next(s.t for s in states  # within the daemon's own goal tolerance
                       if np.max(np.abs(s.q_cmd - step)) < ROBOT.goal_tolerance) - step_at
        v, a, j = (float(x[0]) for x in (ROBOT.max_velocity, ROBOT.max_acceleration,
                                         ROBOT.max_jerk))
        fastest = 2.0 / v + v / a + a / j  # time-optimal rest to rest (V, A and J reached)
        print(f"2 rad step: reached in {reached:.3f} s (fastest {fastest:.3f} s), peak "
              f"velocity {peak:.3f} rad/s, overshoot "
              f"{1000 * (float(np.max(q[:, 0])) - step[0]):.1f} mrad")
        # at the limits: near the fastest, behind it by the delay and one input period
        assert reached <= 1.5 * fastest + 0.3  # offsets plan at most 0.8 of the limits
        # "a jump is followed at the limits without overshoot" (armd/loop/tracking.py):
        # half the goal tolerance (20 mrad) allowed
        assert float(np.max(q[:, 0])) <= step[0] + 0.01
    else:
        before = np.array([s.q_cmd for s in states if s.t < aside_at])
        assert len(before) > 300
        assert float(np.max(np.abs(before - HOME))) <= 1e-6  # never went towards the step
        assert 18 <= dropped <= 20
        event = wait_for_event(recorder, session, "target_dropped")
        assert event["dropped_targets"] >= 1
        assert len(stream_events(recorder, session, "target_dropped")) <= 2  # 1 a second


def test_overlapping_stamped_chunks_switch_without_a_jerk(arm: Arm, recorder: Recorder) -> None:
    dt, truth = 1 / 30, daemon_offset(arm)
    delay = 2 * dt  # what the automatic delay starts with; set, so the switches are known
    with arm.stream(timeout=2.0, follow="track", delay=delay, stamped=True) as stream:
        start = time.monotonic() + 0.15
        for k in range(6):  # 50 rows every 10 rows, each chunk 100 ms ahead of its t0
            t0 = start + k * 10 * dt
            time.sleep(max(0.0, t0 - 0.1 - time.monotonic()))
            offset = 0.02 * (k % 2)  # successive chunks disagree by 20 mrad
            rows = [sine(k * 10 * dt + i * dt) + offset for i in range(50)]
            stream.chunk(np.array(rows), dt, t0=t0)
        final = rows[-1]
        time.sleep(max(0.0, start + 105 * dt - time.monotonic()))  # past the last row (99)
        stream.joints(final, at=start + 105 * dt)  # the sender holds: no watchdog
        wait_for_state(arm, lambda s: float(np.max(np.abs(s.q_cmd - final))) < 1e-3, timeout=5)
        session = stream.session
    states = session_states(recorder, session)
    assert_smooth(states)
    assert states[-1].raw["stream"]["dropped_targets"] == 0
    t = np.array([s.t for s in states]) - (start + truth)
    ddq = np.array([s.raw["ddq_cmd"] for s in states])
    jerk = np.abs(np.diff(ddq, axis=0)) / np.diff(t)[:, None] / ROBOT.max_jerk
    middle = t[1:]
    near = np.zeros(len(middle), dtype=bool)
    for k in range(3, 6):  # the switches once the start from rest has settled (~0.6 s)
        switch = k * 10 * dt - delay  # where the new chunk's first row is played
        near |= np.abs(middle - switch) <= 0.1
    peak = float(np.max(jerk[near]))
    print(f"chunk switches: peak jerk {peak:.2f} of the limit")
    # within the limit (the guard holds it; a naive switch of these chunks would ask 1e5
    # times it): the blend asks half, and the tracker may add to it while it catches up
    assert peak <= 1.0 + 1e-6


def test_a_sender_whose_clock_is_off_by_seconds_is_followed_through_the_offset(
        arm: Arm, recorder: Recorder, monkeypatch: pytest.MonkeyPatch) -> None:
    truth = daemon_offset(arm)
    plain, plain_error, _, _ = tracked_sine(arm, recorder, 30.0, 2.5, 0.05, truth)
    arm.home(timeout=20)
    shifted_time = ShiftedTime(5.0)
    monkeypatch.setattr(client_module, "time", shifted_time)  # stamps and clock_offset
    lag, error, states, notes = tracked_sine(arm, recorder, 30.0, 2.5, 0.05, truth,
                                             shifted_time.monotonic, shift=5.0)
    print(f"clock 5 s off: lag {1000 * lag:.1f} ms (unshifted {1000 * plain:.1f} ms), error "
          f"p50 {1000 * error:.2f} mrad (unshifted {1000 * plain_error:.2f})")
    assert abs(lag - plain) <= 0.015, notes
    assert lag <= 0.05 + 0.04 and error <= 0.015, notes
    assert_smooth(states)


@pytest.mark.parametrize("shift", [
    -5.0,
    5.0,
])
def test_targets_stamped_on_a_wrong_clock_are_refused_and_counted(
        arm: Arm, recorder: Recorder, monkeypatch: pytest.MonkeyPatch, shift: float) -> None:
    truth = daemon_offset(arm)
    shifted_time = ShiftedTime(shift)
    monkeypatch.setattr(client_module, "time", shifted_time)
    with arm.stream(timeout=0.5, follow="track", stamped=True) as stream:
        stream.offset = truth  # it takes its clock for the daemon's: stamps `shift` s off
        send_sine(stream, 30.0, 2.5, shifted_time.monotonic)  # 75 targets
        time.sleep(0.1)
        state = arm.state()
        session = stream.session
    states = session_states(recorder, session)
    assert_smooth(states)
    followed = state.raw["stream"]["received"]
    assert followed >= 60  # of 75 (a few may be lost to a loaded machine)
    assert state.raw["stream"]["dropped_targets"] >= followed - 1  # the first may be taken
    assert wait_for_event(recorder, session, "target_dropped")["dropped_targets"] >= 1
    q = np.array([s.q_cmd for s in states])
    assert float(np.max(np.abs(q - HOME))) <= 1e-3  # sine(0) is home: no motion at all


def test_a_tracked_stream_that_goes_silent_comes_to_rest_by_the_watchdog(
        arm: Arm, recorder: Recorder) -> None:
    with arm.stream(timeout=0.2, follow="track", delay=0.05, stamped=True) as stream:
        send_sine(stream, 30.0, 1.2)  # and then nothing, moving at 0.76 rad/s
        silent_at = time.monotonic()
        last = sine(1.2 - 1 / 30)
        state = wait_for_state(arm, lambda s: s.mode == "idle", timeout=3)
        rested_in = time.monotonic() - silent_at
        session = stream.session
    assert state.raw["stream"]["reason"].startswith("watchdog: no stream message for")
    ended = wait_for_event(recorder, session, "ended")
    assert ended["reason"].startswith("watchdog")
    assert np.all(state.dq_cmd == 0.0)
    print(f"watchdog: at rest {rested_in:.3f} s after the last target, "
          f"{1000 * float(np.max(np.abs(state.q_cmd - last))):.1f} mrad from it")
    assert rested_in <= 1.0
    # about a braking distance from the last target: stopping from 0.76 rad/s takes 86 mrad
    # at the limits of j1..j3 (time-optimal at 8 rad/s^2, 60 rad/s^3; measured 28-85 mrad)
    assert float(np.max(np.abs(state.q_cmd - last))) <= 0.15
    assert_smooth(session_states(recorder, session))


def test_a_stop_lands_within_ticks_and_ends_the_tracked_stream(
        arm: Arm, recorder: Recorder) -> None:
    truth = daemon_offset(arm)
    with arm.stream(timeout=0.5, follow="track", delay=0.05, stamped=True) as stream:
        send_sine(stream, 30.0, 1.0)
        before = arm.state().raw["stops"]
        sent = time.monotonic()
        arm.stop()
        for _ in stream.ticks(30.0):  # the sender goes on: its session is over
            if time.monotonic() - sent > 0.3:
                break
            stream.joints(sine(1.0))
        state = wait_for_state(arm, lambda s: s.mode == "idle", timeout=3)
        session = stream.session
    states = session_states(recorder, session)
    stopped = next(s for s in states if s.raw["stops"] > before)
    latency = stopped.t - (sent + truth)
    print(f"stop landed {1000 * latency:.1f} ms after it was sent")
    assert latency <= 0.05  # 2 ms ticks over loopback: 0.2-2 ms, 15 ms on a loaded machine
    assert stopped.mode in ("stopping", "idle")
    assert wait_for_event(recorder, session, "ended")["reason"] == "stop requested"
    assert state.raw["stream"]["ignored"] >= 5 and not state.raw["stream"]["active"]
    assert not [s for s in states if s.t > stopped.t and s.mode == "streaming"]
    assert_smooth(states)
