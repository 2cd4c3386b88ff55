"""Meshes MuJoCo cannot decode itself: COLLADA (``.dae``), as ROS description packages ship.

MuJoCo reads STL, OBJ and MSH files only.  A ``.dae`` mesh of a URDF is read
with trimesh (and pycollada) and handed to MuJoCo as vertices and faces, in
metres (the file's ``<unit meter=...>`` applied).  When one cannot be read, the
geoms using it are dropped: the model keeps its collision meshes, and one log
line says so.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

log = logging.getLogger(__name__)

#: Mesh file suffixes converted here (MuJoCo has no decoder for them).
CONVERTED_SUFFIXES = (".dae",)
_UNITS = re.compile(r"^\s*([0-9.eE+-]+)\s*\*\s*meters?\s*$")


def load_foreign_meshes(spec: mujoco.MjSpec, meshdir: Path) -> int:
    """Replace the spec's COLLADA mesh files by their vertices and faces.

    Args:
        spec: a spec read from a URDF, not compiled yet.
        meshdir: folder that relative mesh paths are relative to.

    Returns:
        How many meshes were converted.
    """
    converted, failed = 0, []
    for mesh in list(spec.meshes):
        if not mesh.file.lower().endswith(CONVERTED_SUFFIXES):
            continue
        path = Path(mesh.file) if Path(mesh.file).is_absolute() else meshdir / mesh.file
        try:
            vertices, faces = read_mesh(path)
        except Exception as exc:  # any reader failure: fall back, never stop the robot
            failed.append((mesh, f"{path.name}: {exc}"))
            continue
        mesh.file = ""
        mesh.uservert = vertices.ravel().tolist()
        mesh.userface = faces.ravel().tolist()
        converted += 1
    if failed:
        _drop_meshes(spec, [mesh for mesh, _ in failed])
        log.warning("%d COLLADA visual mesh(es) could not be read (%s); the simulation shows "
                    "the collision meshes instead", len(failed), failed[0][1])
    return converted


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [m], shape (n, 3), and triangles, shape (m, 3), of a mesh file.

    Raises:
        ImportError: trimesh or pycollada is not installed.
        ValueError: the file holds no triangles.
        OSError: it cannot be read.
    """
    import trimesh  # deferred: only URDFs with COLLADA meshes need it

    mesh: Any = trimesh.load(str(path), force="mesh")
    vertices = np.asarray(mesh.vertices, dtype=float) * _unit_scale(mesh.metadata)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    if len(faces) == 0:
        raise ValueError("no triangles in it")
    return vertices, faces


def _unit_scale(metadata: dict[str, Any]) -> float:
    """Metres per file unit, from trimesh's ``units`` ("meters" or "0.001 * meters")."""
    units = str(metadata.get("units", "meters"))
    match = _UNITS.match(units)
    return float(match.group(1)) if match else 1.0


def _drop_meshes(spec: mujoco.MjSpec, meshes: list[Any]) -> None:
    names = {mesh.name for mesh in meshes}
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.meshname in names:
            spec.delete(geom)
    for mesh in meshes:
        spec.delete(mesh)
