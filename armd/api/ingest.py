"""Ingestion: what arrives on the bus, bounded and checked before the loop sees it.

zenoh calls back at whatever rate and size senders choose.  A callback here
(:meth:`Intake.knock`) only leaves the item on its key's doorstep, a deque
that keeps the newest :data:`DOORSTEP` items with the stop epoch and time they
arrived at (:class:`Arrival`); nothing is decoded, nothing grows.

One ingestion thread takes the doorsteps in about every millisecond: a cheap
screen per item (the sender: the zenoh session id a request carries in its
source info, or ``""`` for a sender that gives none; the exact key; the size)
files it in that sender's :class:`Mailbox`:

- a stream message joins the sender's newest :data:`MAX_STREAMED` unread
  ones (a tracked stream needs every target; the one pushed out is counted);
- a request (goal, control, info, fk, ik, status) joins the sender's queue of
  at most :data:`MAX_QUEUED`; beyond it, or beyond :data:`MAX_SENDERS` senders,
  it is refused with ``unavailable`` (or dropped and counted when even the
  refusals overflow).

It then serves the mailboxes round-robin, per sender and round its waiting
stream messages and one request, decoding and validating each (the
handlers), within a CPU budget (:data:`BUSY_SHARE` of one core), letting go of
the interpreter between items: a flood costs the control loop at most that
share, and one sender never delays another by more than one round.

Stops do not wait for any of this: the daemon's stop subscriber raises the
loop's stop flag in its callback, and a small valid stop or hold goal raises
it when it is taken in (:func:`peek_stop`), before it is queued behind
anything, so a stop lands at the next tick whatever else is waiting.
"""

from __future__ import annotations

import functools
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from armd.api.control import parse_client

log = logging.getLogger(__name__)

#: Requests (goals, control, info) one sender may have waiting [-].
MAX_QUEUED = 8
#: Stream messages one sender may have waiting (the oldest give way) [-].
MAX_STREAMED = 8
#: Senders served at once; requests from more are refused until some are done [-].
MAX_SENDERS = 64
#: Refusals waiting to be sent, beyond which excess requests are dropped unanswered [-].
MAX_REFUSALS = 256
#: Share of one core the ingestion thread may spend handling items [-].
BUSY_SHARE = 0.3
#: Most CPU time the budget may save up [s] (a burst after a quiet spell).
BURST = 0.02
#: Largest goal payload :func:`peek_stop` looks into [bytes] (a stop goal is ~20).
PEEK_BYTES = 256
#: Items of one kind waiting to be taken in: a callback keeps only the newest [-].
DOORSTEP = 32
#: Shortest time between two takings-in [s]: bounds their cost under a flood.
PASS_PERIOD = 0.001
#: Wait between two takings-in while input keeps coming [s] (the stream ring is polled),
#: and once nothing came for :data:`QUIET` [s]: a quiet daemon wakes less often.
BUSY_PERIOD, IDLE_PERIOD, QUIET = 0.001, 0.005, 0.1
#: Period of the ingestion thread's housekeeping [s].
HOUSEKEEPING = 0.2
#: Client liveliness changes waiting, beyond which new tokens are ignored (their
#: going is always kept) [-].
MAX_TOKENS = 1024


@dataclass(frozen=True, slots=True)
class Arrival:
    """When and in which order something arrived.

    Attributes:
        number: arrival order across every key [-].
        epoch: the control loop's stop epoch at arrival: a stop requested after
            it cancels it.
        received: monotonic time of arrival [s].
    """

    number: int
    epoch: int
    received: float


@dataclass
class Mailbox:
    """One sender's items waiting for the ingestion thread."""

    streams: deque[tuple[Any, Arrival]] = field(
        default_factory=lambda: deque(maxlen=MAX_STREAMED))
    requests: deque[tuple[str, Any, Arrival]] = field(default_factory=deque)

    @property
    def empty(self) -> bool:
        """True when nothing waits."""
        return not self.streams and not self.requests


