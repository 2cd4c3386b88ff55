"""``armd bench stream`` runs end to end (a smoke run: timing is not judged here)."""

from __future__ import annotations

import math
import subprocess

import numpy as np

from armd.bench.stream import Limits, SineMotion
from armd.robot import load_robot
from tests.conftest import REPO, armd_command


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
        armd_command("bench", "stream", "--rates", "30", "--duration", "2"),
        cwd=REPO, capture_output=True, text=True, timeout=180,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "python " in out and " cpus, load " in out  # the machine line
    latency = _table(out, "planned p50")
    assert [(r[0], r[1], len(r)) for r in latency] == [("stream", "30", 12), ("goals", "30", 12)]
    for row in latency:
        sent, matched = int(row[2]), int(row[3])
        # every target is seen followed in state (a VM pause may batch the last goal with the stop)
        assert 30 <= sent <= 61 and sent - 1 <= matched <= sent
        planned = [float(x) for x in row[4:8]]  # p50 p90 p99 max [ms]
        assert all(math.isfinite(x) for x in planned) and planned == sorted(planned)
    motion = _table(out, "jerk/lim")
    assert [(r[0], r[1], len(r)) for r in motion] == [("stream", "30", 12), ("goals", "30", 12)]
    for row in motion:
        jerk, acceleration, velocity = float(row[3]), float(row[5]), float(row[6])
        assert 0 < jerk <= 1.0 + 1e-3  # the loop keeps every limit: behaviour, not timing
        assert 0 < acceleration <= 1.0 + 1e-6 and 0 < velocity <= 1.0 + 1e-6
    assert "the sine itself needs at most: jerk/limit" in out
    assert "goals/stream at 30 Hz, medians: planned latency" in out
    assert "30 Hz stream: planned latency p50" in out  # its PASS or MISS line
    assert "30 Hz stream: peak jerk/limit" in out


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
