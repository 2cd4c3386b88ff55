"""The shipped examples run as users run them: as subprocesses against a daemon."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO, Daemon


def test_example_moves_the_arm_and_prints_state(sim_daemon: Daemon) -> None:
    result = subprocess.run(
        [sys.executable, "clients/example.py", "--connect", sim_daemon.endpoint],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("connected to desk6: desk6 on sim at 500 Hz")
    assert [line.split()[0] for line in lines[1:]] == ["start", "reached", "on", "home"]
    assert "mode=moving" in lines[3]
