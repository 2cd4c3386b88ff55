"""The real arm on a Feetech STS/SCS servo bus.

Each tick is one SYNC_READ of present position and speed (and, every
``health_every`` cycles, load, voltage and temperature in the same contiguous
read) and one SYNC_WRITE of goal positions.  A servo missing from the
SYNC_READ is asked again on its own within the tick, up to the bus's retries;
one that still does not answer, one that reports error bits, or a port that
vanished is a :class:`BackendError` naming the servo and why, which puts the
loop in fault.  The port is then re-opened in the background; once it works,
the servos are read again and commanded where they are, so nothing jumps, and
motion resumes only on a new goal.

Start-up reads every servo before commanding any: the first goal position
written is where each servo already is, then torque is switched on.  Closing
leaves torque on, holding the arm: a gravity-loaded arm must never drop.

The state read carries each servo's load (every cycle) and temperature (with
the health read) for the loop's stall and heat protection, and the loop's
torque limits go to each STS servo's ``torque_limit`` register (an SCS servo
has none), re-applied whenever the port is opened again, as are the RAM
registers of ``[bus.settings]`` (``armd setup-servos`` writes the EEPROM ones).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Any

import numpy as np

from armd.backends.base import Backend, JointState
from armd.bus import feetech
from armd.bus.calibration import Calibration, TickMap
from armd.bus.client import BusClient, PendingRead
from armd.bus.feetech import ERROR_FLAGS, PROTOCOLS, Block, table
from armd.errors import BackendError, BusError, ConfigError, ServoAlarm
from armd.robot import Bus, FloatArray, Robot

log = logging.getLogger(__name__)

#: Wait between attempts to re-open a vanished port [s].
REOPEN_INTERVAL = 0.5
#: Share of a tick a bus cycle may take before the bus is read every other tick (or rarer).
BUS_SHARE = 0.8
#: Bytes of the per-tick read from present_position: position and speed (2 each), load.
FAST_READ = 6
#: ... and with voltage and temperature.
HEALTH_READ = 8
#: ``read_ahead = "lead"``: the least time a cycle's SYNC_READ goes out before its tick [s].
MIN_LEAD = 0.0005
#: ... and by how much of itself it shrinks in a cycle whose answers were in (2 s to 1/e at 250 Hz).
LEAD_DECAY = 0.002
#: Full scale of ``present_load`` and ``torque_limit`` [0.1 % of the servo's maximum torque].
FULL_SCALE = 1000


class ServoHealth:
    """What state reports about the servos, in joint order, as last read.

    Attributes:
        ids: bus ids.
        joints: joint names.
        load: each servo's ``present_load``, signed [0.1 % of its maximum torque].
        voltage: [V], NaN until read.
        temperature: [°C], NaN until read.
        errors: error bits last reported.
        timeouts: replies that did not come, per servo.
    """

    def __init__(self, ids: tuple[int, ...], joints: tuple[str, ...]) -> None:
        self.ids = ids
        self.joints = joints
        self.load = np.zeros(len(ids))
        self.voltage = np.full(len(ids), math.nan)
        self.temperature = np.full(len(ids), math.nan)
        self.errors = [0] * len(ids)
        self.timeouts = [0] * len(ids)

    def note(self, block: Block) -> None:
        """Take one cycle's readings.

        Raises:
            ServoAlarm: a servo reported error bits (the first such, named).
        """
        values = block.values
        if "present_load" in values:
            self.load = np.array(values["present_load"], dtype=float)
        if "present_voltage" in values:
            self.voltage = np.array(values["present_voltage"], dtype=float) / 10.0
        if "present_temperature" in values:
            self.temperature = np.array(values["present_temperature"], dtype=float)
        self.errors = block.errors
        if any(block.errors):
            joint = next(k for k, error in enumerate(block.errors) if error)
            error = ERROR_FLAGS[block.errors[joint]]
            raise ServoAlarm(f"servo {self.ids[joint]} ({self.joints[joint]}) reports "
                             f"{error.describe()}", self.ids[joint], int(error))

    def to_wire(self) -> list[dict[str, Any]]:
        """Each servo's map in state."""
        return [{"id": servo_id, "joint": joint, "temperature": _number(temperature),
                 "voltage": _number(voltage), "load": load / FULL_SCALE,
                 "errors": ERROR_FLAGS[error].describe(), "timeouts": timeouts}
                for servo_id, joint, temperature, voltage, load, error, timeouts in zip(
                    self.ids, self.joints, self.temperature.tolist(), self.voltage.tolist(),
                    self.load.tolist(), self.errors, self.timeouts, strict=True)]


