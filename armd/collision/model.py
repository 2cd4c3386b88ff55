"""The robot's collision model: its bodies as Coal shapes on Pinocchio's kinematics, and a floor.

The shapes come from the very MuJoCo model the simulator compiles
(:func:`armd.backends.model.compile_model`), one per geom: a URDF link's
``<collision>`` shapes (its visuals when it has none), an MJCF's collision
geoms (groups 3 and up) or else its visible ones.  Spheres, capsules,
cylinders, boxes and ellipsoids stay exact; a mesh becomes its convex hull.
Each shape rides on its body's Pinocchio frame, so one
:func:`pinocchio.computeDistances` places them all and measures every pair
checked.

The floor is the half-space below ``[workspace] floor`` less the margin: kept
the margin away, every body stays above the floor, as the tool's goals do.

Pairs never checked (MoveIt's "allowed collision matrix"), found once from
sampled configurations and cached (:mod:`armd.collision.pairs`): bodies a
joint joins, bodies touching in nearly every configuration (by design), and
bodies never near each other; then ``[collision] allow`` and ``check``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import coal
import mujoco
import numpy as np
import pinocchio as pin

from armd.backends.model import compile_model
from armd.errors import ConfigError
from armd.kinematics import Kinematics
from armd.robot import FloatArray, Robot

#: The name of the floor's shape (and body).
FLOOR = "floor"
#: The prefix of a scene object's body name (``scene/<id>``).
SCENE = "scene/"
#: MuJoCo's group of a URDF's ``<collision>`` geoms (its ``<visual>`` ones: 1).
URDF_COLLISION_GROUP = 0
#: MJCF files keep collision-only geoms in groups from this one up (MuJoCo Menagerie's habit).
MJCF_COLLISION_GROUPS = 3


@dataclass(frozen=True)
class Shape:
    """One collision shape.

    Attributes:
        name: unique in the model (``<body>/<k>``).
        body: the body it belongs to (``world`` for fixed ones, ``floor``).
        geometry: the Coal shape.
        placement: its pose in its body's frame.
    """

    name: str
    body: str
    geometry: coal.CollisionGeometry
    placement: pin.SE3


@dataclass(frozen=True)
class Nearest:
    """The closest pair of bodies at one configuration.

    Attributes:
        distance: between them [m] (negative: by how much they overlap).
        bodies: their names.
        points: the closest point of each, in the base frame [m].
    """

    distance: float
    bodies: tuple[str, str]
    points: tuple[FloatArray, FloatArray]


@dataclass(frozen=True)
class Contact:
    """Where a path comes too close.

    Attributes:
        at: the place along the path, in rows (fractional: between two rows).
        q: the joints there [rad].
        nearest: the pair too close, and how close.
    """

    at: float
    q: FloatArray
    nearest: Nearest


def fixed(body: str) -> bool:
    """Whether ``body`` never moves: the robot's base (``world``), the floor, a scene object."""
    return body in ("world", FLOOR) or body.startswith(SCENE)


def robot_shapes(robot: Robot) -> list[Shape]:
    """The robot's bodies as collision shapes, from the model the simulator compiles."""
    model = compile_model(robot)
    urdf = robot.model_path.suffix.lower() == ".urdf"
    shapes: list[Shape] = []
    for geom in _collision_geoms(model, urdf):
        geometry = _coal_shape(model, geom)
        if geometry is None:
            continue
        body = model.body(model.geom_bodyid[geom]).name
        placement = pin.XYZQUATToSE3(np.concatenate(
            [model.geom_pos[geom], np.roll(model.geom_quat[geom], -1)]))  # wxyz -> xyzw
        shapes.append(Shape(f"{body}/{len(shapes)}", body, geometry, placement))
    return shapes


