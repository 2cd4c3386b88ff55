"""The kinematics scheduler's fairness, by the order slices run in (no timing)."""

from __future__ import annotations

import threading
import time

import pytest

from armd.api.scheduler import MAX_QUERIES, KinematicsScheduler
from armd.errors import RequestError


class FakeJob:
    """A job of ``slices`` slices; each slice notes its client in the shared log."""

    is_goal = False

    def __init__(self, client: str, slices: int, log: list[str], lock: threading.Lock,
                 slice_s: float = 0.005) -> None:
        self.client, self.received = client, time.monotonic()
        self.left, self.log, self.lock, self.slice_s = slices, log, lock, slice_s
        self.dropped = ""
        self.finished = threading.Event()

    def step(self) -> bool:
        time.sleep(self.slice_s)
        with self.lock:
            self.log.append(self.client)
        self.left -= 1
        if self.left == 0:
            self.finished.set()
        return self.left == 0

    def drop(self, why: str) -> None:
        self.dropped = why
        self.finished.set()


def test_a_newcomer_waits_at_most_one_slice_of_a_hog() -> None:
    log: list[str] = []
    lock = threading.Lock()
    scheduler = KinematicsScheduler()
    try:
        hogs = [FakeJob("hog", 40, log, lock) for _ in range(MAX_QUERIES)]
        for job in hogs:
            scheduler.add(job)
        time.sleep(0.05)  # the hog is being served
        for _ in range(5):
            with lock:
                before = len(log)
            honest = FakeJob("honest", 1, log, lock)
            scheduler.add(honest)
            assert honest.finished.wait(5)
            with lock:
                served = log[before:]
            assert served.index("honest") <= 1, served  # at most the slice that was running
    finally:
        scheduler.close()


def test_a_client_over_its_share_is_refused_and_a_forgotten_one_dropped() -> None:
    log: list[str] = []
    lock = threading.Lock()
    scheduler = KinematicsScheduler()
    try:
        jobs = [FakeJob("greedy", 50, log, lock) for _ in range(MAX_QUERIES)]
        for job in jobs:
            scheduler.add(job)
        with pytest.raises(RequestError, match="already has"):
            scheduler.add(FakeJob("greedy", 1, log, lock))
        scheduler.forget("greedy")  # its liveliness token went away
        assert all(job.finished.wait(5) for job in jobs)
        assert all(job.dropped == "the client went away" for job in jobs)
        assert scheduler.counters.forgotten == MAX_QUERIES
    finally:
        scheduler.close()
