"""The one interface every backend implements.

The control loop talks to a backend only through :class:`Backend`, so it never
knows whether a simulation, a test double or a servo bus is underneath.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

from armd.robot import FloatArray


class JointState(NamedTuple):
    """Measured joint state.

    Attributes:
        q: positions [rad], in the robot's joint order.
        dq: velocities [rad/s].
        load: each joint's load, signed, as a fraction of its full torque [-1, 1];
            None when the backend cannot measure it.
        temperature: each joint's servo temperature [°C], NaN where not (yet)
            read; None when the backend has no thermometers.
    """

    q: FloatArray
    dq: FloatArray
    load: FloatArray | None = None
    temperature: FloatArray | None = None


class Backend(ABC):
    """An arm the loop can drive: connect, read, write setpoints, stop, close.

    ``read`` and ``write`` are called once per tick and must not block the
    event loop for longer than the tick allows.
    """

    #: short name reported in ``info`` (``sim``, ``mock``, ``serial``)
    kind: str = "?"

    @abstractmethod
    async def connect(self) -> JointState:
        """Open the arm and return its measured state, before any command is sent."""

    @abstractmethod
    async def read(self, t: float) -> JointState:
        """Measured state at loop time ``t`` [s, monotonic].

        Raises:
            BackendError: the arm could not be read.
        """

    @abstractmethod
    async def write(self, q: FloatArray, dq: FloatArray) -> None:
        """Command joint positions ``q`` [rad] with feed-forward velocities ``dq`` [rad/s].

        Raises:
            BackendError: the command could not be sent.
        """

    @abstractmethod
    def stop(self) -> None:
        """Hold the arm where it is now, as directly as the backend can.

        The last-resort path when the loop itself fails; must never raise.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the arm and its resources; idempotent."""

    def relax(self) -> bool:
        """Switch the actuators' torque off (the arm is parked); False if it cannot.

        Called only once the arm rests in its park pose, never to stop it.
        """
        return False

    def limit_torque(self, joint: int, fraction: float) -> bool:
        """Cap joint ``joint``'s torque at ``fraction`` of its full torque; False if it cannot.

        1.0 restores the full torque.  Called from the loop's tick: it must be quick.
        """
        return False

    def report(self) -> dict[str, Any] | None:
        """Health the backend wants in state (a servo bus: per-servo temperature, errors)."""
        return None
