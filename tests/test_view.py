"""``armd view``, the real program, against sim daemons: a browser's inputs, a browser's pixels.

The controls are driven through the page's websocket with the messages a
browser sends (:class:`tests.viewpage.Page`); the pixels come from Debian's
headless Chromium loading the page (skipped where it is not installed; CI
installs it).
"""

from __future__ import annotations

import math
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser

from armd.client import Arm, ArmState
from armd.errors import ConfigError
from armd.robot import load_robot
from armd.view.app import robot_for
from armd.view.geometry import RobotGeometry
from armd.view.scene import GHOST_AFTER, UNREACHABLE, ArmScene
from tests.conftest import REPO, Daemon, armd_command, free_port, start_daemon, wait_for_state
from tests.test_serial import IDS, SerialDaemon
from tests.viewpage import Page, screenshot

DEG = math.pi / 180


@dataclass
class View:
    """A running ``armd view`` and the port of its page."""

    process: subprocess.Popen[str]
    port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def page(self) -> Page:
        """A connected page, once the view's controls are there."""
        page = Page(self.port)
        page.wait_for(lambda p: "Stop" in p.gui and "Home" in p.gui, what="the controls")
        return page

    def stop(self) -> str:
        """End it with SIGTERM; its stderr."""
        self.process.terminate()
        _, err = self.process.communicate(timeout=15)
        assert self.process.returncode == 0, err
        return err


