"""Periodic wake-ups for the control loop.

Why a timerfd: the control loop runs on a fixed time grid and every
microsecond of wake-up latency is taken from its compute budget.
``asyncio.sleep`` turns the remaining time into an ``epoll_wait`` timeout that
is rounded *up* to whole milliseconds, so on this VM it wakes ~700 us late
(median) at 500 Hz.  A Linux timerfd armed on CLOCK_MONOTONIC with an
absolute first expiry and a fixed interval makes the kernel's hrtimer do the
timing; its fd becomes readable at the grid point and we watch it with
``loop.add_reader`` so the loop itself stays the only thing that blocks.
That wakes ~110-150 us late (median) on the same VM.  ``SleepClock`` keeps
the naive ``asyncio.sleep`` version as a benchmark baseline.  Measured here,
2000 ticks at 500 Hz in one process: median lateness 100-137 us (timerfd)
vs 662-682 us (sleep); p99 290-480 us vs ~1.2 ms.

Python 3.11 has no ``os.timerfd_create`` (added in 3.13), so the two syscalls
are called through ctypes on libc, with errno checked.

Accounting (both clocks): ticks lie on the fixed grid ``t0 + k * period``
(kept in integer nanoseconds, the unit of CLOCK_MONOTONIC, so the kernel's
grid and ours are the same numbers).  ``wait()`` returns the *latest* grid
point that has passed when it resumes, never a burst of catch-up ticks;
skipped points are reported in ``Tick.missed``.  Hence every returned tick
has ``0 <= lateness < period``, and long delays show up as misses.
"""

from __future__ import annotations

import asyncio
import ctypes
import functools
import math
import os
import sys
import time
from typing import NamedTuple, Protocol, runtime_checkable

__all__ = ["PeriodicClock", "SleepClock", "Tick", "TimerfdClock", "make_clock"]

_NS_PER_S = 1_000_000_000
# Keeps absolute expiry times (t0 + period, in ns) inside a signed 64-bit
# timespec; ~146 years, far beyond any control-loop use.
_MAX_NS = 2**62
_TFD_TIMER_ABSTIME = 1
_COUNT_BYTES = 8  # a timerfd read yields one native-endian uint64


class Tick(NamedTuple):
    """One wake-up of a periodic clock."""

    index: int  # type: ignore[assignment]  # shadows tuple.index, by design
    """Grid index k: this tick's grid time is ``t0 + k * period``."""
    time: float
    """Grid time of this tick [s, ``time.monotonic()`` clock]."""
    wake: float
    """``time.monotonic()`` when the waiter resumed [s]."""
    missed: int
    """Grid ticks skipped since the previous returned tick (0 normally)."""

    @property
    def lateness(self) -> float:
        """Wake-up latency past the grid point, ``wake - time`` [s]."""
        return self.wake - self.time


@runtime_checkable
class PeriodicClock(Protocol):
    """A source of wake-ups on the grid ``t0 + k * period``."""

    period: float
    """Grid spacing [s] (rounded to whole nanoseconds)."""

    def start(self, t0: float | None = None) -> None:
        """Set the grid origin ``t0`` [s, monotonic]; default now.

        The first tick is at ``t0 + period`` (index 1).
        """
        ...

    async def wait(self) -> Tick:
        """Wait for the next grid tick (the latest passed one if late)."""
        ...

    def close(self) -> None:
        """Release resources; idempotent."""
        ...


def _to_ns(seconds: float, what: str) -> int:
    """Convert ``seconds`` [s] to integer ns, rejecting non-finite/huge values."""
    if not math.isfinite(seconds):
        raise ValueError(f"{what} must be finite, got {seconds!r}")
    ns = round(seconds * _NS_PER_S)
    if abs(ns) >= _MAX_NS:
        raise ValueError(f"{what} {seconds!r} s is out of range")
    return ns


def _ns_to_s(ns: int) -> float:
    """Convert ns to seconds exactly as ``time.monotonic()`` does (ns / 1e9)."""
    return ns / 1e9