def _number(value: float) -> float | None:
    """A reading for the wire: None until read."""
    return None if math.isnan(value) else value


class BusBackend(Backend):
    """A robot's joints on one Feetech bus.

    Args:
        robot: the robot; its ``[bus]`` map gives protocol, baud rate and ids.
        port: the serial device.
        calibration: this arm's calibration (ticks <-> radians).

    Raises:
        ConfigError: the robot has no STS/SCS bus map, or the calibration does
            not match it.
    """

    kind = "serial"

    def __init__(self, robot: Robot, port: str, calibration: Calibration) -> None:
        bus = _sts_or_scs(robot)
        self.robot = robot
        self.bus = bus
        self.calibration = calibration
        self.map = _checked_map(robot, bus, calibration)
        self.client = BusClient(port, bus.baud, PROTOCOLS[bus.protocol], bus.latency, bus.retries)
        self.health = ServoHealth(self.map.ids, tuple(robot.joint_names))
        self._cycle = 0  # bus cycles (reads) done
        self._ticks = 0  # read() calls
        self.every = 1  # bus cycles happen every this many ticks
        self._cycle_time = 0.0  # smoothed duration of a bus cycle [s]
        self._period = 0.0  # smoothed time between ticks [s]
        self._last_t: float | None = None
        self._last = JointState(np.zeros(robot.dof), np.zeros(robot.dof))
        self._last_ticks: FloatArray | None = None
        self._reopening: asyncio.Task[None] | None = None
        self._ready = False  # opened, servos checked and holding: ticks may use the bus
        # Torque switched off (parked): on an STS servo a goal write would switch it on again.
        self._relaxed = False
        self._ahead: PendingRead | None = None  # the next cycle's SYNC_READ, if sent
        self._asking: asyncio.TimerHandle | None = None  # read_ahead "lead": when it is sent
        self._lead = MIN_LEAD  # read_ahead "lead": how long before its tick [s]
        self._can_limit = "torque_limit" in table(PROTOCOLS[bus.protocol])
        self._goal_register = feetech.register_of(PROTOCOLS[bus.protocol], "goal_position")
        self._torque_limit = [1.0] * robot.dof  # per joint, of its maximum torque, as last asked
        self._max_torque = np.full(robot.dof, float(FULL_SCALE))  # each servo's [0.1 % of stall]

    # -- Backend ---------------------------------------------------------------

    async def connect(self) -> JointState:  # noqa: D102
        await self._open()
        return self._last

    async def read(self, t: float) -> JointState:  # noqa: D102
        if not self._ready or not self.client.is_open:  # never beside a re-open's traffic
            self._ready = False
            self._reopen_in_background()
            raise BackendError(f"{self.client.port} is gone; re-opening it in the background")
        self._note_period(t)
        self._ticks += 1
        if self._ticks % self.every:
            return self._last  # the bus cannot keep up with every tick: see report()
        started = time.monotonic()
        self._cycle += 1
        ahead, self._ahead = self._ahead, None
        values = (await self._read_all(self._read_length(self._cycle), ahead)).values
        ticks = np.array(values["present_position"], dtype=float)
        speed = np.array(values["present_speed"], dtype=float)
        self._last_ticks = ticks
        self._last = JointState(self.map.to_radians(ticks), self.map.speed_to_radians(speed),
                                self._loads(), self._temperatures())
        self._note_cycle(time.monotonic() - started)
        if self.bus.read_ahead == "lead":
            self._ask_before_next_tick(t, ahead is not None)
        return self._last

    async def write(self, q: FloatArray, dq: FloatArray) -> None:  # noqa: D102
        if self._ticks % self.every or self._relaxed:
            return  # between bus cycles, or limp on purpose
        goals = feetech.sync_write_values(self._goal_register, self.map.ids,
                                          self._goal_ticks(q), self.client.protocol)
        try:
            if self.bus.read_ahead == "tick":  # with the next cycle's reading
                self._ahead = self.client.sync_read_request(
                    "present_position", self._read_length(self._cycle + 1), self.map.ids,
                    preceding=goals)
            else:
                self.client.send(goals)
        except BusError as exc:
            raise BackendError(str(exc)) from exc

    def stop(self) -> None:  # noqa: D102
        ticks = self._last_ticks
        if ticks is None or not self.client.is_open or self._relaxed:
            return
        with contextlib.suppress(Exception):  # the stop path never raises
            hold = [round(float(x)) for x in ticks]
            self.client.sync_write("goal_position", dict(zip(self.map.ids, hold, strict=True)))

    def limit_torque(self, joint: int, fraction: float) -> bool:  # noqa: D102
        if not self._can_limit:
            return False
        self._torque_limit[joint] = min(max(fraction, 0.0), 1.0)
        if self.client.is_open:  # else _open() writes it
            try:
                self.client.sync_write("torque_limit",
                                       {self.map.ids[joint]: self._limit_register(joint)})
            except BusError as exc:  # the next read finds the port gone and re-opens it
                log.warning("could not limit %s's torque: %s", self.robot.joint_names[joint], exc)
        return True

    def relax(self) -> bool:  # noqa: D102
        if not self.client.is_open:
            return False
        self.client.sync_write("torque_enable", dict.fromkeys(self.map.ids, 0))
        self._relaxed = True
        return True

    def close(self) -> None:  # noqa: D102
        self._cancel_asking()
        if self._reopening is not None:
            self._reopening.cancel()
            self._reopening = None
        self.client.close()

    @property
    def asked_ahead(self) -> PendingRead | None:
        """The next bus cycle's SYNC_READ, sent ahead and not yet collected, if any."""
        return self._ahead

    def report(self) -> dict[str, Any]:
        """Bus and per-servo health for state."""
        rate = 0.0 if self._period <= 0 else 1.0 / (self._period * self.every)
        return {"port": self.client.port, "baud": self.bus.baud, "open": self.client.is_open,
                "rate": round(rate, 1), "every": self.every,
                "cycle_us": round(self._cycle_time * 1e6, 1), "read_ahead": self.bus.read_ahead,
                "lead_us": round(self._lead * 1e6, 1) if self.bus.read_ahead == "lead" else None,
                **self.client.stats(),
                "servos": self.health.to_wire()}

    def _note_period(self, t: float) -> None:
        if self._last_t is not None and t > self._last_t:
            step = t - self._last_t
            self._period = step if self._period == 0 else 0.95 * self._period + 0.05 * step
        self._last_t = t

    def _note_cycle(self, duration: float) -> None:
        """Read the bus every ``every`` ticks when a cycle takes more than its share of one."""
        smooth = self._cycle_time
        self._cycle_time = duration if smooth == 0 else 0.9 * smooth + 0.1 * duration
        if self._period <= 0 or self._cycle < 20:
            return
        every = max(1, math.ceil(self._cycle_time / (BUS_SHARE * self._period)))
        if every < self.every and self._cycle_time * 1.25 > BUS_SHARE * self._period * every:
            return  # hysteresis: slow down at once, speed up only with margin
        if every != self.every:
            self.every = every
            log.warning("a bus cycle takes %.2f ms, %.0f %% of a tick: the bus runs every %d "
                        "ticks (%.0f Hz)", self._cycle_time * 1e3,
                        100 * self._cycle_time / self._period, every,
                        1 / (self._period * every))

    def _ask_before_next_tick(self, t: float, asked_ahead: bool) -> None:
        """``read_ahead = "lead"``: send the next bus cycle's SYNC_READ shortly before its tick.

        The lead starts at :data:`MIN_LEAD` and grows by what a tick had to wait
        for answers asked ahead that were not all in (the bus's round trip,
        found out), to half the time between bus cycles at most, and shrinks
        by :data:`LEAD_DECAY` a cycle while none waits: it follows the longest
        round trips (a tick that waits is a tick of ``read_ahead = "off"``).

        Args:
            t: this tick's time on the loop's grid [s, monotonic].
            asked_ahead: this tick's reading was asked ahead (so its wait counts).
        """
        if self._period <= 0 or self._asking is not None:
            return  # the first tick: its period is not known yet
        between = self.every * self._period
        if asked_ahead and self.client.waited > 0:
            self._lead = min(self._lead + self.client.waited, between / 2)
        elif asked_ahead:
            self._lead = max(MIN_LEAD, self._lead * (1 - LEAD_DECAY))
        delay = t + between - min(self._lead, between / 2) - time.monotonic()
        self._asking = asyncio.get_running_loop().call_later(max(0.0, delay), self._ask)

    def _ask(self) -> None:
        """Send the next bus cycle's SYNC_READ (its tick collects the answers)."""
        self._asking = None
        if self._ahead is not None or not self._ready or not self.client.is_open:
            return
        with contextlib.suppress(BusError):  # the tick finds the port gone and says so
            self._ahead = self.client.sync_read_request(
                "present_position", self._read_length(self._cycle + 1), self.map.ids)

    def _cancel_asking(self) -> None:
        if self._asking is not None:
            self._asking.cancel()
            self._asking = None

    # -- start-up and recovery -------------------------------------------------

    async def _open(self) -> None:
        """Open the port, find every servo, read them, command them where they are."""
        self._ahead = None  # asked on a port that is gone
        self._cancel_asking()
        try:
            await self.client.open()
        except BusError as exc:
            raise BackendError(f"{exc}; `armd scan` lists the ports and what answers") from exc
        try:
            await self._check_servos()
            ticks = np.array((await self._read_all(HEALTH_READ)).values["present_position"],
                             dtype=float)
            self._last_ticks = ticks
            self._last = JointState(self.map.to_radians(ticks), np.zeros(self.robot.dof),
                                    self._loads(), self._temperatures())
            hold = dict(zip(self.map.ids, (int(x) for x in ticks), strict=True))
            self.client.sync_write("goal_position", hold)  # first command: where it is
            self._write_ram_settings()
            if self._can_limit:
                self.client.sync_write("torque_limit", {
                    i: self._limit_register(joint) for joint, i in enumerate(self.map.ids)})
            self.client.sync_write("torque_enable", dict.fromkeys(self.map.ids, 1))
            self._ready = True
        except BaseException:
            self.client.close()
            raise

    async def _check_servos(self) -> None:
        """Ping every servo; read its maximum torque; check a LeRobot calibration's offsets."""
        for joint, (servo, name) in enumerate(zip(self.health.ids, self.health.joints,
                                                   strict=True)):
            try:
                await self.client.ping(servo)
            except BusError as exc:
                raise BackendError(
                    f"servo {servo} ({name}) does not answer on {self.client.port} "
                    f"at {self.bus.baud} baud: check its power and cable, the baud rate and "
                    f"its id (`armd scan`)") from exc
            values, _ = await self.client.read(servo, "max_torque", 2)
            self._max_torque[joint] = max(1, values["max_torque"])
            expected = self.calibration.joints[name].homing_offset
            if expected is not None:
                values, _ = await self.client.read(servo, "homing_offset", 2)
                if values["homing_offset"] != expected:
                    raise ConfigError(
                        f"servo {servo} ({name}) has homing offset "
                        f"{values['homing_offset']}, the calibration expects {expected}: this "
                        f"calibration was made for another arm or the servo was re-homed")

    def _write_ram_settings(self) -> None:
        """``[bus.settings]`` values of RAM registers (``acceleration``): lost at power-off."""
        registers = table(PROTOCOLS[self.bus.protocol])
        for servo, joint in zip(self.map.ids, self.robot.joint_names, strict=True):
            for name, value in self.bus.settings_of(joint).items():
                if not registers[name].eeprom:
                    self.client.sync_write(name, {servo: value})

    def _reopen_in_background(self) -> None:
        if self._reopening is None or self._reopening.done():
            self._ready = False
            self._reopening = asyncio.get_running_loop().create_task(self._reopen())

    async def _reopen(self) -> None:
        """Try to re-open the port until it works (the loop keeps its fault meanwhile)."""
        self.client.close()
        while True:
            await asyncio.sleep(REOPEN_INTERVAL)
            try:
                await self._open()
            except (BackendError, ConfigError) as exc:
                log.debug("re-opening %s failed: %s", self.client.port, exc)
                continue
            log.warning("%s is back; servos read and holding where they are", self.client.port)
            return

    # -- per tick ----------------------------------------------------------------

    def _read_length(self, cycle: int) -> int:
        """Bytes bus cycle ``cycle`` reads: with voltage and temperature every ``health_every``."""
        return HEALTH_READ if cycle % self.bus.health_every == 0 else FAST_READ

    async def _read_all(self, length: int, ahead: PendingRead | None = None) -> Block:
        """Present state of every servo: one SYNC_READ, then single reads for the missing.

        Args:
            length: bytes to read from ``present_position``.
            ahead: that SYNC_READ, already sent (``[bus] read_ahead``), or None.

        Raises:
            BackendError: a servo did not answer after the retries, reported error
                bits, or the port failed.
        """
        try:
            if ahead is None or ahead.length != length:
                ahead = self.client.sync_read_request("present_position", length, self.map.ids)
            block = await self.client.sync_read_block(ahead)
            if block is None:
                block = await self._read_each(ahead)
        except BusError as exc:
            raise BackendError(str(exc)) from exc
        self.health.note(block)
        return block

    async def _read_each(self, pending: PendingRead) -> Block:
        """What came of a SYNC_READ, and a single read of each servo missing from it."""
        answers = await self.client.sync_read_answers(pending)
        for joint, servo in enumerate(self.map.ids):
            if servo not in answers:
                self.health.timeouts[joint] += 1
                try:
                    values, status = await self.client.read(servo, "present_position",
                                                            pending.length)
                except BusError as exc:
                    raise BackendError(f"servo {servo} ({self.health.joints[joint]}) did not "
                                       f"answer: {exc}") from exc
                answers[servo] = (values, status.error)
        names = answers[self.map.ids[0]][0]
        return Block({name: [answers[i][0][name] for i in self.map.ids] for name in names},
                     [int(answers[i][1]) for i in self.map.ids])

    def _limit_register(self, joint: int) -> int:
        """``torque_limit`` for ``joint``'s limit [0.1 % of stall torque]."""
        return round(self._torque_limit[joint] * float(self._max_torque[joint]))

    def _loads(self) -> FloatArray:
        """Each joint's load, signed, as a fraction of its servo's maximum torque."""
        loads: FloatArray = self.health.load / self._max_torque
        return loads

    def _temperatures(self) -> FloatArray:
        """Each joint's servo temperature [°C], NaN before the first health read."""
        return self.health.temperature

    def _goal_ticks(self, q: FloatArray) -> list[int]:
        """Goal positions [ticks], never beyond the calibrated range."""
        ticks = np.rint(self.map.to_ticks(q))
        np.maximum(ticks, self.map.low, out=ticks)  # np.clip costs twice these two
        np.minimum(ticks, self.map.high, out=ticks)
        goals: list[int] = ticks.astype(int).tolist()
        return goals


