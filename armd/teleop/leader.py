"""Leader-follower teleoperation: a leader arm moved by hand drives the follower daemon.

``armd-teleop leader --port /dev/ttyACM1 --arm so101`` reads a leader arm (an
SO-101 leader: STS3215 servos on their own bus, torque off so a person moves
it) through the bus client, turns its ticks into joint angles with the
leader's own calibration, maps them by joint name onto the follower's joints,
clamps them into the follower's joint limits and streams them to the follower
daemon as joint targets (:meth:`armd.client.Streamer.joints`) at ``--rate``
(150 Hz).  The follower's calibration is the daemon's business: it is
commanded in radians.

The stream is tracked (``follow: track``, ``--follow rest`` for the old
plan-to-rest behaviour) and stamped: each target carries the time its leader
positions were read (the middle of the SYNC_READ, this process's
``time.monotonic()`` mapped to the daemon's clock by the offset the streamer
measures once), so the follower places it on its timeline by when it was
measured, not by when it arrived, and plays the timeline back ``--delay``
behind (its jitter buffer; default the daemon's automatic one).  A target
further than ``--max-step`` from the follower's reference (a leader read
glitch) is dropped by the daemon and counted in the status line.

Start-up: every leader servo is pinged (missing ones are named), its torque is
switched off, and it is read; if the follower is far from the leader's pose it
is first brought there by an ordinary joint goal at reduced speed, so the
stream never begins with a big step.  Each cycle is one SYNC_READ of the
leader's positions (servos missing from it are asked once more); a cycle whose
read fails is skipped and counted, and a leader that cannot be read for
``failure_time`` stops the follower and ends the tool with an error.  A status
line comes about twice a second.  SIGINT or SIGTERM stops the follower and
exits 0; if the tool dies, the daemon's watchdog (``--timeout``) stops the arm.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armd.api.transport import DEFAULT_ENDPOINT
from armd.api.validate import MAX_DELAY
from armd.bus import calibration as calibration_files
from armd.bus.calibration import Calibration, TickMap
from armd.bus.client import BusClient
from armd.bus.feetech import PROTOCOLS, ServoError
from armd.client import Arm, ArmState, GoalHandle, Streamer
from armd.errors import ArmdError, ArmdTimeout, BusError, ConfigError, GoalFailed
from armd.loop.stream import FOLLOW_MODES
from armd.robot import Bus, FloatArray, Robot, load_robot

log = logging.getLogger(__name__)

#: Bytes read from ``present_position`` each cycle (the position alone).
POSITION_BYTES = 2
#: How long a stream the follower ended may stay ended before the tool gives up [s].
ENDED_GRACE = 0.5


class LeaderError(ArmdError, RuntimeError):
    """Teleoperation cannot go on: the leader is lost, or the follower refused."""


@dataclass(frozen=True)
class LeaderOptions:
    """What ``armd-teleop leader`` was asked to do.

    Attributes:
        port: the leader's serial device.
        arm: the follower arm's name (its daemon's ``--name``).
        connect: zenoh endpoints of the follower daemon (or of a router).
        leader_robot: the leader's robot definition (its ``[bus]`` map and joints).
        leader_name: the leader arm's name, for its default calibration file;
            None: ``<leader_robot>-leader``.
        leader_calibration: a calibration file (armd or LeRobot), ``nominal``, or
            None for the leader's default file.
        rate: stream rate [Hz].
        timeout: the daemon's watchdog for this stream [s].
        speed: fraction of the follower's joint limits used to follow, in (0, 1].
        follow: ``track`` (stamped targets followed as a reference trajectory)
            or ``rest`` (each target planned to rest: one braking distance behind).
        delay: the follower's jitter buffer [s], in [0, 0.5], or None: the
            daemon's automatic one (from the targets' period, lateness and noise).
        max_step: leader targets further than this from the follower's
            reference are dropped by the daemon [rad], or None: followed at the
            limits.
        gripper_scale: factor applied to the leader's gripper angle [-], or None.
        approach_speed: speed of the goal that brings the follower to the leader, (0, 1].
        approach_threshold: largest joint gap streamed without that goal [rad].
        failure_time: how long the leader may go unread before the tool stops [s].
        status_period: time between status lines [s].
    """

    port: str
    arm: str = "so101"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    leader_robot: str = "so101"
    leader_name: str | None = None
    leader_calibration: str | None = None
    rate: float = 150.0
    timeout: float = 0.2
    speed: float = 1.0
    follow: str = "track"
    delay: float | None = None
    max_step: float | None = None
    gripper_scale: float | None = None
    approach_speed: float = 0.3
    approach_threshold: float = 0.1
    failure_time: float = 0.5
    status_period: float = 0.5

    def __post_init__(self) -> None:
        checks = [("rate", self.rate, 0.0, 1000.0), ("timeout", self.timeout, 0.0, 2.0),
                  ("speed", self.speed, 0.0, 1.0),
                  ("approach_speed", self.approach_speed, 0.0, 1.0)]
        for name, value, low, high in checks:
            if not low < value <= high:
                raise ConfigError(f"{name} = {value:g} is outside ({low:g}, {high:g}]")
        if self.follow not in FOLLOW_MODES:
            raise ConfigError(f"follow {self.follow!r} is not one of {', '.join(FOLLOW_MODES)}")
        if self.delay is not None and not 0.0 <= self.delay <= MAX_DELAY:
            raise ConfigError(f"delay = {self.delay:g} s is outside [0, {MAX_DELAY:g}] s")
        if self.max_step is not None and not self.max_step > 0.0:
            raise ConfigError(f"max_step = {self.max_step:g} rad must be > 0")

    @property
    def leader(self) -> str:
        """The leader arm's name."""
        return self.leader_name or f"{self.leader_robot}-leader"


