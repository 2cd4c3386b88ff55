"""Fair kinematics: fk/ik queries and pose/linear planning shared out between clients.

The kinematics worker is one process; whoever sends the most work must not
keep everyone else waiting.  The scheduler's thread runs one slice at a time
(at most :data:`armd.api.worker.SLICE`, 50 ms), choosing round-robin between
the clients that have work, goals before queries (a goal is one short slice):

- a client (the sender's zenoh id; senders that give none share one) has at
  most :data:`MAX_QUERIES` fk/ik queries and :data:`MAX_PLANS` goals waiting;
  more are refused at once with ``unavailable``;
- work older than :data:`MAX_AGE` is dropped, and so is the work of a client
  whose liveliness token went away (:meth:`KinematicsScheduler.forget`): the
  caller is gone, nobody would read the answer;

so one client keeps another waiting for at most one slice, plus its own work.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

from armd.errors import RequestError

log = logging.getLogger(__name__)

#: fk/ik queries one client may have waiting or being answered [-].
MAX_QUERIES = 4
#: Pose and linear goals one client may have being planned [-].
MAX_PLANS = 2
#: Clients with work at once; work from more is refused [-].
MAX_CLIENTS = 64
#: Oldest work still done [s]: past it, its caller has long given up.
MAX_AGE = 30.0


class Job(Protocol):
    """Work for the kinematics worker, done one slice at a time."""

    client: str
    received: float  # monotonic arrival time [s]
    is_goal: bool

    def step(self) -> bool:
        """Run one slice (blocking); True when the job is finished (and answered)."""

    def drop(self, why: str) -> None:
        """Give up on the job: answer its caller with ``why`` and free what it holds."""


@dataclass
class _Client:
    goals: deque[Job] = field(default_factory=deque)
    queries: deque[Job] = field(default_factory=deque)


@dataclass
class SchedulerCounters:
    """What the scheduler did, for state."""

    slices: int = 0
    refused: int = 0  # jobs refused: their client already had its share waiting
    expired: int = 0  # jobs dropped for age
    forgotten: int = 0  # jobs dropped because their client went away


class KinematicsScheduler:
    """Runs jobs in the kinematics worker, one slice at a time, round-robin by client."""

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self._clients: dict[str, _Client] = {}
        self._turns: deque[str] = deque()  # clients with work, in the order they are served
        self._running = True
        self.counters = SchedulerCounters()
        self._thread = threading.Thread(target=self._serve, name="armd-kinematics", daemon=True)
        self._thread.start()

    def add(self, job: Job) -> None:
        """Queue ``job`` behind its client's own work.

        Raises:
            RequestError: ``unavailable``: the client already has its share waiting.
        """
        with self._lock:
            client = self._clients.get(job.client)
            if client is None:
                if len(self._clients) >= MAX_CLIENTS:
                    self.counters.refused += 1
                    raise RequestError("unavailable", f"{MAX_CLIENTS} clients already have "
                                       "kinematics work waiting; send it again later")
                client = self._clients[job.client] = _Client()
                if job.client not in self._turns:
                    self._turns.append(job.client)
            queue, limit = ((client.goals, MAX_PLANS) if job.is_goal
                            else (client.queries, MAX_QUERIES))
            if len(queue) >= limit:
                self.counters.refused += 1
                what = "goals being planned" if job.is_goal else "fk/ik queries waiting"
                raise RequestError("unavailable", f"this client already has {limit} {what}; "
                                   "send this one once they are answered")
            queue.append(job)
            self._lock.notify()

    def forget(self, client_id: str) -> None:
        """Drop the work of a client that went away (its liveliness token is gone)."""
        with self._lock:
            client = self._clients.pop(client_id, None)
        if client is None:
            return
        for job in (*client.goals, *client.queries):
            self.counters.forgotten += 1
            job.drop("the client went away")

    def close(self) -> None:
        """Stop the thread; waiting jobs are dropped."""
        with self._lock:
            self._running = False
            clients, self._clients = list(self._clients.values()), {}
            self._lock.notify()
        for client in clients:
            for job in (*client.goals, *client.queries):
                job.drop("the daemon is shutting down")
        self._thread.join(timeout=5.0)

    def _serve(self) -> None:
        while True:
            taken = self._next()
            if taken is None:
                return
            client, job = taken
            if time.monotonic() - job.received > MAX_AGE:
                self.counters.expired += 1
                job.drop(f"it waited more than {MAX_AGE:g} s")
                finished = True
            else:
                self.counters.slices += 1
                try:
                    finished = job.step()
                except Exception:  # a bug in one job must not end the scheduler
                    log.exception("kinematics job failed")
                    finished = True
            self._finish(client, job, finished)

    def _next(self) -> tuple[_Client, Job] | None:
        """The next client's next job (goals first), or None once closed."""
        with self._lock:
            while self._running:
                for _ in range(len(self._turns)):
                    client_id = self._turns.popleft()
                    client = self._clients.get(client_id)
                    if client is None:
                        continue
                    queue = client.goals or client.queries
                    if queue:  # its next turn is queued when this slice ends
                        return client, queue.popleft()
                    del self._clients[client_id]
                self._lock.wait()
            return None

    def _finish(self, client: _Client, job: Job, finished: bool) -> None:
        """After a slice: an unfinished job goes back to the front of its client's queue."""
        with self._lock:
            forgotten = self._clients.get(job.client) is not client
            if not forgotten:  # behind everyone who came meanwhile, so a newcomer waits
                self._turns.append(job.client)  # one slice at most
            if not finished and not forgotten:
                (client.goals if job.is_goal else client.queries).appendleft(job)
                return
        if not finished:
            self.counters.forgotten += 1
            job.drop("the client went away")


def describe(counters: SchedulerCounters) -> dict[str, Any]:
    """The scheduler's counters as state shows them."""
    return {"slices": counters.slices, "refused": counters.refused,
            "expired": counters.expired, "forgotten": counters.forgotten}