class CollisionModel:
    """The robot's shapes and the floor on Pinocchio's kinematics; distances at any joints.

    Args:
        robot: the robot.
        kinematics: its kinematics (a model of its own is loaded if None).
        excluded: body pairs not to check (see :mod:`armd.collision.pairs`);
            None checks every pair of different bodies.

    Raises:
        ConfigError: a body of the model has no frame in Pinocchio's.
    """

    def __init__(self, robot: Robot, kinematics: Kinematics | None = None,
                 excluded: set[frozenset[str]] | None = None, scene: Sequence[Shape] = (),
                 shapes: Sequence[Shape] | None = None) -> None:
        self.robot = robot
        self.kinematics = kinematics or Kinematics(robot)
        self.margin = robot.collision.margin
        self.robot_shapes = list(robot_shapes(robot) if shapes is None else shapes)
        self.shapes = list(self.robot_shapes)
        floor = robot.workspace.floor - self.margin  # kept a margin away: bodies stay above
        if np.isfinite(floor):                           # [workspace] floor, as the tool does
            self.shapes.append(Shape(FLOOR, FLOOR, coal.Halfspace(np.array([0.0, 0.0, 1.0]),
                                                                 float(floor)), pin.SE3.Identity()))
        self.shapes.extend(scene)
        self.bodies = sorted({shape.body for shape in self.shapes})
        self.geometry = pin.GeometryModel()
        for shape in self.shapes:
            self.geometry.addGeometryObject(self._placed(shape))
        self.excluded = set() if excluded is None else set(excluded)
        self.pairs = self._add_pairs()
        self._data = pin.GeometryData(self.geometry)
        # views into the data's results, updated in place by each query: reading them
        # costs a quarter of fetching each result from the data again
        self._results = list(self._data.distanceResults)
        self._pair_bodies = [(self.shapes[pair.first].body, self.shapes[pair.second].body)
                             for pair in self.geometry.collisionPairs]
        self._model_data = self.kinematics.model.createData()
        self.reach = self._reach()
        self.queries = 0  # nearest() calls so far

    def with_scene(self, scene: Sequence[Shape]) -> CollisionModel:
        """The same robot and floor with the scene's shapes (fixed in the base frame) added."""
        return CollisionModel(self.robot, self.kinematics, self.excluded, scene,
                              self.robot_shapes)

    def first_contact(self, path: FloatArray, margin: float | None = None) -> Contact | None:
        """The first place along ``path`` (rows of joints [rad]) closer than ``margin`` [m].

        Between two rows the joints are interpolated finely enough that no
        point of the robot moves more than half the margin between checks.  A
        path that starts closer than the margin (the arm already near something)
        may go on as long as it comes no closer than it starts: moving away is
        always allowed.

        Args:
            path: joint rows, shape (n, dof).
            margin: the least distance allowed [m] (default the robot's margin).
        """
        margin = self.margin if margin is None else margin
        rows = np.asarray(path, dtype=float)
        first = self.nearest(rows[0])
        if first is None:
            return None
        floor = min(margin, first.distance - 1e-6)
        step = margin / 2 / self.reach  # [rad]: the most any joint-space step may sum to
        for k in range(len(rows) - 1):
            delta = rows[k + 1] - rows[k]
            checks = max(1, int(np.ceil(np.sum(np.abs(delta)) / step)))
            for i in range(1, checks + 1):
                q = rows[k] + delta * (i / checks)
                nearest = self.nearest(q)
                if nearest is not None and nearest.distance < floor:
                    return Contact(k + i / checks, q, nearest)
        return None

    def nearest(self, q: FloatArray) -> Nearest | None:
        """The closest pair checked at joints ``q`` [rad] (None when no pair is checked)."""
        self.queries += 1
        if not self.pairs:
            return None
        index = pin.computeDistances(self.kinematics.model, self._model_data, self.geometry,
                                     self._data, self.kinematics.configuration(q))
        return self._result(index)

    def last_distances(self) -> FloatArray:
        """Every checked shape pair's distance [m] at the joints of the last :meth:`nearest`."""
        return np.array([result.min_distance for result in self._results])

    def distances(self, q: FloatArray) -> dict[frozenset[str], float]:
        """Every checked body pair's distance at joints ``q`` [rad] (the least of its shapes')."""
        out: dict[frozenset[str], float] = {}
        if not self.pairs:
            return out
        pin.computeDistances(self.kinematics.model, self._model_data, self.geometry,
                             self._data, self.kinematics.configuration(q))
        for names, result in zip(self._pair_bodies, self._results, strict=True):
            bodies = frozenset(names)
            out[bodies] = min(result.min_distance, out.get(bodies, np.inf))
        return out

    # -- internals ---------------------------------------------------------------------

    def _placed(self, shape: Shape) -> pin.GeometryObject:
        """``shape`` on its body's Pinocchio frame (the universe for the fixed ones)."""
        model = self.kinematics.model
        if fixed(shape.body):
            return pin.GeometryObject(shape.name, 0, 0, shape.placement, shape.geometry)
        frame_id = model.getFrameId(shape.body, pin.BODY)
        if frame_id >= len(model.frames):
            raise ConfigError(f"body {shape.body!r} of the MuJoCo model has no frame in "
                              f"Pinocchio's model of {self.robot.model_path.name}")
        frame = model.frames[frame_id]
        return pin.GeometryObject(shape.name, frame.parentJoint, frame_id,
                                  frame.placement * shape.placement, shape.geometry)

    def _add_pairs(self) -> list[frozenset[str]]:
        """Add every shape pair of two bodies not excluded; the body pairs checked."""
        checked: set[frozenset[str]] = set()
        for i, first in enumerate(self.shapes):
            for j in range(i + 1, len(self.shapes)):
                bodies = frozenset((first.body, self.shapes[j].body))
                if len(bodies) < 2 or bodies in self.excluded or all(map(fixed, bodies)):
                    continue  # the same body, a pair left out, or two that never move
                self.geometry.addCollisionPair(pin.CollisionPair(i, j))
                checked.add(bodies)
        return sorted(checked, key=sorted)

    def _reach(self) -> float:
        """An upper bound on how far any point of the robot is from any joint's axis [m].

        Every joint offset along the chain, plus the farthest a shape reaches
        from its joint: a joint turned by δ rad moves no point more than
        ``reach · δ`` m.
        """
        model = self.kinematics.model
        chain = sum(float(np.linalg.norm(placement.translation))
                    for placement in model.jointPlacements)
        farthest = 0.0
        for shape, placed in zip(self.shapes, self.geometry.geometryObjects, strict=True):
            if fixed(shape.body):
                continue
            placed.geometry.computeLocalAABB()
            farthest = max(farthest, float(np.linalg.norm(placed.placement.translation))
                           + float(placed.geometry.aabb_radius))
        return max(chain + farthest, 1e-3)

    def _result(self, index: int) -> Nearest:
        result = self._results[index]
        return Nearest(float(result.min_distance), self._pair_bodies[index],
                       (np.array(result.getNearestPoint1()), np.array(result.getNearestPoint2())))