# -- the leader arm -----------------------------------------------------------


def leader_calibration(robot: Robot, options: LeaderOptions) -> Calibration:
    """The leader's calibration: its file, the default file of its name, or nominal.

    Raises:
        ConfigError: the file is missing or invalid, or the robot has no servo bus.
    """
    bus = servo_bus(robot)
    if options.leader_calibration == "nominal":
        from armd.backends.serial import nominal_calibration

        return nominal_calibration(robot)
    path = (Path(options.leader_calibration) if options.leader_calibration
            else calibration_files.default_path(options.leader))
    turn = PROTOCOLS[bus.protocol].ticks_per_turn
    return calibration_files.load(path, ticks_per_turn=turn, robot=robot.name)


def servo_bus(robot: Robot) -> Bus:
    """The robot's STS/SCS ``[bus]`` map.

    Raises:
        ConfigError: it has none (or a write-only PWM bus, which cannot be read).
    """
    bus = robot.bus
    if bus is None or bus.protocol not in PROTOCOLS:
        found = "no [bus] table" if bus is None else f"a {bus.protocol!r} bus"
        raise ConfigError(f"leader robot {robot.name} has {found}; a leader is read on an "
                          f"sts or scs bus")
    return bus


class LeaderArm:
    """The leader's servos on their bus, read as joint angles.

    Args:
        robot: the leader's robot definition (joints and ``[bus]`` map).
        port: the serial device.
        calibration: the leader's calibration.

    Raises:
        ConfigError: the calibration lacks a joint or names other servo ids.
    """

    def __init__(self, robot: Robot, port: str, calibration: Calibration) -> None:
        bus = servo_bus(robot)
        self.robot = robot
        self.calibration = calibration
        self.map: TickMap = calibration.mapping(robot.joint_names)
        if self.map.ids != bus.ids:
            raise ConfigError(f"the leader calibration {calibration.arm!r} names servo ids "
                              f"{list(self.map.ids)}, the bus map of {robot.name} "
                              f"{list(bus.ids)}")
        self.client = BusClient(port, bus.baud, PROTOCOLS[bus.protocol], bus.latency,
                                bus.retries)
        self.retried = 0  # servos missing from a SYNC_READ and asked again
        self.alarms: dict[int, str] = {}  # error bits each servo last reported

    @property
    def names(self) -> dict[int, str]:
        """Joint name of each servo id."""
        return dict(zip(self.map.ids, self.robot.joint_names, strict=True))

    async def open(self) -> None:
        """Open the port, find every servo, check homing offsets, switch torque off.

        Raises:
            BusError: the port cannot be opened, or servos do not answer (named).
            ConfigError: a servo's homing offset is not the calibration's.
        """
        await self.client.open()
        try:
            await self._ping_all()
            await self._check_homing()
            for servo_id in self.map.ids:  # one by one: each write is acknowledged
                await self.client.write(servo_id, "torque_enable", 0)
        except BaseException:
            self.client.close()
            raise

    async def _ping_all(self) -> None:
        missing = []
        for servo_id, joint in self.names.items():
            try:
                await self.client.ping(servo_id)
            except BusError:
                missing.append(f"{servo_id} ({joint})")
        if missing:
            plural = "s" if len(missing) > 1 else ""
            raise BusError(f"leader servo{plural} {', '.join(missing)} did not answer on "
                           f"{self.client.port} at {self.client.baud} baud: check power, "
                           f"cable, baud rate and ids (`armd scan`)")

    async def _check_homing(self) -> None:
        for servo_id, joint in self.names.items():
            expected = self.calibration.joints[joint].homing_offset
            if expected is None:
                continue
            values, _ = await self.client.read(servo_id, "homing_offset", 2)
            if values["homing_offset"] != expected:
                raise ConfigError(f"leader servo {servo_id} ({joint}) has homing offset "
                                  f"{values['homing_offset']}, its calibration expects "
                                  f"{expected}: a calibration of another arm?")

    async def read(self) -> FloatArray:
        """Joint positions [rad]: one SYNC_READ, then one more for servos missing from it.

        Raises:
            BusError: servos still missing (named), or the port failed.
        """
        q, _ = await self.read_timed()
        return q

    async def read_timed(self) -> tuple[FloatArray, float]:
        """Joint positions [rad] and when they were read [s, ``time.monotonic()``].

        The time is the middle of the (first) SYNC_READ: request sent to
        replies in, when the servos report their positions; a servo asked
        again is read a reply later.

        Raises:
            BusError: servos still missing (named), or the port failed.
        """
        ids = self.map.ids
        sent = time.monotonic()
        answers = await self.client.sync_read("present_position", POSITION_BYTES, ids)
        read_at = 0.5 * (sent + time.monotonic())
        missing = [i for i in ids if i not in answers]
        if missing:
            self.retried += len(missing)
            answers.update(await self.client.sync_read("present_position", POSITION_BYTES,
                                                       missing))
        absent = [f"{i} ({self.names[i]})" for i in ids if i not in answers]
        if absent:
            raise BusError(f"leader servo {', '.join(absent)} did not answer")
        for servo_id, (_, error) in answers.items():
            self._note_alarm(servo_id, error)
        ticks = np.array([answers[i][0]["present_position"] for i in ids], dtype=float)
        return self.map.to_radians(ticks), read_at

    def _note_alarm(self, servo_id: int, error: ServoError) -> None:
        """Log error bits when they change (a leader's position is still good to follow)."""
        text = error.describe()
        if self.alarms.get(servo_id, "none") != text:
            log.warning("leader servo %d (%s) reports %s", servo_id, self.names[servo_id], text)
        self.alarms[servo_id] = text

    def close(self) -> None:
        """Close the port; the leader's torque stays off."""
        self.client.close()


