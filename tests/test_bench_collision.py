"""``armd bench collision`` runs end to end and reports each robot (numbers are not judged)."""

from __future__ import annotations

import re
import subprocess

from tests.conftest import REPO, armd_command


def test_bench_collision_prints_a_query_and_a_goal_check_per_robot() -> None:
    result = subprocess.run(
        armd_command("bench", "collision", "--queries", "200", "--goals", "3"),
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    for robot in ("desk6", "so101"):
        block = result.stdout.split(f"{robot}:", 1)[1]
        checked, every = map(int, re.search(r"(\d+) body pairs checked of (\d+)", block).groups())
        assert 0 < checked < every  # some pairs left out, most checked
        assert re.search(r"per-tick query\s+p50\s+[\d.]+ µs", block)
        assert re.search(r"every/checked p50 [\d.]+", block)
        queries = int(re.search(r"\((\d+) queries each", block).group(1))
        assert queries > 100  # a 2 s goal is checked at many places, not only its rows
