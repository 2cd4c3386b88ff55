"""docs/security.md's "Running" section, run as written in a temporary folder: the shell
steps make the dictionary and the configs, the daemon starts on them, the Python snippet
drives the arm (only the port differs from the doc's: a free one instead of 7447)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from armd.client import Arm
from armd.errors import NotConnected
from tests.conftest import REPO, armd_command, free_port

START_TIMEOUT = 40.0  # a daemon's start on a busy 2-core VM [s]


def running_section() -> tuple[list[str], str]:
    """The section's shell lines (continuations joined) and its Python snippet."""
    text = (REPO / "docs" / "security.md").read_text()
    section = text.split("## Running", 1)[1].split("\n## ", 1)[0]
    shell = re.search(r"```sh\n(.*?)```", section, re.S)
    python = re.search(r"```python\n(.*?)```", section, re.S)
    assert shell and python, section
    return shell.group(1).replace("\\\n", " ").splitlines(), python.group(1)


def wait_for_daemon(process: subprocess.Popen[str], config: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        if process.poll() is not None:
            raise AssertionError(f"armd exited early: {process.communicate()[1]}")
        try:
            Arm("desk6", zenoh_config=config, timeout=1.0).close()
            return
        except NotConnected:
            assert time.monotonic() < deadline, "the daemon never let the client in"
        time.sleep(0.1)


def test_the_running_steps_work_as_written(tmp_path: Path) -> None:
    shutil.copytree(REPO / "docs" / "zenoh", tmp_path / "docs" / "zenoh")  # a checkout's
    lines, snippet = running_section()
    *setup, start = lines
    subprocess.run(["bash", "-euc", "\n".join(setup)], cwd=tmp_path, check=True, timeout=30)
    secrets = tmp_path / "zenoh-secrets"
    assert (secrets / "zenoh-users.txt").stat().st_mode & 0o077 == 0
    port = free_port()
    for config in secrets.glob("*.json5"):
        config.write_text(config.read_text().replace(":7447", f":{port}"))
    args = start.split()
    assert args[0] == "armd", start
    daemon = subprocess.Popen(armd_command(*args[1:]), cwd=tmp_path, text=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        wait_for_daemon(daemon, secrets / "client.json5")
        done = subprocess.run([sys.executable, "-c", snippet], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
    finally:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.communicate()
