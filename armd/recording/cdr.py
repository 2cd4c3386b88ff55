"""The two ROS 2 messages a recording carries, encoded as ROS 2 does: CDR.

``sensor_msgs/msg/JointState`` (the joints, as ``ros2 bag``, Foxglove and
PlotJuggler show them) and ``tf2_msgs/msg/TFMessage`` (the tool's pose in the
base frame).  Each is a little-endian XCDR1 stream after its 4-byte
encapsulation header; every primitive is aligned to its own size, counted from
the end of that header; a string is its length with the terminating NUL, its
bytes and the NUL; a sequence is its length, then its elements.  The message
definitions below are the schemas a reader needs (``ros2msg``: the message,
then each nested type after a line of ``=``).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

#: Little-endian CDR, no options.
ENCAPSULATION = b"\x00\x01\x00\x00"

JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

_SEPARATOR = "=" * 80
_HEADER = """\
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id"""
_TIME = """\
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec"""

#: The schema text of each message type (ROS 2's ``.msg`` definitions, nested types after).
DEFINITIONS = {
    JOINT_STATE: "\n".join([
        "std_msgs/Header header",
        "string[] name",
        "float64[] position",
        "float64[] velocity",
        "float64[] effort",
        _SEPARATOR, _HEADER, _SEPARATOR, _TIME]),
    TF_MESSAGE: "\n".join([
        "geometry_msgs/TransformStamped[] transforms",
        _SEPARATOR,
        "MSG: geometry_msgs/TransformStamped",
        "std_msgs/Header header",
        "string child_frame_id",
        "Transform transform",
        _SEPARATOR,
        "MSG: geometry_msgs/Transform",
        "Vector3 translation",
        "Quaternion rotation",
        _SEPARATOR,
        "MSG: geometry_msgs/Vector3",
        "float64 x", "float64 y", "float64 z",
        _SEPARATOR,
        "MSG: geometry_msgs/Quaternion",
        "float64 x", "float64 y", "float64 z", "float64 w",
        _SEPARATOR, _HEADER, _SEPARATOR, _TIME]),
}


class _Cdr:
    """A CDR stream being written."""

    def __init__(self) -> None:
        self.data = bytearray(ENCAPSULATION)

    def _align(self, size: int) -> None:
        self.data += b"\x00" * (-(len(self.data) - len(ENCAPSULATION)) % size)

    def uint32(self, value: int) -> None:
        self._align(4)
        self.data += struct.pack("<I", value)

    def stamp(self, ns: int) -> None:
        """A ``builtin_interfaces/Time`` of ``ns`` [ns since the epoch]."""
        self._align(4)
        self.data += struct.pack("<iI", ns // 1_000_000_000, ns % 1_000_000_000)

    def string(self, text: str) -> None:
        raw = text.encode()
        self.uint32(len(raw) + 1)
        self.data += raw + b"\x00"

    def strings(self, texts: Sequence[str]) -> None:
        self.uint32(len(texts))
        for text in texts:
            self.string(text)

    def doubles(self, values: Sequence[float], counted: bool = True) -> None:
        """float64s: a sequence (its length first), or a fixed group when not ``counted``."""
        if counted:
            self.uint32(len(values))
        if values:
            self._align(8)
            self.data += struct.pack(f"<{len(values)}d", *values)


def joint_state(stamp_ns: int, frame: str, names: Sequence[str], position: Sequence[float],
                velocity: Sequence[float], effort: Sequence[float] = ()) -> bytes:
    """A ``sensor_msgs/msg/JointState`` [ns since the epoch, rad, rad/s, N·m]."""
    cdr = _Cdr()
    cdr.stamp(stamp_ns)
    cdr.string(frame)
    cdr.strings(names)
    cdr.doubles(position)
    cdr.doubles(velocity)
    cdr.doubles(effort)
    return bytes(cdr.data)


def transform(stamp_ns: int, parent: str, child: str, p: Sequence[float],
              quat_xyzw: Sequence[float]) -> bytes:
    """A ``tf2_msgs/msg/TFMessage`` of one transform: ``child`` in ``parent`` [ns, m]."""
    cdr = _Cdr()
    cdr.uint32(1)
    cdr.stamp(stamp_ns)
    cdr.string(parent)
    cdr.string(child)
    cdr.doubles(p, counted=False)
    cdr.doubles(quat_xyzw, counted=False)
    return bytes(cdr.data)