class _GridClock:
    """Grid and missed-tick accounting shared by both clocks.

    Attributes:
        period: Grid spacing [s], rounded to whole ns so that the float and
            the kernel's integer grid agree.
        ticks: Total ticks returned by ``wait()``.
        missed: Total grid points skipped over all returned ticks.
    """

    def __init__(self, period: float) -> None:
        """Create a stopped clock; call ``start()`` before ``wait()``.

        Args:
            period: Grid spacing [s]; finite, >= 1 ns.

        Raises:
            ValueError: If the period is not finite or rounds to < 1 ns.
        """
        self._period_ns = _to_ns(period, "period")
        if self._period_ns < 1:
            raise ValueError(f"period must be >= 1 ns, got {period!r} s")
        self.period: float = _ns_to_s(self._period_ns)
        self.ticks = 0
        self.missed = 0
        self._t0_ns: int | None = None
        self._last_index = 0
        self._closed = False
        self._busy = False

    @property
    def t0(self) -> float | None:
        """Grid origin [s, monotonic], or None before ``start()``."""
        return None if self._t0_ns is None else _ns_to_s(self._t0_ns)

    def _origin_ns(self, t0: float | None) -> int:
        """Validate a requested grid origin and return it in ns."""
        if self._closed:
            raise RuntimeError("clock is closed")
        t0_ns = time.monotonic_ns() if t0 is None else _to_ns(t0, "t0")
        if t0_ns + self._period_ns <= 0:
            # A timerfd cannot be armed at or before monotonic time 0.
            raise ValueError(f"t0 + period must be > 0, got t0={t0!r} s")
        return t0_ns

    def _reset_grid(self, t0_ns: int) -> None:
        """Adopt a new grid; the previous tick is taken as index 0."""
        self._t0_ns = t0_ns
        self._last_index = 0

    def _check_open(self) -> int:
        """Return the grid origin [ns]; raise if closed or not started."""
        if self._closed:
            raise RuntimeError("clock is closed")
        if self._t0_ns is None:
            raise RuntimeError("clock not started; call start() first")
        return self._t0_ns

    def _begin_wait(self) -> None:
        """Guard against waits on a closed clock or concurrent waits."""
        self._check_open()
        if self._busy:
            raise RuntimeError("wait() is already in progress on this clock")
        self._busy = True

    def _grid_ns(self, index: int) -> int:
        """Grid time of ``index`` [ns]."""
        return self._check_open() + index * self._period_ns

    def _take_tick(self, now_ns: int) -> Tick | None:
        """Return the latest grid point passed by ``now_ns``, if it is new.

        Using one clock reading for both the index and ``wake`` makes
        ``0 <= lateness < period`` hold exactly.
        """
        index = (now_ns - self._check_open()) // self._period_ns
        if index <= self._last_index:
            return None
        missed = index - self._last_index - 1
        self._last_index = index
        self.ticks += 1
        self.missed += missed
        return Tick(index, _ns_to_s(self._grid_ns(index)), _ns_to_s(now_ns), missed)


# --- timerfd through ctypes (Python 3.11 has no os.timerfd_*) ---------------


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


@functools.cache
def _libc() -> ctypes.CDLL:
    """Load libc once, with errno capture and typed timerfd prototypes."""
    libc = ctypes.CDLL(None, use_errno=True)
    try:
        create, settime = libc.timerfd_create, libc.timerfd_settime
    except AttributeError:
        raise OSError("timerfd is unavailable (Linux only); use kind='sleep'") from None
    create.argtypes = [ctypes.c_int, ctypes.c_int]
    create.restype = ctypes.c_int
    spec_p = ctypes.POINTER(_Itimerspec)
    settime.argtypes = [ctypes.c_int, ctypes.c_int, spec_p, spec_p]
    settime.restype = ctypes.c_int
    return libc


def _raise_errno(call: str) -> None:
    """Raise OSError for the errno left by the last ctypes libc call."""
    err = ctypes.get_errno()
    raise OSError(err, f"{call} failed: {os.strerror(err)}")


def _timerfd_create() -> int:
    """Create a non-blocking, close-on-exec CLOCK_MONOTONIC timerfd."""
    flags = os.O_NONBLOCK | os.O_CLOEXEC  # == TFD_NONBLOCK | TFD_CLOEXEC
    fd: int = _libc().timerfd_create(time.CLOCK_MONOTONIC, flags)
    if fd < 0:
        _raise_errno("timerfd_create(CLOCK_MONOTONIC)")
    return fd


