"""Real-time options of the daemon: SCHED_FIFO, mlockall, a frozen GC.

All are off by default.  :func:`apply` applies what was asked, never raises,
and returns one :class:`Applied` per option, which :func:`describe` turns into
the single start-up log line ("what was applied, what failed and why").

- ``--sched-fifo PRIO`` gives the calling thread, the asyncio thread that
  runs the control loop, the SCHED_FIFO policy.  Linux applies
  ``sched_setscheduler(0, ...)`` to the calling thread only, and a thread
  inherits its policy when it is created, so applying it once zenoh's session
  and the kinematics worker are up keeps their threads (and the worker
  process) at SCHED_OTHER.  ``SCHED_RESET_ON_FORK`` makes threads and
  processes created later (tokio's blocking pool, asyncio's executor, a
  restarted kinematics worker) start at SCHED_OTHER too.
- ``--mlockall``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the
  daemon is paged out and faulted back in mid-tick.
- ``--gc-freeze``: one full collection, then ``gc.freeze()`` (the start-up
  objects, ~all of the heap, leave the collector's view) and automatic
  collection off; :class:`GcBetweenTicks` runs the collections CPython would
  have run, right after a tick that leaves time before the next one.

Permissions: SCHED_FIFO needs CAP_SYS_NICE or ``RLIMIT_RTPRIO >= PRIO``
(systemd ``LimitRTPRIO=``); mlockall needs CAP_IPC_LOCK or an
``RLIMIT_MEMLOCK`` above the daemon's size (``LimitMEMLOCK=infinity``).
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from armd.errors import ConfigError
from armd.loop.stats import LoopStats

#: ``mlockall`` flags (linux/mman.h).
MCL_CURRENT, MCL_FUTURE = 1, 2
#: Highest SCHED_FIFO priority Linux accepts.
MAX_PRIORITY = 99
#: A collection runs only when at least this fraction of the period is left after the tick.
GC_MIN_SLACK = 0.25
#: Young objects beyond this many thresholds are collected even without slack.
GC_BACKLOG = 10


@dataclass(frozen=True)
class RealtimeOptions:
    """What ``--sched-fifo``, ``--mlockall`` and ``--gc-freeze`` ask for.

    Attributes:
        sched_fifo: SCHED_FIFO priority of the control-loop thread, 1..99, or None.
        mlockall: lock current and future memory.
        gc_freeze: freeze the start-up heap; collect only between ticks.
    """

    sched_fifo: int | None = None
    mlockall: bool = False
    gc_freeze: bool = False

    def __post_init__(self) -> None:
        prio = self.sched_fifo
        if prio is not None and not 1 <= prio <= MAX_PRIORITY:
            raise ConfigError(f"--sched-fifo {prio} is outside 1..{MAX_PRIORITY}")

    @property
    def enabled(self) -> bool:
        """Whether any option is on."""
        return self.sched_fifo is not None or self.mlockall or self.gc_freeze


class Applied(NamedTuple):
    """The outcome of one option.

    Attributes:
        name: the option (``sched_fifo``, ``mlockall``, ``gc_freeze``).
        ok: whether it took effect.
        detail: what was done, or why it failed.
    """

    name: str
    ok: bool
    detail: str


def apply(options: RealtimeOptions) -> list[Applied]:
    """Apply ``options`` to this process and the calling thread; never raises.

    Call on the control loop's thread, after zenoh and the kinematics worker
    have started (their threads then keep the normal policy).
    """
    done = []
    if options.mlockall:
        done.append(_attempt("mlockall", lock_memory))
    if options.sched_fifo is not None:
        prio = options.sched_fifo
        done.append(_attempt("sched_fifo", lambda: set_fifo(prio)))
    if options.gc_freeze:
        done.append(_attempt("gc_freeze", freeze_gc))
    return done


def _attempt(name: str, action: Callable[[], str]) -> Applied:
    try:
        return Applied(name, True, action())
    except OSError as exc:
        return Applied(name, False, _why(name, exc))


def _why(name: str, exc: OSError) -> str:
    code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    hint = {
        ("sched_fifo", errno.EPERM): "needs CAP_SYS_NICE or LimitRTPRIO= (RLIMIT_RTPRIO)",
        ("mlockall", errno.EPERM): "needs CAP_IPC_LOCK or LimitMEMLOCK= (RLIMIT_MEMLOCK)",
        ("mlockall", errno.ENOMEM): "RLIMIT_MEMLOCK too small: LimitMEMLOCK=infinity",
    }.get((name, exc.errno or 0), exc.strerror or "")
    return f"{code} ({hint})" if hint else code


def describe(results: list[Applied]) -> str:
    """One log line: each option applied or failed (and why)."""
    if not results:
        return "armd: realtime: off"
    parts = [f"{r.name} {'applied' if r.ok else 'FAILED'}: {r.detail}" for r in results]
    return "armd: realtime: " + "; ".join(parts)


def set_fifo(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread only (reset in its children).

    Raises:
        OSError: EPERM without CAP_SYS_NICE or enough RLIMIT_RTPRIO.
    """
    policy = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    os.sched_setscheduler(0, policy, os.sched_param(priority))
    return f"priority {priority} on thread {threading.get_native_id()}"


