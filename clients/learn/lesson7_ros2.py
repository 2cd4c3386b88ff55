"""Lesson 7: the hand-off to ROS 2: a recording ROS 2 tools open, and where MoveIt fits.

armd needs no ROS, and a ROS 2 system can still use what armd does.
``armd record`` writes MCAP, the default file format of ``ros2 bag``: its
``/joint_states`` channel is a ``sensor_msgs/msg/JointState`` and ``/tf`` a
``tf2_msgs/msg/TFMessage``, in ROS 2's own encoding (CDR).  We record the arm
moving, then read the file back with ``mcap_ros2``, the reader ROS 2 tools
build on (no ROS installed).  On a ROS 2 machine:

    ros2 bag info lesson7.mcap
    ros2 bag play lesson7.mcap     # RViz shows the arm from /joint_states and /tf

MoveIt plans collision-free paths in ROS 2 and sends them to a controller; armd
plays that role for a desktop arm: a ROS 2 node can send MoveIt's joint path
to armd as stamped joint chunks (``stream.chunk``), and read back
``armd/<arm>/state``.  Start with armd alone; add ROS when you need its tools.

    python clients/learn/lesson7_ros2.py      # with `armd` running
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
from lesson import arguments, save
from matplotlib.figure import Figure
from mcap_ros2.reader import read_ros2_messages

from armd.client import Arm


def record_a_motion(arm: Arm, name: str, connect: str, path: str) -> None:
    """``armd record`` the arm while it moves two joints and comes back."""
    recorder = subprocess.Popen([sys.executable, "-m", "armd.cli", "record", "--arm", name,
                                 "--connect", connect, "--duration", "6", "-o", path],
                                stderr=subprocess.DEVNULL)
    time.sleep(2.0)  # the recorder is listening by then
    home = arm.state().q
    arm.move_joints(home + np.array([0.5, 0.3, -0.3, 0.0, 0.0, 0.0]), speed=0.6)
    arm.move_joints(home, speed=0.6)
    if recorder.wait(timeout=30) != 0:
        raise SystemExit("armd record failed")


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    args.out.mkdir(parents=True, exist_ok=True)
    path = str(args.out / "lesson7.mcap")
    with Arm(args.arm, args.connect) as arm:
        arm.home()
        record_a_motion(arm, args.arm, args.connect, path)

    times, positions, names = [], [], []
    for message in read_ros2_messages(path, topics=["/joint_states"]):
        joint_state = message.ros_msg  # a sensor_msgs/msg/JointState, as ROS 2 has it
        names = list(joint_state.name)
        times.append(joint_state.header.stamp.sec + 1e-9 * joint_state.header.stamp.nanosec)
        positions.append(list(joint_state.position))
    print(f"{path}: {len(times)} sensor_msgs/msg/JointState messages, joints {names}")
    tf = next(iter(read_ros2_messages(path, topics=["/tf"]))).ros_msg.transforms[0]
    print(f"/tf: {tf.header.frame_id} -> {tf.child_frame_id} at "
          f"({tf.transform.translation.x:.3f}, {tf.transform.translation.y:.3f}, "
          f"{tf.transform.translation.z:.3f}) m")

    t = np.array(times) - times[0]
    figure = Figure(figsize=(8, 4))
    axes = figure.add_subplot()
    for k, name in enumerate(names):
        axes.plot(t, [row[k] for row in positions], label=name)
    axes.set_xlabel("time [s] (header.stamp)")
    axes.set_ylabel("position [rad]")
    axes.legend(ncol=3)
    axes.set_title("Lesson 7: /joint_states, read as ROS 2 reads it")
    save(figure, args.out, "lesson7_joint_states.png")


if __name__ == "__main__":
    main()
