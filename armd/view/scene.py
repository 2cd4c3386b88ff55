"""The view's 3D scene: the arm as measured, its command as a ghost, targets, trail, workspace.

Everything is in the robot's base frame (the frame of state's ``ee`` and of
IK targets), z up.  Only what changed is sent to the browsers: a part whose
pose moved, a trail that grew.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import trimesh
import viser

from armd.robot import FloatArray, Robot
from armd.view.geometry import RobotGeometry

#: The commanded arm's colour and opacity (drawn only when it is apart from the measured one).
GHOST_COLOR, GHOST_OPACITY = (90, 170, 255), 0.35
#: The ghost shows once any joint is this far from its command [rad or m].
GHOST_AFTER = 0.005
#: How many tool positions the trail keeps, and the least step between two [m].
TRAIL_POINTS, TRAIL_STEP = 600, 0.002
TRAIL_COLOR = (255, 140, 0)
#: Colours of a target the arm can reach, and of one it cannot.
REACHABLE, UNREACHABLE = (40, 190, 90), (230, 40, 40)
#: A part is sent again once it moved this much [m, or quaternion units].
MOVED = 1e-5
#: Scene objects' colour; the nearest pair's when near (within NEAR_MARGINS margins).
OBJECT_COLOR, NEAR_COLOR, NEAR_MARGINS = (150, 110, 200), (255, 150, 0), 3.0


class _Arm:
    """One copy of the robot's parts in the scene, posed as a whole."""

    def __init__(self, server: viser.ViserServer, geometry: RobotGeometry, root: str,
                 color: tuple[int, int, int] | None = None, opacity: float | None = None) -> None:
        self._geometry = geometry
        self._meshes = [
            server.scene.add_mesh_simple(
                f"{root}/{part.name}", part.vertices, part.faces,
                color=part.color if color is None else color,
                opacity=part.opacity if opacity is None else opacity,
                cast_shadow=opacity is None, receive_shadow=opacity is None)
            for part in geometry.parts]
        self._shown: list[tuple[FloatArray, FloatArray]] = []

    def pose(self, q: FloatArray) -> None:
        """Place every part at joints ``q`` [rad]; only the parts that moved are sent."""
        poses = self._geometry.poses(q)
        for k, (mesh, (p, wxyz)) in enumerate(zip(self._meshes, poses, strict=True)):
            if k < len(self._shown):
                shown_p, shown_wxyz = self._shown[k]
                if (np.max(np.abs(p - shown_p)) < MOVED
                        and np.max(np.abs(wxyz - shown_wxyz)) < MOVED):
                    continue
            mesh.position, mesh.wxyz = p, wxyz
        self._shown = poses

    def show(self, visible: bool) -> None:
        """Show or hide every part."""
        for mesh in self._meshes:
            if mesh.visible != visible:
                mesh.visible = visible


class Target:
    """A marked pose: axes, a ball coloured by reachability, and a label."""

    def __init__(self, server: viser.ViserServer, name: str, size: float) -> None:
        self._frame = server.scene.add_frame(name, axes_length=size, axes_radius=size / 15,
                                             visible=False)
        self._ball = server.scene.add_icosphere(f"{name}/ball", radius=size / 4,
                                                color=REACHABLE, opacity=0.8)
        self._label = server.scene.add_label(f"{name}/label", "", position=(0, 0, size),
                                             font_screen_scale=0.8)

    def place(self, p: FloatArray, wxyz: FloatArray, reachable: bool, text: str) -> None:
        """Show it at ``p`` [m], oriented ``wxyz``, green or red, labelled ``text``."""
        self._frame.position, self._frame.wxyz = p, wxyz
        self._ball.color = REACHABLE if reachable else UNREACHABLE
        self._label.text = text
        self._frame.visible = True

    def hide(self) -> None:
        """Take it off the page."""
        self._frame.visible = False


