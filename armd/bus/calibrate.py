"""``armd calibrate``: measure one physical arm's calibration, or import LeRobot's.

The interactive flow, on a Feetech bus (the robot's ``[bus]`` map):

1. open the port at the bus's baud rate and ping every servo of the map (a
   missing one is named, with its joint);
2. torque off every servo, so the user can move the arm by hand;
3. the user puts the arm in its zero pose (the model's ``q = 0``) and presses
   Enter: the positions read are the offsets;
4. one joint at a time, the user moves the joint through its whole range and
   presses Enter, while the positions of all servos are sampled in the
   background at about 50 Hz: the lowest and highest ticks of the joint are
   its range.  One joint at a time keeps each range clean (a joint moved by
   mistake does not widen it) and lets a range that fails its checks (too
   small, not covering the zero pose, crossing the servo's 0/4095 wrap) be
   measured again at once;
5. the calibration is written (:func:`armd.bus.calibration.save`) and a summary
   is printed, with a warning for each joint whose model limits reach beyond
   the range measured.  Torque is left off.

Directions are +1 (ticks grow with the joint angle) unless ``--invert JOINT``.
Prompts and output are injectable (:data:`Ask`, :data:`Print`) so a test can
script the flow against the emulator; the command line reads stdin from a
thread, so the event loop (and the sampling) never waits on the terminal.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import sys
import threading
from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from armd.bus import calibration as cal
from armd.bus.calibration import Calibration, JointCalibration
from armd.bus.client import BusClient
from armd.bus.feetech import PROTOCOLS, Protocol
from armd.errors import ArmdError, BusError, BusTimeout, ConfigError
from armd.robot import Robot, load_robot

#: A prompt: shows the text, returns the line typed (without its newline).
#: Raises EOFError when input has ended.
Ask = Callable[[str], Awaitable[str]]
#: Prints one line (or several, joined by newlines).
Print = Callable[[str], None]

#: Sampling period of positions while a joint is moved [s] (50 Hz).
SAMPLE_PERIOD = 0.02
#: Smallest range a joint must span to be believed [deg].
MIN_SPAN_DEG = 10.0
#: How far outside the measured range the zero pose may lie [deg].
ZERO_TOLERANCE_DEG = 2.0
#: How far the model's limits may reach beyond the measured range unwarned [deg].
LIMIT_TOLERANCE_DEG = 2.0

#: One line per robot saying what its zero pose looks like.
ZERO_POSE_HINTS = {
    "so101": "SO-101: LeRobot's calibration pose: every joint in the middle of its travel "
             "(base facing forward, wrist roll centred), except the gripper: closed.",
}


class Aborted(ArmdError):
    """The user stopped the calibration (``quit``, or input ended)."""


@dataclass(frozen=True)
class Measured:
    """The range one servo covered while sampled.

    Attributes:
        low: lowest position seen [ticks].
        high: highest position seen [ticks].
        samples: positions read.
        wrapped: two consecutive samples jumped by most of a turn: the range
            crosses the servo's 0 / ticks_per_turn wrap.
    """

    low: int
    high: int
    samples: int
    wrapped: bool


class Sampler:
    """Reads every servo's position at ~50 Hz in a task, tracking each one's range.

    The task is stopped by asking it to (:meth:`stop`), never by cancelling it:
    a cancel landing inside a bus transaction would leave a request in flight,
    and on Python 3.11 ``asyncio.wait_for`` (which the client's transactions
    use) swallows a cancel that arrives just as the reply does, so the task
    would go on sampling and :meth:`stop` would wait for it forever.

    Args:
        bus: an open bus client (nothing else may use it while sampling).
        ids: servos to sample.
        turn: ticks per turn [ticks].
        period: sampling period [s].
    """

    def __init__(self, bus: BusClient, ids: Sequence[int], turn: int,
                 period: float = SAMPLE_PERIOD) -> None:
        self.bus = bus
        self.ids = tuple(ids)
        self.turn = turn
        self.period = period
        self.count = 0  # sampling rounds done
        self.low: dict[int, int] = {}
        self.high: dict[int, int] = {}
        self.seen: dict[int, int] = {}
        self.last: dict[int, int] = {}
        self.wrapped: set[int] = set()
        self._sampled = asyncio.Event()
        self._stopping = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Sampler:
        await self.sample()  # the range always holds where the joint started
        self._stopping.clear()
        self._task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def stop(self) -> None:
        """End the background task, then take a last sample (where the joint ended).

        The task ends at once if it is between rounds, or when the round it is
        in finishes (a transaction has a deadline, so that is bounded too).

        Raises:
            BusError: the port went away while sampling.
        """
        task, self._task = self._task, None
        if task is None:
            return
        self._stopping.set()
        await task
        await self.sample()

    async def wait(self, rounds: int = 1, timeout: float = 5.0) -> None:
        """Wait until ``rounds`` more sampling rounds are done (for scripts and tests).

        Raises:
            TimeoutError: they were not done within ``timeout`` [s] (the task died
                or is not running).
        """
        target = self.count + rounds
        try:
            async with asyncio.timeout(timeout):
                while self.count < target:
                    self._sampled.clear()
                    await self._sampled.wait()
        except TimeoutError:
            raise TimeoutError(f"{self.count - target + rounds} of {rounds} sampling rounds "
                               f"in {timeout} s (sampling task running: "
                               f"{self._task is not None and not self._task.done()})") from None

    async def sample(self) -> None:
        """One round: read every position once (SYNC_READ), update the ranges."""
        answers = await self.bus.sync_read("present_position", 2, self.ids)
        for servo_id, (values, _) in answers.items():
            self._add(servo_id, values["present_position"])
        self.count += 1
        self._sampled.set()

    def measured(self, servo_id: int) -> Measured | None:
        """The range seen of one servo, or None if it never answered."""
        if servo_id not in self.seen:
            return None
        return Measured(self.low[servo_id], self.high[servo_id], self.seen[servo_id],
                        servo_id in self.wrapped)

    def _add(self, servo_id: int, ticks: int) -> None:
        previous = self.last.get(servo_id)
        if previous is not None and abs(ticks - previous) > 0.75 * self.turn:
            self.wrapped.add(servo_id)
        self.last[servo_id] = ticks
        self.low[servo_id] = min(ticks, self.low.get(servo_id, ticks))
        self.high[servo_id] = max(ticks, self.high.get(servo_id, ticks))
        self.seen[servo_id] = self.seen.get(servo_id, 0) + 1

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        stopping = asyncio.ensure_future(self._stopping.wait())
        try:
            next_time = loop.time()
            while True:
                next_time += self.period
                # asyncio.wait, unlike wait_for, neither cancels nor swallows a cancel
                await asyncio.wait({stopping}, timeout=max(0.0, next_time - loop.time()))
                if stopping.done():
                    return
                next_time = max(next_time, loop.time())  # late: skip, never burst
                await self.sample()
        finally:
            stopping.cancel()


# -- the interactive flow -------------------------------------------------------


def degrees_to_ticks(degrees: float, turn: int) -> float:
    """An angle [deg] as servo ticks [ticks]."""
    return degrees / 360 * turn


class Calibrator:
    """Walks a user through the calibration of one arm on an open bus.

    Args:
        robot: the robot definition (joint names, limits, bus map).
        bus: an open client on the arm's bus.
        arm: the physical arm's name (goes into the file).
        ask: prompt function (see :data:`Ask`).
        out: print function.
        invert: joints whose ticks decrease as the joint angle grows.
        period: sampling period [s].
    """

    def __init__(self, robot: Robot, bus: BusClient, arm: str, ask: Ask, out: Print,
                 invert: Iterable[str] = (), period: float = SAMPLE_PERIOD) -> None:
        if robot.bus is None:
            raise ConfigError(f"robot {robot.name!r} has no [bus] table: nothing to calibrate")
        self.robot = robot
        self.ids = robot.bus.ids
        self.bus = bus
        self.arm = arm
        self.ask = ask
        self.out = out
        self.invert = frozenset(invert)
        self.period = period
        self.turn = bus.protocol.ticks_per_turn
        self.sampler: Sampler | None = None  # while a joint is being measured
        unknown = sorted(self.invert - set(robot.joint_names))
        if unknown:
            raise ConfigError(f"--invert {', '.join(unknown)}: not a joint of {robot.name}; "
                              f"joints: {', '.join(robot.joint_names)}")

    async def run(self) -> Calibration:
        """The whole flow; returns the calibration (not yet saved).

        Raises:
            BusError: a servo is missing or the port failed.
            Aborted: the user quit.
        """
        await self.check_servos()
        homing = await self.read_homing_offsets()
        await self.torque_off()
        offsets = await self.zero_pose()
        self.out("Now each joint in turn, one at a time: positions are sampled at "
                 f"{1 / self.period:.0f} Hz while you move it.")
        joints = {}
        for index, name in enumerate(self.robot.joint_names):
            servo_id = self.ids[index]
            low, high = await self.measure(name, servo_id, offsets[servo_id])
            direction = -1 if name in self.invert else 1
            joints[name] = JointCalibration(servo_id, float(offsets[servo_id]), direction,
                                            (low, high), homing.get(servo_id))
        return Calibration(self.arm, self.robot.name, self.turn, joints)

    async def check_servos(self) -> None:
        """Ping every servo of the bus map.

        Raises:
            BusError: some did not answer; the message names their ids and joints.
        """
        missing = []
        for name, servo_id in zip(self.robot.joint_names, self.ids, strict=True):
            try:
                await self.bus.ping(servo_id)
            except BusTimeout:
                missing.append(f"{servo_id} ({name})")
        if missing:
            raise BusError(f"no answer from servo id {', '.join(missing)} on {self.bus.port} at "
                           f"{self.bus.baud} baud; found the others. Check power and cables, "
                           f"then run `armd scan --port {self.bus.port} --robot "
                           f"{self.robot.name}`")
        self.out(f"all {len(self.ids)} servos answer ({self.robot.name}: ids "
                 f"{', '.join(str(i) for i in self.ids)})")

    async def read_homing_offsets(self) -> dict[int, int]:
        """The homing-offset register of each servo (kept in the file, to be checked later)."""
        offsets = {}
        for servo_id in self.ids:
            values, _ = await self.bus.read(servo_id, "homing_offset", 2)
            offsets[servo_id] = values["homing_offset"]
        return offsets

    async def torque_off(self) -> None:
        """Torque off every servo, so the arm moves by hand."""
        for servo_id in self.ids:
            await self.bus.write(servo_id, "torque_enable", 0)
        self.out("torque is OFF on every servo: the arm is limp, support it.")

    async def zero_pose(self) -> dict[int, int]:
        """Ask for the zero pose; the positions then read [ticks], by id."""
        self.out("Put the arm in its zero pose: every joint where the model has q = 0 "
                 "(for most arms the middle of each joint's range).")
        hint = ZERO_POSE_HINTS.get(self.robot.name)
        if hint:
            self.out(hint)
        await self._ask("Hold it there and press Enter")
        positions = await self.read_positions()
        self.out("zero pose: " + ", ".join(
            f"{name} {positions[i]}" for name, i in zip(self.robot.joint_names, self.ids,
                                                         strict=True)) + " [ticks]")
        return positions

    async def read_positions(self) -> dict[int, int]:
        """Every servo's present position [ticks]; those SYNC_READ missed are read alone."""
        answers = await self.bus.sync_read("present_position", 2, self.ids)
        positions = {i: values["present_position"] for i, (values, _) in answers.items()}
        for servo_id in self.ids:
            if servo_id not in positions:
                values, _ = await self.bus.read(servo_id, "present_position", 2)
                positions[servo_id] = values["present_position"]
        return positions

    async def measure(self, name: str, servo_id: int, offset: int) -> tuple[int, int]:
        """Sample one joint while the user moves it; repeat until its range passes the checks.

        Returns:
            The range [ticks]: (lowest, highest).
        """
        prompt = f"Move {name} through its whole range, then press Enter"
        kept: tuple[int, int] | None = None
        while True:
            sampler = Sampler(self.bus, self.ids, self.turn, self.period)
            async with sampler:
                self.sampler = sampler
                try:
                    answer = await self._ask(prompt)
                finally:
                    self.sampler = None
            if answer == "keep" and kept is not None:
                return kept
            seen = sampler.measured(servo_id)
            problem = self.check_range(name, offset, seen, sampler)
            if not problem and seen is not None:
                self.out(f"{name}: ticks {seen.low}..{seen.high} "
                         f"({self._degrees(seen.high - seen.low):.0f} deg, "
                         f"{seen.samples} samples)")
                return seen.low, seen.high
            self.out(f"{name}: {problem}")
            kept = (seen.low, seen.high) if seen is not None else None
            prompt = (f"Move {name} through its whole range again, then press Enter "
                      f"({'type keep to accept it anyway, ' if kept else ''}quit to stop)")

    def check_range(self, name: str, offset: int, seen: Measured | None,
                    sampler: Sampler) -> str:
        """Why a measured range is not believable, or "" if it is."""
        if seen is None:
            return "its servo never answered while sampled"
        if seen.wrapped:
            return (f"the position jumped across the servo's 0/{self.turn - 1} wrap: this "
                    "joint's range crosses the servo's zero, so the ticks jump by a turn "
                    "inside it; re-fit the horn or set the servo's homing offset (LeRobot's "
                    "calibration does)")
        span = seen.high - seen.low
        if span < degrees_to_ticks(MIN_SPAN_DEG, self.turn):
            moved = [n for n, i in zip(self.robot.joint_names, self.ids, strict=True)
                     if n != name and (m := sampler.measured(i)) is not None
                     and m.high - m.low >= degrees_to_ticks(MIN_SPAN_DEG, self.turn)]
            also = f"; {', '.join(moved)} moved instead?" if moved else ""
            return (f"moved only {self._degrees(span):.1f} deg (ticks {seen.low}..{seen.high}),"
                    f" less than {MIN_SPAN_DEG:g} deg{also}")
        tolerance = degrees_to_ticks(ZERO_TOLERANCE_DEG, self.turn)
        if not seen.low - tolerance <= offset <= seen.high + tolerance:
            return (f"the range measured, ticks {seen.low}..{seen.high}, does not hold its "
                    f"zero pose ({offset} ticks): was the arm moved before the zero pose "
                    "was read, or another joint moved?")
        return ""

    def _degrees(self, ticks: float) -> float:
        return ticks * 360 / self.turn

    async def _ask(self, prompt: str) -> str:
        try:
            answer = (await self.ask(prompt + ": ")).strip().lower()
        except EOFError:
            raise Aborted("input ended: calibration not saved") from None
        if answer in ("q", "quit"):
            raise Aborted("calibration stopped: not saved")
        return answer


