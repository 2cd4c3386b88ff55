"""Kinematics on Pinocchio, loaded from the robot's single model file: FK, Jacobians, IK."""

from armd.kinematics.ik import MODES, IkOptions, IkResult, IkSolver, IkTarget
from armd.kinematics.model import Kinematics, Pose

__all__ = ["MODES", "IkOptions", "IkResult", "IkSolver", "IkTarget", "Kinematics", "Pose"]
