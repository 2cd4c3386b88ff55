"""Per-tick timing kept in preallocated ring buffers.

Percentiles are recomputed a few times per second, not every tick, so
reporting them costs the tick nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Distribution(NamedTuple):
    """Summary of a timing window [µs]."""

    p50: float
    p99: float
    max: float


class LoopReport(NamedTuple):
    """Loop timing as published in state.

    Attributes:
        rate: loop rate [Hz].
        ticks: ticks run since start.
        missed: grid ticks skipped because the loop woke too late.
        overruns: ticks whose compute time exceeded the period.
        lateness_us: wake-up lateness over the recent window [µs].
        compute_us: compute time per tick over the recent window [µs].
    """

    rate: float
    ticks: int
    missed: int
    overruns: int
    lateness_us: Distribution
    compute_us: Distribution


_EMPTY = Distribution(0.0, 0.0, 0.0)


class LoopStats:
    """Counts ticks and keeps recent lateness and compute times.

    Args:
        rate: loop rate [Hz].
        window: ticks kept for percentiles.
        refresh: ticks between percentile updates.
    """

    def __init__(self, rate: float, window: int = 2000, refresh: int = 100) -> None:
        self.rate = rate
        self.period = 1.0 / rate
        self._lateness = np.zeros(window)
        self._compute = np.zeros(window)
        self._refresh = refresh
        self.ticks = 0
        self.missed = 0
        self.overruns = 0
        self._report = LoopReport(rate, 0, 0, 0, _EMPTY, _EMPTY)

    def record(self, lateness: float, compute: float, missed: int) -> None:
        """Account one tick: ``lateness``, ``compute`` [s] and ``missed`` ticks before it."""
        slot = self.ticks % len(self._lateness)
        self._lateness[slot] = lateness
        self._compute[slot] = compute
        self.ticks += 1
        self.missed += missed
        if compute > self.period:
            self.overruns += 1
        if self.ticks % self._refresh == 0 or self.ticks == 1:
            self._report = self._summarise()

    @property
    def report(self) -> LoopReport:
        """The latest summary (refreshed every ``refresh`` ticks)."""
        r = self._report
        return LoopReport(r.rate, self.ticks, self.missed, self.overruns, r.lateness_us,
                          r.compute_us)

    def _summarise(self) -> LoopReport:
        n = min(self.ticks, len(self._lateness))
        return LoopReport(
            self.rate, self.ticks, self.missed, self.overruns,
            _distribution(self._lateness[:n]), _distribution(self._compute[:n]),
        )


def _distribution(seconds: np.ndarray) -> Distribution:
    """Nearest-rank percentiles: one partial sort, cheap enough to run between ticks."""
    n = len(seconds)
    ranks = sorted({(n - 1) // 2, (99 * (n - 1)) // 100, n - 1})
    ordered = np.partition(seconds, ranks)
    p50, p99, top = (float(ordered[k]) * 1e6 for k in ((n - 1) // 2, (99 * (n - 1)) // 100, n - 1))
    return Distribution(round(p50, 1), round(p99, 1), round(top, 1))
