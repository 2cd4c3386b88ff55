"""``armd bench soak``: a daemon running for a long time while clients come and go.

A daemon (subprocess, zenoh over loopback TCP) runs its control loop while
clients connect and leave in a loop, one after another: each opens a session
(``Arm``), sends a few joint goals and waits for them, streams joint velocities
for a moment, asks fk and ik (one target and a small batch), then stops the arm
and closes.  An observer client stays connected the whole time and samples:

- the daemon's resident memory (``VmRSS`` of ``/proc/<pid>/status``), so a
  leak per client, per request or per tick shows as a slope;
- the loop's accounting: every state sample's ``ticks + missed`` must equal its
  grid index (less the gap just before that tick, which is recorded after it is
  published), so a tick lost without being counted shifts that lag for good;
- lateness and compute-time percentiles as the daemon reports them.

It prints the series (memory over time, per-window timing and throughput) and
the totals: clients served, requests answered, errors by code (``internal`` is
a bug).  Like every benchmark it exits 0 whatever the numbers; the CI test
(tests/test_soak.py) runs it for a minute and judges the result.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from armd.bench.process import daemon_process, positive_float
from armd.client import Arm, ArmState
from armd.errors import ArmdError, ArmdTimeout, GoalFailed, RequestError

ARM_NAME = "soak"


@dataclass(frozen=True)
class SoakOptions:
    """What ``armd bench soak`` runs.

    Attributes:
        duration: how long clients keep coming [s].
        robot: robot name under ``robots/`` or a ``robot.toml`` path.
        backend: the daemon's backend (``sim`` or ``mock``).
        rate: the daemon's loop rate [Hz], or None for the robot's.
        interval: time between two memory samples [s].
        window: width of a row of the timing table [s].
        warmup: first part of the run left out of the memory comparison [s].
        seed: seed of the clients' random goals.
    """

    duration: float = 600.0
    robot: str = "desk6"
    backend: str = "sim"
    rate: float | None = None
    interval: float = 1.0
    window: float = 10.0
    warmup: float = 10.0
    seed: int = 1

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> SoakOptions:
        """Options from the parsed ``armd bench soak`` command line."""
        return cls(duration=ns.duration, robot=ns.robot, backend=ns.backend, rate=ns.rate,
                   interval=ns.interval, window=ns.window, warmup=ns.warmup, seed=ns.seed)


def add_soak_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``armd bench soak`` flags to ``parser``."""
    parser.add_argument("--duration", type=positive_float, default=600.0, metavar="S",
                        help="how long clients keep connecting and leaving (default 600)")
    parser.add_argument("--robot", default="desk6",
                        help="robot name under robots/ or a robot.toml path (default desk6)")
    parser.add_argument("--backend", default="sim", choices=["sim", "mock"],
                        help="the daemon's backend (default sim)")
    parser.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                        help="the daemon's loop rate (default the robot's: 500 Hz for desk6)")
    parser.add_argument("--interval", type=positive_float, default=1.0, metavar="S",
                        help="seconds between memory samples (default 1)")
    parser.add_argument("--window", type=positive_float, default=10.0, metavar="S",
                        help="seconds per row of the timing table (default 10)")
    parser.add_argument("--warmup", type=float, default=10.0, metavar="S",
                        help="seconds left out of the memory comparison (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the random goals")


# -- what is measured ----------------------------------------------------------------


@dataclass(frozen=True)
class Probe:
    """One sample of the observer.

    Attributes:
        elapsed: since the clients started [s].
        rss_kb: the daemon's resident memory [kB].
        worker_rss_kb: its children's (the kinematics worker) [kB].
        ticks, missed: the loop's counters in the latest state.
        lag: grid ticks since the first state less ticks + missed counted since
            then, the mode over the samples since the previous probe [ticks].
        lateness_us, compute_us: (p50, p99) the daemon reports [µs].
        clients, requests: totals so far.
    """

    elapsed: float
    rss_kb: int
    worker_rss_kb: int
    ticks: int
    missed: int
    lag: int
    lateness_us: tuple[float, float]
    compute_us: tuple[float, float]
    clients: int
    requests: int


@dataclass
class SoakResult:
    """What a soak run found."""

    options: SoakOptions
    probes: list[Probe] = field(default_factory=list)
    clients: int = 0
    requests: int = 0  # answered (replies and errors)
    puts: int = 0  # stream messages and stops sent
    errors: Counter[str] = field(default_factory=Counter)  # by code, goal failures included
    exit_code: int | None = None
    rate: float = 0.0

    @property
    def internal(self) -> int:
        """Requests the daemon answered with ``internal`` (a bug)."""
        return self.errors["internal"]

    def rss_growth_mb(self, worker: bool = False) -> float:
        """Median RSS of the last third less that of the first third, after warm-up [MB].

        Args:
            worker: of the kinematics worker instead of the daemon.
        """
        rss = [p.worker_rss_kb if worker else p.rss_kb for p in self.probes
               if p.elapsed >= self.options.warmup]
        if len(rss) < 3:
            return 0.0
        third = len(rss) // 3
        return (statistics.median(rss[-third:]) - statistics.median(rss[:third])) / 1024

    def ticks_lost(self) -> int:
        """Ticks neither run nor counted as missed, from the first probe to the last."""
        if len(self.probes) < 2:
            return 0
        return self.probes[-1].lag - self.probes[0].lag


