"""systemd's notification protocol, spoken directly (no libsystemd).

Under ``Type=notify`` systemd passes ``$NOTIFY_SOCKET``, a Unix datagram
socket (a path, or an abstract name written with a leading ``@``); each
datagram is newline-separated ``KEY=VALUE`` lines (``READY=1``,
``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``).  With ``WatchdogSec=``
systemd also passes ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, the process
meant to ping) and restarts the service when pings stop.

Outside systemd every call is a no-op, and a notification that cannot be sent
is logged once and dropped: telling systemd how the daemon is doing must never
take the daemon down.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Sends notifications to ``$NOTIFY_SOCKET``; a no-op when it is unset.

    Args:
        environ: where ``NOTIFY_SOCKET`` is read (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = _address(env.get("NOTIFY_SOCKET", ""))
        self._sock: socket.socket | None = None
        self._warned = False

    @property
    def enabled(self) -> bool:
        """Whether a notification socket was given."""
        return self.address is not None

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; return whether it was sent.

        Never raises and never blocks: a full or missing socket drops the message.
        """
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(lines).encode(), self.address)
            return True
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.warning("armd: cannot notify systemd on %r: %s", self.address, exc)
            return False

    def ready(self, status: str = "") -> bool:
        """``READY=1`` (with a ``STATUS=`` line when given)."""
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        """``STATUS=text``: shown by ``systemctl status``."""
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        """``STOPPING=1``: shutdown has begun."""
        return self.notify("STOPPING=1", "STATUS=stopping the arm")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: one keep-alive ping."""
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        """Close the socket (notifications after this reopen it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _address(name: str) -> str | bytes | None:
    """The socket address of a ``$NOTIFY_SOCKET`` value: ``@name`` is abstract."""
    if not name:
        return None
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name if name.startswith("/") else None


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout this process must honour [s], or None.

    None when ``$WATCHDOG_USEC`` is unset or not a positive integer, or when
    ``$WATCHDOG_PID`` names another process.
    """
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if usec <= 0 or (pid and pid != str(os.getpid())):
        return None
    return usec * 1e-6


async def watchdog(notifier: Notifier, timeout: float, progress: Callable[[], int]) -> None:
    """Ping every ``timeout / 2`` [s], only while ``progress()`` keeps advancing.

    ``progress`` is the control loop's tick counter: a loop stuck in a tick,
    or an event loop blocked outright, stops the pings and systemd restarts
    the service.  A check that wakes more than a whole interval late means the
    event loop itself was blocked: it re-baselines instead of pinging, so the
    first ping after a stall proves ticks ran after it.  Runs until cancelled.
    """
    interval = timeout / 2
    loop = asyncio.get_running_loop()
    last = progress()
    due = loop.time() + interval
    while True:
        await asyncio.sleep(max(0.0, due - loop.time()))
        now, ticks = loop.time(), progress()
        late = now - due > interval
        if ticks != last and not late:
            notifier.watchdog()
        last, due = ticks, now + interval
