"""``armd bench stream``: its metrics on synthetic signals, and one end-to-end smoke run."""

from __future__ import annotations

import argparse
import math
import subprocess

import numpy as np
import pytest

from armd.bench import tracking_metrics as tm
from armd.bench.stream import (
    CHUNK_ARMD,
    Limits,
    RunResult,
    Sent,
    SineMotion,
    States,
    StreamBenchOptions,
    _analyse,
    _delay,
    _switch_verdicts,
    expected_delay,
    format_report,
)
from armd.loop.tracking import MAX_DELAY
from armd.robot import load_robot
from tests.conftest import REPO, armd_command

DT = 0.002  # the 500 Hz control grid [s]


def _sine(t: np.ndarray, frequency: float = 0.5) -> np.ndarray:
    """Two joints: 0.3 rad sines at ``frequency`` and 1.15 times it."""
    return 0.3 * np.sin(2 * np.pi * frequency * np.outer(t, [1.0, 1.15]))


def test_a_signal_delayed_by_37_ms_lags_37_ms() -> None:
    t = np.arange(0.0, 4.0, DT)
    lag = tm.lag_by_xcorr(_sine(t - 0.037), _sine(t), DT, max_lag=0.5)
    assert abs(lag - 0.037) <= 1e-3
    assert abs(tm.lag_by_xcorr(_sine(t + 0.011), _sine(t), DT, 0.5) + 0.011) <= 1e-3  # a lead
    assert math.isnan(tm.lag_by_xcorr(_sine(t[:100]), _sine(t[:100]), DT, 0.5))  # too short


def test_passing_a_10_hz_stream_through_lags_half_its_period() -> None:
    sent = np.arange(0.0, 4.0, 0.1)
    grid = np.arange(0.0, 4.0, DT)
    held = tm.hold(sent, _sine(sent), grid)
    assert abs(tm.lag_by_xcorr(held, _sine(grid), DT, 0.5) - 0.05) <= 2e-3
    second = (grid >= 0.1 + 1e-9) & (grid < 0.2 - 1e-9)
    np.testing.assert_array_equal(held[second], np.tile(_sine(sent)[1], (second.sum(), 1)))
    errors = tm.tracking_error(held, _sine(grid))
    assert errors.max() <= 0.3 * 2 * np.pi * 0.575 * 0.1 + 1e-9  # at most one step of the sine


def test_errors_and_peaks_on_known_signals() -> None:
    stats = tm.error_stats(np.array([0.001, 0.002, 0.003]), np.array([0.1, 0.2, 0.3]))
    assert stats.p50 == 0.002 and stats.raw_p50 == 0.2 and stats.p99 <= 0.003
    t = np.arange(0.0, 1.0, DT)
    q = np.column_stack([t**3, -(t**3)])  # jerk 6, acceleration 6 t, velocity 3 t²
    limits = (np.array([3.0, 6.0]), np.array([6.0, 6.0]), np.array([6.0, 3.0]))
    peaks = tm.position_peaks(q, DT, limits)
    assert abs(peaks.jerk - 2.0) < 1e-6  # the second joint's 6 / 3
    assert abs(peaks.acceleration - 1.0) < 1e-2 and abs(peaks.velocity - 1.0) < 1e-2
    assert peaks.worst == peaks.jerk


def test_lerobot_aggregation_of_two_identical_overlapping_chunks_equals_the_chunk() -> None:
    actions = _sine(np.arange(60) / 30.0)
    first = tm.Chunk(start=0, arrival=9, actions=actions[:50])
    second = tm.Chunk(start=10, arrival=19, actions=actions[10:60])
    queue = tm.aggregate({}, first, latest=8, new_weight=tm.LEROBOT_NEW_WEIGHT)
    assert sorted(queue) == list(range(9, 50))  # steps already executed are dropped
    queue = {s: a for s, a in queue.items() if s > 18}
    merged = tm.aggregate(queue, second, latest=18, new_weight=tm.LEROBOT_NEW_WEIGHT)
    assert sorted(merged) == list(range(19, 60))
    np.testing.assert_allclose(np.array([merged[s] for s in range(19, 60)]), actions[19:60])
    played = tm.play_chunks([first, second], 60, tm.LEROBOT_NEW_WEIGHT, actions[0])
    np.testing.assert_allclose(played.actions[9:], actions[9:])
    np.testing.assert_allclose(played.actions[:9], np.tile(actions[0], (9, 1)))  # held
    assert played.first == 9 and played.switches.tolist() == [19]


