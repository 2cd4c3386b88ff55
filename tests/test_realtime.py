"""Real-time options: parsed, reported, applied to the loop thread only, GC between ticks."""

from __future__ import annotations

import errno
import gc
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from armd import realtime
from armd.cli import daemon_options
from armd.errors import ConfigError
from armd.loop.stats import LoopStats
from armd.realtime import (
    Applied,
    GcBetweenTicks,
    RealtimeOptions,
    after_each_tick,
    apply,
    describe,
    thread_policies,
)
from tests.conftest import REPO, start_daemon

FIFO = os.SCHED_FIFO


def is_fifo(policy: int) -> bool:
    return policy & ~os.SCHED_RESET_ON_FORK == FIFO


def fifo_permitted() -> str | None:
    """None if this process may use SCHED_FIFO, else the reason it may not."""
    result: list[str | None] = []

    def probe() -> None:  # in a thread of its own: the test's threads stay as they are
        try:
            realtime.set_fifo(1)
            result.append(None)
        except OSError as exc:
            result.append(f"SCHED_FIFO not permitted here ({errno.errorcode[exc.errno or 0]}: "
                          "needs CAP_SYS_NICE or RLIMIT_RTPRIO)")

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return result[0]


@pytest.fixture
def restore_gc() -> Iterator[None]:
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if enabled:
        gc.enable()


# -- options and report -------------------------------------------------------------------


def test_options_are_parsed_and_off_by_default() -> None:
    assert daemon_options([]).realtime == RealtimeOptions()
    assert not RealtimeOptions().enabled
    o = daemon_options(["--sched-fifo", "80", "--mlockall", "--gc-freeze"]).realtime
    assert o == RealtimeOptions(sched_fifo=80, mlockall=True, gc_freeze=True) and o.enabled
    with pytest.raises(SystemExit) as exit_:
        daemon_options(["--sched-fifo", "0"])
    assert exit_.value.code == 2
    with pytest.raises(ConfigError, match=r"outside 1\.\.99"):
        RealtimeOptions(sched_fifo=120)


def test_report_says_what_applied_and_why_not(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "lock_memory", lambda: "current and future pages locked")
    results = apply(RealtimeOptions(sched_fifo=50, mlockall=True))
    assert results == [
        Applied("mlockall", True, "current and future pages locked"),
        Applied("sched_fifo", False, "EPERM (needs CAP_SYS_NICE or LimitRTPRIO= (RLIMIT_RTPRIO))"),
    ]
    line = describe(results)
    assert "\n" not in line
    assert line == ("armd: realtime: mlockall applied: current and future pages locked; "
                    "sched_fifo FAILED: EPERM (needs CAP_SYS_NICE or LimitRTPRIO= "
                    "(RLIMIT_RTPRIO))")
    assert describe(apply(RealtimeOptions())) == "armd: realtime: off"


def test_mlockall_locks_memory() -> None:
    code = ("from armd import realtime\n"
            "r = realtime.apply(realtime.RealtimeOptions(mlockall=True))\n"
            "print(realtime.describe(r)); print(open('/proc/self/status').read())")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    if "mlockall FAILED" in done.stdout:
        pytest.skip(done.stdout.splitlines()[0])
    locked = next(int(line.split()[1]) for line in done.stdout.splitlines()
                  if line.startswith("VmLck:"))
    assert locked > 1000  # KiB: at least the interpreter


# -- the garbage collector ------------------------------------------------------------------


def test_gc_freeze_disables_automatic_collection(restore_gc: None) -> None:
    [result] = apply(RealtimeOptions(gc_freeze=True))
    assert result.ok and "objects frozen" in result.detail
    assert not gc.isenabled()
    assert gc.get_freeze_count() > 1000


def make_cycles(n: int) -> None:
    for _ in range(n):
        a: list[object] = []
        a.append(a)


def test_collections_run_between_ticks_when_time_remains(restore_gc: None) -> None:
    gc.collect()
    gc.disable()
    policy = GcBetweenTicks(period=0.002)
    policy(0.0001, 0.0001)
    assert policy.collections == [0, 0, 0]  # nothing due
    make_cycles(policy.thresholds[0] + 50)
    policy(0.0008, 0.0008)  # 0.4 ms left of 2 ms: too little
    assert policy.collections == [0, 0, 0] and policy.deferred == 1
    policy(0.0001, 0.0002)
    assert sum(policy.collections) == 1
    assert gc.get_count()[0] < policy.thresholds[0]


