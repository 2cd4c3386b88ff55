"""``armd view``: the arm live in a web browser, with controls.

    armd view [--arm NAME] [--connect ENDPOINT] [--port 8080] [--host 127.0.0.1]

A client program like any other (it never runs inside the daemon): it
subscribes to the arm's state and events and serves a page, with viser,
that shows the arm as measured with its meshes (from the robot's own model,
as the simulator compiles it), the commanded arm as a ghost when the two
are apart, the running goal's target and the last IK target, a trail of the
tool, the workspace box and the floor; and a panel with mode, goal, faults,
loop timing, the stream and, on a servo bus, each servo's temperature,
voltage and load.  Its controls (:mod:`armd.view.controls`) send goals
through the same client API as any script.

The page is redrawn at ``--fps`` (state samples in between are skipped).
Before the daemon answers, and while it is away, the page says so; when it
comes back (restarted), the view carries on.  Ctrl-C or SIGTERM ends it.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from types import FrameType
from typing import Any

import viser

from armd.api.transport import add_client_arguments, client_endpoints
from armd.client import Arm, ArmState
from armd.errors import ArmdError, ConfigError, NotConnected
from armd.robot import Robot, load_robot
from armd.view.controls import Controls
from armd.view.geometry import RobotGeometry
from armd.view.panel import status_markdown, waiting_markdown
from armd.view.scene import ArmScene

#: How often the page is redrawn by default [Hz].
FPS = 30.0
#: The panel's text is rewritten every this many frames.
PANEL_EVERY = 6
#: How long one attempt to reach the daemon waits [s].
CONNECT_TIMEOUT = 2.0


class _Latest:
    """The newest state sample and when it came (written on zenoh's thread)."""

    def __init__(self) -> None:
        self.state: ArmState | None = None
        self.arrived = time.monotonic()  # [s]; before the first sample, when it was created

    def put(self, state: ArmState) -> None:
        self.state, self.arrived = state, time.monotonic()


class Viewer:
    """Serves the view of one arm until told to stop.

    Args:
        server: the viser server it draws in.
        arm: the arm's name.
        endpoints: zenoh endpoints of the daemon.
        zenoh_config: a zenoh JSON5 config file, or None.
        robot: a robot name or ``robot.toml`` path (default: the daemon's robot).
        fps: redraws per second.
    """

    def __init__(self, server: viser.ViserServer, arm: str, endpoints: list[str],
                 zenoh_config: str | None = None, robot: str | None = None,
                 fps: float = FPS) -> None:
        self.server = server
        self._name, self._endpoints, self._zenoh_config = arm, endpoints, zenoh_config
        self._robot_choice = robot
        self._period = 1.0 / fps
        self._notice = ""
        server.gui.configure_theme(control_width="medium", show_logo=False,
                                   show_share_button=False)
        server.scene.set_up_direction("+z")
        self.panel = server.gui.add_markdown(waiting_markdown(arm, self._where(), ""))
        self.controls: Controls | None = None

    def run(self, stop: threading.Event) -> None:
        """Connect (retrying until the daemon answers), then draw until ``stop`` is set.

        Raises:
            ConfigError: the daemon's robot is not one this machine has (``--robot``).
        """
        arm = self._connect(stop)
        if arm is None:
            return
        with arm:
            info = arm.info()
            robot = robot_for(info, self._robot_choice)
            geometry = RobotGeometry(robot)
            scene = ArmScene(self.server, geometry)
            self.controls = Controls(self.server, arm, info, geometry, scene, self._report)
            latest = _Latest()
            arm.subscribe(latest.put)
            arm.on_event(self.controls.on_event)
            self.controls.show_scene()
            try:
                self._draw(stop, info, latest, scene)
            finally:
                self.controls.commands.close()

    def _connect(self, stop: threading.Event) -> Arm | None:
        """A client of the arm, once its daemon answers; None if stopped first."""
        while not stop.is_set():
            try:
                return Arm(self._name, self._endpoints, zenoh_config=self._zenoh_config,
                           timeout=CONNECT_TIMEOUT)
            except NotConnected as exc:
                self.panel.content = waiting_markdown(self._name, self._where(), str(exc))
                stop.wait(CONNECT_TIMEOUT / 2)
        return None

    def _draw(self, stop: threading.Event, info: dict[str, Any], latest: _Latest,
              scene: ArmScene) -> None:
        """Redraw at the frame rate: the arm each frame it moved, trail and panel less often."""
        assert self.controls is not None
        shown, frame = -1, 0
        next_frame = time.monotonic()
        while not stop.wait(max(0.0, next_frame - time.monotonic())):
            next_frame += self._period
            frame += 1
            state = latest.state
            if state is not None and state.seq != shown:
                shown = state.seq
                with self.server.atomic():
                    scene.show_arm(state.q, state.q_cmd, state.ee_p)
                    self.controls.follow(state)
            if frame % PANEL_EVERY == 0:
                scene.draw_trail()
                scene.show_nearest(None if state is None else state.collision)
                age = time.monotonic() - latest.arrived
                self.panel.content = status_markdown(info, state, age, self._notice)

    def _report(self, outcome: str) -> None:
        self._notice = f"last command: {outcome}"

    def _where(self) -> str:
        return ", ".join(self._endpoints) or "the zenoh config file's endpoints"


def robot_for(info: dict[str, Any], choice: str | None) -> Robot:
    """The robot to draw: ``choice`` (a name or path), else the daemon's, with its joints.

    Raises:
        ConfigError: not found here, or its joints are not the daemon's.
    """
    name = choice or info["robot"]
    try:
        robot = load_robot(name)
    except ConfigError as exc:
        if choice is not None:
            raise
        raise ConfigError(f"arm {info['arm']!r} runs robot {name!r}, which this machine does "
                          f"not have ({exc}); pass --robot PATH to its robot.toml") from exc
    joints = [joint["name"] for joint in info["joints"]]
    if list(robot.joint_names) != joints:
        raise ConfigError(f"robot {robot.name!r} has joints {', '.join(robot.joint_names)}; "
                          f"arm {info['arm']!r} has {', '.join(joints)}")
    return robot


def main(argv: Sequence[str] | None = None) -> int:
    """``armd view``."""
    parser = argparse.ArgumentParser(prog="armd view", description=__doc__.split("\n")[0])
    parser.add_argument("--arm", default="desk6", help="the arm's name (default desk6)")
    add_client_arguments(parser)
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the page is served on (default 127.0.0.1: this machine "
                        "only; 0.0.0.0 lets anyone on the network drive the arm)")
    parser.add_argument("--port", type=int, default=8080, help="its port (default 8080)")
    parser.add_argument("--robot", metavar="NAME_OR_PATH",
                        help="the robot's name or robot.toml (default: the daemon's robot)")
    parser.add_argument("--fps", type=_fps, default=FPS, help=f"redraws per second "
                        f"(default {FPS:g})")
    args = parser.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    logging.getLogger("websockets").setLevel(logging.WARNING)  # not a line per page opened
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    try:
        viewer = Viewer(server, args.arm, client_endpoints(args), args.zenoh_config,
                        args.robot, args.fps)
        print(f"armd view: arm {args.arm!r} at http://{args.host}:{server.get_port()}/ "
              "(Ctrl-C to stop)", file=sys.stderr, flush=True)
        if not ipaddress.ip_address(socket.gethostbyname(args.host)).is_loopback:
            print(f"armd view: warning: served on {args.host}: anyone who reaches port "
                  f"{server.get_port()} can drive the arm", file=sys.stderr, flush=True)
        viewer.run(stop)
    except ArmdError as exc:
        print(f"armd view: error: {exc}", file=sys.stderr)
        return 2
    finally:
        server.stop()
    return 0


def _fps(text: str) -> float:
    value = float(text)
    if not 1 <= value <= 120:
        raise argparse.ArgumentTypeError(f"{text} is not within 1 to 120")
    return value
