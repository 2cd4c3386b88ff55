"""``armd bench loop``: how precisely and how cheaply the real control loop ticks.

Each run is the daemon's own loop, not a model of it: :class:`ControlLoop` on
the MuJoCo :class:`SimBackend`, Pinocchio FK for the tool pose, and state
published every tick through the real :class:`ApiServer` sink on a zenoh
session listening on loopback.  A second zenoh session (client mode,
connected over TCP) subscribes to the state key and counts what arrives, so
every ``put`` really crosses a link.  While a run ticks, a joint goal
alternates between home and a second pose every :data:`GOAL_INTERVAL`, so the
Ruckig trajectory is sampled on most ticks and goals are planned in-tick.

The baseline is the same loop on the naive ``asyncio.sleep`` clock
(``LoopConfig(clock="sleep")``), in the same process, same load.  Per-tick
samples come from :class:`RecordingStats`, a :class:`LoopStats` that also
keeps every sample (the loop's own stats keep only a ring window); it is
swapped in before the loop starts, so armd's code runs unchanged.

``--realtime`` adds runs of the same loop at the baseline rate with the
daemon's real-time options (:mod:`armd.realtime`): ``+gc`` (``--gc-freeze``:
heap frozen, collections between ticks), ``+fifo`` (``--sched-fifo``: the
asyncio thread at SCHED_FIFO, zenoh's threads as they were) and both, so they
sit in one table beside the plain run.  The FIFO runs are skipped, with the
reason, where SCHED_FIFO is not permitted.

Timing on these 2-core shared VMs is noisy: the table is a distribution, the
goals are informational, and the command exits 0 whatever the numbers say.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, TextIO

import numpy as np
import numpy.typing as npt
import zenoh

from armd.api.keys import Keys
from armd.api.server import ApiServer, info_to_wire
from armd.api.transport import open_session, zenoh_config
from armd.backends.sim import SimBackend
from armd.bench.process import free_port, positive_float
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.loop import ControlLoop, Distribution, JointGoal, LoopConfig, LoopStats, Mode
from armd.loop.controller import StateSample
from armd.realtime import (
    GcBetweenTicks,
    after_each_tick,
    freeze_gc,
    normal_scheduling,
    set_fifo,
    unfreeze_gc,
)
from armd.robot import Robot, load_robot

__all__ = [
    "GOALS", "LoopBenchOptions", "RecordingStats", "RunResult", "add_loop_arguments",
    "format_report", "run_loop_bench",
]

#: Seconds between alternating joint goals (home <-> :data:`AWAY_OFFSET`) [s].
GOAL_INTERVAL = 1.5
#: Second pose of the motion, as an offset from home [rad]; about 1 s of motion
#: at desk6's limits, so the trajectory is sampled on ~2/3 of the ticks.
AWAY_OFFSET = (1.2, -0.4, 0.5, -0.6, -0.7, 1.2)
#: Ticks run before recording starts (first-call costs, zenoh link warm-up) [s].
WARMUP = 0.5
#: Longest wait for the subscriber to be matched by the state publisher [s].
MATCH_TIMEOUT = 5.0
#: Time left for the last samples to arrive before counting them [s].
DRAIN = 0.2

#: Goals of the issue, checked at the baseline rate.
GOALS = {
    "lateness_p50_us": 100.0,  # armd median wake-up lateness < this [µs]
    "compute_p50_us": 150.0,  # armd median compute time per tick < this [µs]
    "ratio": 5.0,  # naive / armd median lateness >= this
}

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class LoopBenchOptions:
    """What ``armd bench loop`` runs.

    Attributes:
        duration: recorded time per run [s] (after :data:`WARMUP`).
        rates: loop rates of the armd (timerfd) runs [Hz].
        baseline_rate: rate of the naive ``asyncio.sleep`` run [Hz]; goals
            are judged at this rate.
        robot: robot name under ``robots/`` or a ``robot.toml`` path.
        publish: publish state over zenoh every tick (else a null sink).
        spin: also run armd at the baseline rate with this clock spin [s] (0: no such run).
        realtime: SCHED_FIFO priority of the ``+fifo`` runs at the baseline rate
            (``+gc``, ``+fifo``, ``+fifo+gc``), or None: no such runs.
    """

    duration: float = 10.0
    rates: tuple[float, ...] = (500.0, 1000.0)
    baseline_rate: float = 500.0
    robot: str = "desk6"
    publish: bool = True
    spin: float = 250e-6
    realtime: int | None = None

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> LoopBenchOptions:
        """Options from the parsed ``armd bench loop`` command line."""
        return cls(duration=ns.duration, rates=tuple(ns.rates), baseline_rate=ns.baseline_rate,
                   robot=ns.robot, publish=not ns.no_publish, spin=ns.spin_us * 1e-6,
                   realtime=ns.realtime)


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench loop`` flags to ``parser``."""
    parser.add_argument("--duration", type=positive_float, default=10.0, metavar="S",
                        help="recorded seconds per run (default 10)")
    parser.add_argument("--rates", type=positive_float, nargs="+", default=[500.0, 1000.0],
                        metavar="HZ", help="armd loop rates to run (default 500 1000)")
    parser.add_argument("--baseline-rate", type=positive_float, default=500.0, metavar="HZ",
                        help="rate of the naive asyncio.sleep run; goals are judged here "
                        "(default 500)")
    parser.add_argument("--robot", default="desk6",
                        help="robot name under robots/ or a robot.toml path (default desk6)")
    parser.add_argument("--spin-us", type=float, default=250.0, metavar="US",
                        help="add an armd run at the baseline rate whose clock busy-waits the "
                        "last US µs before each tick (armd --spin-us); 0 skips it (default 250)")
    parser.add_argument("--no-publish", action="store_true",
                        help="discard state instead of publishing it over zenoh")
    parser.add_argument("--realtime", type=int, nargs="?", const=10, metavar="PRIO",
                        help="add runs at the baseline rate with armd --gc-freeze, "
                        "--sched-fifo PRIO (default 10; skipped if not permitted) and both")


