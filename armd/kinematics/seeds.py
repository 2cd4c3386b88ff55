"""Restart seeds for IK: sampled configurations whose tool poses lie nearest the target.

A random restart lands in the right branch of a hard target only now and
then: on a 7-joint arm a target the seed attempt misses took 2 to 17 random
restarts.  A configuration whose tool already sits near the target is in its
branch far more often.  :class:`SeedTable` samples configurations uniformly
within the joint limits once, keeps their tool poses as feature rows, and
answers with the configurations nearest a target: position scaled by the
arm's reach, and the rotation (or the tool axis) weighted by
:data:`ROTATION_WEIGHT`.

Measured on the UR5 and Panda URDFs (3000 random reachable targets from the
mid-limits seed, iterations to success without a time budget): the share
solved within 50 LM iterations rose from 97.7 to 99.7 % (UR5) and 95.7 to
99.7 % (Panda) with 8 such seeds tried before random ones.
"""

from __future__ import annotations

import numpy as np

from armd.kinematics.model import Kinematics
from armd.robot import FloatArray

#: Configurations sampled (about 5 MB for a 7-joint arm, built in a few 100 ms).
SAMPLES = 16384
#: Weight of a rotation-matrix (or tool-axis) entry against the position / reach.
ROTATION_WEIGHT = 0.22


class SeedTable:
    """Sampled configurations of one frame, searched by the frame's pose.

    Args:
        kinematics: the solver's kinematics.
        frame_id: the frame whose pose is searched.
        reach: the arm's reach [m], the scale of positions.
        samples: configurations to sample.
        seed: seed of the sampling, for repeatable tables.
    """

    def __init__(self, kinematics: Kinematics, frame_id: int, reach: float,
                 samples: int = SAMPLES, seed: int = 0x5EED) -> None:
        robot = kinematics.robot
        rng = np.random.default_rng(seed)
        self.q = rng.uniform(robot.lower, robot.upper, size=(samples, robot.dof))
        self._scale = 1.0 / max(reach, 1e-9)
        positions = np.empty((samples, 3))
        rotations = np.empty((samples, 9))
        for i, q in enumerate(self.q):
            positions[i], rotation = kinematics.placement(q, frame_id)
            rotations[i] = rotation.ravel()
        positions *= self._scale
        rotations *= ROTATION_WEIGHT
        # float32: a seed needs no more, and the search reads half the memory.
        self._features = {
            "pose": np.hstack((positions, rotations), dtype=np.float32),
            "axis": np.hstack((positions, rotations[:, 2::3]), dtype=np.float32),  # z column
            "position": positions.astype(np.float32),
        }
        self._norms = {mode: np.einsum("ij,ij->i", f, f) for mode, f in self._features.items()}

    def nearest(self, mode: str, p: FloatArray, rotation: FloatArray | None,
                count: int) -> FloatArray:
        """The ``count`` configurations whose poses lie nearest the target, nearest first.

        Args:
            mode: ``pose``, ``axis`` or ``position``.
            p: the target position [m].
            rotation: the target rotation (3x3); unused in ``position`` mode.
            count: how many configurations.

        Returns:
            Configurations [rad], shape (count, dof).
        """
        wanted = p * self._scale
        if mode != "position":
            assert rotation is not None
            turn = rotation.ravel() if mode == "pose" else rotation[:, 2]
            wanted = np.concatenate((wanted, ROTATION_WEIGHT * turn))
        distance = self._norms[mode] - 2.0 * self._features[mode].dot(wanted.astype(np.float32))
        count = min(count, len(distance))
        nearest = np.argpartition(distance, count - 1)[:count]
        ordered: FloatArray = self.q[nearest[np.argsort(distance[nearest])]]
        return ordered