# -- checks and summaries ---------------------------------------------------------


def limit_warnings(calibration: Calibration, robot: Robot) -> list[str]:
    """A warning for each joint whose model limits map outside its calibrated range."""
    names = [n for n in robot.joint_names if n in calibration.joints]
    ticks = calibration.mapping(names)
    tolerance = degrees_to_ticks(LIMIT_TOLERANCE_DEG, calibration.ticks_per_turn)
    warnings = []
    for index, name in enumerate(names):
        joint = robot.joints[robot.joint_names.index(name)]
        ends = sorted(float(ticks.offset[index] + q / ticks.scale[index]) for q in joint.position)
        low, high = calibration.joints[name].range
        if ends[0] < low - tolerance or ends[1] > high + tolerance:
            warnings.append(
                f"warning: {name}: the model's limits [{joint.position[0]:.3g}, "
                f"{joint.position[1]:.3g}] rad map to ticks {ends[0]:.0f}..{ends[1]:.0f}, "
                f"beyond the calibrated range {low}..{high}: the joint would hit its stop "
                "before the model's limit (narrow the limits in the robot definition)")
    return warnings


SUMMARY_HEADERS = ("joint", "id", "offset [ticks]", "direction", "range [ticks]",
                   "range [rad]", "model limits [rad]")