def normal_scheduling() -> None:
    """SCHED_OTHER for the calling thread again (benchmarks and tests in one process)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def lock_memory() -> str:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``.

    Raises:
        OSError: EPERM or ENOMEM (RLIMIT_MEMLOCK).
    """
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))
    return f"current and future pages locked ({_locked_kib()} KiB)"


def _locked_kib() -> int:
    """VmLck of this process [KiB] (0 if unknown)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def freeze_gc() -> str:
    """One full collection, ``gc.freeze()``, automatic collection off."""
    gc.collect()
    gc.freeze()
    gc.disable()
    return f"{gc.get_freeze_count()} objects frozen, automatic collection off"


def unfreeze_gc() -> None:
    """Undo :func:`freeze_gc` (for benchmarks and tests in one process)."""
    gc.unfreeze()
    gc.enable()


def thread_policies(pid: int | str = "self") -> dict[int, int]:
    """Scheduling policy of each thread of a process, by thread id (Linux).

    The ``SCHED_RESET_ON_FORK`` flag is kept in the value, as the kernel reports it.
    """
    policies = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            policies[int(tid)] = os.sched_getscheduler(int(tid))
        except OSError:  # the thread ended meanwhile
            continue
    return policies


class GcBetweenTicks:
    """The collections CPython would run, moved to the time between ticks.

    After each tick, if a generation's count is over its threshold (the
    thresholds in effect when this was made), collect the oldest such
    generation, provided at least :data:`GC_MIN_SLACK` of the period is left
    before the next tick (or the young backlog is over :data:`GC_BACKLOG`
    thresholds: memory stays bounded on a loop with no slack).

    Args:
        period: loop period [s].
        spin: the clock's busy-wait before each tick [s] (time not free for a collection).
    """

    def __init__(self, period: float, spin: float = 0.0) -> None:
        self.period = period
        self.spin = spin
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.deferred = 0

    def __call__(self, lateness: float, compute: float) -> None:
        """Run after a tick that woke ``lateness`` late and computed ``compute`` [s]."""
        counts = gc.get_count()
        due = [g for g in range(3) if self.thresholds[g] and counts[g] > self.thresholds[g]]
        if not due:
            return
        slack = self.period - lateness - compute - self.spin
        backlog = counts[0] > GC_BACKLOG * self.thresholds[0]
        if slack < GC_MIN_SLACK * self.period and not backlog:
            self.deferred += 1
            return
        generation = due[-1]
        gc.collect(generation)
        self.collections[generation] += 1


def after_each_tick(stats: LoopStats, hook: Callable[[float, float], None]) -> None:
    """Call ``hook(lateness, compute)`` [s] right after each tick of the loop owning ``stats``.

    The loop accounts every tick through ``stats.record`` once the tick is
    done (and its compute time taken), so a hook there runs between ticks and
    is never counted as the tick's compute.  For loops that have only their
    stats (the loop benchmark's); :class:`~armd.loop.ControlLoop` has its own
    ``after_tick`` hook.
    """
    record = stats.record

    def record_then_hook(lateness: float, compute: float, missed: int) -> None:
        record(lateness, compute, missed)
        hook(lateness, compute)

    stats.record = record_then_hook  # type: ignore[method-assign]