def _timespec(ns: int) -> _Timespec:
    """Build a timespec from integer ns (>= 0)."""
    sec, nsec = divmod(ns, _NS_PER_S)
    return _Timespec(sec, nsec)


def _timerfd_arm(fd: int, first_ns: int, period_ns: int) -> None:
    """Arm ``fd``: first expiry at absolute ``first_ns``, then every ``period_ns``."""
    spec = _Itimerspec(_timespec(period_ns), _timespec(first_ns))
    if _libc().timerfd_settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
        _raise_errno("timerfd_settime(TFD_TIMER_ABSTIME)")


def _timerfd_read(fd: int) -> int:
    """Return expirations since the last read, 0 if none (EAGAIN)."""
    try:
        data = os.read(fd, _COUNT_BYTES)
    except BlockingIOError:
        return 0
    if len(data) != _COUNT_BYTES:
        raise OSError(f"timerfd read returned {len(data)} bytes, expected 8")
    return int.from_bytes(data, sys.byteorder)


class TimerfdClock(_GridClock):
    """Periodic clock driven by a kernel timerfd watched with ``add_reader``.

    The reader stays registered from the first ``wait()`` until ``close()``,
    saving two epoll_ctl calls per tick; it drains the fd on every wake so a
    level-triggered selector never spins.  A clock binds to the event loop of
    its first ``wait()``; it may move to a new loop once the old one closed.
    """

    def __init__(self, period: float, spin: float = 0.0) -> None:
        """Create a stopped clock (no fd yet).

        Args:
            period: Grid spacing [s]; finite, >= 1 ns.
            spin: Wake this long before each grid point and busy-wait the rest
                [s], in [0, period / 2].  Trades CPU (spin / period of a core)
                for wake-ups on the grid point itself, with the CPU warm.
        """
        super().__init__(period)
        if not (math.isfinite(spin) and 0.0 <= spin <= period / 2):
            raise ValueError(f"spin must be in [0, period/2] = [0, {period / 2:g}] s, got {spin!r}")
        self._spin_ns = _to_ns(spin, "spin")
        self._fd: int | None = None
        self._expired = 0  # kernel expiration count since arming == grid index
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future[None] | None = None

    def start(self, t0: float | None = None) -> None:
        """Arm the timer on the grid ``t0 + k * period``, first tick at k=1.

        Calling it again re-arms on a new grid (totals are kept).

        Args:
            t0: Grid origin [s, ``time.monotonic()``]; default now.

        Raises:
            RuntimeError: If the clock is closed.
            OSError: If the timerfd cannot be created or armed.
        """
        t0_ns = self._origin_ns(t0)
        if self._fd is None:
            self._fd = _timerfd_create()
        _timerfd_arm(self._fd, t0_ns + self._period_ns - self._spin_ns, self._period_ns)
        self._expired = 0  # timerfd_settime resets the kernel count too
        self._reset_grid(t0_ns)

    async def wait(self) -> Tick:
        """Wait until the next grid tick; return at once if one has passed.

        Returns:
            The latest grid point passed at wake-up, with skipped points in
            ``missed``.

        Raises:
            RuntimeError: If not started, closed (also while waiting), or
                another ``wait()`` is in progress.
        """
        self._begin_wait()
        try:
            loop = self._bind_loop()
            self._expired += _timerfd_read(self._require_fd())  # late caller
            while True:
                tick = self._take_tick(time.monotonic_ns())
                if tick is not None:
                    return tick
                await self._next_event(loop)
        finally:
            self._busy = False

    def close(self) -> None:
        """Remove the reader, close the fd and fail a pending ``wait()``."""
        if self._closed:
            return
        self._closed = True
        fd, self._fd = self._fd, None
        if fd is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(fd)
            os.close(fd)
        self._loop = None
        self._wake(RuntimeError("clock closed while waiting"))

    def _require_fd(self) -> int:
        """Return the open fd, or raise if the clock was closed."""
        if self._fd is None:
            raise RuntimeError("clock is closed")
        return self._fd

    def _bind_loop(self) -> asyncio.AbstractEventLoop:
        """Register the fd reader with the running loop on first use."""
        loop = asyncio.get_running_loop()
        if loop is self._loop:
            return loop
        if self._loop is not None and not self._loop.is_closed():
            raise RuntimeError("clock is bound to another event loop")
        loop.add_reader(self._require_fd(), self._on_readable)
        self._loop = loop
        return loop

    async def _next_event(self, loop: asyncio.AbstractEventLoop) -> None:
        """Block until the reader sees an expiration (or a spurious wake)."""
        self._require_fd()
        if self._spin_ns and self._expired > self._last_index:
            # Woken ``spin`` early on purpose: busy-wait to the grid point.
            grid_ns = self._grid_ns(self._last_index + 1)
            while time.monotonic_ns() < grid_ns:
                pass
            return
        if self._expired > self._last_index:
            # The kernel counted a grid point that our monotonic reading has
            # not reached. Both are CLOCK_MONOTONIC, so this gap is at most
            # nanoseconds: re-check after one loop pass instead of sleeping
            # through a whole period (which would report a false miss).
            await asyncio.sleep(0)
            return
        self._waiter = loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    def _on_readable(self) -> None:
        """Reader callback: drain the count and wake the waiter, if any."""
        if self._fd is None:
            return
        try:
            count = _timerfd_read(self._fd)
        except OSError as exc:
            self._wake(exc)
            return
        if count:  # 0 means a spurious wake-up (EAGAIN): keep waiting
            self._expired += count
            self._wake(None)

    def _wake(self, exc: BaseException | None) -> None:
        """Resolve the pending waiter with success or ``exc``."""
        waiter = self._waiter
        if waiter is None or waiter.done():
            return
        if exc is None:
            waiter.set_result(None)
        else:
            waiter.set_exception(exc)


