"""Spherical wrists, found in the model, and their closed-form orientation IK.

A 6-joint chain whose last three revolute axes meet in one point (the wrist
centre) splits in two (Pieper): the first three joints alone place the wrist
centre, and, the arm placed, the last three alone turn the tool, in closed
form (Paden–Kahan subproblems 2 and 1).  :class:`SphericalWrist` finds such
a wrist from the Jacobian at random configurations, so any model that has
one (an MJCF or a URDF) gets it, and a model without one gets ``None``.

The IK solver uses it for its restarts: a 3-D search for the wrist centre
over the arm joints, then every wrist solution within the limits.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from armd.kinematics.model import Kinematics
from armd.robot import FloatArray

IntArray = npt.NDArray[np.intp]

#: Largest distance between a wrist axis and the wrist centre accepted as meeting [m].
MEET_TOLERANCE = 1e-9
#: Configurations on which the wrist axes must meet.
CHECKS = 20


class SphericalWrist:
    """The last three joints of a 6-joint chain, turning about one point.

    Args:
        arm: joint indices (armd order) of the three joints before the wrist,
            base first.
        wrist: joint indices of the three wrist joints, base first.
        offset: the wrist centre in the frame's own axes, from its origin [m].
    """

    def __init__(self, arm: IntArray, wrist: IntArray, offset: FloatArray) -> None:
        self.arm = arm
        self.wrist = wrist
        self.offset = offset

    @classmethod
    def detect(cls, kinematics: Kinematics, frame_id: int,
               moving: npt.NDArray[np.bool_]) -> SphericalWrist | None:
        """The frame's spherical wrist, or None when its chain has none.

        Args:
            kinematics: the robot's kinematics.
            frame_id: the frame the IK places.
            moving: which joints move that frame.
        """
        chain = _chain(kinematics, frame_id, moving)
        if chain is None or len(chain) != 6:
            return None
        arm, wrist = chain[:3], chain[3:]
        robot = kinematics.robot
        rng = np.random.default_rng(2024)
        offset = None
        for q in rng.uniform(robot.lower, robot.upper, size=(CHECKS, robot.dof)):
            _, rotation, jac = kinematics.placement_and_jacobian(q, frame_id)
            rotation = rotation.copy()
            v, w = jac[:3, wrist], jac[3:, wrist]
            if np.any(np.abs(np.linalg.norm(w, axis=0) - 1.0) > 1e-9):
                return None  # not revolute
            # The centre c = p + d moves with none of the wrist joints: v_i + w_i x d = 0.
            skew = np.vstack([_skew(w[:, i]) for i in range(3)])  # skew(w_i) d = w_i x d
            rhs = -v.T.reshape(-1)
            d, *_ = np.linalg.lstsq(skew, rhs, rcond=None)
            if np.linalg.norm(skew @ d - rhs) > MEET_TOLERANCE:
                return None  # the axes do not meet
            local = rotation.T @ d
            if offset is None:
                offset = local
            elif np.linalg.norm(local - offset) > MEET_TOLERANCE:
                return None
        if offset is None:
            return None
        return cls(arm, wrist, offset)

    def center(self, p: FloatArray, rotation: FloatArray) -> FloatArray:
        """The wrist centre [m] of a frame at ``p`` [m] turned by ``rotation``."""
        center: FloatArray = p + rotation @ self.offset
        return center

    def center_rows(self, p: FloatArray, rotation: FloatArray,
                    jac: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The wrist centre [m] and its Jacobian [m/rad] from the frame's (LOCAL_WORLD_ALIGNED).

        The wrist joints' columns come out zero: the centre is on their axes.
        """
        d = rotation @ self.offset
        x, y, z = d.tolist()
        skew = np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))
        rows: FloatArray = jac[:3] - skew @ jac[3:]
        return p + d, rows

    def wrist_solutions(self, kinematics: Kinematics, frame_id: int, q: FloatArray,
                        rotation: FloatArray) -> list[FloatArray]:
        """Wrist angles [rad] that turn the frame to ``rotation``, the arm as in ``q``.

        Returns:
            Up to two rows of three angles in (-pi, pi], for ``self.wrist``;
            near the wrist singularity (first and last axes aligned) one, with
            the first wrist joint kept as in ``q``.
        """
        zero = q.copy()
        zero[self.wrist] = 0.0
        _, rotation0, jac = kinematics.placement_and_jacobian(zero, frame_id)
        w1, w2, w3 = (tuple(axis) for axis in jac[3:, self.wrist].T.tolist())  # spatial axes
        goal = rotation @ rotation0.T  # exp(w1 t1) exp(w2 t2) exp(w3 t3) = goal
        v = tuple((goal @ np.array(w3)).tolist())
        solutions = []
        for z in _subproblem2(w1, w2, w3, v):
            if _norm(_reject(z, w1)) < 1e-7:  # w3 turned onto w1: t1 is free
                first = float(q[self.wrist[0]])
                z = tuple((pin.exp3(np.array(w1) * -first) @ np.array(v)).tolist())
            else:
                first = _subproblem1(w1, z, v)
            second = _subproblem1(w2, w3, z)
            rest = pin.exp3(np.array(w2) * -second) @ pin.exp3(np.array(w1) * -first) @ goal
            perpendicular = _perpendicular(w3)
            turned = tuple((rest @ np.array(perpendicular)).tolist())
            third = _subproblem1(w3, perpendicular, turned)
            solutions.append(np.array([first, second, third]))
        return solutions


