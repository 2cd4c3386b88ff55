"""Control arbitration: who may move the arm when several programs talk to it.

With no lease the arm is open: every client's goals and streams are taken.
A client takes control with a lease (owner id, priority) on
``armd/<arm>/control``; from then on goals and streams of anyone else are
refused with the owner's name, unless they carry a higher priority.  A stop
from anyone is always obeyed, and queries (info, fk, ik) are never arbitrated.

A client proves it is still there with a liveliness token
``armd/<arm>/clients/<id>``: when the owner's token goes away (the program
ended, crashed, or lost the network), the lease ends and the robot's
``on_client_loss`` policy runs (hold, decelerate or park).

The lease is bound to the zenoh session that took it (the session id its
requests carry, see :func:`armd.api.ingest.sender_of`): a request from another
session that names the owner's id is refused like anyone else's.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Any

from armd.api.codec import show
from armd.errors import RequestError

#: Client ids usable as one key chunk (their liveliness token's last chunk).
_CLIENT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
#: Priorities a client may claim.
MIN_PRIORITY, MAX_PRIORITY = -1000, 1000


@dataclass(frozen=True)
class Client:
    """Who sent a request, as it says.

    Attributes:
        id: the client's id (its liveliness token's last key chunk).
        priority: its priority; higher wins.
    """

    id: str
    priority: int = 0


@dataclass(frozen=True)
class Lease:
    """Control of the arm held by one client.

    Attributes:
        owner: the client holding it.
        name: a human-readable label (``teleop on bench-pc``), for refusals.
        since: wall-clock time it was taken [s since the epoch].
        session: the zenoh session id that took it ("" when it gave none).
    """

    owner: Client
    name: str
    since: float
    session: str = ""

    def to_wire(self) -> dict[str, Any]:
        """The lease as ``control`` replies and ``info`` show it."""
        return {"owner": self.owner.id, "priority": self.owner.priority, "name": self.name,
                "since": self.since, "session": self.session}

    def held_by(self, client: Client, session: str) -> bool:
        """True when ``client``, sending from ``session``, is the owner."""
        return client.id == self.owner.id and (not self.session or session == self.session)


def parse_client(value: Any) -> Client | None:
    """The ``client`` field of a request: ``{"id": str, "priority"?: int}``, or absent.

    Raises:
        RequestError: ``invalid`` (not a map, a bad id or priority).
    """
    if value is None:
        return None
    if not isinstance(value, dict):
        raise RequestError("invalid", "client must be a map {\"id\": str, \"priority\": int}")
    unknown = sorted(set(value) - {"id", "priority"})
    if unknown:
        raise RequestError("invalid", f"unknown field {show(unknown[0])} in client; fields: id, "
                           "priority")
    client_id = value.get("id")
    if not isinstance(client_id, str) or not _CLIENT_ID.match(client_id):
        raise RequestError("invalid", f"client id {show(client_id)} must be 1..64 letters, digits, "
                           "'_', '.' or '-'")
    priority = value.get("priority", 0)
    if isinstance(priority, bool) or not isinstance(priority, int) \
            or not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise RequestError("invalid", f"client priority must be an integer in "
                           f"[{MIN_PRIORITY}, {MAX_PRIORITY}], got {show(priority)}")
    return Client(client_id, priority)


class Arbiter:
    """Holds the lease and judges each goal or stream against it."""

    def __init__(self) -> None:
        self.lease: Lease | None = None
        self.present: set[str] = set()  # client ids whose liveliness tokens exist
        self.refused = 0  # goals and streams refused for want of control

    def take(self, client: Client, name: str, session: str = "") -> Lease:
        """Give ``client`` the lease, if it is free, its own, or held at a lower priority.

        Raises:
            RequestError: ``unavailable``: held by another client at the same or a
                higher priority; ``invalid``: the client has no liveliness token.
        """
        if client.id not in self.present:
            raise RequestError("invalid", f"client {client.id!r} has no liveliness token "
                               f"armd/<arm>/clients/{client.id}: declare it before taking "
                               f"control (armd.client.Arm does)")
        lease = self.lease
        if lease is not None and not lease.held_by(client, session) \
                and client.priority <= lease.owner.priority:
            raise RequestError("unavailable", f"the arm is controlled by {self._who(lease)}; "
                               f"a higher priority than {lease.owner.priority} takes over")
        self.lease = Lease(client, name or client.id, time.time(), session)
        return self.lease

    def release(self, client: Client, session: str = "") -> bool:
        """End ``client``'s lease (sent from ``session``); False when it held none."""
        if self.lease is None or not self.lease.held_by(client, session):
            return False
        self.lease = None
        return True

    def check(self, client: Client | None, what: str, session: str = "") -> None:
        """Refuse ``what`` (a goal, a stream) from ``client`` unless it may move the arm.

        ``session`` is the zenoh session id the request came from.

        Raises:
            RequestError: ``unavailable``, naming the owner.
        """
        lease = self.lease
        if lease is None:
            return
        if client is not None and (lease.held_by(client, session)
                                   or client.priority > lease.owner.priority):
            return
        self.refused += 1
        sender = "a client without an id" if client is None else f"client {client.id!r}"
        raise RequestError("unavailable", f"{what} refused: the arm is controlled by "
                           f"{self._who(lease)}; {sender} needs a priority above "
                           f"{lease.owner.priority} (a stop is always obeyed)")

    def appeared(self, client_id: str) -> None:
        """A client's liveliness token appeared."""
        self.present.add(client_id)

    def vanished(self, client_id: str) -> Lease | None:
        """A client's token went away; returns the lease it ended, if it held one."""
        self.present.discard(client_id)
        lease = self.lease
        if lease is not None and lease.owner.id == client_id:
            self.lease = None
            return lease
        return None

    @staticmethod
    def _who(lease: Lease) -> str:
        label = "" if lease.name == lease.owner.id else f" ({lease.name})"
        return f"{lease.owner.id!r}{label} at priority {lease.owner.priority}"
