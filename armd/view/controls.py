"""The view's controls: joint sliders, the tool handle, home, stop, gripper, speed.

Each control is an ordinary client call of :class:`armd.client.Arm`, made
on one worker thread (:class:`Commands`) so that viser's callbacks never
wait on the bus, in the order the controls were used.  A slider dragged or
a handle moved faster than the daemon answers sends only its latest value.
Stop is the exception: a plain put, sent at once from the callback.

While nobody touches them, the sliders show the commanded joints and the
handle sits on the tool.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from armd.client import TERMINAL, Arm, ArmState
from armd.errors import ArmdError, RequestError
from armd.robot import FloatArray
from armd.view.geometry import RobotGeometry
from armd.view.scene import REACHABLE, UNREACHABLE, ArmScene, wxyz_of

log = logging.getLogger(__name__)

#: Sliders and the handle follow the arm again this long after the last touch [s].
FOLLOW_AFTER = 1.0
#: An unreachable handle stays where it was let go this long, red, before it returns [s].
SHOW_UNREACHABLE = 4.0
#: Speeds offered, as fractions of the limits, and the initial one.
SPEED_RANGE, INITIAL_SPEED = (0.05, 1.0), 0.5
#: How long a command from the view may wait for the daemon [s].
COMMAND_TIMEOUT = 5.0


class Commands:
    """One worker thread running the view's client calls in order; the latest per key.

    Args:
        report: called with each call's outcome (a sentence), or its error.
    """

    def __init__(self, report: Callable[[str], None]) -> None:
        self._report = report
        self._pending: OrderedDict[str, Callable[[], str]] = OrderedDict()
        self._ready = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="armd-view-commands", daemon=True)
        self._thread.start()

    def submit(self, key: str, call: Callable[[], str]) -> None:
        """Run ``call`` soon; it replaces a call of the same ``key`` not yet started."""
        with self._ready:
            self._pending[key] = call
            self._ready.notify()

    def close(self) -> None:
        """End the worker once the call running (if any) returns; calls not started are dropped."""
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._thread.join(timeout=COMMAND_TIMEOUT + 1)

    def _run(self) -> None:
        while True:
            with self._ready:
                while not self._pending and not self._closed:
                    self._ready.wait()
                if self._closed:
                    return
                _, call = self._pending.popitem(last=False)
            try:
                outcome = call()
            except RequestError as exc:
                outcome = f"refused: {exc}"
            except ArmdError as exc:
                outcome = f"failed: {exc}"
            except Exception as exc:  # a bug must not end the view's commands
                log.exception("a command of the view failed")
                outcome = f"failed: {exc!r}"
            if outcome:
                self._report(outcome)


def ik_mode(info: dict[str, Any]) -> str:
    """The handle's IK mode: a full pose for six or more arm joints, the tool's axis for five."""
    gripper = (info.get("gripper") or {}).get("joint")
    arm_joints = sum(joint["name"] != gripper for joint in info["joints"])
    return "pose" if arm_joints >= 6 else "axis" if arm_joints == 5 else "position"


class Controls:
    """The panel's controls and the tool handle, wired to ``arm``.

    Args:
        server: the viser server.
        arm: the client the controls drive.
        info: the daemon's ``info``.
        geometry: the robot's parts (which joints slide).
        scene: the scene (its targets).
        report: where the outcome of each command goes (the panel).
    """

    def __init__(self, server: viser.ViserServer, arm: Arm, info: dict[str, Any],
                 geometry: RobotGeometry, scene: ArmScene, report: Callable[[str], None]) -> None:
        self._arm, self._info, self._scene = arm, info, scene
        self.commands = Commands(report)
        self._touched = 0.0  # when a person last moved a slider or the handle [s, monotonic]
        self._dragging = False
        self._unreachable_until = 0.0
        self._lock = threading.Lock()  # the joint targets: viser's threads and the drawing one
        gui = server.gui
        self.stop_button = gui.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP,
                                          hint="stop now (jerk-limited); always works")
        self.stop_button.on_click(self._stop)
        self.home_button = gui.add_button("Home", icon=viser.Icon.HOME)
        self.home_button.on_click(self._home)
        self.speed = gui.add_slider("Speed", min=SPEED_RANGE[0], max=SPEED_RANGE[1], step=0.05,
                                    initial_value=INITIAL_SPEED,
                                    hint="fraction of the joint limits for goals from here")
        self.gripper_buttons = self._add_gripper(gui, info)
        self.ik_mode = gui.add_dropdown("Tool handle", ("pose", "axis", "position"),
                                        initial_value=ik_mode(info),
                                        hint="what the handle asks of IK: the whole pose, "
                                        "the position and the tool's z axis, or the position")
        self.sliders = self._add_sliders(gui, info, geometry.linear)
        self.handle = server.scene.add_transform_controls(
            "/tool_handle", scale=scene.size / 3, depth_test=False)
        self._handle_ball = server.scene.add_icosphere(
            "/tool_handle/ball", radius=scene.size / 40, color=REACHABLE)
        self.handle.on_update(self._on_handle)

    # -- following the arm -----------------------------------------------------

    def follow(self, state: ArmState) -> None:
        """Sliders to the commanded joints, the handle onto the tool, unless someone is at them."""
        now = time.monotonic()
        if self._dragging or now - self._touched < FOLLOW_AFTER or now < self._unreachable_until:
            return
        with self._lock:
            self._q = [float(q) for q in state.q_cmd]
        for slider, q, scale in zip(self.sliders, state.q_cmd, self._scales, strict=True):
            slider.value = round(float(q) * scale, 1)  # type: ignore[misc]  # viser's setter: T | array
        self.handle.position = state.ee_p
        self.handle.wxyz = wxyz_of(state.ee_quat_xyzw)
        self._handle_ball.color = REACHABLE

    def on_event(self, event: dict[str, Any]) -> None:
        """Show an arm goal's target while it runs (events arrive on a zenoh thread)."""
        if event.get("kind") == "scene":
            self.show_scene()
        if event.get("kind") != "goal":
            return
        if event.get("status") == "active" and "target" in event:
            target, goal = event["target"], event["id"]
            self.commands.submit("goal target", lambda: self._show_goal_target(goal, target))
        elif event.get("status") in TERMINAL and event.get("type") != "gripper":
            self._scene.goal_target.hide()

    def show_scene(self) -> None:
        """Draw the scene's objects as the daemon has them now (asked on the worker thread)."""
        def draw() -> str:
            self._scene.show_objects(self._arm.scene())
            return ""

        self.commands.submit("scene", draw)

    def _show_goal_target(self, goal: int, target: list[float]) -> str:
        pose = self._arm.fk(target, timeout=COMMAND_TIMEOUT)
        self._scene.goal_target.place(np.array(pose["p"]), wxyz_of(pose["quat_xyzw"]), True,
                                      f"goal {goal}")
        return ""

    # -- buttons -----------------------------------------------------------------

    def _stop(self, _: viser.GuiEvent[Any]) -> None:
        self._arm.stop()  # a put: never queued behind anything

    def _home(self, _: viser.GuiEvent[Any]) -> None:
        speed = self.speed.value
        self.commands.submit("goal", lambda: _sent(self._arm.home(speed=speed, wait=False)))

    def _add_gripper(self, gui: Any, info: dict[str, Any]) -> list[viser.GuiButtonHandle]:
        if info.get("gripper") is None:
            return []
        buttons = []
        for command in ("open", "close"):
            button = gui.add_button(f"Gripper {command}")
            button.on_click(lambda _, command=command: self.commands.submit(
                "gripper", lambda: _sent(self._arm.gripper(command, speed=self.speed.value,
                                                           wait=False))))
            buttons.append(button)
        return buttons

    # -- joint sliders -----------------------------------------------------------

    def _add_sliders(self, gui: Any, info: dict[str, Any],
                     linear: tuple[bool, ...]) -> list[viser.GuiSliderHandle[float]]:
        """A slider per joint, in degrees (or millimetres for a sliding joint)."""
        self._scales = [1e3 if slides else 180 / math.pi for slides in linear]
        self._q = [float(q) for q in info["home"]]  # each joint's target [rad or m]
        sliders: list[viser.GuiSliderHandle[float]] = []
        with gui.add_folder("Joints"):
            for joint, scale, slides in zip(info["joints"], self._scales, linear, strict=True):
                low, high = (round(limit * scale, 1) for limit in joint["position"])
                home = self._q[len(sliders)] * scale
                slider = gui.add_slider(f"{joint['name']} ({'mm' if slides else '°'})",
                                        min=low, max=high, step=0.1,
                                        initial_value=round(min(max(home, low), high), 1))
                slider.on_update(self._on_slider)
                sliders.append(slider)
        return sliders

    def _on_slider(self, event: viser.GuiEvent[Any]) -> None:
        if event.client_id is None:  # set here, following the arm
            return
        self._touched = time.monotonic()
        k = self.sliders.index(event.target)
        with self._lock:  # the others as commanded, not as rounded on their sliders
            self._q[k] = event.target.value / self._scales[k]
            q = list(self._q)
        speed = self.speed.value
        self.commands.submit("goal", lambda: _sent(self._arm.move_joints(q, speed=speed,
                                                                         wait=False)))

    # -- the tool handle -----------------------------------------------------------

    def _on_handle(self, event: viser.TransformControlsEvent) -> None:
        self._touched = time.monotonic()
        p, wxyz = np.array(self.handle.position), np.array(self.handle.wxyz)
        if event.phase == "start":
            self._dragging = True
        elif event.phase == "update":
            self.commands.submit("ik", lambda: self._check_reach(p, wxyz))
        else:
            self._dragging = False
            self.commands.submit("goal", lambda: self._move_tool(p, wxyz))

    def _check_reach(self, p: FloatArray, wxyz: FloatArray) -> str:
        """Ask IK about the handle's pose; colour the handle and mark the target."""
        result = self._arm.ik(p, _xyzw(wxyz), mode=self.ik_mode.value, timeout=COMMAND_TIMEOUT)
        self._mark(p, wxyz, bool(result["success"]),
                   "reachable" if result["success"] else f"unreachable: {result['reason']}")
        return ""

    def _move_tool(self, p: FloatArray, wxyz: FloatArray) -> str:
        """Send the tool to the handle's pose, or say why it cannot go there."""
        try:
            goal = self._arm.move_pose(p, _xyzw(wxyz), mode=self.ik_mode.value,
                                       speed=self.speed.value, wait=False)
        except RequestError as exc:
            reason = exc.details.get("reason") or exc.message
            self._mark(p, wxyz, False, f"unreachable: {reason}")
            self._unreachable_until = time.monotonic() + SHOW_UNREACHABLE
            return f"pose refused ({exc.code}): {reason}"
        self._mark(p, wxyz, True, f"goal {goal.id}")
        return _sent(goal)

    def _mark(self, p: FloatArray, wxyz: FloatArray, reachable: bool, text: str) -> None:
        self._handle_ball.color = REACHABLE if reachable else UNREACHABLE
        self._scene.ik_target.place(p, wxyz, reachable, text)


def _sent(goal: Any) -> str:
    return f"goal {goal.id} ({goal.type}) sent"


def _xyzw(wxyz: FloatArray) -> list[float]:
    w, x, y, z = (float(c) for c in wxyz)
    return [x, y, z, w]