def nominal_calibration(robot: Robot) -> Calibration:
    """Servo zero at mid-turn, ticks growing with the angle, the whole turn usable.

    Right for the emulator and for servos set up that way; a real arm needs its
    own calibration.

    Raises:
        ConfigError: the robot has no STS/SCS bus map.
    """
    from armd.bus.calibration import JointCalibration

    bus = _sts_or_scs(robot)
    turn = PROTOCOLS[bus.protocol].ticks_per_turn
    joints = {name: JointCalibration(i, turn / 2, 1, (0, turn - 1))
              for name, i in zip(robot.joint_names, bus.ids, strict=True)}
    return Calibration(robot.name, robot.name, turn, joints, source="nominal")


def _sts_or_scs(robot: Robot) -> Bus:
    bus = robot.bus
    if bus is None or bus.protocol not in PROTOCOLS:
        found = "no [bus] table" if bus is None else f"a {bus.protocol!r} bus"
        raise ConfigError(f"robot {robot.name} has {found}; the serial backend needs a [bus] "
                          f"table with protocol sts or scs")
    return bus


def _checked_map(robot: Robot, bus: Bus, calibration: Calibration) -> TickMap:
    """The calibration's tick map, checked against the bus map and the joint limits."""
    mapping = calibration.mapping(robot.joint_names)
    if mapping.ids != bus.ids:
        raise ConfigError(f"the calibration of {calibration.arm!r} names servo ids "
                          f"{list(mapping.ids)}, the bus map of {robot.name} {list(bus.ids)}")
    warn_outside_range(robot, mapping)
    return mapping


def warn_outside_range(robot: Robot, mapping: TickMap) -> None:
    """Log each joint whose limits reach beyond what its servo was calibrated to reach."""
    low, high = mapping.range_radians()
    for name, lo, hi, limit_lo, limit_hi in zip(robot.joint_names, low, high, robot.lower,
                                                 robot.upper, strict=True):
        if limit_lo < lo - 1e-9 or limit_hi > hi + 1e-9:
            log.warning("joint %s: limits [%.3f, %.3f] rad reach beyond the calibrated range "
                        "[%.3f, %.3f] rad; commands are clamped to the range", name, limit_lo,
                        limit_hi, lo, hi)
