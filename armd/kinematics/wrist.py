"""Spherical wrists, found in the model, and their closed-form IK.

A 6-joint chain whose last three revolute axes meet in one point (the wrist
centre) splits in two (Pieper): the first three joints alone place the wrist
centre, and, the arm placed, the last three alone turn the tool, in closed
form (Paden–Kahan subproblems 2 and 1).  When the first two axes meet too (a
shoulder like a PUMA's or desk6's) the arm has a closed form as well
(subproblems 3 and 2): every solution of a pose, up to 4 arms x 2 wrists,
comes out in a few dozen microseconds.

:class:`SphericalWrist` finds both from the Jacobian (product of exponentials
at the zero configuration, checked on random configurations), so any model
that has them, MJCF or URDF, gets them, and a model without gets ``None``.

Three-vectors are tuples of floats here: ``np.cross`` and the like cost
microseconds each, more than the arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from armd.kinematics.model import Kinematics
from armd.robot import FloatArray

IntArray = npt.NDArray[np.intp]
Vec = tuple[float, float, float]

#: Largest distance between two axes accepted as meeting [m].
MEET_TOLERANCE = 1e-9
#: Random configurations on which the product of exponentials must match the FK.
CHECKS = 20


class SphericalWrist:
    """The last three joints of a 6-joint chain, turning about one point.

    Built by :meth:`detect`.  Axes and points are those of the zero configuration.

    Attributes:
        arm: joint indices (armd order) of the three joints before the wrist, base first.
        wrist: joint indices of the three wrist joints, base first.
        offset: the wrist centre in the frame's own axes, from its origin [m].
        shoulder: where the first two axes meet [m], or None (no closed-form arm).
    """

    def __init__(self, arm: IntArray, wrist: IntArray, offset: FloatArray,
                 rotation0: FloatArray, axes: list[Vec], points: list[Vec],
                 center0: Vec, shoulder: Vec | None) -> None:
        self.arm = arm
        self.wrist = wrist
        self.offset = offset
        self.shoulder = shoulder
        self._rotation0 = rotation0
        self._axes = axes
        self._points = points
        self._center0 = center0
        self._axis_arrays = [np.array(axis) for axis in axes]
        self._perpendicular = _perpendicular(axes[5])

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
        robot = kinematics.robot
        zero = np.zeros(robot.dof)
        p0, rotation0, jac = (x.copy() for x in kinematics.placement_and_jacobian(zero, frame_id))
        w, v = jac[3:, chain], jac[:3, chain]
        if np.any(np.abs(np.linalg.norm(w, axis=0) - 1.0) > 1e-9):
            return None  # a joint that is not revolute
        # Joint i turns about the line through p + w_i x v_i (v_i: the frame origin's velocity).
        axes = [_vec(w[:, i]) for i in range(6)]
        points = [_vec(p0 + np.cross(w[:, i], v[:, i])) for i in range(6)]
        center = _meeting_point(axes[3:], points[3:])
        if center is None:
            return None
        offset = rotation0.T @ (np.array(center) - p0)
        shoulder = _meeting_point(axes[:2], points[:2])
        wrist = cls(chain[:3], chain[3:], offset, rotation0, axes, points, center, shoulder)
        rng = np.random.default_rng(2024)
        for q in rng.uniform(robot.lower, robot.upper, size=(CHECKS, robot.dof)):
            p, rotation = kinematics.placement(q, frame_id)
            center_q = wrist.center(p, rotation)
            if (np.abs(wrist.rotation(q) - rotation).max() > 1e-9
                    or np.linalg.norm(wrist.arm_center(q[wrist.arm]) - center_q) > 1e-9):
                return None  # not the chain the product of exponentials describes
            q_other = q.copy()
            q_other[wrist.wrist] = rng.uniform(robot.lower, robot.upper)[wrist.wrist]
            if np.linalg.norm(wrist.center(*kinematics.placement(q_other, frame_id))
                              - center_q) > 1e-9:
                return None
        return wrist

    # -- the wrist centre ---------------------------------------------------------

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

    def arm_center(self, arm: FloatArray) -> FloatArray:
        """The wrist centre [m] with the arm joints at ``arm`` [rad] (product of exponentials)."""
        c = self._center0
        for i in (2, 1, 0):
            c = _turn_about(self._axes[i], self._points[i], float(arm[i]), c)
        return np.array(c)

    # -- orientation --------------------------------------------------------------

    def rotation(self, q: FloatArray) -> FloatArray:
        """The frame's rotation at joint positions ``q`` [rad] (product of exponentials)."""
        rotation: FloatArray = self._arm_rotation(q[self.arm]) @ self._wrist_rotation(
            q[self.wrist]) @ self._rotation0
        return rotation

    def _arm_rotation(self, arm: FloatArray) -> FloatArray:
        a = self._axis_arrays
        rotation: FloatArray = (pin.exp3(a[0] * float(arm[0])) @ pin.exp3(a[1] * float(arm[1]))
                                @ pin.exp3(a[2] * float(arm[2])))
        return rotation

    def _wrist_rotation(self, angles: FloatArray) -> FloatArray:
        a = self._axis_arrays
        rotation: FloatArray = (pin.exp3(a[3] * float(angles[0]))
                                @ pin.exp3(a[4] * float(angles[1]))
                                @ pin.exp3(a[5] * float(angles[2])))
        return rotation

    def wrist_solutions(self, arm: FloatArray, rotation: FloatArray,
                        near_first: float) -> list[FloatArray]:
        """Wrist angles [rad] that turn the frame to ``rotation``, the arm at ``arm`` [rad].

        Returns:
            Up to two rows of three angles in (-pi, pi], for ``self.wrist``;
            at the wrist singularity (first and last axes aligned) one, the
            first wrist joint at ``near_first`` [rad].
        """
        w1, w2, w3 = self._axes[3:]
        goal = self._arm_rotation(arm).T @ rotation @ self._rotation0.T
        # exp(w1 t1) exp(w2 t2) exp(w3 t3) = goal, all axes through the centre.
        v = _vec(goal @ self._axis_arrays[5])
        solutions = []
        for z in _subproblem2(w1, w2, w3, v):
            if _norm(_reject(z, w1)) < 1e-9:  # w3 turned onto w1: t1 is free
                first = near_first
                z = _turn(w1, -first, v)
            else:
                first = _subproblem1(w1, z, v)
            second = _subproblem1(w2, w3, z)
            rest = (pin.exp3(self._axis_arrays[4] * -second)
                    @ pin.exp3(self._axis_arrays[3] * -first) @ goal)
            turned = _vec(rest @ np.array(self._perpendicular))
            third = _subproblem1(w3, self._perpendicular, turned)
            solutions.append(np.array([first, second, third]))
        return solutions

    # -- every solution -----------------------------------------------------------

    def arm_solutions(self, center: FloatArray, near_first: float) -> list[FloatArray]:
        """Arm angles [rad] that put the wrist centre at ``center`` [m] (needs ``shoulder``).

        The distance from the shoulder to the centre depends on the third
        joint alone (subproblem 3); the first two then turn the centre into
        place (subproblem 2).  With the centre on the first axis, the first
        joint is free and kept at ``near_first`` [rad].

        Returns:
            Up to four rows of three angles in (-pi, pi]; none out of reach.
        """
        assert self.shoulder is not None
        w1, w2, w3 = self._axes[:3]
        s = self.shoulder
        target = _sub(_vec(center), s)
        solutions = []
        for third in _subproblem3(w3, self._points[2], self._center0, s, _norm(target)):
            u = _sub(_turn_about(w3, self._points[2], third, self._center0), s)
            for z in _subproblem2(w1, w2, u, target):
                if _norm(_reject(z, w1)) < 1e-9 * max(_norm(target), 1e-3):
                    first = near_first
                    z = _turn(w1, -first, target)
                else:
                    first = _subproblem1(w1, z, target)
                solutions.append(np.array([first, _subproblem1(w2, u, z), third]))
        return solutions

    def solutions(self, p: FloatArray, rotation: FloatArray, near: FloatArray,
                  lower: FloatArray, upper: FloatArray) -> list[FloatArray]:
        """Every joint vector within [lower, upper] reaching the pose, nearest ``near`` first.

        Needs ``shoulder``.  Joints outside the chain keep ``near``'s values;
        angles are shifted by whole turns towards ``near``.

        Args:
            p: the frame's position [m].
            rotation: the frame's rotation.
            near: the seed [rad].
            lower: joint lower limits [rad].
            upper: joint upper limits [rad].
        """
        arm_index, wrist_index = self.arm, self.wrist
        found = []
        for arm in self.arm_solutions(self.center(p, rotation), float(near[arm_index[0]])):
            arm_q = within_limits(arm, lower[arm_index], upper[arm_index], near[arm_index])
            if arm_q is None:
                continue
            for angles in self.wrist_solutions(arm_q, rotation, float(near[wrist_index[0]])):
                wrist_q = within_limits(angles, lower[wrist_index], upper[wrist_index],
                                        near[wrist_index])
                if wrist_q is None:
                    continue
                q = near.copy()
                q[arm_index] = arm_q
                q[wrist_index] = wrist_q
                found.append(q)
        found.sort(key=lambda q: float(np.sum((q - near) ** 2)))
        return found


