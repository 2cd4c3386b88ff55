"""The scene: objects beside the arm (a box on the table, a fixture), in the base frame.

A scene request is ``{"add": OBJECT}``, ``{"remove": ID}``, ``{"clear": true}``
or ``{}`` (list); an object is ``{"id", "shape", "size", "p", "quat_xyzw"?}``
with ``shape`` one of ``box`` (``size`` = x, y, z extents [m]), ``sphere``
(radius [m]), ``cylinder`` (radius, length along its z [m]) or ``mesh`` (a
``path`` to a mesh file trimesh reads, ``size`` = one scale factor; the
shape is its convex hull).  Every bad field gets an error naming it.  The
scene is kept in a JSON file so that it survives a restart.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import coal
import numpy as np
import pinocchio as pin

from armd.collision.model import SCENE, Shape, convex_hull
from armd.errors import RequestError

log = logging.getLogger(__name__)

#: Shapes and how many sizes each takes.
SIZES = {"box": 3, "sphere": 1, "cylinder": 2, "mesh": 1}
#: The most objects a scene holds.
MAX_OBJECTS = 64
#: The largest size or coordinate accepted [m].
MAX_EXTENT = 10.0
MAX_ID = 64
#: The largest mesh file read [bytes].
MAX_MESH_BYTES = 16 << 20
FIELDS = {"id", "shape", "size", "p", "quat_xyzw", "path"}


@dataclass(frozen=True)
class SceneObject:
    """One object of the scene, validated.

    Attributes:
        id: its name, unique in the scene.
        shape: ``box``, ``sphere``, ``cylinder`` or ``mesh``.
        size: its sizes [m] (a mesh: its scale).
        p: its position in the base frame [m].
        quat_xyzw: its orientation (unit quaternion).
        path: a mesh's file, else empty.
    """

    id: str
    shape: str
    size: tuple[float, ...]
    p: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    path: str = ""

    def to_wire(self) -> dict[str, Any]:
        """The object as the scene's reply lists it."""
        wire = asdict(self)
        if not self.path:
            del wire["path"]
        return wire

    def shape_of(self) -> Shape:
        """Its Coal shape, placed in the base frame (a mesh: read and hulled now).

        Raises:
            RequestError: a mesh file that cannot be read.
        """
        placement = pin.XYZQUATToSE3(np.array([*self.p, *self.quat_xyzw]))
        name = f"{SCENE}{self.id}"
        return Shape(name, name, _geometry(self), placement)


def parse_request(message: Any) -> tuple[str, Any]:
    """A scene request as (verb, value): ``add`` and its object, ``remove`` and an id, or not.

    The verbs: ``add`` (a :class:`SceneObject`), ``remove`` (an id), ``clear``
    and ``list`` (None).

    Raises:
        RequestError: ``invalid`` or ``out_of_range``, naming the field.
    """
    if not isinstance(message, dict):
        raise RequestError("invalid", "a scene request is a map: {\"add\": OBJECT}, "
                           "{\"remove\": ID}, {\"clear\": true} or {}")
    if not message:
        return "list", None
    if len(message) != 1 or next(iter(message)) not in ("add", "remove", "clear"):
        raise RequestError("invalid", f"a scene request has one of add, remove, clear; got "
                           f"{', '.join(map(str, message))}")
    (verb, value), = message.items()
    if verb == "add":
        return "add", parse_object(value)
    if verb == "remove":
        return "remove", _id(value, "remove")
    if value is not True:
        raise RequestError("invalid", "clear must be true")
    return "clear", None


def parse_object(value: Any) -> SceneObject:
    """An object of an ``add`` request, validated.

    Raises:
        RequestError: ``invalid`` or ``out_of_range``, naming the field.
    """
    if not isinstance(value, dict):
        raise RequestError("invalid", "add takes an object: {\"id\", \"shape\", \"size\", \"p\", "
                           "\"quat_xyzw\"?}")
    unknown = sorted(map(str, set(value) - FIELDS))
    if unknown:
        raise RequestError("invalid", f"unknown field {unknown[0]!r} in a scene object; fields: "
                           f"{', '.join(sorted(FIELDS))}")
    shape = value.get("shape")
    if shape not in SIZES:
        raise RequestError("invalid", f"shape must be one of {', '.join(SIZES)}, got {shape!r}")
    size = _numbers(value.get("size"), "size", SIZES[shape])
    if any(not 0 < s <= MAX_EXTENT for s in size):
        raise RequestError("out_of_range", f"size = {list(size)}: each must be in (0, "
                           f"{MAX_EXTENT:g}] m")
    p = _numbers(value.get("p"), "p", 3)
    if any(abs(x) > MAX_EXTENT for x in p):
        raise RequestError("out_of_range", f"p = {list(p)}: each coordinate within "
                           f"±{MAX_EXTENT:g} m")
    quat = _numbers(value.get("quat_xyzw", [0.0, 0.0, 0.0, 1.0]), "quat_xyzw", 4)
    norm = math.sqrt(sum(c * c for c in quat))
    if abs(norm - 1.0) > 1e-3:
        raise RequestError("invalid", f"quat_xyzw must be a unit quaternion (norm {norm:.4g})")
    path = value.get("path", "")
    if (shape == "mesh") != bool(path) or not isinstance(path, str):
        raise RequestError("invalid", "a mesh takes a path to its file; other shapes none")
    found = SceneObject(_id(value.get("id"), "id"), shape, size, p,  # type: ignore[arg-type]
                        tuple(c / norm for c in quat), path)  # type: ignore[arg-type]
    found.shape_of()  # a mesh that cannot be read is refused now, not at the next goal
    return found