def test_a_backlog_is_collected_even_without_slack(restore_gc: None) -> None:
    gc.collect()
    gc.disable()
    policy = GcBetweenTicks(period=0.002)
    make_cycles(realtime.GC_BACKLOG * policy.thresholds[0] + 50)
    policy(0.001, 0.0009)
    assert sum(policy.collections) == 1


def test_older_generations_follow_cpythons_thresholds(restore_gc: None) -> None:
    gc.collect()
    gc.disable()
    policy = GcBetweenTicks(period=0.002)
    for _ in range(5000):
        make_cycles(policy.thresholds[0] + 1)
        policy(0.0, 0.0)
        if policy.collections[2]:
            break
    assert policy.collections[1] >= 1 and policy.collections[2] >= 1
    assert policy.collections[0] > policy.collections[1] > policy.collections[2]


def test_the_hook_runs_after_each_recorded_tick() -> None:
    stats = LoopStats(500.0)
    seen: list[tuple[float, float, int]] = []
    after_each_tick(stats, lambda lateness, compute: seen.append((lateness, compute,
                                                                  stats.ticks)))
    stats.record(1e-4, 2e-4, 0)
    stats.record(3e-4, 4e-4, 1)
    assert seen == [(1e-4, 2e-4, 1), (3e-4, 4e-4, 2)]  # after the tick was accounted
    assert stats.missed == 1


# -- SCHED_FIFO --------------------------------------------------------------------------


def test_fifo_applies_to_the_calling_thread_only() -> None:
    reason = fifo_permitted()
    if reason:
        pytest.skip(reason)
    seen: dict[str, int] = {}

    def loop_thread() -> None:
        before = threading.Thread(target=lambda: threading.Event().wait(0.3))
        before.start()
        realtime.set_fifo(3)
        seen["self"] = os.sched_getscheduler(0)
        seen["earlier"] = os.sched_getscheduler(before.native_id or 0)
        later = threading.Thread(
            target=lambda: seen.__setitem__("later", os.sched_getscheduler(0)))
        later.start()
        later.join()
        before.join()

    thread = threading.Thread(target=loop_thread)
    thread.start()
    thread.join()
    assert is_fifo(seen["self"])
    assert not is_fifo(seen["earlier"])  # created before: unchanged
    assert not is_fifo(seen["later"])  # created after: SCHED_RESET_ON_FORK
    assert not is_fifo(os.sched_getscheduler(0))  # the test's own thread


def children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def test_daemon_loop_thread_is_fifo_and_zenoh_threads_are_not() -> None:
    daemon = start_daemon("--backend", "mock", "--sched-fifo", "5", "--gc-freeze")
    pid = daemon.process.pid
    try:
        policies = thread_policies(pid)
        names = {tid: Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
                 for tid in policies}
        workers = {child: thread_policies(child) for child in children(pid)}
    finally:
        code, err = daemon.stop()
    assert code == 0, err
    report = next(line for line in err.splitlines() if line.startswith("armd: realtime:"))
    assert "gc_freeze applied" in report
    if "sched_fifo FAILED" in report:
        pytest.skip(report)
    assert f"sched_fifo applied: priority 5 on thread {pid}" in report  # the asyncio thread
    assert is_fifo(policies[pid])
    others = {names[tid]: p for tid, p in policies.items() if tid != pid}
    assert len(others) >= 2  # zenoh's runtime threads at least
    assert not any(is_fifo(p) for p in others.values()), others
    assert workers, "no kinematics worker process found"
    assert not any(is_fifo(p) for w in workers.values() for p in w.values()), workers


def test_bench_loop_runs_the_realtime_variants_side_by_side() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "armd.cli", "bench", "loop", "--duration", "0.3", "--rates", "500",
         "--spin-us", "0", "--no-publish", "--realtime", "3"],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rows = [line.split() for line in done.stdout.splitlines()]
    runs = [r[1] for r in rows if len(r) > 10 and r[0] in ("armd", "naive") and r[2].isdigit()]
    fifo = [] if "not permitted" in done.stderr else ["timerfd+fifo", "timerfd+fifo+gc"]
    assert runs == ["timerfd", "timerfd+gc", *fifo, "sleep"]
    assert "between ticks" in done.stdout  # the +gc runs say what their collector did
    assert not is_fifo(os.sched_getscheduler(0))
