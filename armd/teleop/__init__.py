"""Teleoperation: ``armd-teleop`` (keyboard, in a terminal) and ``armd-teleop leader``.

``armd-teleop [OPTIONS]`` jogs the arm from the keyboard (:mod:`armd.teleop.keyboard`);
``armd-teleop leader --port DEV [OPTIONS]`` streams a leader arm's joints to the
follower daemon (:mod:`armd.teleop.leader`).  Both stream through
:class:`armd.client.Streamer`, so the daemon's watchdog stops the arm whenever
they stop sending.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``armd-teleop`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "leader":
        from armd.teleop.leader import main as leader_main

        return int(leader_main(args[1:]))
    from armd.teleop.keyboard import main as keyboard_main

    return int(keyboard_main(args))
