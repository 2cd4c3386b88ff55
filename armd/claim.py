"""One daemon per arm name on a machine, whatever ports or zenoh networks they use.

The daemon claims its arm name by binding a Unix socket in Linux's abstract
namespace (``@armd/arm/<name>``).  Such a name belongs to the network
namespace, not to the file system: a daemon run by hand and one run by systemd
(with ``PrivateTmp``, as another user) see the same claim, and the kernel
drops it the moment the process ends, however it ends: no stale lock file
after a crash or a power cut.

The socket also listens, so a second daemon can learn who holds the name: the
kernel tells a connecting process its peer's pid (``SO_PEERCRED``) without the
holder doing anything.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import socket
import struct

from armd.errors import ConfigError

#: Longest abstract socket name Linux takes (``sun_path`` is 108 bytes, one is the NUL).
_MAX_NAME = 107


class ArmNameClaim:
    """A claim on an arm name on this machine, held until :meth:`close` (or the process ends).

    Args:
        arm: the arm name (its zenoh key chunk).

    Raises:
        ConfigError: another process on this machine holds the name: an armd
            for that arm already runs here (the message names its pid).
    """

    def __init__(self, arm: str) -> None:
        address = _address(arm)
        holder = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            holder.bind(address)
        except OSError as exc:
            holder.close()
            if exc.errno != errno.EADDRINUSE:
                raise ConfigError(f"cannot claim arm name {arm!r} on this machine: {exc}") from exc
            pid = _holder_pid(address)
            who = f" (pid {pid})" if pid else ""
            raise ConfigError(
                f"an armd for arm {arm!r} is already running on this machine{who}, whatever "
                f"port it listens on; stop it or give this one another --name"
            ) from None
        holder.listen(8)
        holder.setblocking(False)
        self._holder = holder
        self._loop: asyncio.AbstractEventLoop | None = None

    def answer_probes(self) -> None:
        """Accept (and close at once) the probes of later daemons on the running event loop.

        Unaccepted, they would fill the backlog and hide the pid from the next one.
        """
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._holder.fileno(), self._answer)

    def close(self) -> None:
        """Release the name."""
        if self._loop is not None:
            self._loop.remove_reader(self._holder.fileno())
            self._loop = None
        self._holder.close()

    def _answer(self) -> None:
        try:
            probe, _ = self._holder.accept()
        except OSError:  # gone before it was accepted
            return
        probe.close()


def _address(arm: str) -> bytes:
    name = f"armd/arm/{arm}".encode()
    if len(name) + 1 > _MAX_NAME:  # a long name: its digest, still one per name
        name = b"armd/arm-sha256/" + hashlib.sha256(arm.encode()).hexdigest().encode()
    return b"\0" + name


def _holder_pid(address: bytes) -> int | None:
    """The pid of the process holding ``address``, or None when it cannot be learned."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.setblocking(False)
        try:
            probe.connect(address)
            credentials = probe.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                           struct.calcsize("3i"))
        except OSError:  # its backlog is full, or it is closing
            return None
    pid, _uid, _gid = struct.unpack("3i", credentials)
    return pid or None
