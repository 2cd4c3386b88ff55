"""Goals planned beside the loop: ordering with stops, time-outs, a dying worker, big batches."""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from armd.client import Arm
from armd.errors import ArmdTimeout, RequestError
from armd.kinematics import Kinematics
from armd.kinematics.service import KinematicsService, plan_line
from armd.robot import load_robot
from tests.conftest import Daemon

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)
#: 10 cm straight down at 3 % of the Cartesian limits: about a second of planning.
SLOW_LINE: dict[str, Any] = {"type": "linear", "p": [0.0, 0.0, -0.1], "relative": True,
                             "speed": 0.03}


def in_background(call: Any, *args: Any) -> Future[Any]:
    """Run ``call(*args)`` on a thread; its result or exception lands in the future."""
    future: Future[Any] = Future()

    def run() -> None:
        try:
            future.set_result(call(*args))
        except BaseException as exc:
            future.set_exception(exc)

    threading.Thread(target=run, daemon=True).start()
    return future


def test_a_stop_cancels_a_goal_still_being_planned(arm: Arm) -> None:
    pending = in_background(arm.send_goal, SLOW_LINE, False)
    time.sleep(0.3)  # the worker is planning the line
    arm.stop()
    with pytest.raises(RequestError) as refused:
        pending.result(timeout=10)
    assert refused.value.code == "canceled"
    assert "was not started" in refused.value.message
    time.sleep(0.2)
    assert arm.state().mode == "idle"  # and it never moved


def test_a_newer_goal_wins_over_an_older_one_still_being_planned(arm: Arm) -> None:
    pending = in_background(arm.send_goal, SLOW_LINE, False)
    time.sleep(0.3)
    newer = arm.hold()  # arrives later, reaches the loop first
    with pytest.raises(RequestError) as refused:
        pending.result(timeout=10)
    assert refused.value.code == "canceled"
    assert arm.state().goal["id"] == newer.id


def test_a_plan_no_longer_wanted_is_abandoned_in_the_worker_which_then_plans_the_next() -> None:
    service = KinematicsService("desk6")
    line = (tuple(ROBOT.home), (0.0, 0.0, -0.1), None, "position", True, "base", 0.03,
            float(ROBOT.rate))
    asked: list[float] = []

    def unwanted() -> bool:  # the goal's caller was answered (canceled, or past plan_timeout)
        asked.append(time.monotonic())
        return True

    try:
        service.warm_up().result(timeout=60)
        plan = service.run(plan_line, *line, check=unwanted)
        assert "abandoned" in plan["error"], plan  # it stopped at a sample, not at the end
        assert len(asked) == 1  # told once; the worker's next sample ended it
        again = service.run(plan_line, *line)  # the next call is wanted: planned whole
        assert "error" not in again and len(again["q"]) > 100
    finally:
        service.close()


def test_a_goal_planned_for_longer_than_its_plan_timeout_is_not_started(arm: Arm) -> None:
    with pytest.raises(RequestError) as refused:
        arm.send_goal({**SLOW_LINE, "plan_timeout": 0.1}, wait=False)
    assert refused.value.code == "unavailable"
    assert "plan_timeout" in refused.value.message
    assert arm.state().mode == "idle"


def test_a_pose_goal_is_served_while_a_long_ik_batch_runs(arm: Arm) -> None:
    batch = in_background(arm.ik_batch, [{"p": [2.0, 0.0, 0.3]}] * 400, 60)  # ~3 s of restarts
    time.sleep(0.3)
    target = KIN.fk(np.array(ROBOT.home) + 0.2)
    arm.move_pose(target.p, target.quat_xyzw, wait=False)  # answered between the batch's slices
    assert not batch.done()
    assert len(batch.result(timeout=60)) == 400


def test_big_batches_are_validated_and_encoded_off_the_loop(arm: Arm) -> None:
    rng = np.random.default_rng(8)
    qs = rng.uniform(ROBOT.lower, ROBOT.upper, size=(10_000, ROBOT.dof))
    before = arm.state()
    poses = arm.fk(qs, timeout=60)["poses"]
    after = arm.state()
    assert len(poses) == 10_000
    np.testing.assert_allclose(poses[-1]["p"], KIN.fk(qs[-1]).p, atol=1e-12)
    ticks = after.loop["ticks"] - before.loop["ticks"]
    missed = after.loop["missed"] - before.loop["missed"]
    assert missed <= 0.05 * ticks + 10  # accounting with a wide margin for a noisy host


def worker_pids(daemon: Daemon) -> list[int]:
    """The daemon's kinematics worker processes (spawned ``multiprocessing`` children)."""
    pids = []
    for task in Path(f"/proc/{daemon.process.pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            command = Path(f"/proc/{child}/cmdline").read_bytes()
            if b"spawn_main" in command:
                pids.append(int(child))
    return pids


def test_a_killed_worker_is_replaced(sim_daemon: Daemon, arm: Arm) -> None:
    [worker] = worker_pids(sim_daemon)
    os.kill(worker, signal.SIGKILL)
    answers: list[str] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            arm.fk(ROBOT.home)
            answers.append("ok")
            break
        except RequestError as exc:
            assert exc.code == "unavailable" and "worker died" in exc.message
            answers.append(exc.code)
        time.sleep(0.2)
    assert answers[-1] == "ok"
    assert len(answers) <= 2  # at most the query in flight when it died is lost
    [replacement] = worker_pids(sim_daemon)
    assert replacement != worker
    assert sim_daemon.process.poll() is None
    arm.home(timeout=20)  # goals work as before


def test_a_client_that_stops_waiting_gets_a_timeout_not_a_bare_error(arm: Arm) -> None:
    """zenoh answers "Timeout" when the daemon still plans at the query's deadline."""
    patient = arm.timeout
    arm.timeout = 0.3  # shorter than planning the line takes
    try:
        with pytest.raises(ArmdTimeout, match=r"did not answer on armd/desk6/goal within 0\.3 s"):
            arm.send_goal({**SLOW_LINE, "plan_timeout": 30.0}, wait=False)
    finally:
        arm.timeout = patient
        arm.stop()