def within_limits(angles: FloatArray, lower: FloatArray, upper: FloatArray,
                  near: FloatArray) -> FloatArray | None:
    """Angles shifted by whole turns into [lower, upper], nearest ``near`` [rad]; None if not."""
    out = np.empty(len(angles))
    for i, (angle, low, high, ref) in enumerate(zip(angles, lower, upper, near, strict=True)):
        turns = np.arange(math.ceil((low - angle) / math.tau - 1e-12),
                          math.floor((high - angle) / math.tau + 1e-12) + 1)
        if turns.size == 0:
            return None
        candidates = angle + math.tau * turns
        out[i] = np.clip(candidates[np.argmin(np.abs(candidates - ref))], low, high)
    return out


def _chain(kinematics: Kinematics, frame_id: int,
           moving: npt.NDArray[np.bool_]) -> IntArray | None:
    """Indices of the moving joints, base first, or None if they are not one serial chain."""
    model = kinematics.model
    path = []
    joint_id = int(model.frames[frame_id].parentJoint)
    while joint_id > 0:
        path.append(joint_id)
        joint_id = int(model.parents[joint_id])
    order = {joint_id: depth for depth, joint_id in enumerate(reversed(path))}
    names = kinematics.robot.joint_names
    indices = [i for i in range(len(names)) if moving[i]]
    depths = []
    for i in indices:
        depth = order.get(int(model.getJointId(names[i])))
        if depth is None:
            return None
        depths.append(depth)
    return np.array([indices[k] for k in np.argsort(depths)], dtype=np.intp)


Vec = tuple[float, ...]


def _skew(v: FloatArray) -> FloatArray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# Three-vectors as tuples of floats: np.cross and friends cost microseconds each.

def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a: Vec) -> float:
    return math.sqrt(_dot(a, a))


def _reject(a: Vec, w: Vec) -> Vec:
    """``a`` less its component along unit ``w``."""
    k = _dot(w, a)
    return (a[0] - k * w[0], a[1] - k * w[1], a[2] - k * w[2])


def _perpendicular(w: Vec) -> Vec:
    p = _cross(w, (1.0, 0.0, 0.0) if abs(w[0]) < 0.9 else (0.0, 1.0, 0.0))
    n = _norm(p)
    return (p[0] / n, p[1] / n, p[2] / n)


def _subproblem1(w: Vec, a: Vec, b: Vec) -> float:
    """Angle [rad] about unit axis ``w`` turning vector ``a`` towards ``b`` (Paden–Kahan 1)."""
    a, b = _reject(a, w), _reject(b, w)
    return math.atan2(_dot(w, _cross(a, b)), _dot(a, b))


def _subproblem2(w1: Vec, w2: Vec, u: Vec, v: Vec) -> list[Vec]:
    """Vectors z with exp(w2 t2) u = z = exp(-w1 t1) v (Paden–Kahan 2, axes through 0).

    Returns two, or one when the two coincide or when no turn of the axes maps
    unit ``u`` onto unit ``v`` (then the nearest).
    """
    c = _dot(w1, w2)
    den = c * c - 1.0
    if abs(den) < 1e-12:
        return []  # parallel axes: no spherical wrist
    a2, b1 = _dot(w2, u), _dot(w1, v)
    alpha = (c * a2 - b1) / den
    beta = (c * b1 - a2) / den
    cross = _cross(w1, w2)
    gamma2 = (_dot(u, u) - alpha * alpha - beta * beta - 2.0 * alpha * beta * c) / _dot(
        cross, cross)
    base = tuple(alpha * x + beta * y for x, y in zip(w1, w2, strict=True))
    if gamma2 <= 1e-14:
        n = _norm(base)
        return [tuple(x / n for x in base)] if n > 0 else []
    gamma = math.sqrt(gamma2)
    return [tuple(b + gamma * x for b, x in zip(base, cross, strict=True)),
            tuple(b - gamma * x for b, x in zip(base, cross, strict=True))]
