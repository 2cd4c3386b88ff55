"""``armd bench loop`` runs end to end (a smoke run: numbers are not judged here)."""

from __future__ import annotations

import subprocess

from tests.conftest import REPO, armd_command


def test_bench_loop_prints_its_table() -> None:
    result = subprocess.run(
        armd_command("bench", "loop", "--duration", "0.5", "--rates", "500", "--spin-us", "100"),
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in result.stdout.splitlines()]
    table = [r for r in rows if len(r) > 10 and r[0] in ("armd", "naive") and r[2].isdigit()]
    runs = [(r[0], r[1], r[2]) for r in table]
    assert runs == [("armd", "timerfd", "500"), ("armd", "timerfd+spin", "500"),
                    ("naive", "sleep", "500")]
    for row in table:
        received, published = map(int, row[-1].split("/"))
        assert published > 0 and received > 0  # states really crossed zenoh
    assert "median lateness naive/armd at 500 Hz" in result.stdout