def start_view(arm: str, endpoint: str) -> View:
    """``armd view`` for ``arm`` at ``endpoint``, once its page is served."""
    port = free_port()
    process = subprocess.Popen(
        armd_command("view", "--arm", arm, "--connect", endpoint, "--port", str(port)),
        cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"armd view exited early: {process.communicate()[1]}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2):
                return View(process, port)
        except OSError:
            if time.monotonic() > deadline:
                process.kill()
                raise
            time.sleep(0.2)


@pytest.fixture(scope="module")
def so101() -> Iterator[Daemon]:
    daemon = start_daemon("--robot", "so101", "--backend", "sim", "--name", "so101-view",
                          name="so101-view")
    yield daemon
    daemon.stop()


@pytest.fixture(scope="module")
def so101_view(so101: Daemon) -> Iterator[View]:
    view = start_view(so101.name, so101.endpoint)
    yield view
    view.stop()


def _joint(page: Page, name: str) -> str:
    """The label of joint ``name``'s slider."""
    return next(label for label in page.gui if label.startswith(f"{name} ("))


def _sliders_at(page: Page, arm: Arm, q: np.ndarray) -> None:
    """Wait until the page's joint sliders show ``q`` [rad]: the view has the arm's state.

    A slider's goal sends the joints not touched as the view last saw them
    commanded; touched before the view has seen a move end (a loaded
    machine), it would send them from before it.
    """
    names = [j["name"] for j in arm.info()["joints"]]
    sliders = {_joint(page, name): value / DEG for name, value in zip(names, q, strict=True)
               if any(label.startswith(f"{name} (") for label in page.gui)}
    page.wait_for(lambda p: all(abs(float(p.gui[label]["value"]) - value) < 0.5
                                for label, value in sliders.items()), what=f"sliders at {q}")


def _at(arm: Arm, q: np.ndarray, tolerance: float = 0.02, timeout: float = 20.0,
        page: Page | None = None) -> ArmState:
    try:
        return wait_for_state(arm, lambda s: s.mode == "idle"
                              and np.max(np.abs(s.q - q)) < tolerance, timeout)
    except AssertionError as exc:  # what the page said of its command
        raise AssertionError(f"{exc}; panel: {page.markdown if page else '-'}") from exc


# -- pixels ------------------------------------------------------------------------------

def _tool_pixels(image: np.ndarray) -> np.ndarray:
    """(row, column) of the pixels of desk6's orange tool."""
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return np.argwhere((r > 150) & (r - b > 90) & (g > 60) & (g < r - 30) & (b < 110))


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_the_page_shows_the_arm_and_moving_the_arm_changes_it(sim_daemon: Daemon,
                                                               tmp_path: Path) -> None:
    view = start_view(sim_daemon.name, sim_daemon.endpoint)
    try:
        with sim_daemon.arm() as arm:
            arm.home(timeout=20)
            page = view.page()
            home = screenshot(view.url, tmp_path / "home.png", tmp_path / "profile-a")
            scene = home[:, : home.shape[1] * 6 // 10]  # left of the panel
            drawn = np.any(np.abs(scene.astype(int) - scene[5, 5].astype(int)) > 30, axis=2)
            assert drawn.mean() > 0.02, "the canvas is blank"
            tool = _tool_pixels(home)
            assert len(tool) > 50, "desk6's orange tool is not on the page"
            _sliders_at(page, arm, np.array(arm.info()["home"]))
            page.set(_joint(page, "j1"), 70.0)  # the base turns: the whole arm swings
            _at(arm, np.array([70 * DEG, *arm.info()["home"][1:]]), page=page)
            # headless Chromium's virtual time can shoot a page before the view's last
            # messages (the arm's new pose) are applied: the arm then shows at home, as
            # in two CI runs; a later shot of a view that never moved shows it home again
            shifts = []
            for shot in range(3):
                moved = screenshot(view.url, tmp_path / "moved.png", tmp_path / f"moved-{shot}")
                moved_tool = _tool_pixels(moved)
                assert len(moved_tool) > 20
                shifts.append(float(np.linalg.norm(moved_tool.mean(axis=0) - tool.mean(axis=0))))
                if shifts[-1] > 20:
                    break
            assert shifts[-1] > 20, f"the tool moved {shifts} px on the page in each shot"
            page.close()
    finally:
        view.stop()


# -- panel and controls ------------------------------------------------------------------

def test_the_panel_says_what_state_says(so101_view: View, so101: Daemon) -> None:
    page = so101_view.page()
    page.wait_for(lambda p: "mode **idle**" in p.markdown, what="the panel's mode")
    assert "**so101-view** · so101 · sim" in page.markdown
    with so101.arm() as arm:
        rate = arm.info()["rate"]
    assert "faults: none" in page.markdown and f"loop {rate:g} Hz" in page.markdown
    assert "stream: none" in page.markdown
    page.close()


def test_a_slider_sends_a_joint_goal_and_its_target_is_marked(so101_view: View,
                                                              so101: Daemon) -> None:
    page = so101_view.page()
    with so101.arm() as arm:
        arm.home(timeout=20)
        events: list[dict[str, Any]] = []
        arm.on_event(events.append)
        target = np.array(arm.info()["home"])
        _sliders_at(page, arm, target)
        target[0] = 30 * DEG
        page.set(_joint(page, "shoulder_pan"), 30.0)
        reached = _at(arm, target, page=page)
        active = [e for e in events if e.get("kind") == "goal" and e["status"] == "active"]
        assert active and active[-1]["type"] == "joint"
        np.testing.assert_allclose(active[-1]["target"], target, atol=1e-6)
        tool = arm.fk(target)["p"]
        page.wait_for(lambda p: np.allclose(p.nodes["/goal_target"].get("position", [0] * 3),
                                            tool, atol=1e-6), what="the goal's target")
        np.testing.assert_allclose(reached.ee_p, tool, atol=0.01)
    page.close()


def test_home_gripper_and_stop_buttons_reach_the_daemon(so101_view: View, so101: Daemon) -> None:
    page = so101_view.page()
    with so101.arm() as arm:
        info = arm.info()
        home = np.array(info["home"])
        gripper = [j["name"] for j in info["joints"]].index(info["gripper"]["joint"])
        page.click("Gripper open")
        wait_for_state(arm, lambda s: abs(s.q[gripper] - info["gripper"]["open"]) < 0.05, 20)
        page.click("Gripper close")
        wait_for_state(arm, lambda s: abs(s.q[gripper] - info["gripper"]["closed"]) < 0.05, 20)
        page.set("Speed", 0.05)
        page.set(_joint(page, "elbow_flex"), 0.0)  # a long, slow move
        wait_for_state(arm, lambda s: s.mode == "moving", 10)
        page.click("Stop")
        stopped = wait_for_state(arm, lambda s: s.mode == "idle", 10)
        assert stopped.goal is not None and stopped.goal["status"] == "canceled"
        assert abs(stopped.q[2]) > 0.05  # stopped on the way, not at the slider's 0
        page.set("Speed", 1.0)
        page.click("Home")
        _at(arm, home)
    page.close()


def test_the_tool_handle_sends_a_pose_goal_and_turns_red_where_ik_cannot_reach(
        so101_view: View, so101: Daemon) -> None:
    page = so101_view.page()
    with so101.arm() as arm:
        arm.home(timeout=20)
        start = arm.state()
        wxyz = np.roll(start.ee_quat_xyzw, 1)
        lower = start.ee_p + np.array([0.0, 0.0, -0.03])
        page.drag("/tool_handle", [(start.ee_p + (lower - start.ee_p) * k / 4, wxyz)
                                   for k in range(1, 5)])
        reached = wait_for_state(arm, lambda s: s.mode == "idle" and s.goal is not None
                                 and s.goal["status"] == "succeeded"
                                 and np.linalg.norm(s.ee_p - lower) < 0.005, 20)
        assert reached.goal is not None
        far = np.array([0.9, 0.0, 0.3])  # beyond the reach of a 0.4 m arm
        page.drag("/tool_handle", [(far, wxyz)])
        page.wait_for(lambda p: p.nodes.get("/tool_handle/ball", {}).get("color")
                      == list(UNREACHABLE), what="the handle to turn red")
        page.wait_for(lambda p: "unreachable" in p.nodes["/ik_target/label"].get("text", ""),
                      what="the reason")
        page.wait_for(lambda p: "pose refused" in p.markdown, what="the refusal in the panel")
        assert arm.state().goal == reached.goal  # nothing was sent
    page.close()


def test_on_a_servo_bus_the_panel_shows_each_servos_temperature_voltage_and_load(
        tmp_path: Path) -> None:
    serial = SerialDaemon(tmp_path)
    try:
        serial.bus.set_temperature(3, 47.0)
        view = start_view("so101", serial.endpoint)
        try:
            page = view.page()
            page.wait_for(lambda p: "| 3 | elbow_flex | 4" in p.markdown, what="the servo table")
            rows = [line.split("|")[1:-1] for line in page.markdown.splitlines()
                    if line.startswith("| ") and line[2].isdigit()]
            assert [int(row[0]) for row in rows] == IDS
            by_id = {int(row[0]): row for row in rows}
            assert 44 <= float(by_id[3][2]) <= 47  # it cools from 47 °C
            assert all(float(row[3]) == 12.0 for row in rows)  # the emulator's 12 V supply
            assert all(row[4].strip().endswith("%") for row in rows)
            page.close()
        finally:
            view.stop()
    finally:
        code, err = serial.close()
        assert code == 0, err


# -- the daemon going away ---------------------------------------------------------------

def test_the_view_waits_for_its_daemon_and_carries_on_after_a_restart() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    view = start_view("viewed", endpoint)
    try:
        page = Page(view.port)
        page.wait_for(lambda p: "Waiting for armd" in p.markdown, what="the waiting panel")
        daemon = start_daemon("--backend", "mock", "--name", "viewed", name="viewed", port=port)
        page.wait_for(lambda p: "Stop" in p.gui, what="the controls")
        daemon.stop()
        page.wait_for(lambda p: "no state for" in p.markdown, what="the view to notice")
        daemon = start_daemon("--backend", "mock", "--name", "viewed", name="viewed", port=port)
        try:
            page.wait_for(lambda p: "no state for" not in p.markdown, what="state again")
            with daemon.arm() as arm:
                target = np.array(arm.info()["home"])
                target[0] = -40 * DEG
                page.set(_joint(page, "j1"), -40.0)
                _at(arm, target)
        finally:
            daemon.stop()
        page.close()
    finally:
        view.stop()


# -- the scene and the robot, in process ---------------------------------------------------

def test_the_ghost_shows_the_command_only_when_it_is_apart_from_the_arm() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        geometry = RobotGeometry(load_robot("desk6"))
        scene = ArmScene(server, geometry)
        page = Page(server.get_port())
        home = np.array(geometry.robot.home)
        ghost = [f"/command/{part.name}" for part in geometry.parts]
        scene.show_arm(home, home + GHOST_AFTER / 2, np.zeros(3))
        page.wait_for(lambda p: all(p.nodes.get(n, {}).get("visible") is False for n in ghost),
                      what="the ghost hidden")
        apart = home.copy()
        apart[1] += 0.3
        scene.show_arm(home, apart, np.zeros(3))
        placed = geometry.poses(apart)
        page.wait_for(lambda p: all(p.nodes.get(name, {}).get("visible") for name in ghost)
                      and np.allclose(p.nodes[ghost[-1]].get("position", [0] * 3),
                                      placed[-1][0], atol=1e-6), what="the ghost at the command")
        page.close()
    finally:
        server.stop()


def test_the_view_finds_the_daemons_robot_or_says_how_to_name_it() -> None:
    info = {"arm": "lab", "robot": "so101",
            "joints": [{"name": n} for n in load_robot("so101").joint_names]}
    assert robot_for(info, None).name == "so101"
    with pytest.raises(ConfigError, match=r"runs robot 'my_arm'.*pass --robot PATH"):
        robot_for({**info, "robot": "my_arm"}, None)
    with pytest.raises(ConfigError, match=r"robot 'desk6' has joints j1.*arm 'lab' has"):
        robot_for(info, "desk6")


def test_scene_objects_are_drawn_and_the_nearest_pair_is_in_the_panel(so101_view: View,
                                                                     so101: Daemon) -> None:
    page = so101_view.page()
    with so101.arm() as arm:
        arm.home(timeout=20)
        tool = arm.state().ee_p
        try:
            arm.add_object("cup", "cylinder", [0.02, 0.05], tool + np.array([0.0, 0.0, 0.06]))
            page.wait_for(lambda p: "/objects/cup" in p.nodes, what="the cup drawn")
            page.wait_for(lambda p: "nearest: " in p.markdown, what="the nearest pair")
            arm.add_object("lamp", "sphere", [0.03], tool + np.array([0.0, 0.0, 0.2]))
            page.wait_for(lambda p: "/objects/lamp" in p.nodes, what="the lamp drawn")
            arm.remove_object("cup")
            page.wait_for(lambda p: "/objects/cup" not in p.nodes, what="the cup removed")
        finally:
            arm.clear_scene()
    page.close()