def _collision_geoms(model: mujoco.MjModel, urdf: bool) -> list[int]:
    """Per body: its collision geoms, or its visible ones when it has none (planes excluded)."""
    groups, bodies = model.geom_group, model.geom_bodyid
    geoms = [g for g in range(model.ngeom) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]
    if urdf:
        colliding = {g for g in geoms if groups[g] == URDF_COLLISION_GROUP}
    else:
        colliding = {g for g in geoms if groups[g] >= MJCF_COLLISION_GROUPS}
    with_colliding = {bodies[g] for g in colliding}
    return [g for g in geoms if g in colliding or bodies[g] not in with_colliding]


def _coal_shape(model: mujoco.MjModel, geom: int) -> coal.CollisionGeometry | None:
    """Geom ``geom`` as a Coal shape in its own frame (a mesh: its convex hull)."""
    kind, size = model.geom_type[geom], model.geom_size[geom]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return coal.Sphere(float(size[0]))
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return coal.Capsule(float(size[0]), float(2 * size[1]))
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return coal.Cylinder(float(size[0]), float(2 * size[1]))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return coal.Box(*(2 * size).astype(float))
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return coal.Ellipsoid(*size.astype(float))
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        first, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        return convex_hull(model.mesh_vert[first:first + count])
    return None


def convex_hull(points: FloatArray) -> coal.Convex:
    """The convex hull of ``points`` (n, 3) [m] as a Coal shape (Coal's own Qhull)."""
    vertices = coal.StdVec_Vec3s()
    for vertex in np.asarray(points, dtype=float):
        vertices.append(vertex)
    hull: coal.Convex = coal.Convex.convexHull(vertices, True, None)
    return hull
