"""The recording file: MCAP, with armd's own messages beside ROS 2's.

Channels:

- ``/armd/<arm>/state``, ``/event``, ``/stream``, ``/stop``: each message as it
  came over zenoh, msgpack (MCAP's well-known ``msgpack`` encoding, schema-less):
  exactly what the daemon published and clients sent.
- ``/joint_states``: ``sensor_msgs/msg/JointState`` in CDR, one per state
  sample: the measured joints (``position``, ``velocity``), stamped with the
  daemon's wall clock.
- ``/tf``: ``tf2_msgs/msg/TFMessage`` in CDR: the tool frame (``tool_frame``)
  in ``base`` at the measured joints.

A metadata record ``armd`` near the start carries the arm's name and its
``info`` (robot, joints and limits, frames) as JSON, so a recording says what
it is of.  Chunks of :data:`CHUNK_SIZE` bytes go to the file as they fill
(:meth:`RecordingWriter.flush` hands them to the operating system), so a
recorder killed outright leaves a file that reads up to its last whole chunk:
:func:`read_recording` reads records in order and stops, saying so, where the
file was cut.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from armd import __version__
from armd.recording import cdr
from armd.robot import FloatArray

#: Bytes of messages gathered before a chunk is compressed and written [bytes].
CHUNK_SIZE = 512 * 1024
#: armd's own channels, by the last part of their zenoh key.
ARMD_KEYS = ("state", "event", "stream", "stop")
#: The ROS 2 channels.
JOINT_STATES, TF = "/joint_states", "/tf"
#: The metadata record naming the arm.
METADATA = "armd"
#: MCAP's schema-less message encoding of armd's messages.
MSGPACK = "msgpack"
#: The frame poses are given in (armd's ``base``, as in twists and IK).
BASE_FRAME = "base"


def armd_topic(arm: str, key: str) -> str:
    """The channel of ``armd/<arm>/<key>``."""
    return f"/armd/{arm}/{key}"


class RecordingWriter:
    """Writes one arm's messages into an MCAP file.

    Args:
        path: the file (created or replaced).
        arm: the arm's name.
        info: its ``info`` map (for joint names, frames, limits).
    """

    def __init__(self, path: Path, arm: str, info: dict[str, Any]) -> None:
        self.path = path
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 (closed in close)
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=f"armd {__version__}")
        self._writer.add_metadata(METADATA, {"arm": arm, "info": json.dumps(info)})
        self._channels = {key: self._writer.register_channel(armd_topic(arm, key), MSGPACK, 0)
                          for key in ARMD_KEYS}
        self._ros = {topic: self._ros_channel(topic, name)
                     for topic, name in ((JOINT_STATES, cdr.JOINT_STATE), (TF, cdr.TF_MESSAGE))}
        self._names = [str(joint["name"]) for joint in info.get("joints", [])]
        self._tool = str(info.get("tool_frame", "tool"))
        self.counts = dict.fromkeys(ARMD_KEYS, 0)
        self.dropped = 0  # state samples missing, by their seq
        self._seq: int | None = None
        self._closed = False
        self._size = 0

    def _ros_channel(self, topic: str, message_type: str) -> int:
        schema = self._writer.register_schema(message_type, "ros2msg",
                                              cdr.DEFINITIONS[message_type].encode())
        return self._writer.register_channel(topic, "cdr", schema)

    def write(self, key: str, payload: bytes, log_ns: int) -> None:
        """One message of ``armd/<arm>/<key>``, received at ``log_ns`` [ns since the epoch]."""
        if key == "state":
            self._write_state(payload, log_ns)
            return
        self._writer.add_message(self._channels[key], log_ns, payload, log_ns, self.counts[key])
        self.counts[key] += 1

    def _write_state(self, payload: bytes, log_ns: int) -> None:
        state = msgpack.unpackb(payload)
        wall = state.get("wall")
        stamp_ns = log_ns if not isinstance(wall, float) else round(wall * 1e9)
        seq = state.get("seq")
        if isinstance(seq, int):
            if self._seq is not None and seq > self._seq + 1:
                self.dropped += seq - self._seq - 1
            self._seq = seq
        n = self.counts["state"]
        self._writer.add_message(self._channels["state"], log_ns, payload, stamp_ns, n)
        self._writer.add_message(self._ros[JOINT_STATES], log_ns, cdr.joint_state(
            stamp_ns, BASE_FRAME, self._names, state["q"], state["dq"]), stamp_ns, n)
        ee = state.get("ee")
        if isinstance(ee, dict):
            self._writer.add_message(self._ros[TF], log_ns, cdr.transform(
                stamp_ns, BASE_FRAME, self._tool, ee["p"], ee["quat_xyzw"]), stamp_ns, n)
        self.counts["state"] += 1

    def flush(self) -> None:
        """Hand the chunks written so far to the operating system (they survive a crash)."""
        self._file.flush()

    @property
    def size(self) -> int:
        """Bytes written to the file so far (whole chunks) [bytes]."""
        return self._size if self._closed else self._file.tell()

    def close(self) -> None:
        """Write the last chunk and the index, and close the file (once)."""
        if not self._closed:
            try:
                self._writer.finish()  # type: ignore[no-untyped-call]
            finally:
                self._size = self._file.tell()
                self._closed = True
                self._file.close()


@dataclass
class Recording:
    """A recording read back: its arm, info and armd messages in order.

    Attributes:
        arm: the arm's name.
        info: its ``info`` map when recorded.
        messages: per armd key (``state``, ``event``...), the decoded maps, with
            ``"_log"`` added: when the recorder received each [s since the epoch].
        truncated: why reading stopped before the file's end (a recorder killed
            outright), or None for a whole file.
    """

    arm: str
    info: dict[str, Any]
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    truncated: str | None = None

    @property
    def states(self) -> list[dict[str, Any]]:
        """The state samples, in order."""
        return self.messages.get("state", [])

    def series(self, name: str) -> FloatArray:
        """A state field over time: one row per sample (``q``, ``dq``, ``t``...)."""
        return np.array([sample[name] for sample in self.states], dtype=float)

    def joint_limits(self, name: str) -> FloatArray:
        """Each joint's limit ``name`` (``velocity``, ``acceleration``, ``jerk``), or NaN."""
        return np.array([_number(joint.get(name)) for joint in self.info.get("joints", [])])


