"""fk and ik queries, answered whole inside the kinematics worker process.

The daemon only moves bytes (on its kinematics thread, never the loop's): the
request's payload goes to the worker, which decodes, validates, solves and
encodes, and the reply's bytes come back.

Work is done in slices of :data:`SLICE` seconds.  A query that needs more
returns a job number, and the daemon's scheduler (:mod:`armd.api.scheduler`)
asks for the next slice when that client's turn comes again.

Every function here runs in the worker (see
:meth:`armd.kinematics.service.KinematicsService.run`).
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack

from armd.api.codec import decode_map, show
from armd.api.validate import parse_fk, parse_ik
from armd.errors import RequestError
from armd.kinematics import service

log = logging.getLogger(__name__)

#: Longest stretch of work [s] before the worker hands back for other requests.
SLICE = 0.05
#: Age [s] after which an unfinished job is forgotten (the daemon dropped it).
JOB_LIFETIME = 60.0


class Step(NamedTuple):
    """What one slice of a query produced.

    Attributes:
        job: the job to resume for the next slice, or 0 when finished.
        reply: the encoded reply (a result map, or an error map when not ``ok``).
        ok: False when ``reply`` is an error.
    """

    job: int
    reply: bytes
    ok: bool


@dataclass
class _Job:
    kind: str  # "fk" or "ik"
    items: list[Any]  # joint vectors or IkQuery
    frame: str | None
    batch: bool
    results: list[dict[str, Any]] = field(default_factory=list)
    created: float = field(default_factory=time.monotonic)


_jobs: dict[int, _Job] = {}
_job_numbers = itertools.count(1)


def start(kind: str, payload: bytes, commanded_q: tuple[float, ...]) -> Step:
    """Decode and validate an ``fk`` or ``ik`` request, then solve its first slice.

    Args:
        kind: ``fk`` or ``ik``.
        payload: the request's bytes.
        commanded_q: the arm's commanded pose [rad], the default IK seed.
    """
    try:
        message = decode_map(payload, f"{kind} query")
        robot = service.worker_robot()
        frames = service.worker_kinematics().frames
        items: list[Any]
        if kind == "fk":
            items, frame, batch = parse_fk(message, robot, frames)
        else:
            items, frame, batch = parse_ik(message, robot, frames, commanded_q)
    except RequestError as exc:
        return Step(0, _pack(exc.to_wire()), ok=False)
    except Exception as exc:  # a bug must not leave the caller without an answer
        log.exception("%s query failed", kind)
        return _internal(kind, exc)
    _forget_old_jobs()
    number = next(_job_numbers)
    _jobs[number] = _Job(kind, items, frame, batch)
    return resume(number)


def resume(number: int) -> Step:
    """Solve the next slice of job ``number``; the reply once the last item is done."""
    job = _jobs.get(number)
    if job is None:
        return Step(0, _pack({"error": "unavailable", "message": "the query waited too long "
                              "between slices and was forgotten"}), ok=False)
    solve = service.solve_fk if job.kind == "fk" else service.solve_ik
    deadline = time.perf_counter() + SLICE
    try:
        while len(job.results) < len(job.items):
            item = job.items[len(job.results)]
            job.results += solve([item], job.frame)
            if time.perf_counter() > deadline and len(job.results) < len(job.items):
                return Step(number, b"", ok=True)
    except Exception as exc:
        del _jobs[number]
        log.exception("%s query failed", job.kind)
        return _internal(job.kind, exc)
    del _jobs[number]
    frame = job.frame or service.worker_robot().tool_frame
    many = "poses" if job.kind == "fk" else "results"
    reply = {"frame": frame, many: job.results} if job.batch else {"frame": frame,
                                                                    **job.results[0]}
    return Step(0, _pack(reply), ok=True)


def _forget_old_jobs() -> None:
    """Drop jobs the daemon stopped resuming (their caller went away or waited too long)."""
    now = time.monotonic()
    for number in [n for n, job in _jobs.items() if now - job.created > JOB_LIFETIME]:
        del _jobs[number]


def _internal(kind: str, exc: Exception) -> Step:
    message = f"the {kind} worker failed: {show(exc)}"
    return Step(0, _pack({"error": "internal", "message": message}), ok=False)


def _pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, use_bin_type=True)  # type: ignore[no-any-return]