@dataclass
class IntakeCounters:
    """What ingestion dropped or refused, for state and the rate-limited event."""

    streams_replaced: int = 0  # stream messages pushed out by newer ones before being read
    oversized: int = 0  # payloads over their key's size limit, never decoded
    refused: int = 0  # requests refused: their sender's queue, or the senders, were full
    unanswered: int = 0  # requests dropped without an answer: even the refusals were full
    handled: int = 0  # items handled
    throttled: float = 0.0  # time the thread waited for its CPU budget [s]

    def to_wire(self) -> dict[str, float]:
        """The counters as state's ``intake`` map."""
        return {"streams_replaced": self.streams_replaced, "oversized": self.oversized,
                "refused": self.refused, "unanswered": self.unanswered,
                "handled": self.handled, "throttled_s": round(self.throttled, 3)}


Handler = Callable[[str, Any, Arrival], None]


#: Screens an item at the ingestion thread's door: returns its sender, or None to drop it.
Screen = Callable[[Any], str | None]


class Intake:
    """Per-sender mailboxes filled from zenoh's callbacks and served by one thread.

    Args:
        stop_epoch: the control loop's stop epoch now (read at each arrival).
        handlers: item kind -> ``handler(sender, item, arrival)``, run on the
            ingestion thread; ``"stream"`` handles stream samples.
        screens: item kind -> a cheap check run when the item is taken in
            (the sender, or None to drop it).
        refuse: ``refuse(kind, item, why)`` answers a request that was not queued
            (on the ingestion thread).
        housekeeping: called on the ingestion thread every :data:`HOUSEKEEPING` s.
    """

    def __init__(self, stop_epoch: Callable[[], int], handlers: dict[str, Handler],
                 screens: dict[str, Screen], refuse: Callable[[str, Any, str], None],
                 housekeeping: Callable[[], None] = lambda: None) -> None:
        self._stop_epoch = stop_epoch
        self._housekeeping = housekeeping
        self._handlers = handlers
        self._screens = screens
        self._refuse = refuse
        self._numbers = itertools.count(1)
        self._lock = threading.Lock()
        self._doorstep = {kind: deque[tuple[Any, int, float]](maxlen=DOORSTEP)
                          for kind in handlers if kind != "token"}
        self._knocks = dict.fromkeys(self._doorstep, 0)  # items put on the doorstep
        self._taken = dict.fromkeys(self._doorstep, 0)  # ... and taken in from it
        self._streams: Any = None  # the stream subscriber's ring channel, once attached
        self._collect_lock = threading.Lock()
        self._mailboxes: dict[str, Mailbox] = {}
        self._refusals: deque[tuple[str, Any, str]] = deque()
        self._tokens: dict[str, bool] = {}  # client id -> token present (the latest news)
        self._wake = threading.Event()
        self._running = True
        self.counters = IntakeCounters()
        self._thread = threading.Thread(target=self._serve, name="armd-ingest", daemon=True)
        self._thread.start()

    # -- zenoh's threads: under a microsecond of work --------------------------------

    def knock(self, kind: str, item: Any) -> None:
        """Leave ``item`` on the doorstep (its newest :data:`DOORSTEP` are kept).

        Called from zenoh's callbacks: no decoding, no lock, nothing that grows.
        """
        self._doorstep[kind].append((item, self._stop_epoch(), time.monotonic()))
        self._knocks[kind] += 1
        if not self._wake.is_set():
            self._wake.set()

    def attach_streams(self, subscriber: Any) -> None:
        """Take stream samples from ``subscriber``, a zenoh subscriber on a RingChannel.

        Stream messages are the one input a sender can flood at line rate with
        nothing to wait for, so they never enter Python one by one: zenoh's
        ring keeps the newest :data:`DOORSTEP` and drops the rest in Rust, and
        the ingestion thread collects what is there each pass.
        """
        self._streams = subscriber

    def stop(self, raise_stop: Callable[[], int]) -> None:
        """A stop arrived (zenoh's receiving thread, in arrival order): raise it.

        The stream samples that arrived before it are collected first, so they
        carry the epoch before the stop and are never followed after it.
        """
        with self._collect_lock:
            self._collect_streams()
            raise_stop()

    def collect(self) -> None:
        """Move what the stream ring holds onto the doorstep (the ingestion thread)."""
        with self._collect_lock:
            self._collect_streams()

    def _collect_streams(self) -> None:
        ring, doorstep = self._streams, self._doorstep["stream"]
        if ring is None:
            return
        epoch, now = self._stop_epoch(), time.monotonic()
        for _ in range(DOORSTEP):
            sample = ring.try_recv()
            if sample is None:
                return
            doorstep.append((sample, epoch, now))
            self._knocks["stream"] += 1

    def offer_token(self, client_id: str, present: bool) -> None:
        """File a client liveliness token's coming or going (only the latest news counts).

        Never refused: a lease must end when its owner goes, whatever floods.
        """
        with self._lock:
            if present and client_id not in self._tokens and len(self._tokens) >= MAX_TOKENS:
                self.counters.refused += 1
                return
            self._tokens[client_id] = present
        self._wake.set()

    def arrival(self) -> Arrival:
        """Stamp something arriving now (thread-safe)."""
        return Arrival(next(self._numbers), self._stop_epoch(), time.monotonic())

    @property
    def dropped_at_door(self) -> int:
        """Items that were pushed off the doorstep by newer ones before being taken in."""
        waiting = sum(len(d) for d in self._doorstep.values())
        return max(0, sum(self._knocks.values()) - sum(self._taken.values()) - waiting)

    # -- the ingestion thread ----------------------------------------------------

    def _take_in(self) -> None:
        """Screen what is on the doorstep and file it in the senders' mailboxes."""
        for kind, doorstep in self._doorstep.items():
            screen = self._screens.get(kind)
            while doorstep:
                item, epoch, received = doorstep.popleft()
                self._taken[kind] += 1
                sender = "" if screen is None else screen(item)
                if sender is None:
                    continue
                arrival = Arrival(next(self._numbers), epoch, received)
                if kind == "stream":
                    self._file_stream(sender, item, arrival)
                else:
                    self._file(kind, sender, item, arrival)

    def _file_stream(self, sender: str, sample: Any, arrival: Arrival) -> None:
        """A stream sample joins the sender's unread ones (the oldest beyond the bound go)."""
        with self._lock:
            box = self._mailbox(sender)
            if box is None or len(box.streams) == MAX_STREAMED:
                self.counters.streams_replaced += 1
            if box is not None:
                box.streams.append((sample, arrival))

    def _file(self, kind: str, sender: str, item: Any, arrival: Arrival) -> None:
        """Queue a request of ``kind`` from ``sender``, or its refusal."""
        with self._lock:
            box = self._mailbox(sender)
            if box is None or len(box.requests) >= MAX_QUEUED:
                self._queue_refusal(kind, item, sender, box is None)
            else:
                box.requests.append((kind, item, arrival))

    def _mailbox(self, sender: str) -> Mailbox | None:
        """The sender's mailbox (made if need be), or None when too many senders wait."""
        box = self._mailboxes.get(sender)
        if box is None and len(self._mailboxes) < MAX_SENDERS:
            box = self._mailboxes[sender] = Mailbox()
        return box

    def _queue_refusal(self, kind: str, item: Any, sender: str, too_many: bool) -> None:
        self.counters.refused += 1
        if len(self._refusals) >= MAX_REFUSALS:
            self.counters.unanswered += 1  # dropping the query ends it: the caller times out
            return
        who = "sender" if sender else "sender without a zenoh source id"
        why = (f"{MAX_SENDERS} senders are already waiting" if too_many else
               f"this {who} already has {MAX_QUEUED} requests waiting")
        self._refusals.append((kind, item, f"{why}; send again once they are answered"))

    # -- the ingestion thread ----------------------------------------------------

    def close(self) -> None:
        """Stop the thread (items still waiting are dropped: their queries end)."""
        self._running = False
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            self._mailboxes.clear()
            self._refusals.clear()

    def _serve(self) -> None:
        budget = _Budget(BUSY_SHARE, BURST)
        kept = last_work = time.monotonic()
        while self._running:
            started = time.perf_counter()
            if time.monotonic() - kept >= HOUSEKEEPING:
                kept = time.monotonic()
                self._keep_house()
            self.collect()
            self._take_in()
            work = self._round()
            if not work:  # streams come by polling: wait a pass at most
                quiet = time.monotonic() - last_work > QUIET
                self._wake.wait(0.1 if self._streams is None
                                else IDLE_PERIOD if quiet else BUSY_PERIOD)
                self._wake.clear()
                continue
            last_work = time.monotonic()
            for run in work:
                self.counters.throttled += budget.wait()
                began = time.perf_counter()
                run()
                budget.spend(time.perf_counter() - began)
                time.sleep(0)  # let the loop's thread have the interpreter
            time.sleep(max(0.0, PASS_PERIOD - (time.perf_counter() - started)))

    def _keep_house(self) -> None:
        try:
            self._housekeeping()
        except Exception:  # a bug in it must not end ingestion
            log.exception("ingestion housekeeping failed")

    def _round(self) -> list[Callable[[], None]]:
        """Take the waiting refusals, and per sender its stream messages and one request."""
        work: list[Callable[[], None]] = []
        with self._lock:
            while self._refusals:
                work.append(functools.partial(self._refuse, *self._refusals.popleft()))
            if self._tokens:
                tokens, self._tokens = self._tokens, {}
                arrival = self.arrival()
                work += [self._bind("token", client_id, present, arrival)
                         for client_id, present in tokens.items()]
            for sender in list(self._mailboxes):
                box = self._mailboxes[sender]
                while box.streams:
                    sample, arrival = box.streams.popleft()
                    work.append(self._bind("stream", sender, sample, arrival))
                if box.requests:
                    kind, item, arrival = box.requests.popleft()
                    work.append(self._bind(kind, sender, item, arrival))
                if box.empty:
                    del self._mailboxes[sender]
        return work

    def _bind(self, kind: str, sender: str, item: Any, arrival: Arrival) -> Callable[[], None]:
        handler = self._handlers[kind]

        def run() -> None:
            self.counters.handled += 1
            try:
                handler(sender, item, arrival)
            except Exception:  # a bug in one item must not end ingestion
                log.exception("ingestion of a %s failed", kind)

        return run


