"""Tests for armd.clock.

The test machine has 2 shared, noisy cores with 30-60 ms pauses, so these
tests assert accounting invariants and medians with wide margins, never a
tail or a maximum latency.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import math
import os
import statistics
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

import pytest

from armd.clock import PeriodicClock, SleepClock, Tick, TimerfdClock, make_clock

KINDS = ["timerfd", "sleep", "timerfd+spin"]  # +spin: wakes 0.5 ms early, busy-waits the rest
RATE_HZ = 500.0
PERIOD = 1.0 / RATE_HZ
T = TypeVar("T")


def _run(factory: Callable[[], Awaitable[T]], timeout: float = 20.0) -> T:
    """Run a coroutine in a fresh loop, failing instead of hanging."""

    async def guarded() -> T:
        return await asyncio.wait_for(factory(), timeout)

    return asyncio.run(guarded())


def _new(kind: str) -> TimerfdClock | SleepClock:
    """Create a 500 Hz clock of ``kind`` with its concrete type (for totals)."""
    kind, _, spin = kind.partition("+")
    clock = make_clock(RATE_HZ, kind, spin=0.5e-3 if spin else 0.0)
    assert isinstance(clock, TimerfdClock | SleepClock)
    return clock


def _check_accounting(clock: TimerfdClock | SleepClock, ticks: list[Tick]) -> None:
    """Invariants that must hold for any run, however noisy the host."""
    t0 = clock.t0
    assert t0 is not None
    indices = [t.index for t in ticks]
    assert all(b > a for a, b in itertools.pairwise(indices))
    for prev, cur in itertools.pairwise(ticks):
        assert cur.index == prev.index + cur.missed + 1
    # The first tick's missed counts from index 0 (the start of the grid).
    assert sum(1 + t.missed for t in ticks) == ticks[-1].index
    assert sum(1 + t.missed for t in ticks[1:]) + 1 == indices[-1] - indices[0] + 1
    for t in ticks:
        assert t.time == pytest.approx(t0 + t.index * clock.period, abs=1e-9)
        # The latest passed grid point is reported, so lateness < period.
        assert 0.0 <= t.lateness < clock.period + 1e-9
        assert t.missed >= 0
    assert clock.ticks == len(ticks)
    assert clock.missed == sum(t.missed for t in ticks)


@pytest.mark.parametrize("kind", KINDS)
def test_run_accounting_and_median_lateness(kind: str) -> None:
    """200 ticks at 500 Hz: accounting closes, median lateness is small."""
    clock = _new(kind)

    async def body() -> list[Tick]:
        clock.start(time.monotonic())
        return [await clock.wait() for _ in range(200)]

    try:
        ticks = _run(body)
    finally:
        clock.close()
    _check_accounting(clock, ticks)
    assert statistics.median(t.lateness for t in ticks) < 2e-3


async def _stall_run(clock: TimerfdClock | SleepClock) -> tuple[list[Tick], float]:
    """Tick, block the loop for 50 ms once, tick on; return ticks, stall [s]."""
    clock.start()
    ticks = [await clock.wait() for _ in range(10)]
    blocked_from = time.monotonic()
    time.sleep(0.05)  # the point: stall the event loop
    blocked = time.monotonic() - blocked_from
    ticks += [await clock.wait() for _ in range(10)]
    return ticks, blocked


@pytest.mark.parametrize("kind", KINDS)
def test_injected_stall_reports_missed_ticks(kind: str) -> None:
    """A 50 ms stall at 500 Hz shows up as ~24 missed ticks, not a burst."""
    for attempt in range(3):
        clock = _new(kind)
        try:
            ticks, blocked = _run(functools.partial(_stall_run, clock))
        finally:
            clock.close()
        _check_accounting(clock, ticks)
        before, after = ticks[9], ticks[10]
        assert after.index == before.index + after.missed + 1
        assert after.time <= after.wake
        # floor(blocked / period) grid points passed during the stall alone.
        assert after.missed >= math.floor(blocked / PERIOD) - 1
        # A host pause around the stall legitimately adds misses; only judge
        # the [20, 30] window on a run without one (retry otherwise).
        extra = (after.wake - before.wake) - 0.05
        if extra < 0.008 or attempt == 2:
            assert 20 <= after.missed <= 30, (after.missed, blocked, extra)
            return


@pytest.mark.parametrize("kind", KINDS)
def test_late_start_reports_latest_grid_point(kind: str) -> None:
    """A grid origin in the past yields the latest passed point at once."""
    clock = _new(kind)

    async def body() -> list[Tick]:
        clock.start(time.monotonic() - 10.5 * PERIOD)
        return [await clock.wait() for _ in range(3)]

    try:
        ticks = _run(body)
    finally:
        clock.close()
    _check_accounting(clock, ticks)
    assert ticks[0].index >= 10
    assert ticks[0].missed == ticks[0].index - 1


def test_timerfd_spurious_wakeup_keeps_waiting() -> None:
    """A waiter woken without an expiration must not return an early tick."""
    clock = TimerfdClock(0.02)

    async def body() -> tuple[Tick, Tick]:
        clock.start()
        first = await clock.wait()
        loop = asyncio.get_running_loop()
        # Fake a spurious wake: resolve the pending waiter, then call the
        # reader callback on an fd that has nothing to read (EAGAIN).
        loop.call_later(0.002, lambda: clock._wake(None))
        loop.call_later(0.004, clock._on_readable)
        return first, await clock.wait()

    try:
        first, second = _run(body)
    finally:
        clock.close()
    _check_accounting(clock, [first, second])
    assert second.wake >= first.time + clock.period


def test_make_clock_kinds_and_period() -> None:
    """make_clock builds the named kind with period = 1 / rate."""
    fd_clock = make_clock(250.0)
    sleep_clock = make_clock(250.0, "sleep")
    try:
        assert isinstance(fd_clock, TimerfdClock)
        assert isinstance(sleep_clock, SleepClock)
        assert isinstance(fd_clock, PeriodicClock)
        assert fd_clock.period == pytest.approx(0.004, abs=1e-12)
    finally:
        fd_clock.close()
        sleep_clock.close()


@pytest.mark.parametrize("rate", [0.0, -1.0, math.nan, math.inf, -math.inf])
def test_make_clock_rejects_bad_rate(rate: float) -> None:
    """Rates must be finite and positive."""
    with pytest.raises(ValueError, match="rate_hz must be finite and > 0"):
        make_clock(rate)


def test_make_clock_rejects_unknown_kind() -> None:
    """The error names the bad kind and the valid ones."""
    with pytest.raises(ValueError, match=r"'bogus'.*'timerfd', 'sleep'"):
        make_clock(100.0, "bogus")


def test_make_clock_rejects_sub_nanosecond_period() -> None:
    """A period that rounds to 0 ns cannot be put on the grid."""
    with pytest.raises(ValueError, match="period must be >= 1 ns"):
        make_clock(1e10)


@pytest.mark.parametrize("kind", KINDS)
def test_close_is_idempotent_and_wait_after_close_raises(kind: str) -> None:
    """close() twice is fine; wait() and start() afterwards raise."""
    clock = _new(kind)

    async def body() -> None:
        clock.start()
        await clock.wait()
        clock.close()
        clock.close()
        with pytest.raises(RuntimeError, match="closed"):
            await clock.wait()

    _run(body)
    clock.close()
    with pytest.raises(RuntimeError, match="closed"):
        clock.start()


def test_timerfd_close_releases_fd_and_fails_pending_wait() -> None:
    """close() during wait() wakes it with RuntimeError and closes the fd."""
    clock = TimerfdClock(1.0)

    async def body() -> None:
        clock.start()
        fd = clock._fd
        assert fd is not None
        asyncio.get_running_loop().call_later(0.01, clock.close)
        with pytest.raises(RuntimeError, match="closed"):
            await clock.wait()
        with pytest.raises(OSError):
            os.fstat(fd)

    _run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_wait_before_start_and_concurrent_wait_raise(kind: str) -> None:
    """wait() needs start() first and allows one waiter at a time."""
    clock = _new(kind)

    async def body() -> None:
        with pytest.raises(RuntimeError, match="start"):
            await clock.wait()
        clock.start()
        first = asyncio.ensure_future(clock.wait())
        await asyncio.sleep(0)
        with pytest.raises(RuntimeError, match="already in progress"):
            await clock.wait()
        await first

    try:
        _run(body)
    finally:
        clock.close()


def test_spin_is_bounded_by_half_a_period() -> None:
    with pytest.raises(ValueError, match=r"spin must be in \[0, period/2\]"):
        make_clock(RATE_HZ, "timerfd", spin=0.6 * PERIOD)