# -- leader joints onto follower joints ---------------------------------------


@dataclass(frozen=True)
class JointMap:
    """Leader joint angles onto the follower's joints, inside the follower's limits.

    Attributes:
        source: for each follower joint, the index of the leader joint of the
            same name, or -1 (held where the follower was at start-up).
        scale: per follower joint, factor on the leader's angle [-].
        lower, upper: the follower's position limits [rad].
        hold: positions of the follower joints the leader lacks [rad].
    """

    source: tuple[int, ...]
    scale: FloatArray
    lower: FloatArray
    upper: FloatArray
    hold: FloatArray

    @classmethod
    def build(cls, leader_joints: Sequence[str], info: dict[str, Any], hold: FloatArray,
              gripper_scale: float | None = None) -> JointMap:
        """From the leader's joint names and the follower daemon's ``info()``.

        Raises:
            ConfigError: no joint in common, or a gripper scale without a gripper.
        """
        names = [joint["name"] for joint in info["joints"]]
        if not set(names) & set(leader_joints):
            raise ConfigError(f"the leader's joints ({', '.join(leader_joints)}) and the "
                              f"follower's ({', '.join(names)}) have no name in common")
        scale = np.ones(len(names))
        if gripper_scale is not None:
            gripper = (info.get("gripper") or {}).get("joint")
            if gripper not in names:
                raise ConfigError(f"--gripper-scale: arm {info.get('arm')!r} has no gripper")
            scale[names.index(gripper)] = gripper_scale
        limits = np.array([joint["position"] for joint in info["joints"]], dtype=float)
        source = tuple(list(leader_joints).index(n) if n in leader_joints else -1 for n in names)
        return cls(source, scale, limits[:, 0], limits[:, 1], np.asarray(hold, dtype=float))

    def __call__(self, q_leader: FloatArray) -> FloatArray:
        """Follower joint targets [rad] for leader positions ``q_leader`` [rad]."""
        index = np.array(self.source)
        q = np.where(index >= 0, q_leader[np.maximum(index, 0)] * self.scale, self.hold)
        clipped: FloatArray = np.clip(q, self.lower, self.upper)
        return clipped

    @property
    def unmapped(self) -> list[int]:
        """Follower joints the leader does not drive."""
        return [i for i, source in enumerate(self.source) if source < 0]