class _Observer:
    """Follows the daemon's state: loop counters and the accounting lag."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self._lock = threading.Lock()
        self._first: tuple[float, int] | None = None
        self._lags: Counter[int] = Counter()
        self.latest: ArmState | None = None

    def __call__(self, state: ArmState) -> None:
        loop = state.loop
        counted = loop["ticks"] + loop["missed"]
        with self._lock:
            if self._first is None:
                self._first = (state.t, counted)
            t0, counted0 = self._first
            self._lags[round((state.t - t0) * self.rate) - (counted - counted0)] += 1
            self.latest = state

    def take_lag(self) -> int:
        """The most common lag since the last call (samples without a gap before them)."""
        with self._lock:
            lags, self._lags = self._lags, Counter()
        return lags.most_common(1)[0][0] if lags else 0


def read_rss_kb(pid: int) -> int:
    """``VmRSS`` of a process [kB] (Linux); 0 once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def children_rss_kb(pid: int) -> int:
    """Total ``VmRSS`` of a process's children (the kinematics worker) [kB]."""
    total = 0
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as children:
                total += sum(read_rss_kb(int(child)) for child in children.read().split())
    return total


# -- the clients ---------------------------------------------------------------------


class _Clients:
    """Clients connecting, working and leaving, one after another, until told to stop."""

    def __init__(self, endpoint: str, result: SoakResult, seed: int) -> None:
        self.endpoint = endpoint
        self.result = result
        self.rng = np.random.default_rng(seed)
        self.stop = threading.Event()
        self._lock = threading.Lock()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                self._one_client()
            except ArmdError as exc:  # counted, and the next client comes
                self._error(type(exc).__name__)
            with self._lock:
                self.result.clients += 1

    def _error(self, code: str) -> None:
        with self._lock:
            self.result.errors[code] += 1

    def _answered(self, n: int = 1) -> None:
        with self._lock:
            self.result.requests += n

    def _one_client(self) -> None:
        with Arm(ARM_NAME, self.endpoint, timeout=5.0) as arm:
            self._answered()  # the info query of the connection
            info = arm.info()
            self._answered()
            home = np.array(info["home"])
            low = np.array([j["position"][0] for j in info["joints"]])
            high = np.array([j["position"][1] for j in info["joints"]])
            for _ in range(2):
                target = np.clip(home + self.rng.uniform(-0.4, 0.4, home.size), low, high)
                self._request(lambda q=target: arm.move_joints(q, speed=1.0, timeout=20))
            with arm.stream(timeout=0.2) as stream:
                for k in stream.ticks(50.0):
                    if k >= 15:
                        break
                    stream.velocities(self.rng.uniform(-0.3, 0.3, home.size))
                    with self._lock:
                        self.result.puts += 1
            with self._lock:
                self.result.puts += 1  # the block's stop
            pose: dict[str, object] = {}
            self._request(lambda: pose.update(arm.fk(home)))
            if pose:
                p = list(pose["p"])  # type: ignore[call-overload]
                quat = list(pose["quat_xyzw"])  # type: ignore[call-overload]
                self._request(lambda: arm.ik(p, quat))
                self._request(lambda: arm.ik_batch([{"p": p, "quat_xyzw": quat}] * 5))
            self._request(lambda: arm.home(speed=1.0, timeout=20))

    def _request(self, call: object) -> None:
        assert callable(call)
        try:
            call()
        except RequestError as exc:
            self._error(exc.code)
        except GoalFailed as exc:
            self._error(f"goal {exc.status}")
        except ArmdTimeout:
            self._error("timeout")
            return
        self._answered()


# -- the daemon ----------------------------------------------------------------------


# -- the bench -----------------------------------------------------------------------


def run_soak(options: SoakOptions, out: TextIO | None = None) -> SoakResult:
    """Run the soak and print its report.

    Args:
        options: what to run.
        out: where the report goes (default stdout); progress goes to stderr.
    """
    stream = sys.stdout if out is None else out
    result = SoakResult(options)
    args = ["--backend", options.backend, "--robot", options.robot]
    if options.rate is not None:
        args += ["--rate", f"{options.rate:g}"]
    with daemon_process(ARM_NAME, args) as daemon:
        process, endpoint = daemon.process, daemon.endpoint
        with daemon.connect() as observer_arm:
            result.rate = float(observer_arm.info()["rate"])
            observer = _Observer(result.rate)
            observer_arm.subscribe(observer)
            print(_environment(options, result.rate), file=stream, flush=True)
            clients = _Clients(endpoint, result, options.seed)
            worker = threading.Thread(target=clients.run, name="soak clients", daemon=True)
            start = time.monotonic()
            worker.start()
            next_probe = start
            next_progress = start + options.window
            while time.monotonic() - start < options.duration and process.poll() is None:
                next_probe += options.interval
                time.sleep(max(0.0, next_probe - time.monotonic()))
                result.probes.append(_probe(process.pid, observer, start, result))
                if time.monotonic() >= next_progress:
                    next_progress += options.window
                    last = result.probes[-1]
                    print(f"  {last.elapsed:6.0f} s: {last.rss_kb / 1024:.1f} MB, "
                          f"{last.clients} clients, {last.requests} requests",
                          file=sys.stderr, flush=True)
            clients.stop.set()
            worker.join(60)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        result.exit_code = process.wait(timeout=15)
    print(format_report(result), file=stream, flush=True)
    return result


