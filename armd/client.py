"""The Python client: drive an arm over zenoh from any program.

    from armd.client import Arm

    with Arm("desk6") as arm:                  # tcp/127.0.0.1:7447 by default
        print(arm.info()["joints"])
        arm.move_joints([0, 1.0, -1.2, 1.8, 1.57, 0], speed=0.5)   # waits
        print(arm.state().q)
        goal = arm.home(wait=False)
        goal.wait(timeout=10)

The client is synchronous and thread-safe; zenoh's callbacks only update the
latest state and goal statuses under a lock.  A rejected goal raises
:class:`RequestError` with the daemon's code and message; a goal that ends in
anything but ``succeeded`` raises :class:`GoalFailed` from ``wait``.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from armd.api.codec import ENCODING, decode
from armd.api.keys import Keys
from armd.api.transport import DEFAULT_ENDPOINT, client_config, open_session
from armd.errors import ArmdTimeout, GoalFailed, NotConnected, RequestError
from armd.robot import FloatArray
from armd.trust import ask, from_daemon, replier

log = logging.getLogger(__name__)

TERMINAL = frozenset({"succeeded", "aborted", "preempted", "canceled"})
#: How long a newer goal must be in state before a goal with no final event counts
#: as replaced [s].
SUPERSEDED_GRACE = 1.0
#: What zenoh replies when the queryable still held the query at the querier's timeout.
ZENOH_TIMEOUT = b"Timeout"


@dataclass(frozen=True)
class ArmState:
    """One state sample, vectors as numpy arrays (SI units).

    Attributes:
        t: daemon loop time [s, monotonic on the daemon's machine].
        wall: the same instant on the daemon's wall clock [s since the epoch]
            (NaN from a daemon that does not send it).
        seq: sample counter.
        mode: ``idle``, ``moving``, ``holding``, ``streaming``, ``stopping`` or ``fault``.
        q, dq: measured positions [rad] and velocities [rad/s].
        q_cmd, dq_cmd: commanded positions [rad] and velocities [rad/s].
        ee_p: tool position [m]; ee_quat_xyzw: tool orientation.
        goal: latest arm goal ``{"id", "status"}`` or None.
        gripper_goal: latest gripper goal ``{"id", "status"}`` or None.
        faults: active faults.
        loop: loop timing (rate, ticks, missed, lateness and compute percentiles [µs]).
        raw: the whole message as received.
        ddq_cmd: commanded accelerations [rad/s²] (empty from a daemon that sends none).
        backend: the servo bus's health (``rate`` [Hz], ``every``, ``timeouts``,
            ``measured``...), or None in simulation.
        stream: the stream followed, or the last one (``session``, ``type``, ``active``,
            ``seq``, ``received``, ``ignored``, ``age`` [s], ``timeout`` [s], ``reason``,
            ``dropped_targets``, ``delay`` [s] when tracked, ``dropped`` for twists), or
            None before any.
        control: the control lease (``owner``, ``priority``, ``name``, ``since``,
            ``session``), or None while nobody holds it.
        stops: stop requests applied so far.
        intake: what ingestion dropped or refused (counters), or None.
        protection: the servos' protection (``torque_limit`` per joint as a
            fraction of full torque, ``released`` and ``hot`` joint names,
            ``holding`` a grasp), or None from a daemon that sends none.
        collision: the closest pair of bodies at the commanded joints
            (``bodies``, ``distance`` [m], ``margin`` [m]), or None without
            collision checking.
    """

    t: float
    seq: int
    mode: str
    q: FloatArray
    dq: FloatArray
    q_cmd: FloatArray
    dq_cmd: FloatArray
    ee_p: FloatArray
    ee_quat_xyzw: FloatArray
    goal: dict[str, Any] | None
    gripper_goal: dict[str, Any] | None
    faults: list[str]
    loop: dict[str, Any]
    raw: dict[str, Any] = field(repr=False)
    wall: float = math.nan
    ddq_cmd: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    backend: dict[str, Any] | None = None
    stream: dict[str, Any] | None = None
    control: dict[str, Any] | None = None
    stops: int = 0
    intake: dict[str, Any] | None = field(default=None, repr=False)
    protection: dict[str, Any] | None = None
    collision: dict[str, Any] | None = None

    @classmethod
    def from_wire(cls, m: dict[str, Any]) -> ArmState:
        """Parse a state message (fields added to the contract later are optional)."""
        return cls(
            t=m["t"], seq=m["seq"], mode=m["mode"], q=np.array(m["q"]), dq=np.array(m["dq"]),
            q_cmd=np.array(m["q_cmd"]), dq_cmd=np.array(m["dq_cmd"]),
            ee_p=np.array(m["ee"]["p"]), ee_quat_xyzw=np.array(m["ee"]["quat_xyzw"]),
            goal=m["goal"], gripper_goal=m.get("gripper_goal"), faults=m["faults"],
            loop=m["loop"], raw=m, wall=m.get("wall", math.nan),
            ddq_cmd=np.array(m.get("ddq_cmd", [])),
            backend=m.get("backend"), stream=m.get("stream"), control=m.get("control"),
            stops=int(m.get("stops") or 0), intake=m.get("intake"),
            protection=m.get("protection"), collision=m.get("collision"),
        )


class GoalHandle:
    """A goal the daemon accepted; :meth:`wait` for its outcome."""

    def __init__(self, arm: Arm, goal_id: int, goal_type: str) -> None:
        self.arm = arm
        self.id = goal_id
        self.type = goal_type

    @property
    def status(self) -> str:
        """Latest known status (``accepted``, ``active`` or a terminal one)."""
        return self.arm._goal_status(self.id)[0]

    def wait(self, timeout: float | None = 30.0) -> str:
        """Block until the goal ends.

        Returns:
            ``succeeded``.

        Raises:
            GoalFailed: it ended ``aborted``, ``preempted`` or ``canceled``.
            ArmdTimeout: it did not end within ``timeout`` [s].
        """
        status, reason = self.arm._wait_goal(self.id, timeout, gripper=self.type == "gripper")
        if status != "succeeded":
            raise GoalFailed(self.id, status, reason)
        return status

    def __repr__(self) -> str:
        return f"GoalHandle(id={self.id}, type={self.type!r}, status={self.status!r})"


class Streamer:
    """Streams targets to the arm: joint positions, joint velocities or a tool twist.

    Use it as a context manager from a control or policy loop::

        with arm.stream(timeout=0.2) as stream:
            for _ in stream.ticks(30.0):            # 30 Hz, on a fixed grid
                stream.joints(policy(arm.state().q))

    Each message carries this session's id, an increasing sequence number and
    the watchdog timeout, so the daemon ignores reordered or repeated messages
    and brings the arm to rest if the messages stop.  A stop or a goal ends the
    session for good: open a new one to stream again.  Leaving the block stops
    the arm (unless ``stop_on_exit`` is False).

    Joint targets (and chunks) are followed as a reference trajectory
    (``follow="track"``, the default): placed on a timeline at their stamp
    (this process's clock mapped to the daemon's, when ``stamped``) or their
    arrival, played back ``delay`` behind, interpolated and tracked within the
    limits.  ``follow="rest"`` plans each target to rest instead (one braking
    distance behind a moving stream).
    """

    def __init__(self, arm: Arm, timeout: float, speed: float, stop_on_exit: bool,
                 follow: str = "track", delay: float | None = None,
                 max_step: float | None = None, stamped: bool = False) -> None:
        self.arm = arm
        self.timeout = timeout
        self.speed = speed
        self.stop_on_exit = stop_on_exit
        self.follow, self.delay, self.max_step = follow, delay, max_step
        self.offset = arm.clock_offset() if stamped else None  # daemon clock - ours [s]
        self.session = f"{threading.get_ident():x}-{time.time_ns():x}"
        self.seq = 0
        self._publisher = arm.session.declare_publisher(
            arm.keys.stream, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP,
            express=True)

    def joints(self, q: Sequence[float] | FloatArray, at: float | None = None) -> None:
        """Stream a joint position target [rad] (followed jerk-limited).

        Args:
            q: the target [rad].
            at: when it is meant for [s, this process's ``time.monotonic()``];
                default now (sent stamped when the streamer is ``stamped``).
        """
        message: dict[str, Any] = {"type": "joint", "q": [float(x) for x in q],
                                   "follow": self.follow, **self._tracking()}
        if self.offset is not None:
            message["stamp"] = (time.monotonic() if at is None else at) + self.offset
        self._send(message)

    def chunk(self, q: Sequence[Sequence[float]] | FloatArray, dt: float,
              t0: float | None = None) -> None:
        """Stream an action chunk: rows of joint targets [rad], ``dt`` [s] apart.

        Args:
            q: the rows (at most 200).
            dt: their spacing [s].
            t0: when the first row is meant to be reached [s, this process's
                ``time.monotonic()``], or None: on arrival plus the delay.  A
                ``t0`` needs the clock offset: make the streamer ``stamped``.
        """
        message: dict[str, Any] = {"type": "chunk", "q": [[float(x) for x in row] for row in q],
                                   "dt": float(dt), **self._tracking()}
        if t0 is not None:
            if self.offset is None:
                raise ValueError("a chunk's t0 needs the daemon's clock: "
                                 "open the streamer with stamped=True")
            message["t0"] = t0 + self.offset
        self._send(message)

    def _tracking(self) -> dict[str, Any]:
        return {key: value for key, value in (("delay", self.delay), ("max_step", self.max_step))
                if value is not None}

    def velocities(self, dq: Sequence[float] | FloatArray) -> None:
        """Stream joint velocities [rad/s]."""
        self._send({"type": "velocity", "dq": [float(x) for x in dq]})

    def twist(self, v: Sequence[float], w: Sequence[float] = (0.0, 0.0, 0.0),
              frame: str = "base") -> None:
        """Stream a tool twist: linear velocity ``v`` [m/s], angular ``w`` [rad/s]."""
        self._send({"type": "twist", "v": [float(x) for x in v], "w": [float(x) for x in w],
                    "frame": frame})

    def ticks(self, rate: float) -> Iterator[int]:
        """Yield at ``rate`` [Hz] on a fixed grid (a late iteration is not made up for)."""
        period = 1.0 / rate
        start = time.monotonic()
        k = 0
        while True:
            yield k
            k += 1
            now = time.monotonic()
            k = max(k, int((now - start) / period) + 1)  # skip ticks that are already past
            time.sleep(max(0.0, start + k * period - now))

    def _send(self, message: dict[str, Any]) -> None:
        self.seq += 1
        message.update(session=self.session, seq=self.seq, timeout=self.timeout,
                       speed=self.speed, client=self.arm.client)
        self._publisher.put(msgpack.packb(message, use_bin_type=True),
                            source_info=self.arm.source_info())

    def close(self) -> None:
        """Undeclare the publisher (the daemon's watchdog takes over)."""
        self._publisher.undeclare()

    def __enter__(self) -> Streamer:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.stop_on_exit:
                self.arm.stop()
        finally:
            self.close()


class Arm:
    """A connection to one arm's daemon.

    Args:
        name: the arm's name (its key prefix ``armd/<name>/``).
        connect: zenoh endpoint(s) of the daemon (or of a router); default: the
            config file's, or without one ``tcp/127.0.0.1:7447``.
        zenoh_config: a zenoh JSON5 config file instead of the defaults (TLS,
            credentials: see docs/security.md).
        timeout: how long to wait for the daemon to answer [s].
        client_id: this client's id in control arbitration (default: a random one).
        priority: its priority: a goal or stream of a higher priority than the
            holder of the control lease is taken anyway.

    Raises:
        NotConnected: no daemon answers for ``name``.
    """

    def __init__(
        self, name: str = "desk6", connect: str | Sequence[str] | None = None,
        *, zenoh_config: str | Path | None = None, timeout: float = 5.0,
        client_id: str | None = None, priority: int = 0,
    ) -> None:
        if connect is None:  # the config file's endpoints, else the local daemon
            connect = [] if zenoh_config is not None else DEFAULT_ENDPOINT
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        self.keys = Keys(name)
        self.timeout = timeout
        self.client: dict[str, Any] = {"id": client_id, "priority": int(priority)}
        self._lock = threading.Condition()
        self._state: ArmState | None = None
        self._goals: dict[int, tuple[str, str]] = {}
        self._listeners: list[Callable[[ArmState], None]] = []
        self._event_listeners: list[Callable[[dict[str, Any]], None]] = []
        self._daemon_gone = False
        self.daemon_zid: str | None = None  # learned at connect: only its answers count
        self._info: dict[str, Any] | None = None
        self.untrusted = 0  # samples and replies from other sessions, ignored
        config = client_config(endpoints, zenoh_config)
        self.session = open_session(config, f"client of arm {name!r}")
        # by default the client's id is its zenoh session's: the daemon ties the lease,
        # the stream sessions and the kinematics work it queues to that session
        self.client["id"] = client_id or str(self.session.zid())
        self._sn = itertools.count(1)
        try:
            self._subs: list[Any] = [
                self.session.declare_subscriber(self.keys.state, self._on_state),
                self.session.declare_subscriber(self.keys.event, self._on_event),
                self.session.liveliness().declare_subscriber(self.keys.alive, self._on_alive),
                # present while this client runs: its control lease ends when it goes
                self.session.liveliness().declare_token(f"{self.keys.clients}/{self.client['id']}"),
            ]
            self._endpoints = endpoints
            self._info = self._wait_for_daemon(endpoints)
        except BaseException:
            self.session.close()
            raise

    # -- queries -----------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        """The daemon's description: robot, backend, rate, joints and limits, home, frames."""
        return self._query(self.keys.info, None)

    def state(self, timeout: float | None = None, fresh: bool = True) -> ArmState:
        """The latest state sample.

        Args:
            timeout: how long to wait for one [s] (default: the client's timeout).
            fresh: wait for a sample newer than the one already held.

        Raises:
            ArmdTimeout: no state arrived in time.
        """
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        if self.daemon_zid is None:  # after a restart: whose samples to believe
            self._relearn()
        with self._lock:
            seen = self._state.seq if (fresh and self._state is not None) else -1
            while self._state is None or self._state.seq == seen:
                if not self._lock.wait(max(0.0, deadline - time.monotonic())):
                    raise ArmdTimeout(f"no state from arm {self.keys.arm!r} in time")
            return self._state

    def subscribe(self, callback: Callable[[ArmState], None]) -> Callable[[], None]:
        """Call ``callback(state)`` for every state sample (on a zenoh thread; keep it short).

        Returns:
            A function that unsubscribes.
        """
        return self._add_listener(self._listeners, callback)

    def on_event(self, callback: Callable[[dict[str, Any]], None]) -> Callable[[], None]:
        """Call ``callback(event)`` for every event: goal status, mode change, fault.

        Events are maps with ``kind`` (``goal``, ``mode``, ``fault``, ``fault_cleared``)
        and ``t``; docs/api.md lists their fields.

        Returns:
            A function that unsubscribes.
        """
        return self._add_listener(self._event_listeners, callback)

    def _add_listener(self, listeners: list[Any], callback: Any) -> Callable[[], None]:
        with self._lock:
            listeners.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in listeners:
                    listeners.remove(callback)

        return unsubscribe

    # -- kinematics ------------------------------------------------------------

    def fk(self, q: Sequence[float] | FloatArray, frame: str | None = None,
           timeout: float | None = None) -> dict[str, Any]:
        """Pose of ``frame`` (default the tool) at joint positions ``q`` [rad].

        ``q`` may also be a list of joint vectors: then the reply has ``poses``.

        Returns:
            ``{"frame", "p", "quat_xyzw"}`` (or ``{"frame", "poses": [...]}``).
        """
        array = np.asarray(q, dtype=float)
        message: dict[str, Any] = {"q": array.tolist()}
        if frame is not None:
            message["frame"] = frame
        return self._query(self.keys.fk, message, timeout)

    def ik(
        self, p: Sequence[float] | FloatArray,
        quat_xyzw: Sequence[float] | FloatArray | None = None, *, mode: str | None = None,
        seed: Sequence[float] | FloatArray | None = None,
        weights: Sequence[float] | None = None, frame: str | None = None,
        timeout: float | None = None,
    ) -> dict[str, Any]:
        """Joint positions that put ``frame`` at position ``p`` [m] and ``quat_xyzw``.

        Args:
            p: target position [m] in the base frame.
            quat_xyzw: target orientation (unit quaternion), or None.
            mode: ``pose`` (default with a quaternion), ``axis`` (position and the tool's
                z axis) or ``position`` (default without one).
            seed: where the search starts [rad]; default the arm's commanded pose.
            weights: per-row error weights (x, y, z, rx, ry, rz).
            frame: the frame to place; default the tool frame.
            timeout: how long to wait for the answer [s] (default: the client's).

        Returns:
            ``{"q", "success", "position_error", "orientation_error", "reason", ...}``;
            ``success`` False comes with the nearest pose found and the reason.
        """
        message: dict[str, Any] = {"p": [float(x) for x in p]}
        for name, value in (("quat_xyzw", quat_xyzw), ("seed", seed), ("weights", weights)):
            if value is not None:
                message[name] = [float(x) for x in value]
        if mode is not None:
            message["mode"] = mode
        if frame is not None:
            message["frame"] = frame
        return self._query(self.keys.ik, message, timeout)

    def ik_batch(self, targets: Sequence[dict[str, Any]], timeout: float | None = None,
                 **defaults: Any) -> list[dict[str, Any]]:
        """Solve many targets in one query: each ``{"p", "quat_xyzw"?, "mode"?, "seed"?}``."""
        message = {"targets": list(targets), **defaults}
        results: list[dict[str, Any]] = self._query(self.keys.ik, message, timeout)["results"]
        return results

    # -- goals ---------------------------------------------------------------

    def move_joints(
        self, q: Sequence[float] | FloatArray, speed: float = 1.0, wait: bool = True,
        timeout: float | None = 30.0,
    ) -> GoalHandle:
        """Move to joint positions ``q`` [rad] at ``speed`` in (0, 1] of the limits.

        Raises:
            RequestError: the daemon rejected the goal (the message says why).
            GoalFailed: with ``wait``, the goal did not succeed.
        """
        q_list = [float(x) for x in np.asarray(q, dtype=float).ravel()]
        return self.send_goal({"type": "joint", "q": q_list, "speed": float(speed)}, wait, timeout)

    def move_pose(
        self, p: Sequence[float] | FloatArray,
        quat_xyzw: Sequence[float] | FloatArray | None = None, *, speed: float = 1.0,
        mode: str | None = None, wait: bool = True, timeout: float | None = 30.0,
    ) -> GoalHandle:
        """Move the tool to position ``p`` [m] (and orientation ``quat_xyzw``).

        The daemon solves IK from the arm's commanded pose, then runs a
        jerk-limited joint motion at ``speed``.

        Raises:
            RequestError: ``unreachable`` (``details`` has the reason and residual),
                ``out_of_range`` (outside the workspace, naming the coordinate), ...
            GoalFailed: with ``wait``, the goal did not succeed.
        """
        goal: dict[str, Any] = {"type": "pose", "p": [float(x) for x in p], "speed": float(speed)}
        if quat_xyzw is not None:
            goal["quat_xyzw"] = [float(x) for x in quat_xyzw]
        if mode is not None:
            goal["mode"] = mode
        return self.send_goal(goal, wait, timeout)

    def move_linear(
        self, p: Sequence[float] | FloatArray,
        quat_xyzw: Sequence[float] | FloatArray | None = None, *, relative: bool = False,
        reference: str = "base", speed: float = 1.0, mode: str | None = None,
        wait: bool = True, timeout: float | None = 30.0,
    ) -> GoalHandle:
        """Move the tool along a straight line, orientation slerped, from rest.

        Args:
            p: goal position [m], or a displacement with ``relative``.
            quat_xyzw: goal orientation (a rotation increment with ``relative``);
                None keeps the present orientation.
            relative: ``p`` and ``quat_xyzw`` are relative to the present tool pose.
            reference: frame of a relative move: ``base`` or ``tool``.
            speed: fraction of the robot's Cartesian limits, in (0, 1].
            mode: ``pose`` (default) or ``position`` (orientation left free).
            wait: block until the move ends.
            timeout: how long to wait [s].

        Raises:
            RequestError: ``unreachable`` with the place and reason along the path
                (outside the workspace, a singularity, a joint too fast), ...
            GoalFailed: with ``wait``, the goal did not succeed.
        """
        goal: dict[str, Any] = {"type": "linear", "p": [float(x) for x in p],
                                "relative": relative, "reference": reference,
                                "speed": float(speed)}
        if quat_xyzw is not None:
            goal["quat_xyzw"] = [float(x) for x in quat_xyzw]
        if mode is not None:
            goal["mode"] = mode
        return self.send_goal(goal, wait, timeout)

    def gripper(self, position: float | str, speed: float = 1.0, wait: bool = True,
                timeout: float | None = 10.0) -> GoalHandle:
        """Move the gripper to ``position`` [rad], or ``"open"`` / ``"close"`` it.

        The gripper has its own trajectory: it moves whether or not the arm
        does, and the arm's goal goes on.  A ``close`` stopped short by an
        object succeeds (the status event says ``grasped``); any other gripper
        goal stopped short is aborted as ``blocked``.
        """
        goal: dict[str, Any] = {"type": "gripper", "speed": float(speed)}
        if isinstance(position, str):
            goal["command"] = position
        else:
            goal["position"] = float(position)
        return self.send_goal(goal, wait, timeout)

    def home(
        self, speed: float = 1.0, wait: bool = True, timeout: float | None = 30.0
    ) -> GoalHandle:
        """Move to the robot's home pose."""
        return self.send_goal({"type": "home", "speed": float(speed)}, wait, timeout)

    def hold(self, wait: bool = True, timeout: float | None = 10.0) -> GoalHandle:
        """Keep the present pose (decelerating first if moving)."""
        return self.send_goal({"type": "hold"}, wait, timeout)

    def stop(self, wait: bool = False, timeout: float = 10.0) -> None:
        """Stop now (jerk-limited). A plain put on ``stop``: works whatever else is going on.

        Args:
            wait: block until the arm reports it is at rest.
            timeout: how long to wait [s].
        """
        self.session.put(self.keys.stop, b"", encoding=ENCODING, source_info=self.source_info())
        if not wait:
            return
        deadline = time.monotonic() + timeout
        moving = ("moving", "stopping", "streaming")
        while self.state(timeout=max(0.0, deadline - time.monotonic())).mode in moving:
            pass

    def take_control(self, name: str = "", priority: int | None = None) -> dict[str, Any]:
        """Take the control lease: others' goals and streams are refused until it ends.

        The lease ends on :meth:`release_control`, or when this client goes away
        (its liveliness token disappears), which runs the robot's
        ``on_client_loss`` policy.  A stop from anyone is always obeyed.

        Args:
            name: a label others see in refusals (``teleop on bench-pc``).
            priority: this client's priority from now on (default: as constructed).

        Raises:
            RequestError: ``unavailable``: another client holds it at the same or
                a higher priority (the message names it).
        """
        if priority is not None:
            self.client = {**self.client, "priority": int(priority)}
        deadline = time.monotonic() + self.timeout
        while True:  # the daemon may not have seen this client's token yet
            try:
                return self._query(self.keys.control, {"take": self.client, "name": name})
            except RequestError as exc:
                if exc.code != "invalid" or "liveliness" not in exc.message \
                        or time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def release_control(self) -> dict[str, Any]:
        """Give the control lease back (nothing happens if this client does not hold it)."""
        return self._query(self.keys.control, {"release": self.client})

    def control(self) -> dict[str, Any] | None:
        """The control lease (``owner``, ``priority``, ``name``, ``since``), or None."""
        lease: dict[str, Any] | None = self._query(self.keys.control, {})["lease"]
        return lease

    # -- the scene ------------------------------------------------------------------

    def scene(self) -> list[dict[str, Any]]:
        """The objects goals are checked against (besides the robot and the floor)."""
        objects: list[dict[str, Any]] = self._query(self.keys.scene, {})["objects"]
        return objects

    def add_object(self, object_id: str, shape: str, size: Sequence[float],
                   p: Sequence[float], quat_xyzw: Sequence[float] | None = None,
                   path: str | None = None) -> list[dict[str, Any]]:
        """Add (or replace) a scene object, in the base frame; the scene after it.

        Args:
            object_id: its name.
            shape: ``box`` (size: x, y, z [m]), ``sphere`` (radius), ``cylinder``
                (radius, length) or ``mesh`` (size: a scale; ``path``: its file on the
                daemon's machine).
            size: its sizes [m].
            p: its centre [m].
            quat_xyzw: its orientation (default none).
            path: a mesh's file.

        Raises:
            RequestError: a bad field, named.
        """
        found: dict[str, Any] = {"id": object_id, "shape": shape,
                                 "size": [float(x) for x in size], "p": [float(x) for x in p]}
        if quat_xyzw is not None:
            found["quat_xyzw"] = [float(x) for x in quat_xyzw]
        if path is not None:
            found["path"] = path
        return self._change_scene({"add": found})

    def remove_object(self, object_id: str) -> list[dict[str, Any]]:
        """Take an object out of the scene; the scene after it."""
        return self._change_scene({"remove": object_id})

    def clear_scene(self) -> list[dict[str, Any]]:
        """Empty the scene."""
        return self._change_scene({"clear": True})

    def _change_scene(self, request: dict[str, Any]) -> list[dict[str, Any]]:
        objects: list[dict[str, Any]] = self._query(
            self.keys.scene, {**request, "client": self.client})["objects"]
        return objects

    def stream(self, timeout: float = 0.2, speed: float = 1.0, stop_on_exit: bool = True,
               follow: str = "track", delay: float | None = None,
               max_step: float | None = None, stamped: bool = False) -> Streamer:
        """A streaming session: send targets at your own rate (see :class:`Streamer`).

        Args:
            timeout: the daemon's watchdog: the arm comes to rest when no message
                arrives for this long [s] (at most 2).
            speed: fraction of the joint limits used to follow, in (0, 1].
            stop_on_exit: stop the arm when the ``with`` block ends.
            follow: ``track`` (a reference trajectory, the default) or ``rest``
                (each target planned to rest) for joint targets.
            delay: the daemon's jitter buffer [s]; default automatic: two input
                periods for prompt, clean targets, more for late or noisy ones
                (at most 0.25 s).
            max_step: joint targets further than this from the reference are
                dropped [rad]; default: followed at the limits.
            stamped: stamp each target with this process's clock mapped to the
                daemon's (measured once, now): for senders on other machines.
        """
        return Streamer(self, timeout, speed, stop_on_exit, follow, delay, max_step, stamped)

    def send_goal(
        self, goal: dict[str, Any], wait: bool = True, timeout: float | None = 30.0
    ) -> GoalHandle:
        """Submit any goal map; see :meth:`move_joints` for errors.

        Pose and linear goals are planned before the daemon replies; they get a
        ``plan_timeout`` inside this client's reply time-out, so a goal the
        client stopped waiting for is never started.
        """
        if goal.get("type") in ("pose", "linear") and "plan_timeout" not in goal:
            goal = {**goal, "plan_timeout": min(0.8 * self.timeout, 120.0)}
        goal = {**goal, "client": self.client}
        reply = self._query(self.keys.goal, goal)
        handle = GoalHandle(self, int(reply["id"]), str(reply.get("type", goal.get("type"))))
        with self._lock:
            self._goals.setdefault(handle.id, ("accepted", ""))
        if wait:
            handle.wait(timeout)
        return handle

    # -- life cycle ------------------------------------------------------------

    def close(self) -> None:
        """Undeclare and close the session."""
        for sub in self._subs:
            sub.undeclare()
        self.session.close()

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def clock_offset(self, samples: int = 8) -> float:
        """The daemon's clock minus this process's ``time.monotonic()`` [s].

        Asks the daemon's ``time`` a few times and keeps the answer with the
        shortest round trip, taking the daemon's time as read at its middle:
        ``daemon_time ≈ time.monotonic() + offset``, good to about half that
        round trip (a millisecond on one machine or a LAN).  Stamp streamed
        targets with it when sender and daemon are different machines.
        """
        best = (math.inf, 0.0)
        for _ in range(samples):
            sent = time.monotonic()
            daemon = float(self._query(self.keys.time, None)["t"])
            received = time.monotonic()
            best = min(best, (received - sent, daemon - (sent + received) / 2))
        return best[1]

    def source_info(self) -> zenoh.SourceInfo:
        """The source info naming this client's zenoh session as a request's sender."""
        return zenoh.SourceInfo(self.session.id, next(self._sn))

    # -- internals -------------------------------------------------------------

    def _query(self, key: str, message: Any, timeout: float | None = None) -> dict[str, Any]:
        """Ask the daemon; only its own answer counts (see :mod:`armd.trust`).

        Raises:
            RequestError: the daemon's error; ``impostor`` when another session
                answered a goal or control request too (the arm is then stopped).
            ArmdTimeout: the daemon did not answer in time.
        """
        payload = None if message is None else msgpack.packb(message, use_bin_type=True)
        timeout = self.timeout if timeout is None else timeout
        answer = ask(self.session, key, payload, timeout, self.source_info(),
                     self._daemon(), encoding=ENCODING)
        if answer.others:
            self._impostors(key, answer.others)
        if answer.reply is None:
            raise ArmdTimeout(f"arm {self.keys.arm!r} did not answer on {key} within "
                              f"{timeout} s")
        reply = answer.reply
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), limit=None)  # type: ignore[no-any-return]
        err = reply.err
        payload = b"" if err is None else err.payload.to_bytes()
        if payload == ZENOH_TIMEOUT:  # the daemon held the query past our timeout
            raise ArmdTimeout(f"arm {self.keys.arm!r} did not answer on {key} within "
                              f"{timeout} s")
        error = _decode_error(payload)
        raise RequestError(error.get("error", "error"), error.get("message", repr(error)),
                           {k: v for k, v in error.items() if k not in ("error", "message")})

    def _daemon(self) -> str | None:
        """The daemon's zenoh id, learned again (from ``info``) after it went away."""
        if self.daemon_zid is None:
            self._wait_for_daemon(self._endpoints)
        return self.daemon_zid

    def _impostors(self, key: str, others: list[str]) -> None:
        """Other sessions answered for the arm: ignore them, and stop a command they saw."""
        self.untrusted += len(others)
        who = ", ".join(sorted(set(others)))
        log.warning("%s was also answered by zenoh session(s) %s, not the daemon %s: ignored",
                    key, who, self.daemon_zid)
        if key in (self.keys.goal, self.keys.control):
            self.stop()
            raise RequestError("impostor", f"another zenoh session ({who}) answered {key} "
                               f"besides the daemon ({self.daemon_zid}): the arm was stopped; "
                               "find the impostor (docs/security.md)")

    def _wait_for_daemon(self, endpoints: list[str]) -> dict[str, Any]:
        """The daemon's ``info``, once one (and only one) session answers for the arm.

        Raises:
            NotConnected: nobody answers, or two sessions do (the client will not guess).
        """
        deadline = time.monotonic() + self.timeout
        while True:
            answer = ask(self.session, self.keys.info, None, min(self.timeout, 2.0),
                         self.source_info(), None)
            reply = answer.reply
            if reply is not None and reply.ok is not None:
                if answer.others:
                    raise NotConnected(
                        f"more than one zenoh session answers for arm {self.keys.arm!r} "
                        f"({', '.join(sorted({replier(reply) or '?', *answer.others}))}): "
                        "refusing to guess which is the daemon (docs/security.md)")
                info: dict[str, Any] = decode(reply.ok.payload.to_bytes(), limit=None)
                with self._lock:
                    self.daemon_zid = replier(reply)
                return info
            if time.monotonic() > deadline:
                where = ", ".join(endpoints) or "the endpoints of the zenoh config file"
                raise NotConnected(
                    f"no armd for arm {self.keys.arm!r} answers on {where}; is the daemon "
                    f"running (armd --name {self.keys.arm}), and are the credentials right?"
                )
            time.sleep(0.05)

    def _on_state(self, sample: zenoh.Sample) -> None:
        if not from_daemon(sample, self.daemon_zid):
            self.untrusted += 1
            return
        state = ArmState.from_wire(decode(sample.payload.to_bytes()))
        with self._lock:
            self._state = state
            goal = state.goal
            if goal is not None and goal["status"] in TERMINAL:
                self._goals[goal["id"]] = (goal["status"], self._goals.get(goal["id"], ("", ""))[1])
            self._lock.notify_all()
            listeners = list(self._listeners)
        for listener in listeners:
            listener(state)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._daemon_gone = sample.kind == zenoh.SampleKind.DELETE
            if self._daemon_gone:  # a restarted daemon is another session: learn it anew
                self.daemon_zid = None
            elif self.daemon_zid is None and self._info is not None:
                threading.Thread(target=self._relearn, daemon=True).start()  # not in a callback
            self._lock.notify_all()

    def _relearn(self) -> None:
        """Learn the daemon's id again, quietly (a caller that needs it gets the error)."""
        with contextlib.suppress(NotConnected, ArmdTimeout, zenoh.ZError):
            self._daemon()

    def _on_event(self, sample: zenoh.Sample) -> None:
        if not from_daemon(sample, self.daemon_zid):
            self.untrusted += 1
            return
        event = decode(sample.payload.to_bytes())
        with self._lock:
            if event.get("kind") == "goal":
                known = self._goals.get(event["id"], ("", ""))[0]
                if known not in TERMINAL:
                    self._goals[event["id"]] = (event["status"], event.get("reason", ""))
                elif event["status"] == known and event.get("reason"):
                    self._goals[event["id"]] = (known, event["reason"])
                self._lock.notify_all()
            listeners = list(self._event_listeners)
        for listener in listeners:
            listener(event)

    def _goal_status(self, goal_id: int) -> tuple[str, str]:
        with self._lock:
            return self._goals.get(goal_id, ("accepted", ""))

    def _wait_goal(self, goal_id: int, timeout: float | None,
                   gripper: bool = False) -> tuple[str, str]:
        """Wait for a terminal status, and have the daemon confirm it.

        Events and state say when a goal has ended; since any process could
        publish them, the outcome is then asked of the daemon itself (its
        ``status`` queryable).  A hint the daemon does not confirm is dropped
        and the wait goes on.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            hint = self._wait_hint(goal_id, deadline, timeout, gripper)
            confirmed = self._confirm(goal_id)
            if confirmed is None or confirmed[0] in TERMINAL:
                return confirmed or hint
            with self._lock:  # not what the daemon says: wait for its real outcome
                self._goals[goal_id] = confirmed
            self.untrusted += 1

    def _confirm(self, goal_id: int) -> tuple[str, str] | None:
        """The daemon's own word on a goal (status, reason), or None when it cannot say."""
        try:
            outcome = self._query(self.keys.status, {"id": goal_id})
        except (RequestError, ArmdTimeout):
            return None
        return outcome["status"], outcome.get("reason", "")

    def _wait_hint(self, goal_id: int, deadline: float | None, timeout: float | None,
                   gripper: bool) -> tuple[str, str]:
        """Wait for events or state to say the goal ended.

        Events are published without blocking the daemon's tick, so under
        congestion one may be lost.  State always carries the latest goal (arm
        and gripper goals separately): once a newer goal has been there for
        :data:`SUPERSEDED_GRACE` without our goal's final event, ours was replaced.
        """
        superseded_since: float | None = None
        with self._lock:
            while True:
                status, reason = self._goals.get(goal_id, ("accepted", ""))
                if status in TERMINAL:
                    return status, reason
                if self._daemon_gone:
                    raise NotConnected(f"the daemon of arm {self.keys.arm!r} went away "
                                       f"while goal {goal_id} was {status}")
                now = time.monotonic()
                latest = None
                if self._state is not None:
                    latest = self._state.gripper_goal if gripper else self._state.goal
                if latest is not None and latest["id"] > goal_id:
                    superseded_since = superseded_since or now
                    if now - superseded_since > SUPERSEDED_GRACE:
                        return "preempted", (f"superseded by goal {latest['id']} (the final "
                                             "event of this goal was not received)")
                remaining = None if deadline is None else deadline - now
                if remaining is not None and remaining <= 0:
                    raise ArmdTimeout(f"goal {goal_id} still {status} after {timeout} s")
                self._lock.wait(0.1 if remaining is None else min(remaining, 0.1))


def _decode_error(payload: bytes) -> dict[str, Any]:
    try:
        error = decode(payload)
    except RequestError:
        return {"error": "error", "message": payload.decode(errors="replace")}
    return error if isinstance(error, dict) else {"error": "error", "message": repr(error)}
