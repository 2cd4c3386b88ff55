"""``armd bench abuse`` runs end to end (a smoke run: timing is not judged here)."""

from __future__ import annotations

import subprocess

from tests.conftest import REPO, armd_command


def test_bench_abuse_prints_its_table() -> None:
    result = subprocess.run(
        armd_command("bench", "abuse", "--duration", "1", "--floods", "none", "big-stream"),
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert any(" cpus, load " in line for line in lines)  # the machine line
    assert any(line.startswith("daemon code: ") for line in lines)
    start = next(i for i, line in enumerate(lines)
                 if line.startswith("flood") and "ticks held" in line)
    rows = [line.split() for line in lines[start + 3:start + 5]]  # header, units, rule
    assert [(row[0], len(row)) for row in rows] == [("none", 13), ("big-stream", 13)]
    assert all(int(row[4]) >= 1 for row in rows)  # at least one stop per flood
    assert "big-stream: flood sent" in result.stdout
