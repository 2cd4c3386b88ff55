"""Benchmarks: ``armd bench <name>``, distributions printed, never asserted.

Speed on these shared, noisy machines is judged by a distribution and a ratio
against a baseline run in the same process, so each benchmark prints both and
exits 0 whatever the numbers say.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from armd.bench.abuse import AbuseOptions, add_abuse_arguments, run_abuse_bench
from armd.bench.bus import BusBenchOptions, add_bus_arguments, run_bus_bench
from armd.bench.collision import (
    CollisionBenchOptions,
    add_collision_arguments,
    run_collision_bench,
)
from armd.bench.ik import IkBenchOptions, add_ik_arguments, run_ik_bench
from armd.bench.loop import LoopBenchOptions, RunResult, add_loop_arguments, run_loop_bench
from armd.bench.soak import SoakOptions, SoakResult, add_soak_arguments, run_soak
from armd.bench.stream import StreamBenchOptions, add_stream_arguments, run_stream_bench

__all__ = [
    "AbuseOptions", "BusBenchOptions", "CollisionBenchOptions", "IkBenchOptions",
    "LoopBenchOptions", "RunResult", "SoakOptions", "SoakResult", "StreamBenchOptions",
    "bench_parser", "main", "run_abuse_bench", "run_bus_bench", "run_collision_bench",
    "run_ik_bench", "run_loop_bench", "run_soak", "run_stream_bench",
]


def bench_parser() -> argparse.ArgumentParser:
    """Build the ``armd bench`` command line: one subcommand per benchmark."""
    parser = argparse.ArgumentParser(
        prog="armd bench", description="Benchmarks of armd; they print distributions and exit 0.")
    sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    loop = sub.add_parser(
        "loop", help="control-loop wake-up lateness and compute time vs a naive asyncio.sleep loop",
        description="Run the real control loop (sim backend, state published over zenoh) at each "
        "rate, then the same loop on a naive asyncio.sleep clock; print lateness and compute "
        "percentiles, missed ticks and the naive/armd median-lateness ratio.")
    add_loop_arguments(loop)
    ik = sub.add_parser(
        "ik", help="IK success rate and solve time vs ikpy and scipy SLSQP on random targets",
        description="Draw random configurations within the limits, take their FK as targets and "
        "solve them with armd's IK from home and from a random seed, in each mode; solve a subset "
        "in pose mode with ikpy and scipy SLSQP too. Every solve is re-checked with FK. Print "
        "success rates, solve-time percentiles, the baseline/armd ratios and the goals.")
    add_ik_arguments(ik)
    stream = sub.add_parser(
        "stream", help="joint-stream latency and smoothness vs one joint goal per target",
        description="Start a sim daemon (subprocess, zenoh over loopback TCP) and, at each input "
        "rate, stream joint targets of a sine to it, then send the same targets as one joint "
        "goal each; print the latency from send to the tick that planned the target, the "
        "client's send time, peak jerk/acceleration/velocity over their limits, tracking error, "
        "the goals/stream ratios and the goals.")
    add_stream_arguments(stream)
    soak = sub.add_parser(
        "soak", help="a daemon running while clients connect and leave: memory, tick "
        "accounting, errors",
        description="Start a daemon (subprocess) and, for --duration seconds, let clients "
        "connect and leave one after another (goals, a short stream, fk and ik, close); print "
        "the daemon's RSS over time, lateness and compute percentiles per window, the tick "
        "accounting, clients served, requests answered and errors by code.")
    add_soak_arguments(soak)
    abuse = sub.add_parser(
        "abuse", help="floods of misbehaving clients: ticks held, state silence, stop latency",
        description="Start a sim daemon (subprocess) and keep the arm moving on a slow joint "
        "goal while other processes flood it (big and small stream messages, 50 clients, ik "
        "batches that hog the worker, 2,000 linear goals), one flood per --duration, with a "
        "stop every --stop-interval; print per flood the ticks held, state samples and "
        "silence, stop latency, setpoint step and acceleration over the limits, the daemon's "
        "RSS and an honest ik client's latency.")
    add_abuse_arguments(abuse)
    bus = sub.add_parser(
        "bus", help="one servo-bus cycle of armd's serial backend vs Feetech's SDK",
        description="On the emulated bus of six STS3215 servos, run bus cycles (one SYNC_READ "
        "of every servo, one SYNC_WRITE of every goal) with armd's serial backend, then with "
        "Feetech's SDK (GroupSyncRead/GroupSyncWrite); print cycle and software time "
        "percentiles, bytes per cycle against the protocol's minimum, the sdk/armd ratio and "
        "the goals.")
    add_bus_arguments(bus)
    collision = sub.add_parser(
        "collision", help="one collision query (a tick's) and one goal check, per robot",
        description="Per robot, time the nearest-distance query over every body pair checked "
        "(self and floor) at random configurations against the same query over every pair, "
        "and the check of random 2 s joint goals as the daemon makes it; print p50 and p99, "
        "the every/checked ratio and the goal (a query at most 50 us p50).")
    add_collision_arguments(collision)
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``armd bench ARGS``; called by :func:`armd.cli.main`.

    Returns:
        The exit code: 0 once the benchmark ran (goals are informational).
    """
    ns = bench_parser().parse_args(list(argv))
    if ns.bench == "loop":
        options = LoopBenchOptions.from_namespace(ns)
        run_loop_bench(options)
        return 0
    if ns.bench == "ik":
        run_ik_bench(IkBenchOptions.from_namespace(ns))
        return 0
    if ns.bench == "stream":
        run_stream_bench(StreamBenchOptions.from_namespace(ns))
        return 0
    if ns.bench == "soak":
        run_soak(SoakOptions.from_namespace(ns))
        return 0
    if ns.bench == "abuse":
        run_abuse_bench(AbuseOptions.from_namespace(ns))
        return 0
    if ns.bench == "bus":
        run_bus_bench(BusBenchOptions.from_namespace(ns))
        return 0
    if ns.bench == "collision":
        run_collision_bench(CollisionBenchOptions.from_namespace(ns))
        return 0
    raise AssertionError(f"unhandled bench {ns.bench!r}")  # pragma: no cover