# -- the tool -------------------------------------------------------------------


class Counters:
    """What the status line reports."""

    def __init__(self) -> None:
        self.sent = 0  # stream messages sent
        self.read_errors = 0  # cycles skipped because the leader could not be read
        self.last_error = ""


class LeaderFollower:
    """Leader-follower teleoperation, as an asyncio task.

    Args:
        options: what to do.
        say: where start-up messages and status lines go (one line each).

    Example:
        >>> stop = asyncio.Event()
        >>> await LeaderFollower(LeaderOptions(port="/dev/ttyACM1")).run(stop)  # doctest: +SKIP
    """

    def __init__(self, options: LeaderOptions, say: Callable[[str], None] | None = None) -> None:
        self.options = options
        self.say = say or _print
        self.counters = Counters()
        self._follower: ArmState | None = None  # latest follower state

    async def run(self, stop: asyncio.Event) -> None:
        """Teleoperate until ``stop`` is set; the follower is stopped on the way out.

        Raises:
            ConfigError: bad options, robot or calibration.
            BusError: the leader cannot be opened or its servos do not answer.
            LeaderError: the leader was lost while streaming, or the follower
                refused (the follower has been stopped).
            NotConnected: no follower daemon answers.
        """
        robot = load_robot(self.options.leader_robot)
        leader = LeaderArm(robot, self.options.port, leader_calibration(robot, self.options))
        await leader.open()
        try:
            self.say(f"leader: servos {_ids(leader.map.ids)} on {self.options.port} answer; "
                     f"torque off: move the leader by hand")
            await leader.read()
            if not stop.is_set():
                await self._with_follower(leader, stop)
        finally:
            leader.close()

    async def _with_follower(self, leader: LeaderArm, stop: asyncio.Event) -> None:
        options = self.options
        arm = await asyncio.to_thread(Arm, options.arm, list(options.connect))
        try:
            unsubscribe = arm.subscribe(self._note_state)
            state = await asyncio.to_thread(arm.state)
            info = await asyncio.to_thread(arm.info)
            joints = JointMap.build(leader.robot.joint_names, info, state.q_cmd,
                                    options.gripper_scale)
            if joints.unmapped:
                held = ", ".join(info["joints"][i]["name"] for i in joints.unmapped)
                self.say(f"follower joints the leader lacks are held: {held}")
            try:
                if await self._approach(arm, leader, joints, stop):
                    await self._stream(arm, leader, joints, stop)
            finally:
                unsubscribe()
        finally:
            arm.close()

    def _note_state(self, state: ArmState) -> None:
        self._follower = state

    @property
    def follower_state(self) -> ArmState | None:
        """The latest follower state received, or None."""
        return self._follower

    # -- approach ---------------------------------------------------------------

    async def _approach(self, arm: Arm, leader: LeaderArm, joints: JointMap,
                        stop: asyncio.Event) -> bool:
        """Bring the follower to the leader's pose by a goal when it is far from it.

        Returns:
            False when ``stop`` was set meanwhile (the follower has been stopped).

        Raises:
            LeaderError: the goal was refused or failed.
        """
        for _ in range(3):  # the leader may move meanwhile: look again after each goal
            target = joints(await leader.read())
            state = await asyncio.to_thread(arm.state)
            gap = float(np.max(np.abs(target - state.q_cmd)))
            if gap <= self.options.approach_threshold or stop.is_set():
                break
            self.say(f"follower is {gap:.2f} rad from the leader: moving it there first "
                     f"(speed {self.options.approach_speed:g})")
            try:
                handle = await asyncio.to_thread(arm.move_joints, target,
                                                 self.options.approach_speed, False)
            except ArmdError as exc:
                raise LeaderError(f"the follower refused the move to the leader: {exc}") from exc
            if not await self._wait_goal(arm, handle, stop):
                return False
        return not stop.is_set()

    async def _wait_goal(self, arm: Arm, handle: GoalHandle, stop: asyncio.Event) -> bool:
        """Wait for the approach goal; stop the follower if ``stop`` comes first.

        Returns:
            True when the goal succeeded, False when stopped.

        Raises:
            LeaderError: the goal failed.
        """
        waiter = asyncio.ensure_future(asyncio.to_thread(handle.wait, 60.0))
        stopper = asyncio.ensure_future(stop.wait())
        await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        if not waiter.done():
            arm.stop()
            with contextlib.suppress(ArmdError):
                await waiter  # the stop cancels the goal: its wait ends
            return False
        try:
            waiter.result()
        except (GoalFailed, ArmdTimeout) as exc:
            raise LeaderError(f"moving the follower to the leader failed: {exc}") from exc
        return True

    # -- streaming ----------------------------------------------------------------

    async def _stream(self, arm: Arm, leader: LeaderArm, joints: JointMap,
                      stop: asyncio.Event) -> None:
        """Stream until ``stop``; leaving stops the follower (whatever the reason).

        The streamer is stamped: opening it measures the clock offset to the
        daemon (a few ``time`` queries).
        """
        options = self.options
        streamer = await asyncio.to_thread(
            arm.stream, timeout=options.timeout, speed=options.speed, stop_on_exit=True,
            follow=options.follow, delay=options.delay, max_step=options.max_step,
            stamped=True)
        with streamer:
            delay = "the daemon's" if options.delay is None else f"{options.delay * 1e3:g} ms"
            self.say(f"streaming the leader to arm {options.arm!r} at {options.rate:g} Hz "
                     f"(follow {options.follow}, stamped, delay {delay}); Ctrl-C stops")
            await self._loop(streamer, leader, joints, stop)
        self.say("stopped: the follower was told to stop")

    async def _loop(self, streamer: Streamer, leader: LeaderArm, joints: JointMap,
                    stop: asyncio.Event) -> None:
        """Cycles on a fixed grid of ``1 / rate`` (late cycles are skipped, not made up for)."""
        period = 1.0 / self.options.rate
        start = last_ok = time.monotonic()
        status = _StatusLine(self, start)
        ended_since: float | None = None
        k = 0
        try:
            while not stop.is_set():
                now = time.monotonic()
                if await self._cycle(streamer, leader, joints):
                    last_ok = now
                elif now - last_ok > self.options.failure_time:
                    raise LeaderError(f"the leader could not be read for {now - last_ok:.2f} s "
                                      f"({self.counters.last_error}): follower stopped")
                ended_since = self._check_follower(streamer, now, ended_since)
                status.maybe_print(now)
                k = max(k + 1, int((time.monotonic() - start) / period) + 1)
                await asyncio.sleep(max(0.0, start + k * period - time.monotonic()))
        finally:
            status.summary(time.monotonic())

    async def _cycle(self, streamer: Streamer, leader: LeaderArm, joints: JointMap) -> bool:
        """Read the leader, send its pose stamped with its read time; False: the read failed."""
        try:
            q, read_at = await leader.read_timed()
        except BusError as exc:
            self.counters.read_errors += 1
            self.counters.last_error = str(exc)
            return False
        streamer.joints(joints(q), at=read_at)
        self.counters.sent += 1
        return True

    def _check_follower(self, streamer: Streamer, now: float, since: float | None
                        ) -> float | None:
        """When the follower ended this stream for good (a stop, a goal, a fault), give up.

        A watchdog end is not for good: the next message starts the stream again.

        Returns:
            Since when the stream has been seen ended [s, monotonic], or None.

        Raises:
            LeaderError: it stayed ended for :data:`ENDED_GRACE`.
        """
        state = self._follower
        stream = None if state is None else state.raw.get("stream")
        if not stream or stream.get("session") != streamer.session or stream.get("active"):
            return None
        if since is None:
            return now
        if now - since > ENDED_GRACE:
            raise LeaderError(f"the follower ended the stream: {stream.get('reason') or '?'}")
        return since


