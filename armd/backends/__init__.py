"""Backends: the arm the control loop drives (simulation, test double, hardware)."""

from __future__ import annotations

from collections.abc import Sequence

from armd.backends.base import Backend, JointState
from armd.errors import ConfigError
from armd.robot import Robot

BACKENDS = ("sim", "mock")


def make_backend(
    kind: str, robot: Robot, initial_q: Sequence[float] | None = None, viewer: bool = False
) -> Backend:
    """Build the backend named on the command line.

    Raises:
        ConfigError: unknown kind; the message lists the valid ones.
    """
    if kind == "sim":
        from armd.backends.sim import SimBackend

        return SimBackend(robot, initial_q=initial_q, viewer=viewer)
    if viewer:
        raise ConfigError(f"--viewer needs --backend sim, not {kind!r}")
    if kind == "mock":
        from armd.backends.mock import MockBackend

        return MockBackend(robot.home if initial_q is None else initial_q)
    raise ConfigError(f"unknown backend {kind!r}; valid backends: {', '.join(BACKENDS)}")


__all__ = ["BACKENDS", "Backend", "JointState", "make_backend"]