def test_the_weighted_average_softens_a_switch_the_naive_one_takes_whole() -> None:
    old = tm.Chunk(0, 0, np.zeros((20, 1)))
    new = tm.Chunk(5, 5, np.ones((20, 1)))
    naive = tm.play_chunks([old, new], 20, tm.NAIVE_NEW_WEIGHT, np.zeros(1))
    lerobot = tm.play_chunks([old, new], 20, tm.LEROBOT_NEW_WEIGHT, np.zeros(1))
    assert naive.actions[5, 0] == 1.0 and abs(lerobot.actions[5, 0] - 0.7) < 1e-12
    assert lerobot.actions[19, 0] == 0.7  # the old chunk's last step: still averaged
    grid = np.arange(0.0, 20 / 30, DT)
    held = [tm.hold(np.arange(20) / 30, p.actions, grid) for p in (naive, lerobot)]
    jerk = [tm.peak_jerk_near(q, grid, np.array([5 / 30]), np.array([1.0]), 2 * DT) for q in held]
    assert abs(jerk[1] / jerk[0] - 0.7) < 1e-9


def test_peak_near_counts_only_the_samples_near_an_event() -> None:
    times = np.arange(0.0, 1.0, 0.01)
    ratios = np.zeros((len(times), 2))
    ratios[50, 1], ratios[10, 0] = -0.8, 3.0  # a big one far from the event
    assert tm.peak_near(ratios, times, np.array([0.52]), 0.025) == 0.8
    assert math.isnan(tm.peak_near(ratios, times, np.array([5.0]), 0.025))
    assert math.isnan(tm.peak_near(ratios, times, np.zeros(0), 0.025))


def test_delay_auto_sends_none_and_expects_two_input_periods() -> None:
    assert _delay("auto") is None and _delay("AUTO") is None
    assert _delay("0.02") == 0.02 and _delay("0") == 0.0
    for bad in ("-0.01", "0.6"):  # a stream may ask for 0..0.5 s
        with pytest.raises(argparse.ArgumentTypeError):
            _delay(bad)
    assert expected_delay(None, 30.0) == pytest.approx(min(2 / 30, MAX_DELAY))
    assert expected_delay(None, 1.0) == MAX_DELAY  # capped
    assert expected_delay(0.05, 30.0) == 0.05


def test_the_chunk_goal_line_compares_armd_with_the_baselines() -> None:
    rows = [RunResult("chunk-sw", 30.0, daemon=False, switch_jerk=9e4),
            RunResult("chunk-avg", 30.0, daemon=False, switch_jerk=1e5),
            RunResult(CHUNK_ARMD, 30.0, switch_jerk=0.49)]
    assert _switch_verdicts(rows) == [
        "PASS  30 Hz chunk switches: chunk-armd jerk / limit 0.49 <= 1 where chunk-sw (9e+04) "
        "and chunk-avg (1e+05) exceed it"]
    over = [*rows[:2], RunResult(CHUNK_ARMD, 30.0, switch_jerk=1.5)]
    assert _switch_verdicts(over)[0].startswith("FAIL  30 Hz chunk switches: chunk-armd")
    refused = [*rows[:2], RunResult(CHUNK_ARMD, 30.0, supported=False)]
    assert _switch_verdicts(refused)[0].startswith("n/a   30 Hz chunk switches: chunk-armd not "
                                                   "supported by this daemon (goal: no jerk")
    assert _switch_verdicts([RunResult("rest", 30.0)]) == []


def test_a_refused_mode_is_reported_as_not_supported() -> None:
    robot = load_robot("desk6")
    limits = Limits(robot.lower, robot.upper, robot.max_velocity, robot.max_acceleration,
                    robot.max_jerk)
    motion = SineMotion(robot.home, limits, 0.3, 0.5)
    q = np.tile(robot.home, (3, 1))
    sent = Sent(0.0, np.array([0.0, 0.1, 0.2]), np.zeros(3), np.arange(1, 4), q, rejected=3)
    states = States(np.zeros(2), np.array([0.0, 0.002]), np.array([-1, -1]), q[:2], 0 * q[:2],
                    0 * q[:2], -1)
    result = _analyse("track", 30.0, sent, states, motion, limits, 500.0)
    assert not result.supported
    report = format_report([result, RunResult("passthru", 30.0, daemon=False)],
                           StreamBenchOptions())
    assert "track          30  not supported by this daemon (3 of 3 messages refused)" in report
    assert "n/a   30 Hz track: not supported by this daemon" in report


