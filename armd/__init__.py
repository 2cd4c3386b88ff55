"""armd: a robot-arm control daemon.

A fixed-rate control loop streams jerk-limited (Ruckig) setpoints to a MuJoCo
simulation or a servo bus; Pinocchio gives the kinematics; everything else
talks to it over zenoh with msgpack payloads.  See README.md.
"""

__version__ = "0.1.0"