class Scene:
    """The scene's objects, kept in ``path`` (a JSON file) across restarts.

    Args:
        path: the file; read now if it exists (a damaged one is set aside and
            the scene starts empty, said in the log).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.objects: dict[str, SceneObject] = {}
        self.version = 0
        if path.exists():
            try:
                for item in json.loads(path.read_text())["objects"]:
                    found = parse_object(item)
                    self.objects[found.id] = found
            except (OSError, ValueError, KeyError, TypeError, RequestError) as exc:
                self.objects.clear()
                with contextlib.suppress(OSError):
                    path.replace(path.with_suffix(".damaged"))
                log.warning("the scene file %s could not be read (%s): set aside as .damaged; "
                            "the scene starts empty", path, exc)

    def apply(self, verb: str, value: Any) -> dict[str, Any]:
        """Carry out one parsed request; the scene after it.

        Raises:
            RequestError: removing an id that is not there, or one object too many.
        """
        if verb == "add":
            if value.id not in self.objects and len(self.objects) >= MAX_OBJECTS:
                raise RequestError("out_of_range", f"the scene holds at most {MAX_OBJECTS} "
                                   "objects")
            self.objects[value.id] = value
        elif verb == "remove":
            if value not in self.objects:
                raise RequestError("invalid", f"no object {value!r} in the scene; objects: "
                                   f"{', '.join(self.objects) or 'none'}")
            del self.objects[value]
        elif verb == "clear":
            self.objects.clear()
        if verb != "list":
            self.version += 1
            self._save()
        return self.to_wire()

    def to_wire(self) -> dict[str, Any]:
        """``{"objects": [...]}``."""
        return {"objects": [found.to_wire() for found in self.objects.values()]}

    def _save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=self.path.parent, delete=False,
                                         suffix=".tmp") as file:
            json.dump(self.to_wire(), file, indent=1)
            file.flush()
            os.fsync(file.fileno())
        Path(file.name).replace(self.path)


def scene_path(arm: str) -> Path:
    """Where arm ``arm``'s scene is kept: ``<folder>/<arm>.json``.

    The folder is ``$ARMD_SCENE_DIR``, else systemd's ``$STATE_DIRECTORY/scene``,
    else ``~/.local/state/armd/scene``.
    """
    if os.environ.get("ARMD_SCENE_DIR"):
        return Path(os.environ["ARMD_SCENE_DIR"]) / f"{arm}.json"
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    folder = Path(state) if state else Path.home() / ".local" / "state" / "armd"
    return folder / "scene" / f"{arm}.json"


def _geometry(found: SceneObject) -> coal.CollisionGeometry:
    size = found.size
    if found.shape == "box":
        return coal.Box(*size)
    if found.shape == "sphere":
        return coal.Sphere(size[0])
    if found.shape == "cylinder":
        return coal.Cylinder(size[0], size[1])
    file = Path(found.path)
    if not file.is_file() or file.stat().st_size > MAX_MESH_BYTES:
        raise RequestError("invalid", f"path: {found.path!r} is not a mesh file of at most "
                           f"{MAX_MESH_BYTES >> 20} MiB on the daemon's machine")
    import trimesh  # deferred: it brings SciPy (tens of MB) that only meshes need

    try:
        mesh = trimesh.load(found.path, force="mesh")
    except Exception as exc:  # trimesh raises many kinds
        raise RequestError("invalid", f"path: cannot read the mesh {found.path!r}: {exc}") from exc
    vertices = np.asarray(getattr(mesh, "vertices", ()), dtype=float)
    if len(vertices) < 4:
        raise RequestError("invalid", f"path: the mesh {found.path!r} has no volume")
    return convex_hull(vertices * size[0])


def _numbers(value: Any, field: str, count: int) -> tuple[float, ...]:
    if (not isinstance(value, list | tuple) or len(value) != count
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)):
        raise RequestError("invalid", f"{field} must be a list of {count} numbers, got "
                           f"{value!r}")
    if not all(math.isfinite(x) for x in value):
        raise RequestError("invalid", f"{field} = {list(value)} is not finite")
    return tuple(float(x) for x in value)


def _id(value: Any, field: str) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= MAX_ID:
        raise RequestError("invalid", f"{field} must be a name of 1 to {MAX_ID} characters, "
                           f"got {value!r}")
    return value