class RecordingStats(LoopStats):
    """:class:`LoopStats` that also keeps every tick while :attr:`recording`.

    Appending to lists costs ~0.1 µs a tick and happens after the loop has
    taken its compute-time reading, so it is not part of what is measured.

    Args:
        rate: loop rate [Hz].
    """

    def __init__(self, rate: float) -> None:
        super().__init__(rate)
        self.recording = False
        self.control: ControlLoop | None = None
        self.lateness: list[float] = []  # [s]
        self.compute: list[float] = []  # [s]
        self.missed_ticks: list[int] = []
        self.moving: list[bool] = []  # loop in Mode.MOVING after the tick

    def record(self, lateness: float, compute: float, missed: int) -> None:
        """Account one tick (``lateness``, ``compute`` [s]) and keep it if recording."""
        if self.recording:
            self.lateness.append(lateness)
            self.compute.append(compute)
            self.missed_ticks.append(missed)
            self.moving.append(self.control is not None and self.control.mode is Mode.MOVING)
        super().record(lateness, compute, missed)


class RunResult(NamedTuple):
    """One run of the loop.

    Attributes:
        name: row label (``armd`` or ``naive``).
        clock: clock kind (``timerfd`` or ``sleep``).
        rate: loop rate [Hz].
        duration: recorded wall time [s].
        lateness: per-tick wake-up lateness [s].
        compute: per-tick compute time [s].
        missed: grid ticks skipped while recording.
        moving: fraction of recorded ticks in ``moving`` mode, 0..1.
        published: state samples handed to the sink over the whole run.
        received: state samples the subscriber received (-1: not publishing).
        sim_skipped: simulated time the sim dropped after long pauses [s].
        gc: garbage collections seen while recording, per generation 0/1/2,
            and the longest one [s] (automatic ones, or between ticks in ``+gc`` runs).
        gc_deferred: collections a ``+gc`` run postponed for lack of time (-1: not such a run).
    """

    name: str
    clock: str
    rate: float
    duration: float
    lateness: FloatArray
    compute: FloatArray
    missed: int
    moving: float
    published: int
    received: int
    sim_skipped: float
    gc: tuple[int, int, int, float] = (0, 0, 0, 0.0)
    gc_deferred: int = -1

    @property
    def ticks(self) -> int:
        """Recorded ticks."""
        return len(self.lateness)

    @property
    def lateness_us(self) -> Distribution:
        """Wake-up lateness p50/p99/max [µs]."""
        return _distribution(self.lateness)

    @property
    def compute_us(self) -> Distribution:
        """Compute time per tick p50/p99/max [µs]."""
        return _distribution(self.compute)


def _distribution(seconds: FloatArray) -> Distribution:
    if len(seconds) == 0:
        return Distribution(float("nan"), float("nan"), float("nan"))
    p50, p99 = np.percentile(seconds, [50, 99]) * 1e6
    return Distribution(float(p50), float(p99), float(seconds.max()) * 1e6)


