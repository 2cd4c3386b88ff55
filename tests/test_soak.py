"""A one-minute soak: clients connect and leave while the daemon runs at 500 Hz.

``armd bench soak --duration 600`` is the long run; this is the same bench,
bounded for CI, and judged: memory flat, every tick accounted for, no
``internal`` error, and the daemon still exits cleanly.
"""

from __future__ import annotations

import io
import subprocess

import pytest

from armd.bench.soak import SoakOptions, run_soak
from tests.conftest import REPO, armd_command

DURATION = 60.0  # [s]


@pytest.mark.timeout(240)
def test_a_minute_of_clients_coming_and_going(capsys: pytest.CaptureFixture[str]) -> None:
    out = io.StringIO()
    result = run_soak(SoakOptions(duration=DURATION, warmup=10.0, interval=1.0, window=10.0),
                      out=out)
    with capsys.disabled():
        print(out.getvalue())
    assert result.exit_code == 0
    assert result.clients >= 10 and result.requests >= 100
    assert result.internal == 0, result.errors
    assert result.errors["timeout"] == 0, result.errors
    assert sum(result.errors.values()) <= 0.01 * result.requests, result.errors
    # memory: the last third's median within +10 MB of the first third's, after warm-up
    assert result.rss_growth_mb() <= 10.0, [p.rss_kb for p in result.probes]
    assert result.rss_growth_mb(worker=True) <= 10.0, [p.worker_rss_kb for p in result.probes]
    # accounting: ticks + missed add up to the grid time elapsed
    assert abs(result.ticks_lost()) <= 1, [p.lag for p in result.probes]
    first, last = result.probes[0], result.probes[-1]
    grid = last.ticks + last.missed - first.ticks - first.missed
    assert grid == pytest.approx((last.elapsed - first.elapsed) * result.rate, rel=0.05)
    assert last.ticks - first.ticks >= 0.8 * grid  # most of them run, not missed


def test_bench_soak_is_registered() -> None:
    result = subprocess.run(armd_command("bench", "soak", "--help"), cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "--duration" in result.stdout and "RSS" in result.stdout
