"""``armd --viewer`` on a virtual display: the window opens, the arm moves, exit is clean.

Needs Xvfb (``.ci/run`` installs it); skipped where it is missing.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator

import pytest

from tests.conftest import REPO, armd_command, free_port

pytestmark = pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed")


@pytest.fixture
def display() -> Iterator[str]:
    number = 90 + os.getpid() % 100
    xvfb = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "1024x768x24", "-nolisten",
                             "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    assert xvfb.poll() is None, "Xvfb did not start"
    yield f":{number}"
    xvfb.terminate()
    xvfb.wait(10)


def test_viewer_opens_follows_the_arm_and_closes_cleanly(display: str) -> None:
    from armd.client import Arm

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = subprocess.Popen(
        armd_command("--viewer", "--listen", endpoint), cwd=REPO, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "DISPLAY": display},
    )
    try:
        with Arm("desk6", endpoint, timeout=20) as arm:
            assert arm.move_joints([0.8, 0.9, -1.0, 1.2, 0.6, 0.4]).status == "succeeded"
    finally:
        daemon.send_signal(signal.SIGINT)
        _, err = daemon.communicate(timeout=20)
    assert daemon.returncode == 0, err
    assert "X Error" not in err
