"""Control arbitration and the policies for a vanished client and for shutdown."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from armd.bus.emulator import VirtualBus
from armd.client import Arm
from armd.errors import RequestError
from armd.robot import load_robot
from tests.conftest import REPO, Daemon, start_daemon, wait_for_state

DESK6 = load_robot("desk6")
HOME = np.array(DESK6.home)
AWAY = HOME + np.array([0.3, -0.2, 0.2, 0.3, -0.3, 0.4])


def robot_with(tmp: Path, name: str, policies: str) -> Path:
    """A copy of robots/<name> with a [policies] table added; returns its robot.toml.

    Its bus allows 20 ms per reply: the emulator shares this test process's
    interpreter with the client, and a loaded VM delays it by several ms.
    """
    folder = tmp / name
    shutil.copytree(REPO / "robots" / name, folder)
    toml = folder / "robot.toml"
    text = toml.read_text().replace("\nbaud = 1000000\n", "\nbaud = 1000000\nlatency = 0.02\n")
    toml.write_text(text + "\n[policies]\n" + policies + "\n")
    return toml


def test_a_lease_refuses_others_unless_they_rank_higher_and_a_stop_always_wins(
        sim_daemon: Daemon) -> None:
    owner = Arm("desk6", sim_daemon.endpoint, client_id="teleop-1")
    other = Arm("desk6", sim_daemon.endpoint, client_id="script-2")
    boss = Arm("desk6", sim_daemon.endpoint, client_id="supervisor", priority=10)
    try:
        lease = owner.take_control(name="teleop on bench")["lease"]
        assert (lease["owner"], lease["priority"]) == ("teleop-1", 0)
        assert other.control() == lease and other.state().raw["control"]["owner"] == "teleop-1"
        with pytest.raises(RequestError, match="controlled by 'teleop-1' \\(teleop on bench\\)") \
                as refused:
            other.move_joints(AWAY)
        assert refused.value.code == "unavailable"
        with pytest.raises(RequestError, match="controlled by 'teleop-1'"):
            other.take_control()  # same priority: no takeover
        with other.stream(stop_on_exit=False) as stream:  # refused streams: the arm stays put
            for k in stream.ticks(50.0):
                stream.joints(AWAY)
                if k == 10:
                    break
        assert other.state().mode == "idle"
        goal = owner.move_joints(AWAY, speed=0.3, wait=False)
        time.sleep(0.2)
        other.stop()  # anyone's stop is obeyed
        with pytest.raises(Exception, match="canceled"):
            goal.wait(timeout=10)
        assert boss.move_joints(HOME, timeout=20).status == "succeeded"  # a higher priority
        owner.release_control()
        assert other.control() is None
        assert other.move_joints(HOME, timeout=20).status == "succeeded"  # open again
    finally:
        for arm in (owner, other, boss):
            arm.close()


def test_the_lease_ends_when_its_owner_dies_and_the_loss_policy_runs(
        tmp_path: Path) -> None:
    toml = robot_with(tmp_path, "desk6", 'on_client_loss = "park"\npark = [0.0, 1.0, -1.3, '
                      '1.8708, 1.5708, 0.0]\npark_speed = 0.5')
    daemon = start_daemon("--robot", str(toml))
    script = (
        "import time\n"
        "from armd.client import Arm\n"
        f"arm = Arm({daemon.name!r}, {daemon.endpoint!r}, client_id='doomed')\n"
        "arm.take_control(name='a script that will crash')\n"
        f"arm.move_joints({AWAY.tolist()!r}, speed=0.3, wait=False)\n"
        "print('controlling', flush=True)\n"
        "time.sleep(60)\n"
    )
    try:
        with daemon.arm() as watcher:
            events: list[dict[str, Any]] = []
            watcher.on_event(events.append)
            client = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, text=True,
                                      stdout=subprocess.PIPE)
            assert client.stdout is not None and client.stdout.readline().strip() == "controlling"
            assert watcher.control()["owner"] == "doomed"  # type: ignore[index]
            time.sleep(0.3)
            client.kill()  # its liveliness token goes with it
            client.wait()
            state = wait_for_state(watcher, lambda s: s.raw["control"] is None, timeout=15)
            lost = [e for e in events if e["kind"] == "control" and e["status"] == "lost"]
            assert lost and lost[0]["owner"] == "doomed" and lost[0]["policy"] == "park"
            park = np.array([0.0, 1.0, -1.3, 1.8708, 1.5708, 0.0])
            state = wait_for_state(watcher, lambda s: s.mode == "idle"
                             and np.allclose(s.q_cmd, park, atol=1e-6), timeout=20)
            assert state.goal is not None and state.goal["status"] == "succeeded"
    finally:
        assert daemon.stop()[0] == 0


@pytest.fixture
def emulated_so101(tmp_path: Path) -> Iterator[tuple[VirtualBus, Path]]:
    bus = VirtualBus(list(load_robot("so101").bus.ids),  # type: ignore[union-attr]
                     initial_ticks=dict.fromkeys(range(1, 7), 2048), link=tmp_path / "tty")
    bus.start()
    toml = robot_with(tmp_path, "so101", 'on_shutdown = "park"\npark = [0.0, -1.2, 1.2, 0.8, '
                      '0.0, 0.0]\ntorque_off_when_parked = true')
    yield bus, toml
    bus.stop()


def test_on_sigterm_the_arm_parks_and_only_then_the_torque_goes_off(
        emulated_so101: tuple[VirtualBus, Path]) -> None:
    bus, toml = emulated_so101
    daemon = start_daemon("--robot", str(toml), "--backend", "serial", "--port", bus.port,
                          "--calibration", "nominal", name="so101")
    try:
        with daemon.arm() as arm:
            arm.move_joints([0.3, 0.2, -0.2, 0.1, 0.4, 0.2], speed=0.8, timeout=20)
        assert all(bus.read_register(i, "torque_enable") == 1 for i in range(1, 7))
    except BaseException:
        daemon.stop(signal.SIGKILL)  # not left holding the arm's name for the next tests
        raise
    code, err = daemon.stop(timeout=40)
    assert code == 0, err
    park = np.array([0.0, -1.2, 1.2, 0.8, 0.0, 0.0])
    ticks = np.array([bus.position(i) for i in range(1, 7)])
    np.testing.assert_allclose((ticks - 2048) * 2 * np.pi / 4096, park, atol=0.02, err_msg=err)
    assert all(bus.read_register(i, "torque_enable") == 0 for i in range(1, 7))  # then off
    assert "parked; torque off" in err, err


def test_after_a_fault_the_arm_parks_once_the_backend_works_again() -> None:
    import asyncio
    import dataclasses

    from armd.backends.mock import MockBackend
    from armd.errors import BackendError
    from armd.kinematics import Kinematics
    from armd.loop import ControlLoop, JointGoal, LoopConfig, Mode
    from armd.robot import Policies
    from tests.test_loop import Sink

    park = (0.0, 1.0, -1.3, 1.8708, 1.5708, 0.0)
    robot = dataclasses.replace(DESK6, policies=Policies(on_fault="park", park=park))
    sink, backend = Sink(), MockBackend(robot.home)
    loop = ControlLoop(robot, backend, Kinematics(robot), LoopConfig(rate=500.0), sink)

    async def main() -> None:
        runner = asyncio.create_task(loop.run())
        await loop.started.wait()
        loop.submit(JointGoal(tuple(AWAY), speed=0.5))
        await asyncio.sleep(0.3)
        backend.fail_reads = BackendError("bus unplugged")
        while loop.mode is not Mode.FAULT:
            await asyncio.sleep(0.01)
        held = loop.commanded_q
        await asyncio.sleep(0.3)
        assert loop.commanded_q == held  # nothing moves during the fault
        backend.fail_reads = None
        for _ in range(1000):
            if loop.mode is Mode.IDLE and np.allclose(loop.commanded_q, park, atol=1e-9):
                break
            await asyncio.sleep(0.01)
        loop.request_shutdown()
        await asyncio.wait_for(runner, 10)

    asyncio.run(main())
    np.testing.assert_allclose(loop.commanded_q, park, atol=1e-9)
    parks = [e for e in sink.events if e["kind"] == "goal" and e["type"] == "park"]
    assert [e["status"] for e in parks] == ["active", "succeeded"]
    kinds = [e["kind"] for e in sink.events]
    assert kinds.index("fault_cleared") < kinds.index("goal", kinds.index("fault_cleared"))
