"""An arm that cannot hold itself is a fault naming the joint, not a quiet ``idle``."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from armd.robot import REPO_ROBOTS
from tests.conftest import start_daemon, wait_for_state


def test_servos_too_weak_for_the_arm_fault_at_rest_naming_the_joint(tmp_path: Path) -> None:
    robot = tmp_path / "weak101"
    shutil.copytree(REPO_ROBOTS / "so101", robot)
    toml = robot / "robot.toml"
    toml.write_text(toml.read_text().replace("torque = 2.9 ", "torque = 0.02 ", 1)
                    .replace('name = "so101"', 'name = "weak101"', 1))
    # started reaching forward, where gravity has leverage (the folded-up home is so near
    # balance that, on a loaded machine, a weak arm may settle there within the tolerance)
    daemon = start_daemon("--robot", str(toml), "--backend", "sim", "--initial-q", "0", "-0.3",
                          "0.3", "0", "0", "0", name="weak101")
    try:
        with daemon.arm() as arm:
            started = time.monotonic()
            state = wait_for_state(arm, lambda s: s.mode == "fault", timeout=10)
            assert time.monotonic() - started < 5  # the gravity pull shows within a second
            (fault,) = state.raw["faults"]
            assert "holding failed" in fault and "at rest" in fault, fault
            assert any(name in fault for name in ("shoulder_lift", "elbow_flex", "wrist_flex"))
    finally:
        daemon.stop()