def summary(calibration: Calibration, robot: Robot) -> str:
    """The calibration as a table, with the model's limits beside each range."""
    from armd.bus.scan import table  # the same table layout as `armd scan`

    rows = []
    for name, joint in calibration.joints.items():
        low, high = calibration.mapping([name]).range_radians()
        limits = next((j.position for j in robot.joints if j.name == name), None)
        rows.append([name, str(joint.servo_id), f"{joint.offset:g}", f"{joint.direction:+d}",
                     f"{joint.range[0]}..{joint.range[1]}",
                     f"{float(low[0]):.3f}..{float(high[0]):.3f}",
                     "?" if limits is None else f"{limits[0]:.3f}..{limits[1]:.3f}"])
    return table(rows, SUMMARY_HEADERS)


def write(calibration: Calibration, robot: Robot, path: Path, out: Print) -> None:
    """Save ``calibration`` (keeping a previous file as ``.bak``) and print its summary.

    Raises:
        SaveError: the file could not be written; a previous one is left as it was.
    """
    backup = cal.save(calibration, path, backup=True)
    if backup is not None:
        out(f"the previous calibration is kept as {backup}")
    out(summary(calibration, robot))
    for warning in limit_warnings(calibration, robot):
        out(warning)
    out(f"wrote the calibration of arm {calibration.arm!r} ({calibration.source}) to {path}")