class _NullSink:
    """Discards state and events (``--no-publish``)."""

    def state(self, sample: StateSample) -> None:
        pass

    def event(self, event: dict[str, Any]) -> None:
        pass


class _Counter:
    """zenoh subscriber callback counting samples; runs on a zenoh thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.count = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.count += 1


class _Link:
    """The daemon-side session and a client session subscribed to it over TCP.

    Args:
        keys: the arm's keys; the subscriber listens on ``keys.state``.
    """

    def __init__(self, keys: Keys) -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.endpoint = endpoint
        self.keys = keys
        self.session = open_session(zenoh_config(listen=[endpoint]), "bench daemon")
        try:
            client = zenoh_config(connect=[endpoint])
            client.insert_json5("mode", '"client"')
            self.subscriber_session = open_session(client, "bench subscriber")
        except BaseException:
            _close(self.session)
            raise

    @contextlib.contextmanager
    def subscribed(self) -> Iterator[_Counter]:
        """Subscribe to state for one run; yields the counter, matched and ready."""
        counter = _Counter()
        subscriber = self.subscriber_session.declare_subscriber(self.keys.state, counter)
        try:
            self._wait_matched()
            yield counter
            time.sleep(DRAIN)
        finally:
            _undeclare(subscriber)

    def _wait_matched(self) -> None:
        """Block until the daemon side sees the subscriber (so no sample is lost to setup)."""
        probe = self.session.declare_publisher(self.keys.state)
        try:
            deadline = time.monotonic() + MATCH_TIMEOUT
            while not _matching(probe):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the state subscriber did not match in {MATCH_TIMEOUT} s")
                time.sleep(0.01)
        finally:
            _undeclare(probe)

    def close(self) -> None:
        """Close both sessions."""
        try:
            _close(self.subscriber_session)
        finally:
            _close(self.session)


def _close(session: Any) -> None:
    """Close a zenoh session (typed ``Any``: ``close`` is untyped in zenoh's stubs)."""
    session.close()


def _undeclare(entity: Any) -> None:
    """Undeclare a zenoh entity (typed ``Any``: ``undeclare`` is untyped in zenoh's stubs)."""
    entity.undeclare()


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether ``publisher`` has a matching subscriber.

    zenoh 1.10 returns a ``MatchingStatus`` object here, though its stubs say bool.
    """
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


async def _drive(control: ControlLoop, poses: Sequence[tuple[float, ...]]) -> None:
    """Submit joint goals cycling through ``poses`` every :data:`GOAL_INTERVAL` s."""
    i = 0
    while True:
        try:
            control.submit(JointGoal(poses[i % len(poses)]))
        except RequestError:  # shutting down
            return
        i += 1
        await asyncio.sleep(GOAL_INTERVAL)


@contextlib.contextmanager
def _realtime(clock: str, stats: LoopStats, spin: float,
              priority: int | None) -> Iterator[GcBetweenTicks | None]:
    """The ``+gc``/``+fifo`` options of a run's ``clock`` label, undone after it.

    Yields:
        The between-ticks collector of a ``+gc`` run, else None.
    """
    flags = set(clock.split("+")[1:])
    policy = None
    if "gc" in flags:
        policy = GcBetweenTicks(stats.period, spin)
        after_each_tick(stats, policy)
        freeze_gc()
    try:
        if "fifo" in flags and priority is not None:
            set_fifo(priority)
        yield policy
    finally:
        if "fifo" in flags:
            normal_scheduling()
        if policy is not None:
            unfreeze_gc()


class _GcWatch:
    """Times every garbage collection while :attr:`recording` (a ``gc.callbacks`` entry)."""

    def __init__(self) -> None:
        self.recording = False
        self.counts = [0, 0, 0]
        self.longest = 0.0  # [s]
        self._start = 0.0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._start = time.perf_counter()
        elif self.recording:
            self.counts[info["generation"]] += 1
            self.longest = max(self.longest, time.perf_counter() - self._start)

    @contextlib.contextmanager
    def installed(self) -> Iterator[_GcWatch]:
        gc.callbacks.append(self)
        try:
            yield self
        finally:
            gc.callbacks.remove(self)

    @property
    def summary(self) -> tuple[int, int, int, float]:
        return self.counts[0], self.counts[1], self.counts[2], self.longest


async def _run_once(
    name: str, clock: str, rate: float, duration: float, robot: Robot,
    kinematics: Kinematics, link: _Link | None, spin: float = 0.0,
    priority: int | None = None,
) -> RunResult:
    """One run: warm up, record ``duration`` s [s], shut down, count samples."""
    backend = SimBackend(robot)
    stats = RecordingStats(rate)
    with contextlib.ExitStack() as stack:
        if link is not None:
            info = info_to_wire(link.keys, robot, kinematics, backend.kind, rate, rate)
            server = ApiServer(link.session, link.keys, info)
            stack.callback(server.close)
            counter: _Counter | None = stack.enter_context(link.subscribed())
            sink: Any = server
        else:
            counter, sink = None, _NullSink()
        config = LoopConfig(rate=rate, clock=clock.split("+")[0], spin=spin)
        control = ControlLoop(robot, backend, kinematics, config, sink)
        control.stats = stats  # keeps every sample; the loop reads it only via its API
        stats.control = control
        collector = stack.enter_context(_realtime(clock, stats, spin, priority))
        watch = stack.enter_context(_GcWatch().installed())
        home = tuple(robot.home)
        away = tuple(float(np.clip(h + d, lo + 0.05, hi - 0.05)) for h, d, lo, hi in
                     zip(home, AWAY_OFFSET, robot.lower, robot.upper, strict=True))
        runner = asyncio.create_task(control.run())
        driver: asyncio.Task[None] | None = None
        try:
            await control.wait_running(runner)
            driver = asyncio.create_task(_drive(control, [away, home]))
            await asyncio.sleep(WARMUP)
            stats.recording = watch.recording = True
            t_start = time.monotonic()
            await asyncio.sleep(duration)
            stats.recording = watch.recording = False
            recorded = time.monotonic() - t_start
        finally:
            if driver is not None:
                driver.cancel()
            control.request_shutdown()
            await runner
        published = stats.ticks if link is not None else 0
    # Leaving the ExitStack drained, undeclared and counted the subscriber.
    return RunResult(
        name=name, clock=clock, rate=rate, duration=recorded,
        lateness=np.array(stats.lateness), compute=np.array(stats.compute),
        missed=sum(stats.missed_ticks),
        moving=float(np.mean(stats.moving)) if stats.moving else 0.0,
        published=published, received=counter.count if counter is not None else -1,
        sim_skipped=backend.skipped_time,
        gc=watch.summary, gc_deferred=collector.deferred if collector else -1,
    )



async def _run_all(
    options: LoopBenchOptions, robot: Robot, kinematics: Kinematics, link: _Link | None,
    progress: Callable[[str], None],
) -> list[RunResult]:
    plan = [("armd", "timerfd", rate, 0.0) for rate in options.rates]
    if options.spin > 0:
        plan.append(("armd", "timerfd+spin", options.baseline_rate, options.spin))
    if options.realtime is not None:
        plan += [("armd", f"timerfd{extra}", options.baseline_rate, 0.0)
                 for extra in _realtime_runs(options.realtime, progress)]
    plan.append(("naive", "sleep", options.baseline_rate, 0.0))
    results = []
    for name, clock, rate, spin in plan:
        progress(f"  {name:<5} {clock:<16} {rate:6g} Hz for {options.duration:g} s ...")
        results.append(await _run_once(name, clock, rate, options.duration, robot, kinematics,
                                       link, spin, options.realtime))
    return results


def _realtime_runs(priority: int, progress: Callable[[str], None]) -> list[str]:
    """The ``--realtime`` runs' clock suffixes: the FIFO ones only if SCHED_FIFO is permitted."""
    try:
        set_fifo(priority)
    except OSError as exc:
        progress(f"  (SCHED_FIFO {priority} not permitted: {exc}; +fifo runs skipped)")
        return ["+gc"]
    normal_scheduling()
    return ["+gc", "+fifo", "+fifo+gc"]


def run_loop_bench(options: LoopBenchOptions, out: TextIO | None = None) -> list[RunResult]:
    """Run every armd rate, then the naive baseline, and print the report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.

    Returns:
        The runs, armd rates first, the naive baseline last.
    """
    stream = sys.stdout if out is None else out
    robot = load_robot(options.robot)
    kinematics = Kinematics(robot)
    print(_environment(options), file=stream, flush=True)

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    link = _Link(Keys(robot.name)) if options.publish else None
    try:
        results = asyncio.run(_run_all(options, robot, kinematics, link, progress))
    finally:
        if link is not None:
            link.close()
    print(format_report(results, options.baseline_rate), file=stream, flush=True)
    return results


def _environment(options: LoopBenchOptions) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    publish = ("state published every tick over zenoh tcp/127.0.0.1, counted by a client "
               "session" if options.publish else "state discarded (--no-publish)")
    return (f"armd bench loop: robot {options.robot}, sim backend, {publish}; "
            f"goal every {GOAL_INTERVAL:g} s\n"
            f"python {platform.python_version()}, {os.cpu_count()} cpus, load {load}")


def format_report(results: Sequence[RunResult], baseline_rate: float) -> str:
    """Format the table of runs, the naive/armd ratio and the goals' PASS/MISS lines."""
    header = (f"{'run':<6}{'clock':<17}{'rate':>6}{'ticks':>7}{'missed':>7}"
              f"{'late p50':>10}{'p99':>8}{'max':>8}{'comp p50':>10}{'p99':>8}{'max':>8}"
              f"{'moving':>8}{'states recv/pub':>17}")
    units = f"{'':<6}{'':<17}{'[Hz]':>6}{'':>7}{'':>7}{'[µs]':>10}{'':>16}{'[µs]':>10}"
    lines = ["", header, units, "-" * len(header)]
    for r in results:
        late, comp = r.lateness_us, r.compute_us
        states = "-" if r.received < 0 else f"{r.received}/{r.published}"
        lines.append(
            f"{r.name:<6}{r.clock:<17}{r.rate:>6g}{r.ticks:>7}{r.missed:>7}"
            f"{late.p50:>10.0f}{late.p99:>8.0f}{late.max:>8.0f}"
            f"{comp.p50:>10.0f}{comp.p99:>8.0f}{comp.max:>8.0f}"
            f"{r.moving:>7.0%} {states:>17}")
        if r.sim_skipped > 0:
            lines.append(f"{'':<6}(sim skipped {r.sim_skipped * 1e3:.1f} ms after long pauses)")
        if sum(r.gc[:3]) or r.gc_deferred >= 0:
            where = (f"between ticks, {r.gc_deferred} deferred for lack of time"
                     if r.gc_deferred >= 0 else "automatic")
            lines.append(f"{'':<6}(gc: {r.gc[0]}/{r.gc[1]}/{r.gc[2]} collections of generation "
                         f"0/1/2 ({where}), longest {r.gc[3] * 1e6:.0f} µs)")
    lines.append("")
    lines += _verdicts(results, baseline_rate)
    return "\n".join(lines)


def _verdicts(results: Sequence[RunResult], baseline_rate: float) -> list[str]:
    armd_runs = [r for r in results if r.name == "armd" and r.rate == baseline_rate and r.ticks]
    naive = next((r for r in results if r.name == "naive"), None)
    if not armd_runs or naive is None or naive.ticks == 0:
        return [f"goals: n/a (no armd run at the baseline rate {baseline_rate:g} Hz)"]
    lines: list[str] = []
    for armd in armd_runs:
        lines += _verdicts_of(armd, naive, baseline_rate)
    return [*lines, "(informational: timing on shared VMs is noisy; the exit code is 0 regardless)"]


def _verdicts_of(armd: RunResult, naive: RunResult, baseline_rate: float) -> list[str]:
    # A spinning clock can reach a 0 µs median; floor it at 0.1 µs to keep a number.
    ratio = naive.lateness_us.p50 / max(armd.lateness_us.p50, 0.1)
    at = f"at {baseline_rate:g} Hz ({armd.clock})"
    late, comp, naive_late = armd.lateness_us.p50, armd.compute_us.p50, naive.lateness_us.p50
    checks = [
        (f"median lateness {at}: {_us(late)} µs < {GOALS['lateness_p50_us']:g} µs",
         late < GOALS["lateness_p50_us"]),
        (f"median compute {at}:  {_us(comp)} µs < {GOALS['compute_p50_us']:g} µs",
         comp < GOALS["compute_p50_us"]),
        (f"median lateness naive/armd {at}: {_us(naive_late)} / {_us(late)} µs = {ratio:.1f}x "
         f">= {GOALS['ratio']:g}x", ratio >= GOALS["ratio"]),
    ]
    return [f"{'PASS' if ok else 'MISS'}  {text}" for text, ok in checks]


def _us(value: float) -> str:
    """Format a time [µs]: whole µs, one decimal below 10 µs."""
    return f"{value:.1f}" if value < 10 else f"{value:.0f}"
