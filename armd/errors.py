"""The one exception tree of armd.

Every error armd raises derives from :class:`ArmdError` and, where a builtin
fits, from that builtin too, so callers can catch either.  Errors that travel
over the API carry a short machine-readable ``code`` next to a message that
names the offending field and the allowed values.
"""

from __future__ import annotations


class ArmdError(Exception):
    """Base of every error armd raises."""


class ConfigError(ArmdError, ValueError):
    """A robot definition, a config file or a command-line option is wrong."""


class BackendError(ArmdError, RuntimeError):
    """The backend (simulation or hardware) failed to read or write."""


class BusError(BackendError):
    """A serial servo bus failed: no port, no answer, a bad packet, a servo alarm."""


class BusTimeout(BusError, TimeoutError):
    """A servo did not answer (completely) within the time its packet needs."""


class PacketError(BusError, ValueError):
    """Bytes that are not a valid packet (bad checksum, impossible length, wrong instruction).

    Attributes:
        consumed: bytes of the input the bad packet took, so a reader can skip them.
    """

    def __init__(self, message: str, consumed: int = 0) -> None:
        super().__init__(message)
        self.consumed = consumed


class ServoAlarm(BusError):
    """A servo reported error bits (overheat, overload, voltage...).

    Attributes:
        servo_id: the servo.
        bits: its error byte.
    """

    def __init__(self, message: str, servo_id: int, bits: int) -> None:
        super().__init__(message)
        self.servo_id = servo_id
        self.bits = bits


class RequestError(ArmdError, ValueError):
    """A request to the daemon was refused.

    Attributes:
        code: machine-readable reason, one of :data:`ERROR_CODES`.
        message: human-readable text naming the field and the allowed range.
        details: any further fields the daemon sent (``reason``, ``position_error``...).
    """

    def __init__(self, code: str, message: str, details: dict[str, object] | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.details = details or {}  # extra fields of the reply (e.g. an IK residual)

    def to_wire(self) -> dict[str, str]:
        """The ``{"error", "message"}`` map sent in a ``reply_err``."""
        return {"error": self.code, "message": self.message}


ERROR_CODES = (
    "malformed",  # the payload is not msgpack
    "invalid",  # wrong shape or type of a field
    "unknown_type",  # a goal type the daemon does not know
    "out_of_range",  # a number outside its allowed range (joint limits, speed)
    "unavailable",  # the arm cannot take goals now (fault, shutting down)
    "unreachable",  # no joint positions reach a pose goal (the reply says why)
    "canceled",  # a stop or a newer goal arrived while the goal was being planned
    "collision",  # the goal's motion would come within the collision margin (the reply says where)
    "internal",  # the daemon failed on a valid request (a bug: please report it)
)


class GoalFailed(ArmdError):
    """A goal ended in a status other than ``succeeded``.

    Attributes:
        goal_id: id the daemon gave the goal.
        status: its final status (``aborted``, ``preempted`` or ``canceled``).
        reason: why, as the daemon reported it.
    """

    def __init__(self, goal_id: int, status: str, reason: str) -> None:
        super().__init__(f"goal {goal_id} {status}: {reason}")
        self.goal_id = goal_id
        self.status = status
        self.reason = reason


class ArmdTimeout(ArmdError, TimeoutError):
    """The daemon did not answer, or a goal did not finish, in time."""


class NotConnected(ArmdError, ConnectionError):
    """No daemon answers for this arm on the configured endpoints."""