def ticks_per_turn(robot: Robot) -> int:
    """Resolution of the robot's servos [ticks/rev].

    Raises:
        ConfigError: the robot has no Feetech bus.
    """
    return _protocol(robot).ticks_per_turn


def _protocol(robot: Robot) -> Protocol:
    if robot.bus is None or robot.bus.protocol not in PROTOCOLS:
        protocol = "none" if robot.bus is None else robot.bus.protocol
        raise ConfigError(f"robot {robot.name!r} has no Feetech bus to calibrate (bus protocol "
                          f"{protocol}); calibration needs one of {', '.join(sorted(PROTOCOLS))}")
    return PROTOCOLS[robot.bus.protocol]


# -- LeRobot import ----------------------------------------------------------------


def import_lerobot(robot: Robot, source: Path, arm: str) -> Calibration:
    """A LeRobot calibration JSON as armd's, checked against the robot.

    Raises:
        ConfigError: a bad file, motor names that are not the robot's joints,
            or ids that differ from the robot's bus map (the message names them).
    """
    loaded = cal.load(source, ticks_per_turn(robot))
    if loaded.source != "lerobot":
        raise ConfigError(f"{source} is an armd calibration already; use it as it is")
    names, joints = set(loaded.joints), set(robot.joint_names)
    if names != joints:
        unknown = ", ".join(sorted(names - joints)) or "none"
        missing = ", ".join(sorted(joints - names)) or "none"
        raise ConfigError(f"{source}: motor names do not match {robot.name}'s joints: unknown "
                          f"{unknown}; missing {missing} (joints: {', '.join(robot.joint_names)})")
    assert robot.bus is not None
    wrong = [f"{n} has id {loaded.joints[n].servo_id}, the bus map says {i}"
             for n, i in zip(robot.joint_names, robot.bus.ids, strict=True)
             if loaded.joints[n].servo_id != i]
    if wrong:
        raise ConfigError(f"{source}: ids do not match {robot.name}'s bus map: "
                          f"{'; '.join(wrong)}")
    ordered = {n: loaded.joints[n] for n in robot.joint_names}
    return dataclasses.replace(loaded, arm=arm, robot=robot.name, joints=ordered)


