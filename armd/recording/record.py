"""``armd record``: what an arm's keys carry, into an MCAP file, until told to stop.

    armd record [--arm NAME] [--duration S] -o FILE.mcap

It is a client like any other: it subscribes to the arm's ``state``,
``event``, ``stream`` and ``stop`` keys and writes each message as it came
(and each state sample as a ROS 2 ``JointState`` and ``TFMessage`` too, see
:mod:`armd.recording.file`).  Goals are queries, which only the daemon sees:
their lifecycle is in the events.  Samples from anyone but the daemon are not
recorded on ``state`` and ``event``.

Zenoh's threads only queue what arrives (at most :data:`QUEUE_LIMIT`
messages; beyond that they are dropped and counted); this thread writes.
Memory stays constant: chunks go to the file as they fill.  A progress line
on stderr says what was recorded; at the end it says how many state samples
are missing (from their ``seq``: dropped on the way or by the recorder).
Ctrl-C, SIGTERM or ``--duration`` end it with the file closed properly.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

import zenoh

from armd.api.transport import add_client_arguments, client_endpoints
from armd.client import Arm
from armd.errors import ArmdError
from armd.recording.file import ARMD_KEYS, RecordingWriter
from armd.trust import from_daemon

#: Messages waiting for the writer at most (about 20 s of state at 500 Hz).
QUEUE_LIMIT = 10_000
#: Keys only the daemon publishes: anyone else's samples are not recorded.
DAEMON_KEYS = ("state", "event")
#: How often the progress line is refreshed [s].
PROGRESS_EVERY = 1.0


@dataclass(frozen=True)
class RecordResult:
    """What a recording took in.

    Attributes:
        path: the file.
        counts: messages written, per armd key.
        dropped: state samples missing by their ``seq``.
        overflow: messages the writer could not keep up with (dropped).
        untrusted: samples on the daemon's keys from another session (not written).
        seconds: how long it recorded [s].
        size: the file's size [bytes].
    """

    path: Path
    counts: dict[str, int]
    dropped: int
    overflow: int
    untrusted: int
    seconds: float
    size: int


class Recorder:
    """Subscribes to one arm's keys and writes what comes into a :class:`RecordingWriter`.

    Args:
        arm: a connected client of the arm (its session and the daemon's id).
        path: the file to write.
    """

    def __init__(self, arm: Arm, path: Path) -> None:
        self.arm = arm
        self.writer = RecordingWriter(path, arm.keys.arm, arm.info())
        self.overflow = 0
        self.untrusted = 0
        self._queue: queue.Queue[tuple[str, bytes, int]] = queue.Queue(QUEUE_LIMIT)
        prefix = f"armd/{arm.keys.arm}"
        self._subscribers = [arm.session.declare_subscriber(f"{prefix}/{key}", self._taker(key))
                             for key in ARMD_KEYS]

    def _taker(self, key: str) -> Any:
        trusted = key in DAEMON_KEYS

        def take(sample: zenoh.Sample) -> None:  # on zenoh's thread: queue it, nothing more
            if trusted and not from_daemon(sample, self.arm.daemon_zid):
                self.untrusted += 1
                return
            try:
                self._queue.put_nowait((key, sample.payload.to_bytes(), time.time_ns()))
            except queue.Full:
                self.overflow += 1

        return take

    def run(self, until: threading.Event, duration: float | None = None,
            progress: TextIO | None = None) -> RecordResult:
        """Write what arrives until ``until`` is set or ``duration`` [s] has passed.

        Returns:
            What was recorded (the file is closed).
        """
        started = time.monotonic()
        shown = started
        try:
            while not until.is_set():
                now = time.monotonic()
                if duration is not None and now - started >= duration:
                    break
                self._write_waiting(timeout=0.1)
                if progress is not None and now - shown >= PROGRESS_EVERY:
                    shown = now
                    print(f"\r{self._progress(now - started)}", end="", file=progress,
                          flush=True)
        finally:
            for subscriber in self._subscribers:
                subscriber.undeclare()
            self._write_waiting(timeout=0.0)  # what came before the subscribers went
            self.writer.close()
        seconds = time.monotonic() - started
        if progress is not None:
            print(f"\r{self._progress(seconds)}", file=progress, flush=True)
        return RecordResult(self.writer.path, dict(self.writer.counts), self.writer.dropped,
                            self.overflow, self.untrusted, seconds,
                            self.writer.path.stat().st_size)

    def _write_waiting(self, timeout: float, most: int = QUEUE_LIMIT) -> None:
        """Write the messages waiting, ``most`` at most (waiting ``timeout`` [s] for the first)."""
        try:
            item = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
            for _ in range(most):
                self.writer.write(*item)
                item = self._queue.get_nowait()
            self.writer.write(*item)
        except queue.Empty:
            pass
        self.writer.flush()  # the chunks filled meanwhile: on disk, whatever happens next

    def _progress(self, seconds: float) -> str:
        counts = self.writer.counts
        lost = self.writer.dropped + self.overflow
        return (f"recording arm {self.arm.keys.arm!r}: {seconds:.0f} s, {counts['state']} states "
                f"({lost} dropped), {counts['event']} events, {counts['stream']} stream "
                f"messages, {self.writer.size / 1e6:.1f} MB")


def main(argv: Sequence[str] | None = None) -> int:
    """``armd record``."""
    args = _parser().parse_args(argv)
    until = threading.Event()

    def stop(signum: int, frame: FrameType | None) -> None:
        until.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, stop)
    try:
        with Arm(args.arm, client_endpoints(args), zenoh_config=args.zenoh_config) as arm:
            result = Recorder(arm, args.output).run(until, args.duration, sys.stderr)
    except (ArmdError, OSError) as exc:
        print(f"armd record: {exc}", file=sys.stderr)
        return 1
    print(_summary(result), file=sys.stderr)
    return 0


def _summary(result: RecordResult) -> str:
    lost = "none dropped" if not result.dropped + result.overflow else (
        f"{result.dropped} missing by their seq; the recorder dropped {result.overflow} "
        f"messages it could not keep up with")
    return (f"wrote {result.path}: {result.seconds:.1f} s, {result.size / 1e6:.2f} MB, "
            f"{result.counts['state']} states ({lost})")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="armd record", description=__doc__.split("\n")[0])
    parser.add_argument("--arm", default="desk6", help="the arm's name (default desk6)")
    add_client_arguments(parser)
    parser.add_argument("--duration", type=_seconds, metavar="S",
                        help="stop after this long [s] (default: Ctrl-C or SIGTERM)")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.mcap",
                        help="the MCAP file to write (replaced if it exists)")
    return parser


def _seconds(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} is not a duration > 0 s")
    return value
