"""Which replies and samples come from the daemon: the client's side of trust on the bus.

Any process on the bus can publish on ``state`` and ``event`` or declare a
queryable on ``goal`` or ``info``.  The client therefore learns the daemon's
zenoh id once, when it connects, and from then on believes only:

- replies whose ``replier_id`` is the daemon's (zenoh sets it; only a session
  started with a forged id can fake it), and
- samples whose source info names the daemon (the daemon sets it on every
  sample; a deliberate forger can copy it, a confused or naive program does not).

Replies are asked for without consolidation, so an impostor's answer cannot
hide the daemon's.  When two processes answer ``info`` at connect time the
client refuses to guess which one is the arm.  docs/security.md says what this
does and does not protect against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

#: How long to keep listening for a second answer after the first, at connect [s].
LINGER = 0.2


@dataclass
class Answer:
    """What came back for one query.

    Attributes:
        reply: the trusted reply (or, before the daemon is known, the first), or None.
        others: zenoh ids of the other sessions that answered too.
    """

    reply: zenoh.Reply | None = None
    others: list[str] = field(default_factory=list)


def replier(reply: zenoh.Reply) -> str | None:
    """The zenoh id of the session that sent ``reply`` (None for zenoh's own timeout)."""
    ident = reply.replier_id
    return None if ident is None else str(ident.zid)


def ask(session: zenoh.Session, key: str, payload: bytes | None, timeout: float,
        source_info: zenoh.SourceInfo, trusted: str | None, **options: Any) -> Answer:
    """Query ``key`` and return the daemon's reply as soon as it arrives.

    Args:
        session: the client's session.
        key: the key to ask.
        payload: the request, or None.
        timeout: how long to wait [s].
        source_info: names the client as the sender.
        trusted: the daemon's zenoh id; None to take the first answer and
            listen :data:`LINGER` longer for a second one (at connect).
        options: further options of ``Session.get`` (encoding).
    """
    replies = session.get(key, payload=payload, timeout=timeout, source_info=source_info,
                          consolidation=zenoh.ConsolidationMode.NONE, **options)
    answer = Answer()
    deadline = time.monotonic() + timeout
    # known daemon: block on the replies (zenoh closes them at the timeout); else poll,
    # to stop listening LINGER after the first answer
    for reply in (replies if trusted is not None else _replies(replies, deadline)):
        zid = replier(reply)
        if zid is None:  # zenoh's own "Timeout"
            continue
        if trusted is not None and zid != trusted:
            answer.others.append(zid)
        elif answer.reply is None:
            answer.reply = reply
            if trusted is not None:
                return answer
            deadline = min(deadline, time.monotonic() + LINGER)
        elif zid != replier(answer.reply):
            answer.others.append(zid)
    return answer


def _replies(handler: Any, deadline: float) -> Any:
    """The replies of ``handler`` until it closes or ``deadline`` (monotonic [s]) passes."""
    while time.monotonic() < deadline:
        try:
            reply = handler.try_recv()
        except zenoh.ZError:  # closed: every queryable has answered
            return
        if reply is None:
            time.sleep(0.0005)
            continue
        yield reply


def from_daemon(sample: zenoh.Sample, daemon: str | None) -> bool:
    """True when ``sample`` names the daemon ``daemon`` (a zenoh id) as its source."""
    info = sample.source_info
    return daemon is not None and info is not None and str(info.source_id.zid) == daemon