# -- running -------------------------------------------------------------------------


async def calibrate(robot: Robot, port: str, arm: str, path: Path, ask: Ask, out: Print,
                    invert: Iterable[str] = (), period: float = SAMPLE_PERIOD) -> Calibration:
    """Open the bus, run the interactive flow, save the file; torque stays off.

    Raises:
        BusError: the port cannot be opened, a servo is missing, the bus failed.
        Aborted: the user quit (nothing is written).
    """
    protocol = _protocol(robot)
    assert robot.bus is not None  # _protocol checked it
    bus = BusClient(port, robot.bus.baud, protocol, latency=max(robot.bus.latency, 0.01),
                    retries=robot.bus.retries)
    await bus.open()
    try:
        calibrator = Calibrator(robot, bus, arm, ask, out, invert, period)
        result = await calibrator.run()
    finally:
        bus.close()
    write(result, robot, path, out)
    out("torque is still OFF: the arm stays limp until the daemon (or you) turns it on.")
    return result


async def terminal_ask(prompt: str) -> str:
    """Read a line from stdin in a daemon thread: the event loop keeps running.

    A daemon thread (not the loop's executor) so that Ctrl-C is never held up
    by a thread blocked in ``input``.

    Raises:
        EOFError: stdin ended.
    """
    loop = asyncio.get_running_loop()
    future: asyncio.Future[str] = loop.create_future()

    def settle(line: str | None) -> None:
        if future.done():
            return
        if line is None:
            future.set_exception(EOFError())
        else:
            future.set_result(line)

    def read() -> None:
        try:
            line: str | None = input(prompt)
        except (EOFError, OSError, ValueError):
            line = None
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(settle, line)

    threading.Thread(target=read, name="armd-calibrate-stdin", daemon=True).start()
    return await future