def _number(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) else math.nan


def read_recording(path: Path) -> Recording:
    """Read a recording, up to where the file was cut if it was.

    Raises:
        ValueError: the file is not an MCAP recording of armd's (no ``armd``
            metadata), or not MCAP at all.
    """
    arm, info, truncated = None, {}, None
    messages: dict[str, list[dict[str, Any]]] = {}
    topics: dict[int, str] = {}
    try:
        for record in _records(path):
            if isinstance(record, Metadata) and record.name == METADATA:
                arm, info = record.metadata["arm"], json.loads(record.metadata["info"])
            elif isinstance(record, Channel) and record.message_encoding == MSGPACK:
                topics[record.id] = record.topic.rsplit("/", 1)[-1]
            elif isinstance(record, Message) and record.channel_id in topics:
                sample = _decoded(record.data)
                if isinstance(sample, dict):
                    sample["_log"] = record.log_time * 1e-9
                    messages.setdefault(topics[record.channel_id], []).append(sample)
    except _Truncated as cut:
        truncated = str(cut)
    if arm is None:
        raise ValueError(truncated or f"{path} is not a recording of armd's (no "
                         f"{METADATA!r} metadata)")
    return Recording(arm, info, messages, truncated)


def _decoded(data: bytes) -> Any:
    """A message's msgpack map, or None (a client may have sent anything on stream or stop)."""
    try:
        return msgpack.unpackb(data)
    except (ValueError, msgpack.UnpackException):
        return None


class _Truncated(Exception):
    """The file ends inside a record."""


def _records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        reader = StreamReader(f)
        try:
            yield from reader.records
        except (McapError, EOFError, ValueError, struct.error) as exc:  # a cut chunk or record
            raise _Truncated(f"{path} ends inside a record ({type(exc).__name__}: {exc}): "
                             f"read up to its last whole chunk") from exc