class ArmScene:
    """The arm, its ghost, the goal's and the last IK target, the trail, the box and floor.

    Args:
        server: the viser server.
        geometry: the robot's parts.
    """

    def __init__(self, server: viser.ViserServer, geometry: RobotGeometry) -> None:
        robot = geometry.robot
        low, high = geometry.bounds(np.array(robot.home))
        self.size = float(np.max(high - low))  # the arm's extent at home [m]
        _draw_surroundings(server, robot, self.size)
        self._aim_camera(server, low, high)
        self._measured = _Arm(server, geometry, "/arm")
        self._ghost = _Arm(server, geometry, "/command", GHOST_COLOR, GHOST_OPACITY)
        self.goal_target = Target(server, "/goal_target", self.size / 8)
        self.ik_target = Target(server, "/ik_target", self.size / 8)
        self._server = server
        self._trail: deque[FloatArray] = deque(maxlen=TRAIL_POINTS)
        self._trail_added = self._trail_drawn = 0  # points appended in all, and when last sent
        self._objects: list[str] = []  # scene objects drawn
        self._nearest_shown = False

    def show_arm(self, q: FloatArray, q_cmd: FloatArray, tool: FloatArray) -> None:
        """The arm as measured at ``q`` [rad], its command ``q_cmd`` (a ghost), the tool [m]."""
        self._measured.pose(q)
        apart = bool(np.max(np.abs(q_cmd - q)) > GHOST_AFTER)
        if apart:
            self._ghost.pose(q_cmd)
        self._ghost.show(apart)
        if not self._trail or np.linalg.norm(tool - self._trail[-1]) >= TRAIL_STEP:
            self._trail.append(np.array(tool, dtype=float))
            self._trail_added += 1

    def show_objects(self, objects: list[dict[str, Any]]) -> None:
        """Draw the scene's objects (boxes, spheres, cylinders; a mesh as its label only)."""
        for name in self._objects:
            self._server.scene.remove_by_name(name)
        self._objects = []
        for found in objects:
            name = f"/objects/{found['id']}"
            wxyz, position = wxyz_of(found["quat_xyzw"]), tuple(found["p"])
            size = found["size"]
            if found["shape"] == "box":
                self._server.scene.add_box(name, OBJECT_COLOR, tuple(size), opacity=0.6,
                                           wxyz=wxyz, position=position)
            elif found["shape"] == "sphere":
                self._server.scene.add_icosphere(name, size[0], OBJECT_COLOR, opacity=0.6,
                                                 wxyz=wxyz, position=position)
            elif found["shape"] == "cylinder":
                cylinder = trimesh.creation.cylinder(radius=size[0], height=size[1])
                self._server.scene.add_mesh_simple(name, cylinder.vertices, cylinder.faces,
                                                   color=OBJECT_COLOR, opacity=0.6, wxyz=wxyz,
                                                   position=position)
            else:
                self._server.scene.add_frame(name, axes_length=0.03, wxyz=wxyz,
                                             position=position)
            self._server.scene.add_label(f"{name}/label", found["id"], font_screen_scale=0.7)
            self._objects.append(name)

    def show_nearest(self, collision: dict[str, Any] | None) -> None:
        """The closest pair of bodies as a line between their closest points, when near.

        Red within the margin, orange within three margins; hidden beyond.
        """
        near = collision is not None and collision["distance"] < NEAR_MARGINS * collision["margin"]
        if not near or collision is None or "points" not in collision:
            if self._nearest_shown:
                self._server.scene.remove_by_name("/nearest")
                self._nearest_shown = False
            return
        colour = UNREACHABLE if collision["distance"] < collision["margin"] else NEAR_COLOR
        segment = np.array([collision["points"]], dtype=float)
        self._server.scene.add_line_segments("/nearest", segment, colour, thickness=4.0,
                                             thickness_units="screen")
        a, b = collision["bodies"]
        self._server.scene.add_label("/nearest/label", f"{a} – {b}: "
                                     f"{1e3 * collision['distance']:.0f} mm",
                                     position=tuple(segment[0, 0]), font_screen_scale=0.8)
        self._nearest_shown = True

    def draw_trail(self) -> None:
        """Send the tool's trail, if it grew since last sent."""
        if len(self._trail) < 2 or self._trail_added == self._trail_drawn:
            return
        path = np.array(self._trail)
        segments = np.stack([path[:-1], path[1:]], axis=1)
        self._server.scene.add_line_segments(  # the same name: it replaces the last one
            "/trail", segments, TRAIL_COLOR, thickness=2.0, thickness_units="screen")
        self._trail_drawn = self._trail_added

    def _aim_camera(self, server: viser.ViserServer, low: FloatArray, high: FloatArray) -> None:
        """Look at the arm from the front right, a little above, two sizes away."""
        centre = (low + high) / 2
        server.initial_camera.look_at = centre
        server.initial_camera.position = centre + self.size * np.array([1.2, -1.5, 0.9])


def _draw_surroundings(server: viser.ViserServer, robot: Robot, size: float) -> None:
    """The table (a grid where the base stands, z = 0) and the box the tool may move in.

    The box is the workspace's, from its floor up (goals below the floor are refused).
    """
    extent = float(np.ceil(40 * size) / 10)  # [m]: about four sizes of the arm, in 0.1 m
    server.scene.add_grid("/floor", width=extent, height=extent, cell_size=0.05,
                          section_size=0.25)
    workspace = robot.workspace
    low, high = np.array(workspace.box_min), np.array(workspace.box_max)
    low[2] = max(low[2], workspace.floor)
    if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        server.scene.add_box("/workspace", color=(120, 120, 120), dimensions=tuple(high - low),
                             wireframe=True, position=tuple((low + high) / 2),
                             cast_shadow=False, receive_shadow=False)


def wxyz_of(quat_xyzw: Any) -> FloatArray:
    """A quaternion (x, y, z, w), as viser takes it: (w, x, y, z)."""
    x, y, z, w = (float(c) for c in quat_xyzw)
    return np.array([w, x, y, z])