def within_limits(angles: FloatArray, lower: FloatArray, upper: FloatArray,
                  near: FloatArray) -> FloatArray | None:
    """Angles shifted by whole turns into [lower, upper], nearest ``near`` [rad]; None if not."""
    out = []
    for angle, low, high, ref in zip(angles.tolist(), lower.tolist(), upper.tolist(),
                                     near.tolist(), strict=True):
        best = None
        k = math.ceil((low - angle) / math.tau - 1e-12)
        while angle + k * math.tau <= high + 1e-12:
            candidate = min(max(angle + k * math.tau, low), high)
            if best is None or abs(candidate - ref) < abs(best - ref):
                best = candidate
            k += 1
        if best is None:
            return None
        out.append(best)
    return np.array(out)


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


def _meeting_point(axes: list[Vec], points: list[Vec]) -> Vec | None:
    """The point where all the lines (axis, point) meet, or None (parallel or skew)."""
    rows, rhs = [], []
    for w, r in zip(axes, points, strict=True):  # x on the line: w x (x - r) = 0
        skew = _skew(w)
        rows.append(skew)
        rhs.append(skew @ np.array(r))
    a, b = np.vstack(rows), np.concatenate(rhs)
    if np.linalg.matrix_rank(a, tol=1e-6) < 3:
        return None  # parallel axes: no single point
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    if np.linalg.norm(a @ x - b) > MEET_TOLERANCE:
        return None
    return _vec(x)


