"""Collision checking: the robot's bodies, a floor and a scene, as Coal shapes."""
