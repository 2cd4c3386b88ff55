"""Run one arm: robot + backend + control loop + zenoh API, until a signal.

Start-up order matters: the arm name is claimed on this machine first
(:mod:`armd.claim`), so a second daemon for it never touches the bus; the
backend is connected and the loop ticking before any key is declared, so
a client that sees the liveliness token can use the arm at once.  Shutdown
is the reverse: stop the arm (jerk-limited), release the backend, undeclare,
close the session, release the name.

Under systemd (``Type=notify``, see ``docs/service.md``) the daemon says
``READY=1`` once the keys are declared, ``STOPPING=1`` on SIGINT/SIGTERM, and
pings the watchdog only while the control loop's tick counter advances.  The
real-time options (:mod:`armd.realtime`) are applied once zenoh and the
kinematics worker are up, before the keys appear.

Test hook: with ``ARMD_TEST_STALL_SIGNAL=S`` in the environment, SIGUSR2 blocks
the event loop for ``S`` seconds (a stalled loop, for the watchdog tests).
Without that variable no SIGUSR2 handler exists.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Coroutine, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from armd.api.codec import decode
from armd.api.keys import Keys
from armd.api.server import ApiServer, info_to_wire
from armd.api.transport import DEFAULT_ENDPOINT, is_loopback, open_session, zenoh_config
from armd.api.validate import joint_vector
from armd.backends import make_backend
from armd.claim import ArmNameClaim
from armd.collision.pairs import collision_model
from armd.errors import ConfigError, RequestError
from armd.kinematics import Kinematics
from armd.kinematics.service import KinematicsService
from armd.loop import ControlLoop, LoopConfig
from armd.notify import Notifier, watchdog, watchdog_interval
from armd.realtime import GcBetweenTicks, RealtimeOptions, apply, describe
from armd.robot import Robot, load_robot
from armd.trust import ask, replier

log = logging.getLogger("armd")

#: Longest wait for a ``--connect`` peer before checking for a duplicate daemon [s].
PEER_WAIT = 2.0
#: How long another thread of the daemon may hold the GIL while the loop's waits [s].
#: Python's default, 5 ms, is 2.5 ticks at 500 Hz: with zenoh's, the ingestion and the
#: scheduler threads busy (a batch of 200 hard IK queries), the loop missed up to 24 %
#: of its ticks; at 0.5 ms, at most 1.7 % (tests/test_kinematics_api.py's heavy batch).
GIL_SWITCH_INTERVAL = 0.0005
#: Environment variable of the stall test hook: seconds SIGUSR2 blocks the event loop.
STALL_HOOK_ENV = "ARMD_TEST_STALL_SIGNAL"


@dataclass(frozen=True)
class DaemonOptions:
    """Everything the ``armd`` command line sets (see ``armd --help``)."""

    robot: str = "desk6"
    backend: str = "sim"
    port: str | None = None
    calibration: str | None = None
    rate: float | None = None
    name: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    state_decimation: int = 1
    viewer: bool = False
    initial_q: tuple[float, ...] | None = None
    clock: str = "timerfd"
    spin: float = 0.0
    realtime: RealtimeOptions = field(default_factory=RealtimeOptions)


async def run_daemon(options: DaemonOptions,
                     stop_requested: Callable[[], bool] = lambda: False) -> int:
    """Run until SIGINT/SIGTERM; return the process exit code.

    Args:
        options: the command line's options.
        stop_requested: whether a stop signal already arrived, before this ran
            (:mod:`armd.cli` catches them from the process's start): if so, the
            daemon starts and stops at once, cleanly.
    """
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    notifier = Notifier()
    # first: a signal during start-up must end it cleanly too
    shutdown = _ShutdownSignals(notifier.stopping, stop_requested)
    robot = load_robot(options.robot)
    keys = Keys(options.name or robot.name)
    rate = _check_options(options, robot)
    claim = ArmNameClaim(keys.arm)  # before the backend: a second daemon never opens the bus
    claim.answer_probes()
    kinematics = Kinematics(robot)
    backend = make_backend(options.backend, robot, options.initial_q, options.viewer,
                           options.port, options.calibration, keys.arm)
    session, listening = _open(options, keys)
    with contextlib.ExitStack() as stack:
        stack.callback(claim.close)
        stack.callback(session.close)
        _refuse_duplicate(session, keys, expect_peers=bool(options.connect))
        info = info_to_wire(keys, robot, kinematics, backend.kind, rate,
                            rate / options.state_decimation, listening)
        server = ApiServer(session, keys, info)
        config = LoopConfig(rate=rate, state_decimation=options.state_decimation,
                            clock=options.clock, spin=options.spin)
        control = ControlLoop(robot, backend, kinematics, config, server)
        if robot.collision.enabled:  # its own Kinematics: the loop's is the loop thread's
            control.collision = collision_model(robot, Kinematics(robot))
        shutdown.attach(control)
        service = KinematicsService(str(robot.source))
        stack.callback(service.close)
        warm = service.warm_up()
        runner = asyncio.create_task(control.run())
        await control.wait_running(runner)
        await asyncio.wrap_future(warm)  # the worker answers before the keys appear
        _apply_realtime(options, control, rate)  # zenoh's threads and the worker exist now
        server.serve(control, robot, service, kinematics.frames)
        where = ", ".join(_endpoints(options)) or "configured endpoints"
        log.info("armd: arm %r (%s, %s backend) at %g Hz on %s", keys.arm, robot.name,
                 backend.kind, rate, where)
        if options.spin:
            log.info("armd: busy-waiting %g µs before each tick (%.1f %% of a core)",
                     options.spin * 1e6, 100 * options.spin * rate)
        notifier.ready(f"arm {keys.arm} at {rate:g} Hz on {where}")
        stack.enter_context(_background(_supervise(notifier, control)))
        _install_stall_hook()
        try:
            await runner
        finally:
            server.close()  # undeclare before the worker and the session go
    log.info("armd: stopped cleanly")
    return 0


def _check_options(options: DaemonOptions, robot: Robot) -> float:
    """Check the options that depend on the robot; return the loop rate [Hz]."""
    rate = robot.rate if options.rate is None else options.rate
    if not (math.isfinite(rate) and 0 < rate <= 5000):
        raise ConfigError(f"--rate {rate:g} Hz is outside (0, 5000] Hz")
    if not 0 <= options.spin <= 0.5 / rate:
        raise ConfigError(
            f"--spin-us {options.spin * 1e6:g} is outside [0, {0.5e6 / rate:g}] µs "
            f"(half the period at {rate:g} Hz)"
        )
    if options.state_decimation < 1:
        raise ConfigError("--state-decimation must be >= 1")
    if options.initial_q is not None:
        try:
            joint_vector(list(options.initial_q), "--initial-q", robot)
        except RequestError as exc:
            raise ConfigError(exc.message) from exc
    return rate


def _apply_realtime(options: DaemonOptions, control: ControlLoop, rate: float) -> None:
    """Apply the real-time options on this (the loop's) thread and log what happened."""
    if options.realtime.gc_freeze:
        control.after_tick = GcBetweenTicks(1.0 / rate, options.spin)
    log.info("%s", describe(apply(options.realtime)))


async def _supervise(notifier: Notifier, control: ControlLoop) -> None:
    """Ping systemd's watchdog while the loop ticks (returns at once without one)."""
    timeout = watchdog_interval()
    if timeout is None or not notifier.enabled:
        return
    await watchdog(notifier, timeout, lambda: control.stats.ticks)


@contextlib.contextmanager
def _background(coroutine: Coroutine[Any, Any, None]) -> Iterator[asyncio.Task[None]]:
    """Run ``coroutine`` as a task for the ``with`` block; cancel it on exit."""
    task = asyncio.create_task(coroutine)
    try:
        yield task
    finally:
        task.cancel()


def _install_stall_hook() -> None:
    """Test hook: SIGUSR2 blocks the event loop ``$ARMD_TEST_STALL_SIGNAL`` s (if set)."""
    value = os.environ.get(STALL_HOOK_ENV)
    if not value:
        return
    seconds = float(value)
    log.warning("armd: test hook %s=%g: SIGUSR2 stalls the event loop", STALL_HOOK_ENV, seconds)
    asyncio.get_running_loop().add_signal_handler(signal.SIGUSR2, time.sleep, seconds)


class _ShutdownSignals:
    """SIGINT/SIGTERM handlers, installed before anything slow starts.

    A signal before the loop exists is remembered and honoured as soon as it does.

    Args:
        on_first: called once, on the first signal (systemd's ``STOPPING=1``).
        earlier: whether a signal arrived before these handlers replaced the
            previous ones (asked once they are in place, so none is missed); if
            so, it counts as the first signal.
    """

    def __init__(self, on_first: Callable[[], object] = lambda: None,
                 earlier: Callable[[], bool] = lambda: False) -> None:
        self.requested = False
        self._on_first = on_first
        self._control: ControlLoop | None = None
        aio = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            aio.add_signal_handler(signum, self._on_signal)
        if earlier():
            self._on_signal()

    def attach(self, control: ControlLoop) -> None:
        self._control = control
        if self.requested:
            control.request_shutdown()

    def _on_signal(self) -> None:
        if not self.requested:
            self._on_first()
        self.requested = True
        if self._control is not None:
            self._control.request_shutdown()


def _open(options: DaemonOptions, keys: Keys) -> tuple[zenoh.Session, list[str]]:
    """The daemon's zenoh session, and the endpoints it listens on (as configured)."""
    listen = options.listen
    if listen is None and options.zenoh_config is None:
        listen = (DEFAULT_ENDPOINT,)
    config = zenoh_config(listen, options.connect or None, options.zenoh_config)
    listening = _listen_endpoints(config)
    for endpoint in listening:  # the file's too, not only --listen
        if not is_loopback(endpoint):
            log.warning("armd: listening beyond this machine on %s: anyone who reaches it "
                        "can command the arm, unless its zenoh config requires credentials "
                        "(docs/security.md)", endpoint)
    return open_session(config, f"armd {keys.arm}"), listening


def _listen_endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints a zenoh config listens on (a mode-keyed map counts all of its lists)."""
    try:
        value = json.loads(config.get_json("listen/endpoints"))
    except (ValueError, zenoh.ZError):
        return []
    if isinstance(value, dict):
        return [e for endpoints in value.values() for e in endpoints]
    return list(value) if isinstance(value, list) else []


def _refuse_duplicate(session: zenoh.Session, keys: Keys, expect_peers: bool) -> None:
    """Two daemons for one arm name would fight over it: refuse to start the second.

    Only a live daemon counts: one that answers ``info`` for this arm.  A bare
    ``alive`` token (or a wildcard one) proves nothing, since any process can
    declare it.  With ``--connect``, the links come up in the background; wait
    for a peer (bounded) so the query reaches the network it is meant for.
    """
    deadline = time.monotonic() + PEER_WAIT
    while expect_peers and not session.info.peers_zid() and time.monotonic() < deadline:
        time.sleep(0.02)
    answer = ask(session, keys.info, None, 1.0, zenoh.SourceInfo(session.id, 0), None)
    reply = answer.reply
    if reply is None or reply.ok is None:
        return
    try:
        running = decode(reply.ok.payload.to_bytes(), limit=None)
    except RequestError:
        return
    if isinstance(running, dict) and running.get("arm") == keys.arm:
        raise ConfigError(
            f"an armd for arm {keys.arm!r} is already running on this zenoh network "
            f"(zenoh id {replier(reply)}); stop it or give this one another --name"
        )


def _endpoints(options: DaemonOptions) -> Sequence[str]:
    if options.listen is not None:
        return options.listen
    return () if options.zenoh_config is not None else (DEFAULT_ENDPOINT,)