def _skew(v: Vec) -> FloatArray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _vec(a: FloatArray) -> Vec:
    x, y, z = (float(c) for c in a)
    return (x, y, z)


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a: Vec, b: Vec) -> Vec:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _norm(a: Vec) -> float:
    return math.sqrt(_dot(a, a))


def _reject(a: Vec, w: Vec) -> Vec:
    """``a`` less its component along unit ``w``."""
    k = _dot(w, a)
    return (a[0] - k * w[0], a[1] - k * w[1], a[2] - k * w[2])


def _turn(w: Vec, angle: float, a: Vec) -> Vec:
    """``a`` turned by ``angle`` [rad] about unit axis ``w`` through 0 (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    k = _dot(w, a) * (1.0 - c)
    x = _cross(w, a)
    return (a[0] * c + x[0] * s + w[0] * k, a[1] * c + x[1] * s + w[1] * k,
            a[2] * c + x[2] * s + w[2] * k)


def _turn_about(w: Vec, r: Vec, angle: float, a: Vec) -> Vec:
    """Point ``a`` turned by ``angle`` [rad] about the line through ``r`` along unit ``w``."""
    t = _turn(w, angle, _sub(a, r))
    return (t[0] + r[0], t[1] + r[1], t[2] + r[2])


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

    Returns two, or one when they coincide, or when no turn of the axes maps
    ``u`` onto ``v`` (|u| = |v| assumed) the nearest; none for parallel axes.
    """
    c = _dot(w1, w2)
    den = c * c - 1.0
    if abs(den) < 1e-12:
        return []
    a2, b1 = _dot(w2, u), _dot(w1, v)
    alpha = (c * a2 - b1) / den
    beta = (c * b1 - a2) / den
    cross = _cross(w1, w2)
    base = (alpha * w1[0] + beta * w2[0], alpha * w1[1] + beta * w2[1],
            alpha * w1[2] + beta * w2[2])
    gamma2 = (_dot(u, u) - _dot(base, base)) / _dot(cross, cross)
    if gamma2 <= 0.0:
        return [base]
    gamma = math.sqrt(gamma2)
    return [(base[0] + gamma * cross[0], base[1] + gamma * cross[1], base[2] + gamma * cross[2]),
            (base[0] - gamma * cross[0], base[1] - gamma * cross[1], base[2] - gamma * cross[2])]


def _subproblem3(w: Vec, r: Vec, p: Vec, q: Vec, delta: float) -> list[float]:
    """Angles [rad] turning point ``p`` about the line (r, w) to ``delta`` [m] from point ``q``.

    Paden–Kahan subproblem 3: none when no turn reaches that distance, one
    when it is just reached.
    """
    u, v = _sub(p, r), _sub(q, r)
    along = _dot(w, _sub(u, v))
    u, v = _reject(u, w), _reject(v, w)
    nu, nv = _norm(u), _norm(v)
    if nu < 1e-12 or nv < 1e-12:
        return []  # the distance does not change with the angle
    theta = math.atan2(_dot(w, _cross(u, v)), _dot(u, v))
    cos = (nu * nu + nv * nv - (delta * delta - along * along)) / (2.0 * nu * nv)
    if cos > 1.0 + 1e-9 or cos < -1.0 - 1e-9:
        return []
    phi = math.acos(min(max(cos, -1.0), 1.0))
    if phi < 1e-9:
        return [theta]
    return [theta - phi, theta + phi]