class _Budget:
    """A CPU-time bucket: earns ``share`` of the wall clock, holds at most ``burst`` [s]."""

    def __init__(self, share: float, burst: float) -> None:
        self.share, self.burst = share, burst
        self.left = burst
        self._last = time.perf_counter()

    def wait(self) -> float:
        """Sleep until the bucket is not in debt; returns the time slept [s]."""
        now = time.perf_counter()
        self.left = min(self.burst, self.left + (now - self._last) * self.share)
        self._last = now
        if self.left >= 0:
            return 0.0
        pause = -self.left / self.share
        time.sleep(pause)
        return pause

    def spend(self, seconds: float) -> None:
        """Take ``seconds`` of work out of the bucket."""
        self.left -= seconds


def sender_of(source_info: Any) -> str:
    """The sender's id: the zenoh session id in a request's source info, or ``""``.

    armd's client puts its session's id there; a plain zenoh program usually
    does not, and all such senders then share one mailbox.  The id is what the
    sender says: on an open bus it can be forged (docs/security.md).
    """
    if source_info is None:
        return ""
    try:
        return str(source_info.source_id.zid)
    except Exception:
        return ""


def peek_stop(payload: bytes) -> bool:
    """True when a small goal payload is a valid stop or hold goal.

    Checked whole here (a stop or hold goal has only ``type`` and an optional
    ``client``), so the stop can be raised before the goal is queued; a
    payload that is anything else, or not valid, goes the usual way.
    """
    if len(payload) > PEEK_BYTES:
        return False
    try:
        message = msgpack.unpackb(payload, raw=False, max_array_len=16, max_map_len=16,
                                  max_str_len=128, max_bin_len=64, max_ext_len=0)
        if not isinstance(message, dict) or message.get("type") not in ("stop", "hold") \
                or not set(message) <= {"type", "client"}:
            return False
        parse_client(message.get("client"))
    except Exception:
        return False
    return True
