"""An emulated Feetech STS (or SCS) servo bus on a pseudo-terminal.

:class:`VirtualBus` opens a pty and answers the real protocol on it, so the
daemon's serial backend opens :attr:`VirtualBus.port` exactly as it opens a
USB adapter and cannot tell the difference except by timing (replies come as
fast as the host allows, not at 1 Mbaud byte times).  Each servo has a
256-byte control table with STS3215 defaults, simple dynamics (the position
moves to the goal at a capped speed and acceleration while torque is on) and
the faults a bus shows in practice: lost and corrupted replies, absent
servos, alarm bits, slow replies and a port that vanishes (cable pulled) and
reappears.

Deliberate choices, where real hardware varies:

* No echo: half-duplex USB adapters with a shared TX/RX line echo the request
  before the reply; this emulator does not (the pty is raw, echo off).
* The EEPROM area (addresses below 40) is kept across a power cycle
  (:meth:`VirtualBus.power_cycle`) only when written while ``lock`` (address
  55) is 0; ``lock`` is 1 at power-on.  A write while locked takes effect at
  once, in RAM, until the power goes, as on a real STS3215.
* A WRITE that changes ``id`` is answered from the old id (the SDK waits for
  the id it addressed); the servo answers to the new one from then on.
* A write of ``goal_position`` switches the torque on, as the firmware does:
  the vendor's examples never write ``torque_enable``.  Writing 0 to it frees
  the servo until the next goal; writing 128 makes the present position the
  middle of the turn (2048 of 4096) by adjusting ``homing_offset``.
* A broadcast PING is answered by every present servo in id order (a real bus
  needs distinct return delays for that; ``armd scan`` relies on unicast).
  Servos that share an id (a new kit's, all at id 1: :meth:`VirtualBus.kit`)
  answer at once and their replies collide: the bytes arrive garbled.
* A servo hears only requests sent at its baud rate (``baud_rate``, address
  6), read from the pty's line settings as the client set them; a rate the
  pty cannot name (250 and 128 kbaud) reaches every servo.
* SYNC_READ replies follow the order of the ids in the request; an absent
  servo leaves a gap.
* A servo whose response status level (address 8) is 0 answers only PING and
  READ, judged after the request runs (so the WRITE that sets it is silent).
* Each reply waits for its servo's return delay (address 7, 2 µs per unit;
  a SYNC_READ's replies one after another): 0 by default, as a set-up arm
  has it; ``return_delay=250`` is a servo as shipped (500 µs).  Use
  :meth:`VirtualBus.reply_delay` for slow replies beyond that.
* A request whose bytes stop arriving for :data:`STALE_S` is dropped, as a
  servo's receive timeout would (much shorter on hardware).
* Load heats the winding (first order: :data:`HEAT_RISE_C` x load² above
  ambient once steady, time constant :data:`HEAT_TAU_S`) and draws current
  (``present_current``, 6.5 mA units).  The firmware's protections: OVERHEAT
  over ``max_temperature``; OVERLOAD after ``protection_time`` over
  ``overload_torque``, the torque then limited to ``protective_torque``; an
  alarm in ``unloading_condition`` switches the torque off.
  :meth:`VirtualBus.elapse` lets emulated minutes pass at once.

Run ``python -m armd.bus.emulator --robot so101`` (or ``armd emulate``) for a
bus a daemon can open from another process.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import sys
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType

from armd.bus import feetech
from armd.bus.feetech import (
    BROADCAST_ID,
    REGISTERS,
    STS,
    Instruction,
    Protocol,
    ServoError,
)
from armd.errors import PacketError

#: Top speed with ``goal_speed`` 0 (STS3215 at 12 V: ~0.8 rev/s) [ticks/s of a 4096-tick turn].
DEFAULT_SPEED = 3400.0
#: Acceleration with ``acceleration`` 0 ("as fast as the motor can") [ticks/s^2 of 4096].
DEFAULT_ACCELERATION = 50_000.0
#: Unit of the ``acceleration`` register [ticks/s^2].
ACCELERATION_UNIT = 100.0
#: Load per tick of error between goal and position, per unit of ``p_coefficient``
#: [0.1 % of max torque / tick]: the default 32 gives full torque 125 ticks (11°) off.
LOAD_PER_P_TICK = 0.25
#: Longest integration step of the dynamics [s].
STEP_S = 0.002
#: Poll period of the serving thread: dynamics advance at least this often [s].
POLL_S = 0.02
#: An incomplete request older than this is dropped (a servo's receive timeout) [s].
STALE_S = 0.25
#: How often ``armd emulate`` prints a PWM-serial controller's pulses, when they changed [s].
PWM_REPORT_EVERY = 1.0
#: Addresses below this are EEPROM (kept across power cycles, guarded by ``lock``).
EEPROM_END = 40
#: Addresses of the read-only firmware version and model number.
READ_ONLY_LOW = range(0, 5)
#: The read-only feedback area (present position to the second goal position).
FEEDBACK = range(56, 80)
#: ``lock`` value at power-on (1: EEPROM writes refused).
LOCK_AT_POWER_ON = 1
#: Temperature read by a healthy servo [°C] and by one with an OVERHEAT alarm (above max).
TEMPERATURE_C = 30
#: Voltage read by a healthy servo [0.1 V].
VOLTAGE_DV = 120
#: Temperature rise of a winding at full load, once steady [°C] (an STS3215 stalled at
#: 12 V passes 70 °C within a minute or two), and its time constant [s].
HEAT_RISE_C = 90.0
HEAT_TAU_S = 60.0
#: Current drawn at rest and added at full load [A] (STS3215 at 12 V: 2.7 A stall).
IDLE_CURRENT_A = 0.05
STALL_CURRENT_A = 2.7
#: Unit of ``present_current`` [A] (6.5 mA).
CURRENT_UNIT_A = 0.0065
#: Address of the unloading condition: the alarm bits that switch the torque off.
UNLOADING_CONDITION = 19
#: Address of the return delay register, and its unit [s].
RETURN_DELAY = REGISTERS["return_delay"].address
RETURN_DELAY_UNIT = 2e-6
#: Address of the ``response status level`` register (0: answer only PING and READ).
RESPONSE_LEVEL = 8
#: Address of the asynchronous-write flag (set by REG_WRITE until ACTION).
ASYNC_FLAG = 64
#: Address of ``baud_rate`` (1 byte: a code of :data:`~armd.bus.feetech.BAUD_RATES`).
BAUD_RATE = REGISTERS["baud_rate"].address
#: Addresses of ``torque_enable`` and ``goal_position`` (2 bytes).
TORQUE_ENABLE = REGISTERS["torque_enable"].address
GOAL_POSITION = REGISTERS["goal_position"].address
#: ``torque_enable`` value that makes the present position the middle of the turn.
SET_MIDDLE = 128

#: Return delay of a servo as the factory ships it [2 µs]: 500 µs.
FACTORY_RETURN_DELAY = 250
#: The pty's line speed code -> baud rate [bit/s], for the rates a servo can be set to.
_LINE_RATES = {code: rate for rate in feetech.BAUD_RATES.values()
               if (code := getattr(termios, f"B{rate}", None)) is not None}

#: Power-on values of the control table beyond those derived from the constructor.
_DEFAULTS = {
    "max_temperature": 70,
    "max_voltage": 140,
    "min_voltage": 40,
    "max_torque": 1000,
    "torque_limit": 1000,
    "present_voltage": VOLTAGE_DV,
    "present_temperature": TEMPERATURE_C,
}
#: Power-on bytes of unnamed STS3215 registers: address -> value.
_DEFAULT_BYTES = {0: 3, 1: 9, RESPONSE_LEVEL: 1, 18: 12, 19: 44, 20: 47, 21: 32, 22: 32,
                  24: 16, 26: 1, 27: 1, 28: 244, 29: 1, 30: 1, 34: 20, 35: 200, 36: 80,
                  37: 10, 38: 200, 39: 10}


@dataclass
class _Fault:
    """A reply fault still to apply: to ``servo_id`` (None: any), ``count`` more times."""

    servo_id: int | None
    count: int | None

    def take(self, servo_id: int) -> bool:
        """Whether this fault hits a reply of ``servo_id`` now (and count it)."""
        if self.servo_id is not None and self.servo_id != servo_id:
            return False
        if self.count is None:
            return True
        if self.count <= 0:
            return False
        self.count -= 1
        return True


class _Servo:
    """One emulated servo: its control table and its motion.

    Positions are floats in ticks: ``raw`` is the encoder angle in
    [0, ticks_per_turn); the servo reports ``raw - homing_offset`` (mod a turn)
    as its present position and steers that value to the goal.
    """

    def __init__(self, servo_id: int, protocol: Protocol, model: int, ticks: int) -> None:
        self.protocol = protocol
        self.table = feetech.table(protocol)
        self.turn = protocol.ticks_per_turn
        self.scale = self.turn / 4096  # speeds and accelerations are quoted for 4096 ticks
        self.memory = bytearray(256)
        self.raw = float(ticks % self.turn)
        self.speed = 0.0  # [ticks/s], signed
        self.present = True
        self.blocked = False
        self.error = 0  # alarm bits injected by a test (set_error)
        self.tripped = 0  # alarm bits the servo's own protections raised
        self.temperature = float(TEMPERATURE_C)  # winding [°C]
        self.overloaded_for = 0.0  # how long the load has been over the overload torque [s]
        self.pending: tuple[int, bytes] | None = None
        self.stale = False  # written since the feedback registers were last refreshed
        self.eeprom = bytearray(EEPROM_END)  # what survives a power cycle
        for address, value in _DEFAULT_BYTES.items():
            self.memory[address] = value
            if address < EEPROM_END:
                self.eeprom[address] = value
        for name, value in _DEFAULTS.items():
            if name in self.table:
                self.set(name, value)
        self.set("model_number", model)
        self.set("id", servo_id)
        self.set("max_position_limit", self.turn - 1)
        self.power_on()

    def power_on(self) -> None:
        """The state after power comes back: EEPROM as kept, RAM at its power-on values."""
        self.memory[:EEPROM_END] = self.eeprom
        self.memory[EEPROM_END:FEEDBACK.start] = bytes(FEEDBACK.start - EEPROM_END)
        if "torque_limit" in self.table:
            self.set("torque_limit", self.get("max_torque"))
        self.set("lock", LOCK_AT_POWER_ON)
        self.set("goal_position", self.position)
        self.speed = 0.0
        self.pending = None
        self.tripped = 0
        self.overloaded_for = 0.0
        self.refresh()

    # -- registers ----------------------------------------------------------

    @property
    def id(self) -> int:
        """Current id (register ``id``) [0..253]."""
        return self.memory[self.table["id"].address]

    def get(self, name: str) -> int:
        """Value of register ``name`` (0 for one the servo's family does not have)."""
        register = self.table.get(name)
        if register is None:
            return 0
        at = register.address
        raw = (self.memory[at] if register.size == 1
               else int.from_bytes(self.memory[at:at + 2], self.protocol.byteorder))
        return feetech.from_sign_magnitude(raw, register.sign_bit)

    def set(self, name: str, value: int) -> None:
        """Store ``value`` in register ``name``, bypassing lock and read-only rules.

        An EEPROM register is kept across a power cycle too (as set at the factory).
        """
        register = self.table[name]
        data = feetech.encode_value(register, value, self.protocol)
        self.memory[register.address:register.address + register.size] = data
        if register.address < EEPROM_END:
            self.eeprom[register.address:register.address + register.size] = data

    def read(self, address: int, length: int) -> bytes | None:
        """``length`` bytes from ``address``, or None past the table's end."""
        if length < 1 or address + length > len(self.memory):
            return None
        if self.stale:
            self.refresh()
        return bytes(self.memory[address:address + length])

    def write(self, address: int, data: bytes) -> None:
        """Apply a WRITE as firmware does (see the module's notes).

        Read-only bytes ignore it; EEPROM bytes written while locked change
        RAM only; a goal switches the torque on; ``torque_enable`` 128 sets
        the middle.
        """
        unlocked = self.memory[self.table["lock"].address] == 0
        torque = self.memory[TORQUE_ENABLE]
        for offset, byte in enumerate(data):
            at = address + offset
            if at in FEEDBACK or at in READ_ONLY_LOW:
                continue
            self.memory[at] = byte
            if at < EEPROM_END and unlocked:
                self.eeprom[at] = byte
        written = range(address, address + len(data))
        if TORQUE_ENABLE in written:
            if self.memory[TORQUE_ENABLE] == SET_MIDDLE and "homing_offset" in self.table:
                self._set_middle()
                self.memory[TORQUE_ENABLE] = torque
        elif GOAL_POSITION in written or GOAL_POSITION + 1 in written:
            self.memory[TORQUE_ENABLE] = 1
        if self.memory[TORQUE_ENABLE] and not torque:  # switched on again: a new start
            self.tripped &= ~ServoError.OVERLOAD
            self.overloaded_for = 0.0
        if not self.get("torque_enable"):
            self.speed = 0.0

    def _set_middle(self) -> None:
        """Make the present position the middle of the turn, in the homing offset (kept)."""
        register = self.table["homing_offset"]
        limit = (1 << (register.sign_bit or 15)) - 1  # sign-magnitude: ±2047 on an STS
        offset = min(max(round(self.raw) - self.turn // 2, -limit), limit)
        self.set("homing_offset", offset)
        self.set("goal_position", self.position)  # no jump when torque comes on

    # -- motion -------------------------------------------------------------

    @property
    def position(self) -> int:
        """Present position [ticks], in [0, ticks_per_turn)."""
        return round(self._frame()) % self.turn

    def _frame(self) -> float:
        return (self.raw - self.get("homing_offset")) % self.turn

    def _goal(self) -> float:
        low, high = self.get("min_position_limit"), self.get("max_position_limit")
        if low == high == 0:  # no limits: any angle of the turn
            low, high = 0, self.turn - 1
        return float(min(max(self.get("goal_position"), low), high))

    def _limits(self) -> tuple[float, float]:
        """Top speed [ticks/s] and acceleration [ticks/s^2]."""
        top = DEFAULT_SPEED * self.scale
        speed = abs(self.get("goal_speed")) * self.scale or top
        acceleration = self.get("acceleration") * ACCELERATION_UNIT or DEFAULT_ACCELERATION
        return min(speed, top), acceleration * self.scale

    @property
    def alarms(self) -> int:
        """The error bits a status packet carries: injected and tripped."""
        return self.error | self.tripped

    def advance(self, dt: float) -> None:
        """Integrate the motion and the heat over ``dt`` [s], then update the feedback registers.

        The present position runs a trapezoidal profile to the goal (clamped to
        the position limits): it never speeds up beyond the top speed, and it
        brakes in time to stop on the goal.
        """
        before = self.raw, self.speed, round(self.temperature, 1), self.alarms, False
        self._heat(dt)
        self._protect(dt)
        if self.get("torque_enable") and not self.blocked and self._torque_limit() > 0:
            offset, goal = self.get("homing_offset"), self._goal()
            top, acceleration = self._limits()
            position = (self.raw - offset) % self.turn
            steps = max(1, math.ceil(dt / STEP_S))
            for _ in range(steps):
                position, self.speed = _step(position, self.speed, goal, top, acceleration,
                                             dt / steps)
                if position == goal and self.speed == 0.0:
                    break
            self.raw = (position + offset) % self.turn
        else:
            self.speed = 0.0
        if (self.raw, self.speed, round(self.temperature, 1), self.alarms, self.stale) != before:
            self.refresh()  # unchanged, the registers already hold the truth

    def _load_fraction(self) -> float:
        """The load as a fraction of the maximum torque [0..1]."""
        return abs(self.get("present_load")) / 1000

    def _heat(self, dt: float) -> None:
        """The winding heats towards :data:`HEAT_RISE_C` x load² above ambient (first order)."""
        steady = TEMPERATURE_C + HEAT_RISE_C * self._load_fraction() ** 2
        self.temperature += (steady - self.temperature) * (1.0 - math.exp(-dt / HEAT_TAU_S))

    def _protect(self, dt: float) -> None:
        """The firmware's protections: overheat and overload alarms, and the torque they cut.

        Over ``max_temperature`` the OVERHEAT bit is set (cleared 5 °C below it).  A load
        over ``overload_torque`` [%] for ``protection_time`` [10 ms] sets OVERLOAD and
        limits the torque to ``protective_torque`` [%].  An alarm whose bit is in
        ``unloading_condition`` (address 19) switches the torque off.
        """
        limit = self.get("max_temperature")
        if self.temperature > limit:
            self._trip(ServoError.OVERHEAT)
        elif self.temperature < limit - 5:
            self.tripped &= ~ServoError.OVERHEAT
        if "overload_torque" not in self.table:
            return
        if self._load_fraction() * 100 > self.get("overload_torque"):
            self.overloaded_for += dt
            if self.overloaded_for >= self.get("protection_time") * 0.01:
                self._trip(ServoError.OVERLOAD)
                self.set("torque_limit", min(self.get("torque_limit"),
                                             10 * self.get("protective_torque")))
        else:
            self.overloaded_for = 0.0

    def _trip(self, alarm: ServoError) -> None:
        self.tripped |= alarm
        if self.memory[UNLOADING_CONDITION] & alarm:
            self.memory[TORQUE_ENABLE] = 0
            self.speed = 0.0

    def _torque_limit(self) -> int:
        """The torque limit [0.1 % of max torque] (an SCS servo has none: full torque)."""
        return self.get("torque_limit") if "torque_limit" in self.table else 1000

    def push(self, ticks: float) -> None:
        """Move the shaft by hand by ``ticks`` (torque on: the servo comes back)."""
        self.raw = (self.raw + ticks) % self.turn

    def refresh(self) -> None:
        """Write present position, speed, load, moving, temperature and status registers."""
        self.stale = False
        torque = bool(self.get("torque_enable"))
        error = self._goal() - self._frame() if torque else 0.0
        cap = min(1000, self._torque_limit())
        stiffness = LOAD_PER_P_TICK * self.get("p_coefficient")
        load = round(min(max(error * stiffness, -cap), cap))
        self.set("present_position", self.position)
        self.set("present_speed", round(self.speed))
        self.set("present_load", load)
        amperes = IDLE_CURRENT_A + STALL_CURRENT_A * abs(load) / 1000
        self.set("present_current", round(amperes / CURRENT_UNIT_A))
        self.set("moving", int(torque and (self.speed != 0.0 or abs(error) >= 1.0)))
        self.set("status", self.alarms)
        injected_hot = self.error & ServoError.OVERHEAT
        temperature = max(self.temperature,
                          self.get("max_temperature") + 5 if injected_hot else 0)
        self.set("present_temperature", min(round(temperature), 255))
        low = self.error & ServoError.VOLTAGE
        self.set("present_voltage", max(self.get("min_voltage") - 1, 0) if low else VOLTAGE_DV)


def _step(position: float, speed: float, goal: float, top: float, acceleration: float,
          dt: float) -> tuple[float, float]:
    """One integration step of a trapezoidal move.

    Args:
        position: present position [ticks].
        speed: present speed [ticks/s].
        goal: where to stop [ticks].
        top: speed limit [ticks/s].
        acceleration: acceleration limit [ticks/s^2].
        dt: step [s].

    Returns:
        The new position [ticks] and speed [ticks/s]; exactly (goal, 0.0) on arrival.
    """
    error = goal - position
    if abs(error) < 0.5 and abs(speed) < acceleration * dt:
        return goal, 0.0
    wanted = math.copysign(min(top, math.sqrt(2 * acceleration * abs(error))), error)
    speed += min(max(wanted - speed, -acceleration * dt), acceleration * dt)
    move = speed * dt
    if move * error > 0 and abs(move) >= abs(error):
        return goal, 0.0
    return position + move, speed


class VirtualBus:
    """An STS servo bus on a pseudo-terminal, served by a background thread.

    Every accessor and fault injector is thread-safe and may be called while a
    client talks to :attr:`port`.  Servos are named by their current id (an id
    change over the bus renames them).

    Args:
        servo_ids: ids of the servos on the bus [1..253].
        protocol: :data:`~armd.bus.feetech.STS` or :data:`~armd.bus.feetech.SCS`.
        model: model number every servo reports (777: STS3215).
        initial_ticks: power-on encoder position per id [ticks]; default half a turn.
        return_delay: every servo's return delay register [2 µs]: 0 as armd sets
            an arm up, 250 as the factory ships a servo.
        link: a symlink to create pointing at the pty (a stable name that vanishes
            and reappears with the port); None: :attr:`port` is the pty itself.

    Example:
        >>> with VirtualBus([1, 2, 3], link="/tmp/ttyARM") as bus:
        ...     serial.Serial(bus.port, 1_000_000)  # doctest: +SKIP
    """

    def __init__(self, servo_ids: Sequence[int], protocol: Protocol = STS, model: int = 777,
                 initial_ticks: Mapping[int, int] | None = None,
                 link: str | Path | None = None, return_delay: int = 0) -> None:
        ids = list(servo_ids)
        bad = [i for i in ids if not 0 <= i <= feetech.MAX_ID]
        if bad or len(set(ids)) != len(ids):
            raise ValueError(f"servo ids {ids} must be distinct, in 0..{feetech.MAX_ID}")
        ticks = dict(initial_ticks or {})
        unknown = sorted(set(ticks) - set(ids))
        if unknown:
            raise ValueError(f"initial_ticks names ids {unknown} that are not on the bus {ids}")
        half = protocol.ticks_per_turn // 2
        self.protocol = protocol
        self.link = Path(link) if link is not None else None
        self._servos = [_Servo(i, protocol, model, ticks.get(i, half)) for i in sorted(ids)]
        for servo in self._servos:
            servo.set("return_delay", return_delay)
            servo.power_on()
        self._lock = threading.RLock()
        self._master: int | None = None
        self._slave: int | None = None
        self._generation = 0
        self._drops: list[_Fault] = []
        self._corruptions: list[_Fault] = []
        self._delay = 0.0
        self._requests = 0
        self._bytes_in = 0  # from the client, as the servos see them
        self._bytes_out = 0  # of the servos' replies
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._last = time.monotonic()
        self._line_rate: int | None = None  # the client's baud rate, if the pty names it

    @classmethod
    def kit(cls, models: Sequence[int], protocol: Protocol = STS,
            link: str | Path | None = None) -> VirtualBus:
        """Servos as a new kit's box holds them: all at id 1, 1 Mbaud, 500 µs return delay.

        None is plugged in: :meth:`plug` connects some of them.

        Args:
            models: each servo's model number (777: STS3215), in the order
                :meth:`plug` counts them from 0.
            protocol: their protocol.
            link: as for the constructor.
        """
        bus = cls([1], protocol, models[0], link=link, return_delay=FACTORY_RETURN_DELAY)
        half = protocol.ticks_per_turn // 2
        bus._servos = [_Servo(1, protocol, model, half) for model in models]
        for servo in bus._servos:
            servo.set("return_delay", FACTORY_RETURN_DELAY)
            servo.power_on()
            servo.present = False
        return bus

    def plug(self, *indices: int) -> None:
        """Connect exactly the servos at ``indices`` (the constructor's order); unplug the rest."""
        with self._lock:
            self._advance()
            for index, servo in enumerate(self._servos):
                servo.present = index in indices

    def register_at(self, index: int, name: str) -> int:
        """Register ``name`` of the servo at ``index`` (the constructor's order), by any id."""
        with self._lock:
            self._advance()
            return self._servos[index].get(name)

    # -- life cycle ---------------------------------------------------------

    def start(self) -> VirtualBus:
        """Open the pty (and link) and start serving; returns self."""
        if self._thread is not None:
            raise RuntimeError("the virtual bus is already running")
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        with self._lock:
            self._open_pty()
            self._last = time.monotonic()
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name="armd-virtual-bus", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, close the pty and remove the link (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stopping.set()
        self._wake()
        thread.join()
        with self._lock:
            self._close_pty()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> VirtualBus:
        return self.start()

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.stop()

    @property
    def port(self) -> str:
        """The path a client opens: the link if one was given, else the pty's slave."""
        if self.link is not None:
            return str(self.link)
        with self._lock:
            if self._slave is None:
                raise RuntimeError("the virtual bus has no port (not started, or vanished)")
            return os.ttyname(self._slave)

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Current ids of all servos, present or removed, ascending."""
        with self._lock:
            return tuple(sorted(s.id for s in self._servos))

    @property
    def requests(self) -> int:
        """Valid packets received so far (to any id, answered or not)."""
        with self._lock:
            return self._requests

    # -- servo state, for tests -----------------------------------------------

    def traffic(self) -> tuple[int, int]:
        """Bytes on the wire so far: (sent by the client, sent by the servos)."""
        with self._lock:
            return self._bytes_in, self._bytes_out

    def position(self, servo_id: int) -> int:
        """Present position of a servo [ticks] (raw position minus homing offset)."""
        with self._lock:
            self._advance()
            return self._servo(servo_id).position

    def read_register(self, servo_id: int, name: str) -> int:
        """Value of a register of the servo's family's table [register units]."""
        with self._lock:
            self._advance()
            return self._servo(servo_id).get(name)

    def write_register(self, servo_id: int, name: str, value: int) -> None:
        """Set a register directly, as a factory tool would (no lock, no read-only rule)."""
        with self._lock:
            self._advance()
            servo = self._servo(servo_id)
            servo.set(name, value)
            servo.refresh()

    def push(self, servo_id: int, ticks: int) -> None:
        """Turn a servo's shaft by hand by ``ticks`` [ticks].

        With torque off it stays there (a user posing a joint, an arm found
        away from home at power-on); with torque on the servo drives back to
        its goal.
        """
        with self._lock:
            self._advance()
            servo = self._servo(servo_id)
            servo.push(ticks)
            servo.refresh()

    def block(self, servo_id: int, blocked: bool = True) -> None:
        """Jam a servo's shaft (an obstacle): it stops moving and its load rises."""
        with self._lock:
            self._advance()
            servo = self._servo(servo_id)
            servo.blocked = blocked
            servo.speed = 0.0
            servo.refresh()

    def elapse(self, seconds: float) -> None:
        """Let ``seconds`` [s] of emulated time pass at once (motion, heat, protections).

        A minute of a stalled gripper heating up takes a moment of real time.
        """
        if seconds < 0:
            raise ValueError(f"cannot elapse {seconds} s")
        with self._lock:
            self._advance()
            for servo in self._servos:
                servo.advance(seconds)

    def power_cycle(self) -> None:
        """Switch the servos off and on: EEPROM as last written unlocked, RAM reset.

        Torque comes back off, ``lock`` 1, the goal where each servo is, and
        an EEPROM write made while locked is gone.
        """
        with self._lock:
            self._advance()
            for servo in self._servos:
                servo.power_on()

    # -- faults ---------------------------------------------------------------

    def drop_replies(self, servo_id: int | None = None, count: int | None = None) -> None:
        """Lose the next ``count`` replies of ``servo_id`` (None: of any servo).

        The servo still executes the request; only its answer is lost.  ``count``
        None: every reply until :meth:`clear_faults`.
        """
        with self._lock:
            self._drops.append(_Fault(servo_id, count))

    def corrupt_replies(self, servo_id: int | None = None, count: int | None = None) -> None:
        """Send the next ``count`` replies of ``servo_id`` (None: any) with a bad checksum."""
        with self._lock:
            self._corruptions.append(_Fault(servo_id, count))

    def remove(self, servo_id: int) -> None:
        """Unplug a servo: it neither answers nor obeys until :meth:`restore`."""
        with self._lock:
            self._servo(servo_id).present = False

    def restore(self, servo_id: int) -> None:
        """Plug a removed servo back, with the state it had."""
        with self._lock:
            self._servo(servo_id).present = True

    def set_error(self, servo_id: int, bits: ServoError | int) -> None:
        """Report ``bits`` in every reply of a servo (0 clears).

        OVERHEAT also raises ``present_temperature`` above ``max_temperature``;
        VOLTAGE drops ``present_voltage`` below ``min_voltage``.
        """
        with self._lock:
            servo = self._servo(servo_id)
            servo.error = int(bits) & 0xFF
            servo.refresh()

    def set_temperature(self, servo_id: int, celsius: float) -> None:
        """Make a servo's winding ``celsius`` [°C] warm (after hard use); it cools from there."""
        with self._lock:
            self._advance()
            servo = self._servo(servo_id)
            servo.temperature = float(celsius)
            servo.refresh()

    def reply_delay(self, seconds: float) -> None:
        """Hold every reply back by ``seconds`` [s] (0: answer at once)."""
        if seconds < 0:
            raise ValueError(f"reply delay {seconds} s must be >= 0")
        with self._lock:
            self._delay = seconds

    def vanish(self) -> None:
        """Pull the cable: close the pty and remove the link.

        A client's reads and writes on the old port fail (EIO, hang-up) and the
        path no longer exists.  The servos keep their state (and keep moving).
        """
        with self._lock:
            self._close_pty()
        self._wake()

    def reappear(self) -> None:
        """Plug the cable back: a new pty, the link re-pointed at it, servo states kept."""
        with self._lock:
            if self._master is None:
                self._open_pty()
        self._wake()

    def clear_faults(self) -> None:
        """End every fault: no drops, corruptions, delay or alarm bits; all servos present.

        A vanished port is not brought back (see :meth:`reappear`).
        """
        with self._lock:
            self._drops.clear()
            self._corruptions.clear()
            self._delay = 0.0
            for servo in self._servos:
                servo.present = True
                servo.blocked = False
                servo.error = servo.tripped = 0
                servo.overloaded_for = 0.0
                servo.refresh()

    # -- internals: the pty -----------------------------------------------------

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._generation += 1
        if self.link is not None:
            self.link.parent.mkdir(parents=True, exist_ok=True)
            fresh = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                fresh.unlink()
            fresh.symlink_to(os.ttyname(slave))
            fresh.replace(self.link)  # atomic: the link never points nowhere

    def _close_pty(self) -> None:
        if self.link is not None and self._master is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        self._generation += 1

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    # -- internals: serving -----------------------------------------------------

    def _serve(self) -> None:
        buffer = bytearray()
        last_byte = time.monotonic()
        generation = -1
        while not self._stopping.is_set():
            with self._lock:
                master, current = self._master, self._generation
            if current != generation:
                buffer.clear()
                generation = current
            ready = self._wait(master)
            with self._lock:
                if master is not None and master in ready and current == self._generation:
                    data = self._receive(master)
                    if data:
                        self._line_rate = _line_rate(master)
                        self._bytes_in += len(data)
                        buffer += data
                        last_byte = time.monotonic()
                self._advance()
                if buffer and time.monotonic() - last_byte > STALE_S:
                    _drop_stale(buffer)
                    last_byte = time.monotonic()
                replies, waited = self._answer(buffer)
                delay = self._delay + waited
            if replies:
                self._reply(replies, delay, current)

    def _wait(self, master: int | None) -> list[int]:
        fds = [self._wake_r] if master is None else [self._wake_r, master]
        try:
            ready, _, _ = select.select(fds, [], [], POLL_S)
        except (OSError, ValueError):  # the pty closed under select: look again
            return []
        if self._wake_r in ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_r, 4096)
        return ready

    def _receive(self, master: int) -> bytes:
        try:
            return os.read(master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def _reply(self, replies: bytes, delay: float, generation: int) -> None:
        if delay > 0 and self._stopping.wait(delay):
            return
        with self._lock:
            if generation == self._generation and self._master is not None:
                _write_all(self._master, replies)
                self._bytes_out += len(replies)

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        for servo in self._servos:
            servo.advance(dt)

    def _servo(self, servo_id: int) -> _Servo:
        found = [servo for servo in self._servos if servo.id == servo_id]
        if len(found) == 1:
            return found[0]
        ids = sorted(s.id for s in self._servos)
        if found:
            raise LookupError(f"{len(found)} servos share id {servo_id}: name one by its index "
                              f"(register_at)")
        raise LookupError(f"no servo with id {servo_id} on the virtual bus; ids are {ids}")

    def _answer(self, buffer: bytearray) -> tuple[bytes, float]:
        """Execute every whole request in ``buffer`` (consuming it).

        Returns:
            The reply bytes, and the return delays they wait for in all [s].
        """
        out = bytearray()
        waited = 0.0
        while buffer:
            try:
                found, used = feetech.split_packet(buffer)
            except PacketError as exc:
                del buffer[:max(exc.consumed, 1)]
                continue
            del buffer[:used]
            if found is None:
                break
            self._requests += 1
            by_id: dict[int, list[bytes]] = {}
            for servo, params, servo_id in self._execute(*found):
                reply = self._send_status(servo, params, servo_id)
                if reply:
                    if servo_id not in by_id:  # servos sharing an id answer at the same time
                        waited += servo.memory[RETURN_DELAY] * RETURN_DELAY_UNIT
                    by_id.setdefault(servo_id, []).append(reply)
            for replies in by_id.values():
                out += replies[0] if len(replies) == 1 else _collide(replies)
        return bytes(out), waited

    def _send_status(self, servo: _Servo, params: bytes, servo_id: int) -> bytes:
        """A servo's status packet from ``servo_id``, after faults.

        Empty if dropped, with a bad checksum if corrupt.
        """
        if any(fault.take(servo_id) for fault in self._drops):
            return b""
        reply = feetech.status(servo_id, servo.alarms, params)
        if any(fault.take(servo_id) for fault in self._corruptions):
            reply = reply[:-1] + bytes((reply[-1] ^ 0x5A,))
        return reply

    def _addressed(self, servo_id: int) -> list[_Servo]:
        """Present servos that hear and obey a request to ``servo_id`` (all, for broadcast)."""
        rate = self._line_rate
        return [s for s in self._servos
                if s.present and (servo_id == BROADCAST_ID or s.id == servo_id)
                and (rate is None or feetech.BAUD_RATES.get(s.memory[BAUD_RATE]) == rate)]

    def _execute(self, servo_id: int, instruction: int, params: bytes) -> list[_Reply]:
        """Run one request on the servos it addresses; (servo, reply params, id) to send."""
        targets = self._addressed(servo_id)
        unicast = servo_id != BROADCAST_ID
        if instruction == Instruction.PING:
            return [(s, b"", s.id) for s in sorted(targets, key=lambda s: s.id)]
        if instruction == Instruction.READ and unicast and len(params) == 2:
            return [(s, data, s.id) for s in targets
                    if (data := s.read(params[0], params[1])) is not None]
        if instruction in (Instruction.WRITE, Instruction.REG_WRITE) and params:
            ids = [s.id for s in targets]  # an id change is answered from the old id
            for servo in targets:
                if instruction == Instruction.WRITE:
                    servo.write(params[0], params[1:])
                else:
                    servo.pending = (params[0], bytes(params[1:]))
                    servo.memory[ASYNC_FLAG] = 1
                servo.refresh()
            return _acknowledge(targets, unicast, ids)
        if instruction == Instruction.ACTION:
            for servo in targets:
                if servo.pending is not None:
                    servo.write(*servo.pending)
                    servo.pending = None
                    servo.memory[ASYNC_FLAG] = 0
                    servo.refresh()
            return _acknowledge(targets, unicast)
        if instruction == Instruction.SYNC_WRITE and not unicast:
            self._sync_write(params)
        if instruction == Instruction.SYNC_READ and not unicast and len(params) >= 2:
            return self._sync_read(params[0], params[1], params[2:])
        return []

    def _sync_write(self, params: bytes) -> None:
        try:
            address, _, items = feetech.sync_write_items(params)
        except PacketError:
            return  # a servo ignores a malformed SYNC_WRITE
        for servo_id, data in items.items():
            for servo in self._addressed(servo_id):
                servo.write(address, data)
                servo.stale = True  # refreshed when next read or advanced: once per cycle

    def _sync_read(self, address: int, length: int, ids: bytes) -> list[_Reply]:
        replies = []
        for servo_id in ids:
            for servo in self._addressed(servo_id):
                data = servo.read(address, length)
                if data is not None:
                    replies.append((servo, data, servo.id))
        return replies


#: A reply to send: the servo, its parameters, and the id it comes from.
_Reply = tuple[_Servo, bytes, int]


def _acknowledge(targets: list[_Servo], unicast: bool,
                 ids: list[int] | None = None) -> list[_Reply]:
    """Empty statuses for a WRITE-like request: none when broadcast or at response level 0.

    Each comes from the servo's id, or from ``ids`` (those before the request ran).
    """
    if not unicast:
        return []
    ids = ids or [s.id for s in targets]
    return [(s, b"", i) for s, i in zip(targets, ids, strict=True)
            if s.memory[RESPONSE_LEVEL] != 0]


def _collide(replies: list[bytes]) -> bytes:
    """What arrives when servos answer at once: a bit is low if any sender drove it low.

    No two servos' clocks agree, so each reply runs a bit behind the one before
    (a rotation here): even identical replies garble each other.
    """
    size = max(len(r) for r in replies)
    merged = bytearray(b"\xff" * size)
    for k, reply in enumerate(replies):
        shift = k % 8
        for i, byte in enumerate(reply):
            merged[i] &= ((byte >> shift) | (byte << (8 - shift))) & 0xFF
    return bytes(merged)


def _line_rate(master: int) -> int | None:
    """The baud rate the client set on the pty, or None if the pty cannot name it."""
    try:
        return _LINE_RATES.get(termios.tcgetattr(master)[4])
    except termios.error:
        return None


def _drop_stale(buffer: bytearray) -> None:
    """Drop an incomplete request's header so parsing resumes at the next one."""
    start = buffer.find(feetech.HEADER, 1)
    del buffer[:start if start > 0 else len(buffer)]


def _write_all(fd: int, data: bytes, timeout: float = 0.2) -> None:
    """Write ``data`` to a non-blocking fd; what does not fit in ``timeout`` [s] is lost."""
    deadline = time.monotonic() + timeout
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            select.select([], [fd], [], left)
        except OSError:
            return  # the port vanished while writing


# -- command line ---------------------------------------------------------------


def _robot_bus(name: str) -> tuple[list[int], str]:
    """Servo ids and protocol of a robot: its bus map if it has one, else 1..dof on STS."""
    from armd.robot import load_robot  # numpy and friends only when a robot is named

    robot = load_robot(name)
    if robot.bus is not None and robot.bus.ids:
        return [int(i) for i in robot.bus.ids], robot.bus.protocol
    return list(range(1, robot.dof + 1)), "sts"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="armd emulate",
        description="Serve an emulated servo bus on a pseudo-terminal: Feetech STS servos, or "
                    "the PWM-serial controller of a robot whose [bus] protocol is pwm (desk6).")
    parser.add_argument("--robot", default="so101",
                        help="robot NAME or PATH whose joints get servos (default so101)")
    parser.add_argument("--ids", type=int, nargs="+", help="servo ids (override the robot's)")
    parser.add_argument("--link", type=Path,
                        help="symlink to the pty (default /tmp/armd-emulator-<pid>/ttyARM)")
    parser.add_argument("--return-delay", type=_return_delay, default=0, metavar="US",
                        help="every servo's return delay [us], in steps of 2: 0 as armd sets an "
                             "arm up (default), 500 as a servo comes from the factory")
    return parser


def _return_delay(text: str) -> int:
    """``--return-delay`` [µs] as the register's value (2 µs units, 0..254)."""
    try:
        microseconds = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a time in us") from None
    if not 0 <= microseconds <= 508:
        raise argparse.ArgumentTypeError(f"{text} us is outside 0..508 us (the register's range)")
    return round(microseconds * 1e-6 / RETURN_DELAY_UNIT)


def main(argv: list[str] | None = None) -> int:
    """Run a virtual bus until SIGINT or SIGTERM (``armd emulate``).

    Prints ``armd emulate: STS bus with servos [...] on PATH`` once the port
    can be opened; for a robot on a PWM-serial controller (desk6), ``armd
    emulate: PWM-serial controller with channels [...] on PATH``, then the
    pulses it got, each second they changed.

    Returns:
        Exit code: 0 after a signal, 2 for a bad robot or id.
    """
    args = _parser().parse_args(argv)
    temporary: Path | None = None
    link = args.link
    if link is None:
        temporary = Path(tempfile.gettempdir()) / f"armd-emulator-{os.getpid()}"
        link = temporary / "ttyARM"
    try:
        ids, protocol = _robot_bus(args.robot)
        ids = args.ids or ids
        if protocol == "pwm":
            _serve_pwm(ids, link)
        else:
            _serve_bus(VirtualBus(ids, link=link, return_delay=args.return_delay),
                       args.return_delay * RETURN_DELAY_UNIT * 1e6)
    except (ValueError, OSError) as exc:  # ConfigError is a ValueError
        print(f"armd emulate: {exc}", file=sys.stderr)
        return 2
    finally:
        if temporary is not None:
            with contextlib.suppress(OSError):
                temporary.rmdir()
    return 0


def _serve_bus(bus: VirtualBus, delay: float) -> None:
    """Serve ``bus`` (its servos' return delay: ``delay`` [µs]) until a signal."""
    with _signals() as done, bus:
        print(f"armd emulate: {bus.protocol.name.upper()} bus with servos "
              f"{list(bus.servo_ids)} on {bus.port}"
              f"{f', return delay {delay:g} us' if delay else ''}", flush=True)
        while not done.wait(0.5):
            pass


def _serve_pwm(channels: list[int], link: Path) -> None:
    """A PWM-serial controller until a signal, printing the pulses it gets when they change."""
    from armd.bus.pwm_emulator import PwmController

    with _signals() as done, PwmController(channels, link=link) as controller:
        print(f"armd emulate: PWM-serial controller with channels {channels} on "
              f"{controller.port} (115200 baud; it answers nothing)", flush=True)
        shown = controller.summary()  # printed once something arrived
        while not done.wait(PWM_REPORT_EVERY):
            summary = controller.summary()
            if summary != shown:
                print(f"armd emulate: {summary}", flush=True)
                shown = summary


@contextlib.contextmanager
def _signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM while inside; the old handlers come back after."""
    done = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        done.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield done
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


if __name__ == "__main__":
    sys.exit(main())
