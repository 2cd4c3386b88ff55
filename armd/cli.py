"""The ``armd`` command: bare ``armd`` runs the daemon; subcommands are tools.

``armd --config FILE`` reads the daemon's options from a TOML file whose keys
are the long flags with underscores (``state_decimation = 2``,
``listen = ["tcp/127.0.0.1:7447"]``, ``sched_fifo = 80``); flags given on the
command line override the file (``--listen``/``--connect`` replace its lists).
Relative paths in the file (``zenoh_config``, ``calibration``, a ``robot``
path) are relative to the file's folder.

Exit codes: 0 clean stop (also after a SIGINT/SIGTERM at any moment, even
during start-up), 2 bad command line or configuration.

The daemon's stop signals are caught first thing in :func:`main`, before
numpy, Pinocchio, MuJoCo and zenoh load (about half a second), so a signal
then is never fatal; this module therefore imports only what is quick at its
top (``logging``, ``tomllib``, ``asyncio`` and the rest come later).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from armd.errors import ArmdError, ConfigError

#: Tool subcommands -> the module whose ``main(argv) -> int`` runs them
#: (``module:function`` names another function of the same shape).
SUBCOMMANDS = {
    "bench": "armd.bench",
    "scan": "armd.bus.scan",
    "calibrate": "armd.bus.calibrate",
    "setup-servos": "armd.bus.setup",
    "emulate": "armd.bus.emulator",
    "record": "armd.recording.record",
    "replay": "armd.recording.replay",
    "plot": "armd.recording.plot",
    "view": "armd.view.app",
    "doctor": "armd.doctor",
    "echo": "armd.api.browse:echo_main",
    "list": "armd.api.browse:list_main",
    "info": "armd.api.browse:info_main",
}


if TYPE_CHECKING:
    from armd.daemon import DaemonOptions


#: The signals that stop the daemon cleanly.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``armd`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    tool = args[0] if args and args[0] in SUBCOMMANDS else None
    # the daemon's first act, before any slow import; the tools keep Python's SIGINT
    # (KeyboardInterrupt: `armd calibrate` reports an interrupted calibration)
    early = _EarlySignals() if tool is None else None
    import logging

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        if tool is not None:
            return _run_tool(tool, args[1:])
        assert early is not None
        return _run_daemon(args, early)
    except ArmdError as exc:
        print(f"armd: error: {exc}", file=sys.stderr)
        return 2


def _run_tool(tool: str, args: list[str]) -> int:
    """Run the tool subcommand ``tool`` with its arguments; its exit code."""
    module, _, function = SUBCOMMANDS[tool].partition(":")
    return int(getattr(importlib.import_module(module), function or "main")(args))


class _EarlySignals:
    """SIGINT/SIGTERM recorded from the very start of the daemon's process.

    Plain :func:`signal.signal` handlers, installed before the heavy imports:
    they only note the signal, and the daemon honours it as soon as it can.
    The daemon's own (asyncio) handlers replace them while it runs; they are
    installed again afterwards, so a signal during the interpreter's exit is
    not fatal either.  Outside the main thread (where Python allows no
    handlers) nothing is installed.
    """

    def __init__(self) -> None:
        self.received: int | None = None  # the first signal's number
        self.install()

    def install(self) -> None:
        """(Re)install the recording handlers."""
        try:
            for signum in STOP_SIGNALS:
                signal.signal(signum, self._record)
        except ValueError:  # not the main thread
            pass

    def requested(self) -> bool:
        """True once a stop signal has arrived."""
        return self.received is not None

    def _record(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum


def _run_daemon(args: list[str], early: _EarlySignals) -> int:
    """Run the daemon, unless a stop signal came first; its exit code."""
    if early.requested():  # before the heavy imports
        return _stopped_before_start(early)
    with _naming_the_config_file(args):
        options = daemon_options(args)  # imports armd.daemon: numpy, Pinocchio, MuJoCo, zenoh
        if early.requested():
            return _stopped_before_start(early)
        import asyncio

        from armd.daemon import run_daemon

        try:
            return asyncio.run(run_daemon(options, stop_requested=early.requested))
        finally:
            early.install()  # asyncio restored SIG_DFL when its loop closed


@contextlib.contextmanager
def _naming_the_config_file(args: Sequence[str]) -> Iterator[None]:
    """Reword a start-up error about an option the config file set: name the file and key.

    ``--rate 20000 Hz is outside ...`` becomes ``/etc/armd/so101.toml: rate = 20000 Hz
    is outside ...`` when the rate came from ``--config /etc/armd/so101.toml``.
    """
    try:
        yield
    except ConfigError as exc:
        first, _ = daemon_parser().parse_known_args(args)
        if first.config is None:
            raise
        message = str(exc)
        for key in CONFIG_KEYS:
            flag = "--" + key.replace("_", "-")
            given = any(a == flag or a.startswith(flag + "=") for a in args)
            if not given and message.startswith(flag + " "):
                raise ConfigError(f"{first.config}: {key} = {message[len(flag) + 1:]}") from exc
        raise


def _stopped_before_start(early: _EarlySignals) -> int:
    import logging

    assert early.received is not None
    name = signal.Signals(early.received).name
    logging.getLogger("armd").info("armd: %s before start: stopped", name)
    return 0


def daemon_options(args: Sequence[str]) -> DaemonOptions:
    """The daemon's options from its command line and the ``--config`` file it names.

    Raises:
        ConfigError: the file is missing, not TOML, or has an unknown key or a bad value.
    """
    from armd.daemon import DaemonOptions
    from armd.realtime import RealtimeOptions

    parser = daemon_parser()
    first, _ = parser.parse_known_args(args)
    config = read_config(first.config) if first.config is not None else {}
    lists = {key: config.pop(key) for key in ("listen", "connect") if key in config}
    parser.set_defaults(**config)
    ns = parser.parse_args(args)
    listen = ns.listen if ns.listen is not None else lists.get("listen")
    connect = ns.connect if ns.connect is not None else lists.get("connect", [])
    with _naming_the_config_file(args):  # a RealtimeOptions value the file set
        return DaemonOptions(
            robot=ns.robot, backend=ns.backend, port=ns.port, calibration=ns.calibration,
            rate=ns.rate, name=ns.name,
            listen=tuple(listen) if listen else None, connect=tuple(connect),
            zenoh_config=Path(ns.zenoh_config) if ns.zenoh_config is not None else None,
            state_decimation=ns.state_decimation,
            viewer=ns.viewer, initial_q=tuple(ns.initial_q) if ns.initial_q else None,
            clock=ns.clock, spin=ns.spin_us * 1e-6,
            realtime=RealtimeOptions(ns.sched_fifo, ns.mlockall, ns.gc_freeze),
        )


#: ``--config`` keys -> the kind of value each takes.
CONFIG_KEYS: dict[str, str] = {
    "robot": "path", "backend": "str", "port": "str", "calibration": "path", "rate": "number",
    "name": "str", "listen": "strings", "connect": "strings", "zenoh_config": "path",
    "state_decimation": "int", "spin_us": "number", "viewer": "bool", "initial_q": "numbers",
    "sched_fifo": "int", "mlockall": "bool", "gc_freeze": "bool",
}


def read_config(path: Path) -> dict[str, Any]:
    """Read a daemon config file: TOML, keys of :data:`CONFIG_KEYS`, values checked.

    Returns:
        The values by ``argparse`` destination, relative paths resolved against
        the file's folder.

    Raises:
        ConfigError: naming the file and the bad key or value.
    """
    import tomllib

    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"--config {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML: {exc}") from exc
    values = {}
    for key, value in table.items():
        dest = key.replace("-", "_")
        if dest not in CONFIG_KEYS:
            raise ConfigError(f"--config {path}: unknown key {key!r}; valid keys: "
                              f"{', '.join(CONFIG_KEYS)}")
        values[dest] = _config_value(path, key, CONFIG_KEYS[dest], value)
    from armd.backends import BACKENDS  # numpy: not before main() caught the signals

    if "backend" in values and values["backend"] not in BACKENDS:
        raise ConfigError(f"--config {path}: backend {values['backend']!r} is not one of "
                          f"{', '.join(BACKENDS)}")
    return values


def _config_value(path: Path, key: str, kind: str, value: Any) -> Any:
    """Check one value of a config file; return it as the parser would have."""
    def number(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool)

    if kind in ("strings", "numbers") and not isinstance(value, list):
        value = [value]
    ok = {
        "str": isinstance(value, str), "path": isinstance(value, str),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "number": number(value), "bool": isinstance(value, bool),
        "strings": isinstance(value, list) and all(isinstance(x, str) for x in value),
        "numbers": isinstance(value, list) and all(number(x) for x in value),
    }[kind]
    if not ok:
        raise ConfigError(f"--config {path}: {key} must be {_KINDS[kind]}, got {value!r}")
    if kind == "number":
        return float(value)
    if kind == "numbers":
        return [float(x) for x in value]
    if kind == "path":
        return _resolve(path, key, value)
    return value


_KINDS = {"str": "a string", "path": "a string (a path)", "int": "an integer",
          "number": "a number", "bool": "true or false", "strings": "a list of strings",
          "numbers": "a list of numbers"}


def _resolve(path: Path, key: str, value: str) -> str:
    """A path of the config file relative to its folder (names stay names)."""
    is_path = key == "zenoh_config" or ("/" in value or value.endswith((".toml", ".json")))
    if not is_path or Path(value).is_absolute():
        return value
    return str((path.parent / value).resolve())


def daemon_parser() -> argparse.ArgumentParser:
    """The daemon's command line (see ``armd --help`` and docs/api.md)."""
    from armd.backends import BACKENDS  # numpy: not before main() caught the signals

    p = argparse.ArgumentParser(
        prog="armd", description="Run the arm control daemon in the foreground. "
        f"Tools: armd {{{','.join(SUBCOMMANDS)}}} --help.")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML file of these options (keys: the long flags with underscores); "
                   "flags given here override it")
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
                   help="zenoh endpoint to listen on, repeatable; replaces the default "
                   "tcp/127.0.0.1:7447 (give it too to keep it)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint (peer or router) to connect to, repeatable; added to "
                   "what the daemon listens on")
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
    add_realtime_arguments(p)
    return p


def add_realtime_arguments(parser: argparse.ArgumentParser) -> None:
    """The real-time flags (:mod:`armd.realtime`), all off by default."""
    g = parser.add_argument_group("real-time (off by default; see docs/service.md)")
    g.add_argument("--sched-fifo", type=_priority, metavar="PRIO",
                   help="SCHED_FIFO priority 1..99 for the control loop's thread only "
                   "(needs CAP_SYS_NICE or RLIMIT_RTPRIO)")
    g.add_argument("--mlockall", action="store_true",
                   help="lock all current and future memory (needs CAP_IPC_LOCK or "
                   "RLIMIT_MEMLOCK)")
    g.add_argument("--gc-freeze", action="store_true",
                   help="freeze the start-up heap and run garbage collection only between "
                   "ticks")


def _priority(text: str) -> int:
    """A SCHED_FIFO priority, 1..99."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..99, got {text!r}")
    return value


if __name__ == "__main__":
    raise SystemExit(main())
