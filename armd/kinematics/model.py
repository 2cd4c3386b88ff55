"""Forward kinematics of a robot's frames with Pinocchio.

Pinocchio reads the same MJCF that MuJoCo simulates, sites becoming frames, so
the kinematics the daemon reports and the physics it drives cannot disagree.
Vectors in armd follow the joint order of ``robot.toml``; this module maps
them onto Pinocchio's configuration order once, at load.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from armd.errors import ConfigError
from armd.robot import FloatArray, Robot


class Pose(NamedTuple):
    """A frame's placement in the base frame.

    Attributes:
        p: position [m], shape (3,).
        quat_xyzw: orientation as a unit quaternion (x, y, z, w), shape (4,).
    """

    p: FloatArray
    quat_xyzw: FloatArray


class Kinematics:
    """FK of the robot's frames.

    Args:
        robot: the robot definition; its model file is loaded with Pinocchio.

    Raises:
        ConfigError: the model lacks a joint of ``robot.toml`` or the tool frame.
    """

    def __init__(self, robot: Robot) -> None:
        path = str(robot.model_path)
        urdf = robot.model_path.suffix.lower() == ".urdf"
        self.model = pin.buildModelFromUrdf(path) if urdf else pin.buildModelFromMJCF(path)
        self.data = self.model.createData()
        self.robot = robot
        self._q_index = np.array([self._q_index_of(name) for name in robot.joint_names])
        self._v_index = np.array([self._v_index_of(name) for name in robot.joint_names])
        self._q = pin.neutral(self.model)
        self._identity_order = bool(
            self.model.nq == len(self._q_index)
            and np.array_equal(self._q_index, np.arange(self.model.nq))
        )
        self._identity_columns = bool(
            self.model.nv == len(self._v_index)
            and np.array_equal(self._v_index, np.arange(self.model.nv))
        )
        # A run of consecutive indices (joints in model order, then a mimic
        # finger, say) is a slice: a view, far cheaper than a gather.
        self._q_slot = _as_slice(self._q_index)
        self._v_slot = _as_slice(self._v_index)
        self.tool_frame = robot.tool_frame
        self._tool_id = self.frame_id(robot.tool_frame)

    @property
    def tool_id(self) -> int:
        """Pinocchio id of the tool frame."""
        return self._tool_id

    @property
    def frames(self) -> list[str]:
        """Names of the model's frames, minus the universe."""
        return [f.name for f in self.model.frames if f.name != "universe"]

    def frame_id(self, name: str) -> int:
        """Pinocchio id of a frame.

        Raises:
            ConfigError: no such frame; the message lists the known ones.
        """
        if not self.model.existFrame(name):
            raise ConfigError(f"frame {name!r} is not in the model; frames: {self.frames}")
        return int(self.model.getFrameId(name))

    def fk(self, q: FloatArray, frame: str | None = None) -> Pose:
        """Pose of ``frame`` (default: the tool frame) at joint positions ``q`` [rad]."""
        frame_id = self._tool_id if frame is None else self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, self.configuration(q))
        placement = pin.updateFramePlacement(self.model, self.data, frame_id)
        xyz_quat = pin.SE3ToXYZQUAT(placement)  # (x, y, z, qx, qy, qz, qw)
        return Pose(xyz_quat[:3], xyz_quat[3:])

    def placement(self, q: FloatArray, frame_id: int) -> tuple[FloatArray, FloatArray]:
        """Position [m] and rotation matrix of a frame at joint positions ``q`` [rad]."""
        pin.forwardKinematics(self.model, self.data, self.configuration(q))
        placement = pin.updateFramePlacement(self.model, self.data, frame_id)
        return placement.translation.copy(), placement.rotation.copy()

    def placement_and_jacobian(
        self, q: FloatArray, frame_id: int
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position [m], rotation and Jacobian (see :meth:`jacobian`) in one pass."""
        full = pin.computeFrameJacobian(
            self.model, self.data, self.configuration(q), frame_id,
            pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        )  # also updates the joint placements
        placement = pin.updateFramePlacement(self.model, self.data, frame_id)
        jacobian = full if self._identity_columns else full[:, self._v_slot]
        return placement.translation, placement.rotation, jacobian

    def jacobian(self, q: FloatArray, frame_id: int) -> FloatArray:
        """Frame Jacobian at ``q`` [m/rad, 1], shape (6, dof).

        Rows are (vx, vy, vz, wx, wy, wz) in the base frame, at the frame's
        origin; columns in joint order.
        """
        return self.placement_and_jacobian(q, frame_id)[2]

    def configuration(self, q: FloatArray) -> FloatArray:
        """Pinocchio's configuration vector for joints ``q`` [rad] (a view; do not keep it)."""
        if self._identity_order:
            return q
        self._q[self._q_slot] = q
        configuration: FloatArray = self._q
        return configuration

    def _v_index_of(self, joint_name: str) -> int:
        return int(self.model.joints[self.model.getJointId(joint_name)].idx_v)

    def _q_index_of(self, joint_name: str) -> int:
        if not self.model.existJointName(joint_name):
            raise ConfigError(f"joint {joint_name!r} of robot.toml is not in the Pinocchio model")
        joint = self.model.joints[self.model.getJointId(joint_name)]
        if joint.nq != 1:
            raise ConfigError(
                f"joint {joint_name!r} has {joint.nq} coordinates; armd drives 1-DoF joints"
            )
        return int(joint.idx_q)


def _as_slice(index: npt.NDArray[np.int_]) -> slice | npt.NDArray[np.int_]:
    """``index`` as a slice when it is a run of consecutive integers, else as it is."""
    start = int(index[0]) if len(index) else 0
    if np.array_equal(index, np.arange(start, start + len(index))):
        return slice(start, start + len(index))
    return index
