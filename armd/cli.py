"""The ``armd`` command: bare ``armd`` runs the daemon; subcommands are tools.

Exit codes: 0 clean stop, 2 bad command line or configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from armd.backends import BACKENDS
from armd.errors import ArmdError

#: Tool subcommands -> the module whose ``main(argv) -> int`` runs them.
SUBCOMMANDS = {
    "bench": "armd.bench",
    "scan": "armd.bus.scan",
    "calibrate": "armd.bus.calibrate",
    "emulate": "armd.bus.emulator",
    "doctor": "armd.doctor",
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``armd`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        if args and args[0] in SUBCOMMANDS:
            tool = importlib.import_module(SUBCOMMANDS[args[0]])
            return int(tool.main(args[1:]))
        return _run_daemon(args)
    except ArmdError as exc:
        print(f"armd: error: {exc}", file=sys.stderr)
        return 2


def _run_daemon(args: list[str]) -> int:
    from armd.daemon import DaemonOptions, run_daemon

    ns = daemon_parser().parse_args(args)
    options = DaemonOptions(
        robot=ns.robot, backend=ns.backend, port=ns.port, calibration=ns.calibration,
        rate=ns.rate, name=ns.name,
        listen=tuple(ns.listen) if ns.listen else None, connect=tuple(ns.connect),
        zenoh_config=ns.zenoh_config, state_decimation=ns.state_decimation,
        viewer=ns.viewer, initial_q=tuple(ns.initial_q) if ns.initial_q else None,
        clock=ns.clock, spin=ns.spin_us * 1e-6,
    )
    return asyncio.run(run_daemon(options))


def daemon_parser() -> argparse.ArgumentParser:
    """The daemon's command line (the contract of DESIGN.md, plus a few extras)."""
    p = argparse.ArgumentParser(
        prog="armd", description="Run the arm control daemon in the foreground. "
        f"Tools: armd {{{','.join(SUBCOMMANDS)}}} --help.")
    p.add_argument("--robot", default="desk6", help="robot name under robots/ or a robot.toml path")
    p.add_argument("--backend", default="sim", choices=BACKENDS,
                   help="sim (MuJoCo, default), mock (ideal tracking) or serial (servo bus)")
    p.add_argument("--port", help="serial device (serial backend)")
    p.add_argument("--calibration", metavar="FILE",
                   help="the arm's calibration (armd or LeRobot JSON; default: the arm's file "
                   "under ~/.local/state/armd/calibration), or 'nominal' (servo zero at "
                   "mid-turn: the emulator)")
    p.add_argument("--rate", type=float, help="control loop rate [Hz] (default: the robot's)")
    p.add_argument("--name", help="arm name: key prefix armd/<name>/ (default: the robot's name)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--state-decimation", type=int, default=1, metavar="N",
                   help="publish state every N ticks (default 1: every tick)")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (needs a display)")
    p.add_argument("--initial-q", type=float, nargs="+", metavar="RAD",
                   help="start pose of the sim/mock arm [rad] (default: home)")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="busy-wait the last US µs before each tick: ticks on time with a warm "
                   "CPU, at the cost of US * rate of a core (default 0: off)")
    p.add_argument("--clock", default="timerfd", choices=["timerfd", "sleep"],
                   help=argparse.SUPPRESS)
    return p


if __name__ == "__main__":
    raise SystemExit(main())
