"""Hobby servos behind a PWM-serial controller: write-only, open loop.

The controller takes one packet per servo (:mod:`armd.bus.pwm`) and answers
nothing, so the state this backend reports is the command last sent (as the
pulses sent stand for it, after clamping to the calibrated range): an honest
open loop, and state says so (``measured: false`` in its report).

At start-up nothing can be read, so the arm is assumed parked at the robot's
home pose and that pose is the first command; from there every motion is the
loop's jerk-limited trajectory.  Hobby servos move at full speed to the first
pulse they get, so park the arm at home before power-on.

The calibration maps radians to pulse widths: its "ticks" are µs, 2000 per
half turn (500 µs at 0°, 2500 µs at 180°).  When the serial line cannot carry
a packet per servo per tick (30 bytes take 2.6 ms at 115200 baud), a tick whose
previous packets are still being sent is skipped; the report counts them.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import serial
import serial_asyncio

from armd.backends.base import Backend, JointState
from armd.backends.serial import warn_outside_range
from armd.bus import pwm
from armd.bus.calibration import Calibration, JointCalibration
from armd.errors import BackendError, ConfigError
from armd.robot import FloatArray, Robot

#: Pulse-width "ticks" per turn [µs/rev]: 2000 µs per half turn.
TICKS_PER_TURN = 4000
#: Wait between attempts to re-open a port that went away [s].
REOPEN_INTERVAL = 0.5


class _Line(asyncio.Protocol):
    """A write-only line: notes only when it goes away."""

    def __init__(self) -> None:
        self.lost: str | None = None

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost = f"the port closed: {exc}" if exc else "the port closed"


class PwmBackend(Backend):
    """A robot's joints on a PWM-serial servo controller.

    Args:
        robot: the robot; its ``[bus]`` map (protocol ``pwm``) gives baud and channel ids.
        port: the serial device.
        calibration: radians <-> pulse width [µs] per joint.

    Raises:
        ConfigError: the robot has no PWM bus map, or the calibration does not match it.
    """

    kind = "serial"

    def __init__(self, robot: Robot, port: str, calibration: Calibration) -> None:
        if robot.bus is None or robot.bus.protocol != "pwm":
            raise ConfigError(f"robot {robot.name} has no [bus] table with protocol pwm")
        self.robot = robot
        self.port = port
        self.baud = robot.bus.baud
        self.map = calibration.mapping(robot.joint_names)
        if self.map.ids != robot.bus.ids:
            raise ConfigError(f"the calibration names channels {list(self.map.ids)}, the bus "
                              f"map of {robot.name} {list(robot.bus.ids)}")
        warn_outside_range(robot, self.map)
        self._transport: asyncio.Transport | None = None
        self._line: _Line | None = None
        self._commanded = JointState(np.array(robot.home, dtype=float), np.zeros(robot.dof))
        self._last_try = -REOPEN_INTERVAL
        self.sent = 0  # ticks whose packets went out
        self.skipped = 0  # ticks skipped because the line was still busy

    async def connect(self) -> JointState:  # noqa: D102
        await self.connect_line()
        sent = self._send(self._commanded.q)  # the assumed parked pose is the first command
        self._commanded = JointState(sent, np.zeros(self.robot.dof))
        return JointState(sent.copy(), self._commanded.dq.copy())

    async def read(self, t: float) -> JointState:  # noqa: D102
        if self._line is not None and self._line.lost is not None:
            await self._reopen(t)
        self._check_line()
        return JointState(self._commanded.q.copy(), self._commanded.dq.copy())

    async def write(self, q: FloatArray, dq: FloatArray) -> None:  # noqa: D102
        self._check_line()
        assert self._transport is not None
        if self._transport.get_write_buffer_size() > 0:
            self.skipped += 1  # the previous tick's packets are still on the wire
            return
        self._commanded = JointState(self._send(q), dq.copy())

    def stop(self) -> None:  # noqa: D102
        pass  # hobby servos hold the last pulse they were sent

    def close(self) -> None:  # noqa: D102
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()

    def report(self) -> dict[str, Any]:  # noqa: D102
        return {"port": self.port, "baud": self.baud, "protocol": "pwm", "measured": False,
                "sent": self.sent, "skipped": self.skipped}

    async def _reopen(self, t: float) -> None:
        """Try the port again (every REOPEN_INTERVAL); on success re-send the last command."""
        if t - self._last_try < REOPEN_INTERVAL:
            return
        self._last_try = t
        self.close()
        try:
            await self.connect_line()
        except BackendError:
            return
        self._send(self._commanded.q)

    async def connect_line(self) -> None:
        """Open the port.

        Raises:
            BackendError: it cannot be opened.
        """
        loop = asyncio.get_running_loop()
        try:
            self._transport, self._line = await serial_asyncio.create_serial_connection(
                loop, _Line, self.port, baudrate=self.baud)
        except (serial.SerialException, OSError) as exc:
            raise BackendError(f"cannot open {self.port}: {exc}; `armd scan` lists the "
                               f"ports") from exc

    def _send(self, q: FloatArray) -> FloatArray:
        """Send ``q`` [rad] as pulses; return the joint positions the pulses stand for."""
        assert self._transport is not None
        pulses = np.clip(np.rint(self.map.to_ticks(q)), self.map.low, self.map.high)
        self._transport.write(b"".join(pwm.encode(channel, int(pulse)) for channel, pulse
                                       in zip(self.map.ids, pulses, strict=True)))
        self.sent += 1
        return self.map.to_radians(pulses)

    def _check_line(self) -> None:
        if self._transport is None or self._line is None:
            raise BackendError(f"{self.port} is not open")
        if self._line.lost is not None:
            raise BackendError(f"{self.port}: {self._line.lost}")


def nominal_pwm_calibration(robot: Robot) -> Calibration:
    """1500 µs at a joint's zero, pulses growing with the angle, 500–2500 µs usable.

    Raises:
        ConfigError: the robot has no PWM bus map.
    """
    if robot.bus is None or robot.bus.protocol != "pwm":
        raise ConfigError(f"robot {robot.name} has no [bus] table with protocol pwm")
    joints = {name: JointCalibration(i, 1500.0, 1, (pwm.MIN_PULSE, pwm.MAX_PULSE))
              for name, i in zip(robot.joint_names, robot.bus.ids, strict=True)}
    return Calibration(robot.name, robot.name, TICKS_PER_TURN, joints, source="nominal")
