"""Kinematics on Pinocchio, loaded from the robot's single model file."""

from armd.kinematics.model import Kinematics, Pose

__all__ = ["Kinematics", "Pose"]