class _StatusLine:
    """A status line every ``status_period``: rate achieved, read errors, follower mode.

    The follower's count of dropped targets (beyond ``max_step``, or stamped
    too late for its jitter buffer) is shown when there are any.
    """

    def __init__(self, tool: LeaderFollower, start: float) -> None:
        self.tool = tool
        self.start = self.last_t = start
        self.last_sent = 0

    def maybe_print(self, now: float) -> None:
        """Print the rate since the last line, if a line is due."""
        if now - self.last_t >= self.tool.options.status_period:
            self._print(self.tool.counters.sent - self.last_sent, now - self.last_t, "")
            self.last_t, self.last_sent = now, self.tool.counters.sent

    def summary(self, now: float) -> None:
        """Print the whole stream's average rate and totals."""
        counters = self.tool.counters
        self._print(counters.sent, now - self.start, f"  ({counters.sent} sent in all)")

    def _print(self, sent: int, elapsed: float, extra: str) -> None:
        rate = sent / elapsed if elapsed > 0 else 0.0
        state = self.tool.follower_state
        self.tool.say(f"{rate:6.1f} Hz  leader read errors {self.tool.counters.read_errors}  "
                      f"follower {_mode(state)}{_dropped(state)}{extra}")


def _mode(state: ArmState | None) -> str:
    """The follower's mode, and why its stream ended when it is not streaming."""
    if state is None:
        return "?"
    stream = state.raw.get("stream") or {}
    if state.mode != "streaming" and stream.get("reason"):
        return f"{state.mode} (stream ended: {stream['reason']})"
    if stream.get("held"):
        return f"{state.mode} (held: {stream['held']})"
    return state.mode