class SleepClock(_GridClock):
    """Naive baseline: ``asyncio.sleep`` until the next grid time.

    Same grid and missed accounting as ``TimerfdClock``; exists so the two
    can be benchmarked against each other.  ``close()`` during a ``wait()``
    makes that wait raise RuntimeError when its sleep ends (<= one period).
    """

    def start(self, t0: float | None = None) -> None:
        """Set the grid ``t0 + k * period``; first tick at k=1.

        Args:
            t0: Grid origin [s, ``time.monotonic()``]; default now.

        Raises:
            RuntimeError: If the clock is closed.
        """
        self._reset_grid(self._origin_ns(t0))

    async def wait(self) -> Tick:
        """Sleep until the next grid tick; return at once if one has passed.

        Returns:
            The latest grid point passed at wake-up, with skipped points in
            ``missed``.

        Raises:
            RuntimeError: If not started, closed, or another ``wait()`` is in
                progress.
        """
        self._begin_wait()
        try:
            while True:
                now_ns = time.monotonic_ns()
                tick = self._take_tick(now_ns)
                if tick is not None:
                    return tick
                target_ns = self._grid_ns(self._last_index + 1)
                await asyncio.sleep((target_ns - now_ns) / 1e9)
                self._check_open()
        finally:
            self._busy = False

    def close(self) -> None:
        """Mark the clock closed (it holds no OS resources); idempotent."""
        self._closed = True


def make_clock(rate_hz: float, kind: str = "timerfd", spin: float = 0.0) -> PeriodicClock:
    """Create a stopped periodic clock; call ``start()`` then ``wait()``.

    Args:
        rate_hz: Tick rate [Hz]; finite and > 0. Period is ``1 / rate_hz``.
        kind: ``"timerfd"`` (precise, Linux) or ``"sleep"`` (baseline).
        spin: timerfd only: busy-wait the last ``spin`` seconds before each tick.

    Returns:
        A ``TimerfdClock`` or ``SleepClock``.

    Raises:
        ValueError: For an unknown kind or a bad rate.
    """
    kinds = ("timerfd", "sleep")
    if kind not in kinds:
        valid = ", ".join(repr(k) for k in kinds)
        raise ValueError(f"unknown clock kind {kind!r}; valid kinds: {valid}")
    if not math.isfinite(rate_hz) or rate_hz <= 0:
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    if kind == "sleep":
        return SleepClock(1.0 / rate_hz)
    return TimerfdClock(1.0 / rate_hz, spin=spin)