def _table(stdout: str, column: str) -> list[list[str]]:
    """Rows of the table whose header names ``column``, split on blanks."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("run") and column in line)
    rows = []
    for line in lines[start + 3:]:  # header, units, rule
        if not line.strip():
            break
        rows.append(line.split())
    return rows


def test_bench_stream_prints_its_tables() -> None:
    result = subprocess.run(
        armd_command("bench", "stream", "--rates", "30", "--duration", "3", "--delay", "auto"),
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "python " in out and " cpus, load " in out, out  # the machine line
    assert "(delay auto: none sent, the daemon's two input periods)" in out, out
    latency = _table(out, "planned p50")
    daemon = ["rest", "goals", CHUNK_ARMD]
    assert [(r[0], r[1], len(r)) for r in latency] == [(n, "30", 16) for n in daemon], out
    for row in latency:
        sent, matched = int(row[2]), int(row[3])
        if row[0] == CHUNK_ARMD:  # one chunk every 10 steps of 30 Hz, from step 9 on
            assert sent == 9 and 1 <= matched <= sent, out
            assert int(row[14]) == 0, out  # no row of a chunk came too late to be followed
        else:  # every target is seen followed (a VM pause may batch the last goal and the stop)
            assert 60 <= sent <= 91 and sent - 1 <= matched <= sent, out
        planned = [float(x) for x in row[4:8]]  # p50 p90 p99 max [ms]
        assert all(math.isfinite(x) for x in planned) and planned == sorted(planned), out
    motion = _table(out, "jerk/lim")
    names = ["rest", "goals", "passthru", "chunk-sw", "chunk-avg", CHUNK_ARMD]
    assert [(r[0], r[1], len(r)) for r in motion] == [(n, "30", 13) for n in names], out
    for row in motion:
        delay, lag, p50, raw_p50 = row[3], float(row[4]), float(row[5]), float(row[7])
        velocity, acceleration, jerk = (float(x) for x in row[9:12])
        assert -100 < lag < 400 and p50 >= 0 and math.isfinite(raw_p50), out
        if row[0] != CHUNK_ARMD:  # the tracker's quality is not this test's
            assert p50 <= raw_p50 + 1e-6, out  # removing the lag helps
        # the delay in use: two 30 Hz periods, expected (state does not report it), or reported
        if row[0] == CHUNK_ARMD:
            assert delay == "66.7*" or float(delay) > 0, out
        else:
            assert delay == "-", out
        if row[0] in daemon:  # the loop keeps every limit: behaviour, not timing
            assert 0 < jerk <= 1.0 + 1e-3, out
            assert 0 < acceleration <= 1.0 + 1e-6 and 0 < velocity <= 1.0 + 1e-6, out
        else:  # held raw goals step: far beyond the limits
            assert jerk > 10, out
        if row[0].startswith("chunk"):
            switch = float(row[12])
            assert switch <= 1.0 + 1e-3 if row[0] == CHUNK_ARMD else switch > 10, out
        else:
            assert row[12] == "-", out
    passthru = next(r for r in motion if r[0] == "passthru")
    assert 10 < float(passthru[4]) < 30, out  # half a 30 Hz period, and the send jitter
    assert "delay *: expected, not reported by state" in out or "*" not in motion[-1][3], out
    assert "the sine itself needs at most: jerk/limit" in out, out
    assert "goals/rest at 30 Hz, medians: planned latency" in out, out
    assert "30 Hz rest: planned latency p50" in out, out  # its PASS or FAIL line
    for name in names:
        assert f"30 Hz {name}: lag " in out, out  # the goals line of every row
    assert "30 Hz chunk-avg: lag" in out and "jerk / limit at chunk switches" in out, out
    assert "PASS  30 Hz chunk switches: chunk-armd jerk / limit " in out, out  # the chunk goal


def test_the_sine_starts_at_home_and_stays_within_the_limits() -> None:
    robot = load_robot("desk6")
    limits = Limits(robot.lower, robot.upper, robot.max_velocity, robot.max_acceleration,
                    robot.max_jerk)
    motion = SineMotion(robot.home, limits, amplitude=1.0, frequency=0.5)
    np.testing.assert_allclose(motion(0.0), np.clip(robot.home, robot.lower + 0.05,
                                                    robot.upper - 0.05))
    q = np.array([motion(t) for t in np.linspace(0, 4, 401)])
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    assert np.ptp(q, axis=0).min() > 0.5  # every joint moves
    np.testing.assert_allclose(motion.at(np.array([-1.0, 0.7])), [motion(0.0), motion(0.7)])
    np.testing.assert_allclose(motion.predict(0.4, np.array([0.4, 0.9]), 0.0),
                               motion.at(np.array([0.4, 0.9])))