def _dropped(state: ArmState | None) -> str:
    """``  dropped N`` when the follower refused targets of its stream, else empty."""
    stream = {} if state is None else state.raw.get("stream") or {}
    dropped = stream.get("dropped_targets") or 0
    return f"  dropped {dropped}" if dropped else ""


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(str(i) for i in ids)


def _print(line: str) -> None:
    print(line, flush=True)


# -- command line -------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    """The ``armd-teleop leader`` options."""
    p = argparse.ArgumentParser(
        prog="armd-teleop leader",
        description="Stream a leader arm (moved by hand, torque off) to a follower armd.")
    p.add_argument("--port", required=True, help="serial device of the leader's bus")
    p.add_argument("--leader-robot", default="so101",
                   help="robot definition of the leader (its [bus] ids, baud, protocol)")
    p.add_argument("--leader-name", help="the leader arm's name (default <leader-robot>-leader),"
                   " for its default calibration file")
    p.add_argument("--leader-calibration", metavar="FILE|nominal",
                   help="the leader's calibration (armd or LeRobot JSON); default the file of "
                   "--leader-name")
    p.add_argument("--arm", default="so101", help="the follower arm's name")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint of the follower daemon (repeatable; default "
                   f"{DEFAULT_ENDPOINT})")
    p.add_argument("--rate", type=float, default=150.0,
                   help="stream rate [Hz] (default 150): one SYNC_READ and one target a cycle")
    p.add_argument("--timeout", type=float, default=0.2,
                   help="the daemon's watchdog: no message for this long stops the arm [s]")
    p.add_argument("--speed", type=float, default=1.0,
                   help="fraction of the follower's joint limits used to follow, (0, 1]")
    p.add_argument("--follow", choices=FOLLOW_MODES, default="track",
                   help="track: stamped targets followed as a reference trajectory (default); "
                   "rest: each target planned to rest (one braking distance behind)")
    p.add_argument("--delay", type=float, metavar="S",
                   help=f"the follower's jitter buffer [s], 0..{MAX_DELAY:g}: targets are "
                   "played this long after they were read; default the daemon's automatic "
                   "buffer")
    p.add_argument("--max-step", type=float, metavar="RAD",
                   help="a leader target further than this from the follower's reference (a "
                   "read glitch) is dropped by the daemon [rad]; default: followed at the "
                   "limits")
    p.add_argument("--gripper-scale", type=float,
                   help="factor on the leader's gripper angle (a leader's trigger travels less)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def options_from(ns: argparse.Namespace) -> LeaderOptions:
    """Options from parsed arguments.

    Raises:
        ConfigError: a value is out of range.
    """
    return LeaderOptions(
        port=ns.port, arm=ns.arm, connect=tuple(ns.connect or (DEFAULT_ENDPOINT,)),
        leader_robot=ns.leader_robot, leader_name=ns.leader_name,
        leader_calibration=ns.leader_calibration, rate=ns.rate, timeout=ns.timeout,
        speed=ns.speed, follow=ns.follow, delay=ns.delay, max_step=ns.max_step,
        gripper_scale=ns.gripper_scale)


async def _run(options: LeaderOptions) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    await LeaderFollower(options).run(stop)


def main(argv: Sequence[str] | None = None) -> int:
    """``armd-teleop leader``: 0 after Ctrl-C or SIGTERM, 1 on an error, 2 on bad usage."""
    ns = parser().parse_args(None if argv is None else list(argv))
    logging.basicConfig(level=logging.DEBUG if ns.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        asyncio.run(_run(options_from(ns)))
    except ArmdError as exc:
        print(f"armd-teleop leader: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
