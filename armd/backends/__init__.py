"""Backends: the arm the control loop drives (simulation, test double, hardware)."""

from __future__ import annotations

from collections.abc import Sequence

from armd.backends.base import Backend, JointState
from armd.errors import ConfigError
from armd.robot import Robot

BACKENDS = ("sim", "mock", "serial")


def make_backend(
    kind: str, robot: Robot, initial_q: Sequence[float] | None = None, viewer: bool = False,
    port: str | None = None, calibration: str | None = None, arm: str | None = None,
) -> Backend:
    """Build the backend named on the command line.

    Args:
        kind: ``sim``, ``mock`` or ``serial``.
        robot: the robot.
        initial_q: start pose of a simulated arm [rad].
        viewer: open the MuJoCo viewer (sim).
        port: the serial device (serial).
        calibration: the arm's calibration file, ``nominal``, or None for the
            arm's default file (serial).
        arm: the arm's name, whose default calibration file is used (default:
            the robot's name).

    Raises:
        ConfigError: unknown kind (the message lists the valid ones), or what
            the chosen backend needs is missing.
    """
    if kind == "sim":
        from armd.backends.sim import SimBackend

        return SimBackend(robot, initial_q=initial_q, viewer=viewer)
    if viewer:
        raise ConfigError(f"--viewer needs --backend sim, not {kind!r}")
    if kind == "mock":
        from armd.backends.mock import MockBackend

        return MockBackend(robot.home if initial_q is None else initial_q)
    if kind == "serial":
        return _serial_backend(robot, port, calibration, initial_q, arm or robot.name)
    raise ConfigError(f"unknown backend {kind!r}; valid backends: {', '.join(BACKENDS)}")


def _serial_backend(robot: Robot, port: str | None, calibration: str | None,
                    initial_q: Sequence[float] | None, arm: str) -> Backend:
    from pathlib import Path

    from armd.backends.pwm import TICKS_PER_TURN, PwmBackend, nominal_pwm_calibration
    from armd.backends.serial import BusBackend, nominal_calibration
    from armd.bus import calibration as calibrations

    if port is None:
        raise ConfigError("--backend serial needs --port DEVICE (`armd scan` lists the ports)")
    if initial_q is not None:
        raise ConfigError("--initial-q is for simulated arms; a real arm starts where it is")
    pulses = robot.bus is not None and robot.bus.protocol == "pwm"
    if calibration == "nominal":
        nominal = nominal_pwm_calibration if pulses else nominal_calibration
        chosen = nominal(robot)
    else:
        path = calibrations.default_path(arm) if calibration is None else Path(calibration)
        chosen = calibrations.load(path, TICKS_PER_TURN if pulses else 4096, robot.name,
                                   "pwm" if pulses else "bus")
    return (PwmBackend if pulses else BusBackend)(robot, port, chosen)


__all__ = ["BACKENDS", "Backend", "JointState", "make_backend"]
