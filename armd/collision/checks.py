"""Goal checks, run in the kinematics worker: whether a planned motion comes too close to anything.

A joint goal (joint, home, or the joint motion a pose goal became) is planned
here with the loop's own planner, from the commanded state it will start
from, and sampled; a linear goal's path is checked as planned.  Either comes
back as ``None`` (clear) or as the contact: the two bodies, their distance,
when and where along the motion.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from armd.collision.model import CollisionModel, Contact
from armd.collision.pairs import collision_model
from armd.collision.scene import SceneObject
from armd.kinematics.service import worker_kinematics, worker_robot
from armd.robot import FloatArray
from armd.trajectory import KinematicLimits, Setpoint, TrajectoryPlanner

#: Time between the samples of a planned motion that are checked (the checks between
#: them are interpolated, finely enough for the margin) [s].
SAMPLE_PERIOD = 0.01

_model: CollisionModel | None = None
_with_scene: tuple[tuple[SceneObject, ...], CollisionModel] | None = None
_planner: TrajectoryPlanner | None = None


def worker_collision(scene: tuple[SceneObject, ...] = ()) -> CollisionModel:
    """The worker's collision model with ``scene`` (call in the worker only).

    Built on first use; the scene's shapes are added again only when it changed.
    """
    global _model, _with_scene
    if _model is None:
        _model = collision_model(worker_robot(), worker_kinematics())
    if not scene:
        return _model
    if _with_scene is None or _with_scene[0] != scene:
        _with_scene = (scene, _model.with_scene([found.shape_of() for found in scene]))
    return _with_scene[1]


def check_motion(start: tuple[tuple[float, ...], ...], target: tuple[float, ...],
                 speed: float, scene: tuple[SceneObject, ...] = ()) -> dict[str, Any] | None:
    """The contact of the motion the loop would plan from ``start`` (q, dq, ddq) to ``target``.

    Returns:
        None when the motion keeps the margin everywhere, else the contact's wire map.
    """
    global _planner
    if _planner is None:
        _planner = TrajectoryPlanner(KinematicLimits.of(worker_robot()))
    q, dq, ddq = (np.array(x, dtype=float) for x in start)
    motion = _planner.to_position(Setpoint(q, dq, ddq), np.array(target, dtype=float), 0.0,
                                  speed)
    times = np.append(np.arange(0.0, motion.duration, SAMPLE_PERIOD), motion.duration)
    rows = np.array([motion.sample(t).q for t in times])
    return check_path(rows, times, scene)


def check_path(rows: FloatArray, times: FloatArray,
               scene: tuple[SceneObject, ...] = ()) -> dict[str, Any] | None:
    """The first contact along joint ``rows`` [rad] reached at ``times`` [s], as a wire map."""
    model = worker_collision(scene)
    contact = model.first_contact(rows)
    return None if contact is None else contact_wire(model, contact, times)


def contact_wire(model: CollisionModel, contact: Contact, times: FloatArray) -> dict[str, Any]:
    """What a refused goal's error details say about its contact."""
    k = min(int(contact.at), len(times) - 2)
    when = float(times[k] + (contact.at - k) * (times[k + 1] - times[k])) if len(times) > 1 \
        else 0.0
    near = contact.nearest
    return {"bodies": list(near.bodies), "distance": round(near.distance, 6),
            "margin": model.margin, "time": round(when, 4),
            "fraction": round(when / float(times[-1]), 4) if times[-1] > 0 else 0.0,
            "q": [round(float(x), 6) for x in contact.q],
            "point": [round(float(x), 6) for x in near.points[0]]}


def describe(contact: dict[str, Any]) -> str:
    """A refusal's sentence: which bodies, how close, where along the motion."""
    a, b = contact["bodies"]
    distance = 1e3 * contact["distance"]
    how = (f"within {distance:.1f} mm of {b}" if distance >= 0
           else f"{-distance:.1f} mm into {b}")
    return (f"the motion would bring {a} {how} (margin {1e3 * contact['margin']:g} mm), "
            f"{contact['time']:.2f} s into it ({100 * contact['fraction']:.0f} % of the way)")