def _probe(pid: int, observer: _Observer, start: float, result: SoakResult) -> Probe:
    state = observer.latest
    loop = state.loop if state is not None else None
    lateness = (loop["lateness_us"]["p50"], loop["lateness_us"]["p99"]) if loop else (0.0, 0.0)
    compute = (loop["compute_us"]["p50"], loop["compute_us"]["p99"]) if loop else (0.0, 0.0)
    return Probe(time.monotonic() - start, read_rss_kb(pid), children_rss_kb(pid),
                 loop["ticks"] if loop else 0,
                 loop["missed"] if loop else 0, observer.take_lag(), lateness, compute,
                 result.clients, result.requests)


def _environment(options: SoakOptions, rate: float) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"armd bench soak: robot {options.robot}, {options.backend} daemon at {rate:g} Hz "
            f"(subprocess), clients over zenoh tcp/127.0.0.1 for {options.duration:g} s; "
            f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, load {load}")


def format_report(result: SoakResult) -> str:
    """The memory series, the per-window table and the totals."""
    options, probes = result.options, result.probes
    lines = ["", "daemon RSS [MB] over time (one sample per "
             f"{options.interval:g} s; warm-up {options.warmup:g} s):"]
    rss = [f"{p.rss_kb / 1024:.1f}" for p in probes]
    for i in range(0, len(rss), 15):
        lines.append(f"  {probes[i].elapsed:6.0f} s: " + " ".join(rss[i:i + 15]))
    lines.append("kinematics worker RSS [MB] over time:")
    worker = [f"{p.worker_rss_kb / 1024:.1f}" for p in probes]
    for i in range(0, len(worker), 15):
        lines.append(f"  {probes[i].elapsed:6.0f} s: " + " ".join(worker[i:i + 15]))
    lines += ["", f"{'window':>13} {'RSS':>7} {'clients':>8} {'requests':>9} {'ticks':>7} "
              f"{'missed':>7} {'lost':>5} {'late p50':>9} {'late p99':>9} {'comp p50':>9} "
              f"{'comp p99':>9}",
              f"{'[s]':>13} {'[MB]':>7} {'':>8} {'':>9} {'':>7} {'':>7} {'':>5} "
              f"{'[µs]':>9} {'[µs]':>9} {'[µs]':>9} {'[µs]':>9}"]
    rows = _windows(probes, options.window)
    for first, last in rows:
        late = [p.lateness_us for p in probes if first.elapsed <= p.elapsed <= last.elapsed]
        comp = [p.compute_us for p in probes if first.elapsed <= p.elapsed <= last.elapsed]
        lines.append(
            f"{first.elapsed:6.0f}-{last.elapsed:<6.0f} {last.rss_kb / 1024:7.1f} "
            f"{last.clients - first.clients:8d} {last.requests - first.requests:9d} "
            f"{last.ticks - first.ticks:7d} {last.missed - first.missed:7d} "
            f"{last.lag - first.lag:5d} "
            f"{statistics.median(x[0] for x in late):9.1f} {max(x[1] for x in late):9.1f} "
            f"{statistics.median(x[0] for x in comp):9.1f} {max(x[1] for x in comp):9.1f}")
    errors = ", ".join(f"{k} {v}" for k, v in sorted(result.errors.items())) or "none"
    lines += [
        "",
        f"clients served: {result.clients}; requests answered: {result.requests}; stream "
        f"messages and stops sent: {result.puts}",
        f"errors: {errors} (internal: {result.internal})",
        f"RSS growth (median of the last third - the first third, after warm-up): "
        f"{result.rss_growth_mb():+.1f} MB (daemon), {result.rss_growth_mb(worker=True):+.1f} "
        f"MB (kinematics worker)",
        f"tick accounting: {result.ticks_lost()} ticks lost (neither run nor counted missed)",
        f"daemon exit code: {result.exit_code}",
    ]
    return "\n".join(lines)


def _windows(probes: Sequence[Probe], width: float) -> list[tuple[Probe, Probe]]:
    rows: list[tuple[Probe, Probe]] = []
    if not probes:
        return rows
    first = probes[0]
    for probe in probes[1:]:
        if probe.elapsed - first.elapsed >= width - 1e-6:
            rows.append((first, probe))
            first = probe
    if first is not probes[-1]:
        rows.append((first, probes[-1]))
    return rows
