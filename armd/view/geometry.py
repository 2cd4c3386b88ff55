"""The robot's shapes, from the very model the simulator compiles, posed at any joints.

Every drawn geom of the robot's MuJoCo model
(:func:`armd.backends.model.compile_model`: MJCF as written, a URDF with its
meshes, COLLADA ones included) becomes a triangle mesh in its own frame:
meshes as they are, boxes, spheres, capsules, cylinders and ellipsoids
tessellated with trimesh.  Drawn are a URDF link's visuals (its collision
shapes when it has none) and an MJCF's geoms of groups 0-2, as MuJoCo's
viewer shows them.  Planes (a floor) are left out: a viewer draws its own.
:meth:`RobotGeometry.poses` places every part at given joint positions with
MuJoCo's forward kinematics, so what a viewer shows is what the simulator
simulates.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from armd.backends.model import compile_model
from armd.robot import FloatArray, Robot

#: Facets of tessellated round shapes (per full turn).
SECTIONS = 24


@dataclass(frozen=True)
class Part:
    """One geom, as a triangle mesh in its own frame.

    Attributes:
        name: a name unique in the robot (its geom's, or ``geom<k>``).
        vertices: (n, 3) [m].
        faces: (m, 3) vertex indices.
        color: RGB, 0-255.
        opacity: 0 (invisible) to 1.
    """

    name: str
    vertices: FloatArray
    faces: np.ndarray
    color: tuple[int, int, int]
    opacity: float


class RobotGeometry:
    """The robot's parts, and where they are at joint positions ``q``.

    Args:
        robot: the robot (its model is compiled here, as the simulator does).
    """

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self._model = compile_model(robot)
        self._data = mujoco.MjData(self._model)
        joints = [self._model.joint(name) for name in robot.joint_names]
        self._qpos = np.array([joint.qposadr[0] for joint in joints])
        #: Per joint: True for a sliding joint (metres), False for a hinge (radians).
        self.linear = tuple(int(joint.type[0]) == mujoco.mjtJoint.mjJNT_SLIDE for joint in joints)
        self._geoms: list[int] = []
        self.parts: list[Part] = []
        urdf = robot.model_path.suffix.lower() == ".urdf"
        for geom in _drawn_geoms(self._model, urdf):
            mesh = _mesh(self._model, geom)
            if mesh is None:
                continue
            rgba = self._model.geom_rgba[geom]
            if rgba[3] <= 0:
                continue  # an invisible geom (collision only)
            name = self._model.geom(geom).name or f"geom{geom}"
            self.parts.append(Part(name, np.asarray(mesh.vertices, dtype=float),
                                   np.asarray(mesh.faces, dtype=np.int32),
                                   tuple(int(255 * c) for c in rgba[:3]),  # type: ignore[arg-type]
                                   float(rgba[3])))
            self._geoms.append(geom)

    def bounds(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The corners (lowest, highest x, y, z) [m] of the box around every part at ``q``."""
        corners = [_placed(part.vertices, p, wxyz) for part, (p, wxyz)
                   in zip(self.parts, self.poses(q), strict=True)]
        points = np.concatenate(corners)
        return points.min(axis=0), points.max(axis=0)

    def poses(self, q: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
        """Each part's place at joints ``q`` [rad]: (position [m], quaternion wxyz), in order."""
        data = self._data
        data.qpos[self._qpos] = q
        mujoco.mj_kinematics(self._model, data)
        placed = []
        for geom in self._geoms:
            wxyz = np.empty(4)
            mujoco.mju_mat2Quat(wxyz, data.geom_xmat[geom])
            placed.append((data.geom_xpos[geom].copy(), wxyz))
        return placed


#: MuJoCo's group of the geoms it makes from a URDF's ``<visual>`` (``<collision>``: group 0).
URDF_VISUAL_GROUP = 1
#: The geom groups MuJoCo's own viewer draws by default (MJCF files put collision-only
#: geoms in higher ones).
SHOWN_GROUPS = 3


def _drawn_geoms(model: mujoco.MjModel, urdf: bool) -> list[int]:
    """The geoms a viewer draws: a URDF link's visuals (its collision shapes if it has none)."""
    groups, bodies = model.geom_group, model.geom_bodyid
    if not urdf:
        return [geom for geom in range(model.ngeom) if groups[geom] < SHOWN_GROUPS]
    with_visuals = {bodies[geom] for geom in range(model.ngeom)
                    if groups[geom] == URDF_VISUAL_GROUP}
    return [geom for geom in range(model.ngeom)
            if groups[geom] == URDF_VISUAL_GROUP or bodies[geom] not in with_visuals]


def _mesh(model: mujoco.MjModel, geom: int) -> trimesh.Trimesh | None:
    """Geom ``geom`` as a triangle mesh in its frame, or None for a plane or an unknown type."""
    kind, size = model.geom_type[geom], model.geom_size[geom]
    shape: trimesh.Trimesh
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh_id = model.geom_dataid[geom]
        first, count = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        face, faces = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        shape = trimesh.Trimesh(model.mesh_vert[first:first + count],
                                model.mesh_face[face:face + faces], process=False)
    elif kind == mujoco.mjtGeom.mjGEOM_BOX:
        shape = trimesh.creation.box(extents=2 * size)
    elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        shape = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        shape = trimesh.creation.capsule(height=2 * size[1], radius=size[0],
                                         count=[SECTIONS, SECTIONS])
    elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        shape = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=SECTIONS)
    elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        shape = trimesh.Trimesh(sphere.vertices * size, sphere.faces, process=False)
    else:
        return None
    return shape


def _placed(vertices: FloatArray, p: FloatArray, wxyz: FloatArray) -> FloatArray:
    """``vertices`` [m] moved by the rotation ``wxyz`` and then by ``p`` [m]."""
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, wxyz)
    return np.asarray(vertices @ rotation.reshape(3, 3).T + p)