def parser() -> argparse.ArgumentParser:
    """``armd calibrate``'s command line."""
    p = argparse.ArgumentParser(
        prog="armd calibrate", description="Measure the calibration of one arm (zero pose, "
        "then each joint's range) and write it; or import a LeRobot calibration JSON.")
    p.add_argument("--robot", default="so101", help="robot name or robot.toml (default so101)")
    p.add_argument("--port", help="serial device of the arm's bus (required unless importing)")
    p.add_argument("--name", help="the arm's name (default: the robot's name)")
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="where to write it (default: the arm's file under "
                   "$ARMD_CALIBRATION_DIR or ~/.local/state/armd/calibration)")
    p.add_argument("--invert", action="append", default=[], metavar="JOINT",
                   help="a joint whose servo counts down as the joint angle grows (repeatable)")
    p.add_argument("--import-lerobot", type=Path, metavar="FILE",
                   help="convert a LeRobot calibration JSON instead (no port needed)")
    return p


def main(argv: Sequence[str] | None = None, ask: Ask = terminal_ask,
         out: Print = print) -> int:
    """``armd calibrate``: 0 when written, 1 when it was not.

    Not written: a servo or the port failed, the user quit, or the file could not
    be saved (disk full...; a previous file is then left as it was).

    Raises:
        ConfigError: a bad robot, option or file (``armd`` exits 2 with its message).
    """
    ns = parser().parse_args(argv)
    robot = load_robot(ns.robot)
    arm = ns.name or robot.name
    path = ns.out or cal.default_path(arm)
    if ns.import_lerobot is None and not ns.port:
        raise ConfigError("armd calibrate needs --port DEVICE (see `armd scan`), "
                          "or --import-lerobot FILE")
    try:
        if ns.import_lerobot is not None:
            write(import_lerobot(robot, ns.import_lerobot, arm), robot, path, out)
        else:
            asyncio.run(calibrate(robot, ns.port, arm, path, ask, out, ns.invert))
    except (BusError, Aborted, cal.SaveError) as exc:
        out(f"armd calibrate: {exc}")
        return 1
    except KeyboardInterrupt:
        out("armd calibrate: interrupted: calibration not saved (torque may be off)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
