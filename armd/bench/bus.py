"""``armd bench bus``: one servo-bus cycle of armd's serial backend against Feetech's SDK.

Both run on the same emulated bus (:class:`~armd.bus.emulator.VirtualBus`, six
STS3215 servos of an SO-101), one after the other.  The emulator runs in a
process of its own, as servos do: in this one it would compete with the
client under test for the interpreter.  A cycle
is what a control tick does on the bus: read every servo's position, speed and
load in one SYNC_READ, then write every goal in one SYNC_WRITE.  Cycles start
on the robot's tick grid (250 Hz for so101; ``--rate 0``: back to back), as the
loop runs them, so the cycle time is what a tick spends on the bus.

- armd: :class:`~armd.backends.serial.BusBackend` itself, ``read()`` then
  ``write()`` (so encode, decode, unit conversion and its bookkeeping count),
  as robot.toml's default ``[bus] read_ahead = "lead"`` runs it: the backend
  sends each cycle's SYNC_READ shortly before its tick (a timer of the event
  loop), and the tick collects the answers waiting.  Its software time adds
  that send's CPU time to the tick's.
- armd-in-tick: ``read_ahead = "off"``: the SYNC_READ goes out in the tick,
  which waits for its answers.
- armd-tick-ahead: ``read_ahead = "tick"``: ``write()`` sends the next cycle's
  SYNC_READ with the goals.
- SDK: ``scservo_sdk``'s ``GroupSyncRead`` and ``GroupSyncWrite``, used as
  Feetech's examples use them (``txRxPacket``, ``getData`` per servo, then
  ``addParam`` per servo, ``txPacket``, ``clearParam``).

Per cycle it measures the wall time, the age of the reading (from its
request to the tick that takes it), the software time (the CPU time of the
calling thread: encoding, decoding and bookkeeping, and any busy polling, but
not the wait for bytes nor the emulator, which runs in a thread of its own),
and the bytes on the wire as the emulator counts them, against the least the
protocol needs for the same reads and writes.  On a pseudo-terminal bytes take
no wire time: a real bus at 1 Mbaud adds 10 µs per byte to every cycle.
"""

from __future__ import annotations

import argparse
import array
import asyncio
import fcntl
import math
import multiprocessing
import os
import platform
import struct
import sys
import termios
import time
from dataclasses import dataclass, replace
from typing import Any, TextIO

import numpy as np

from armd.backends.serial import FAST_READ, HEALTH_READ, BusBackend, nominal_calibration
from armd.bus import feetech
from armd.bus.emulator import VirtualBus
from armd.robot import READ_AHEAD, FloatArray, Robot, load_robot

#: Goals: software time per cycle [s], and the SDK's cycle time over armd's.
SOFTWARE_GOAL = 150e-6
RATIO_GOAL = 2.0
#: Status packet bytes besides the data: header (2), id, length, error, checksum.
STATUS_OVERHEAD = 6
#: SYNC_READ request bytes besides the ids: header, id, length, instruction, address,
#: length to read, checksum.
SYNC_READ_OVERHEAD = 8
#: SYNC_WRITE bytes besides the servos' data: the same, with the data length.
SYNC_WRITE_OVERHEAD = 8
#: Goal position: 2 bytes per servo.
GOAL_BYTES = 2
#: Wait for the answers to a read asked ahead, before and after the measured cycles [s].
SETTLE_S = 0.01


@dataclass(frozen=True)
class BusBenchOptions:
    """What ``armd bench bus`` runs.

    Attributes:
        robot: the robot whose ``[bus]`` the emulator puts on the pty (default so101).
        cycles: measured cycles per client.
        warmup: cycles run first and not measured.
        rate: cycles per second [Hz]; None: the robot's loop rate; 0: back to back.
    """

    robot: str = "so101"
    cycles: int = 3000
    warmup: int = 200
    rate: float | None = None

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> BusBenchOptions:
        """From ``armd bench bus``'s parsed command line."""
        return cls(robot=ns.robot, cycles=ns.cycles, warmup=ns.warmup, rate=ns.rate)


@dataclass(frozen=True)
class BusRow:
    """One client's measured cycles.

    Attributes:
        client: ``armd`` (``read_ahead`` lead), ``armd-in-tick``, ``armd-tick-ahead`` or ``sdk``.
        wall: each cycle's wall time [s].
        software: each cycle's CPU time on the calling thread [s].
        wire_bytes: bytes on the wire over all measured cycles, both ways.
        minimum_bytes: the least the protocol needs for the same reads and writes.
        late: replies that missed their deadline: armd asks again (bytes beyond the
            minimum), the SDK's cycle fails.
        age: each cycle's reading's age when the cycle took it: from its request
            to the cycle's start (0: asked in the cycle) [s].
    """

    client: str
    wall: FloatArray
    software: FloatArray
    wire_bytes: int
    minimum_bytes: int
    late: int
    age: FloatArray

    def percentile_us(self, series: str, q: float) -> float:
        """Percentile ``q`` of ``wall``, ``software`` or ``age`` [µs]."""
        values: FloatArray = getattr(self, series)
        return float(np.percentile(values, q) * 1e6)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``armd bench bus``'s options."""
    defaults = BusBenchOptions()
    parser.add_argument("--robot", default=defaults.robot,
                        help=f"robot whose [bus] is emulated (default {defaults.robot})")
    parser.add_argument("--cycles", type=_positive, default=defaults.cycles,
                        help=f"measured cycles per client (default {defaults.cycles})")
    parser.add_argument("--warmup", type=_positive, default=defaults.warmup,
                        help=f"cycles run first, not measured (default {defaults.warmup})")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="cycles per second (default: the robot's loop rate; 0: back to "
                             "back)")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not a count >= 1")
    return value


def minimum_cycle_bytes(servos: int, read_length: int) -> int:
    """The least bytes one cycle needs [bytes].

    A SYNC_READ of ``read_length`` bytes from each of ``servos`` and their
    replies, and a SYNC_WRITE of every goal.
    """
    read = SYNC_READ_OVERHEAD + servos + servos * (STATUS_OVERHEAD + read_length)
    write = SYNC_WRITE_OVERHEAD + servos * (1 + GOAL_BYTES)
    return read + write


def run_bus_bench(options: BusBenchOptions, stream: TextIO = sys.stdout) -> list[BusRow]:
    """Run armd's cycles, then the SDK's, on one emulated bus; print the report."""
    robot = load_robot(options.robot)
    if robot.bus is None or robot.bus.protocol != "sts":
        raise SystemExit(f"armd bench bus: {robot.name} has no STS [bus] to emulate")
    ids = list(robot.bus.ids)
    print(_environment(options, robot), file=stream, flush=True)
    rows = []
    period = 0.0 if options.rate == 0 else 1.0 / (options.rate or robot.rate)
    with EmulatorProcess(ids) as bus:
        for mode in READ_AHEAD:
            mode_robot = replace(robot, bus=replace(robot.bus, read_ahead=mode))
            rows.append(asyncio.run(_armd_cycles(bus, mode_robot, options, period)))
        rows.append(asyncio.run(_armd_warm_cycles(bus, robot, options)))
        sdk = _sdk_cycles(bus, ids, options, period)
    notes = [] if isinstance(sdk, BusRow) else [sdk]
    rows += [sdk] if isinstance(sdk, BusRow) else []
    if period > 0:
        notes.append(_idle_penalty(period))
    print(format_report(rows, len(ids), notes), file=stream, flush=True)
    return rows


def _idle_penalty(period: float, samples: int = 300) -> str:
    """What this machine charges code for sleeping between ticks, measured on a fixed workload.

    A CPU left idle for a tick (a VM's halted vCPU, a core clocked down, caches
    taken by others) runs the next code slower: every row's software time
    pays this, the SDK's too.  The workload is the same in every armd version
    (a status block's unpack and a few array operations), so it is a baseline
    to read the software times against.
    """
    layout = struct.Struct("<" + "5BHHHB" * 6)
    block = layout.pack(*[x for k in range(6) for x in (255, 255, k + 1, 8, 0, 2048, 16, 32, 0)])
    offset = np.full(6, 2048.0)

    def workload() -> float:
        started = time.thread_time()
        fields = layout.unpack(block)
        for k in range(6):
            sum(block[k * 12 + 2:k * 12 + 11])
        ticks = np.array(fields[5::9], dtype=float)
        np.rint((ticks - offset) * 0.0015 / 0.0015 + offset).astype(int).tolist()
        return time.thread_time() - started

    hot = [workload() for _ in range(samples)]
    idle = []
    for _ in range(samples):
        time.sleep(period)
        idle.append(workload())
    hot_us, idle_us = (float(np.median(x)) * 1e6 for x in (hot, idle))
    return (f"this machine: a fixed workload takes {hot_us:.1f} us of CPU back to back and "
            f"{idle_us:.1f} us right after {period * 1e3:g} ms idle ({idle_us / hot_us:.1f}x): "
            f"paced rows pay that on all their code, {WARM} does not")


def _goals(robot: Robot, cycle: int) -> FloatArray:
    """A slow sine about home on every joint [rad]."""
    goals: FloatArray = np.asarray(robot.home, dtype=float) + 0.2 * math.sin(cycle * 0.01)
    return goals


#: Each ``[bus] read_ahead`` mode's row.
CLIENTS = {"lead": "armd", "off": "armd-in-tick", "tick": "armd-tick-ahead"}
#: The row of armd's cycles on a warm CPU (its software time, without the idle penalty).
WARM = "armd-warm"


async def _armd_cycles(bus: EmulatorProcess, robot: Robot, options: BusBenchOptions,
                       period: float) -> BusRow:
    backend = BusBackend(robot, bus.port, nominal_calibration(robot))
    await backend.connect()
    asking = _timed(backend)
    zero = np.zeros(robot.dof)
    wall, cpu, age = (np.empty(options.cycles) for _ in range(3))
    assert robot.bus is not None
    grid = time.monotonic()
    try:
        for k in range(options.warmup + options.cycles):
            await asyncio.sleep(_until(grid, k, period))
            if k == options.warmup:
                await asyncio.sleep(SETTLE_S)  # a read asked ahead is answered: counted before
                before, timeouts = sum(bus.traffic()), backend.client.timeouts
            started, spent = time.monotonic(), time.thread_time()
            ahead = backend.asked_ahead
            await backend.read(grid + k * period)
            await backend.write(_goals(robot, k), zero)
            if k >= options.warmup:
                i = k - options.warmup
                cpu[i] = time.thread_time() - spent + asking.take()
                wall[i] = time.monotonic() - started
                age[i] = 0.0 if ahead is None else started - ahead.sent
            asking.take()
        await asyncio.sleep(SETTLE_S)  # the last cycle's read asked ahead: counted
        wire = sum(bus.traffic()) - before
        late = backend.client.timeouts - timeouts
    finally:
        backend.close()
    minimum = _minimum_bytes(robot, options, robot.bus.read_ahead != "off" and period > 0)
    return BusRow(CLIENTS[robot.bus.read_ahead], wall, cpu, wire, minimum, late, age)


async def _armd_warm_cycles(bus: EmulatorProcess, robot: Robot,
                            options: BusBenchOptions) -> BusRow:
    """Cycles of armd's code on a warm CPU: each starts once its answers are in the port.

    ``read_ahead = "tick"`` (the next cycle's SYNC_READ goes out with the goals);
    between cycles the bench spins, never sleeping, until the emulator's answers
    are all in the port (``FIONREAD`` on a second descriptor of the pty), outside
    the measured time.  So a cycle's time is what armd's code and the port's
    system calls cost, without the machine's penalty for waking from idle.
    """
    assert robot.bus is not None
    robot = replace(robot, bus=replace(robot.bus, read_ahead="tick"))
    backend = BusBackend(robot, bus.port, nominal_calibration(robot))
    await backend.connect()
    probe = os.open(bus.port, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    zero = np.zeros(robot.dof)
    wall, cpu = np.empty(options.cycles), np.empty(options.cycles)
    try:
        for k in range(options.warmup + options.cycles + 1):
            pending = backend.asked_ahead
            if pending is not None:
                _spin_until_waiting(probe, pending.size, pending.deadline)
            if k == options.warmup:
                before, timeouts = sum(bus.traffic()), backend.client.timeouts
            if k == options.warmup + options.cycles:
                break  # the last cycle's read asked ahead is in: counted
            started, spent = time.monotonic(), time.thread_time()
            await backend.read(started)
            await backend.write(_goals(robot, k), zero)
            if k >= options.warmup:
                i = k - options.warmup
                cpu[i], wall[i] = time.thread_time() - spent, time.monotonic() - started
        wire = sum(bus.traffic()) - before
        late = backend.client.timeouts - timeouts
    finally:
        os.close(probe)
        backend.close()
    minimum = _minimum_bytes(robot, options, True)
    return BusRow(WARM, wall, cpu, wire, minimum, late, np.zeros(options.cycles))


def _spin_until_waiting(fd: int, size: int, deadline: float) -> None:
    """Busy-wait until ``size`` bytes wait in the port ``fd`` reads, or ``deadline`` passes."""
    count = array.array("i", [0])
    while time.monotonic() < deadline:
        fcntl.ioctl(fd, termios.FIONREAD, count)
        if count[0] >= size:
            return


class _AskTimer:
    """The CPU time of the backend's sends of SYNC_READs ahead of their ticks."""

    def __init__(self) -> None:
        self.spent = 0.0

    def take(self) -> float:
        """The CPU time since the last take [s]."""
        spent, self.spent = self.spent, 0.0
        return spent


def _timed(backend: BusBackend) -> _AskTimer:
    """Count the CPU time of ``backend``'s ``read_ahead = "lead"`` sends (its timer's callback)."""
    timer, ask = _AskTimer(), backend._ask

    def timed_ask() -> None:
        started = time.thread_time()
        ask()
        timer.spent += time.thread_time() - started

    backend._ask = timed_ask  # type: ignore[method-assign]
    return timer


def _minimum_bytes(robot: Robot, options: BusBenchOptions, ahead: bool) -> int:
    """The least bytes of the measured cycles, health reads counted where they fall."""
    assert robot.bus is not None
    reads = {FAST_READ: 0, HEALTH_READ: 0}
    # the backend counts its bus cycles from 1 and reads health every health_every of them;
    # asked ahead, the reads counted are each one cycle later
    first = options.warmup + 1 + ahead
    for cycle in range(first, first + options.cycles):
        reads[HEALTH_READ if cycle % robot.bus.health_every == 0 else FAST_READ] += 1
    return sum(n * minimum_cycle_bytes(robot.dof, length) for length, n in reads.items())


class EmulatorProcess:
    """A :class:`~armd.bus.emulator.VirtualBus` in a process of its own.

    Offers what the bench uses of it: :attr:`port` and :meth:`traffic`.

    Args:
        ids: the servo ids, every servo at the middle of its turn.
    """

    def __init__(self, ids: list[int]) -> None:
        context = multiprocessing.get_context("spawn")
        self._pipe, child = context.Pipe()
        self._process = context.Process(target=_serve_bus, args=(ids, child), daemon=True)

    def __enter__(self) -> EmulatorProcess:
        self._process.start()
        self.port: str = self._pipe.recv()
        return self

    def __exit__(self, *exc: object) -> None:
        self._pipe.send("stop")
        self._process.join(10)

    def traffic(self) -> tuple[int, int]:
        """Bytes on the wire so far: (sent by the client, sent by the servos)."""
        self._pipe.send("traffic")
        sent, answered = self._pipe.recv()
        return int(sent), int(answered)


def _serve_bus(ids: list[int], pipe: Any) -> None:
    """The emulator process: serve the bus, answer the bench's questions until told to stop."""
    with VirtualBus(ids, initial_ticks=dict.fromkeys(ids, 2048)) as bus:
        pipe.send(bus.port)
        while pipe.recv() == "traffic":
            pipe.send(bus.traffic())


def _until(grid: float, k: int, period: float) -> float:
    """Time left until cycle ``k``'s start on the grid from ``grid`` [s, monotonic] (0: late)."""
    return max(0.0, grid + k * period - time.monotonic())


def _sdk_cycles(bus: EmulatorProcess, ids: list[int], options: BusBenchOptions,
                period: float) -> BusRow | str:
    """The SDK's cycles, or why they could not run."""
    try:
        import scservo_sdk as scs
    except ImportError:
        return "sdk baseline skipped: scservo_sdk is not importable (pip install feetech-servo-sdk)"
    port = scs.PortHandler(bus.port)
    if not port.openPort():
        return f"sdk baseline skipped: it could not open {bus.port}"
    packets = scs.PacketHandler(0)
    position = feetech.REGISTERS["present_position"].address
    goal = feetech.REGISTERS["goal_position"].address
    reader = scs.GroupSyncRead(port, packets, position, FAST_READ)
    for servo_id in ids:
        reader.addParam(servo_id)
    writer = scs.GroupSyncWrite(port, packets, goal, GOAL_BYTES)
    wall, cpu = np.empty(options.cycles), np.empty(options.cycles)
    failed = 0
    grid = time.monotonic()
    try:
        for k in range(options.warmup + options.cycles):
            time.sleep(_until(grid, k, period))
            if k == options.warmup:
                before, failed = sum(bus.traffic()), 0
            started, spent = time.monotonic(), time.thread_time()
            target = 2048 + round(200 * math.sin(k * 0.01))
            failed += not _sdk_cycle(scs, reader, writer, ids, position, target)
            if k >= options.warmup:
                i = k - options.warmup
                cpu[i], wall[i] = time.thread_time() - spent, time.monotonic() - started
        wire = sum(bus.traffic()) - before
    finally:
        port.closePort()
    minimum = options.cycles * minimum_cycle_bytes(len(ids), FAST_READ)
    return BusRow("sdk", wall, cpu, wire, minimum, failed, np.zeros(options.cycles))


def _sdk_cycle(scs: Any, reader: Any, writer: Any, ids: list[int], position: int,
               target: int) -> bool:
    """One cycle as Feetech's sync examples write it; False if its read failed."""
    read = bool(reader.txRxPacket() == scs.COMM_SUCCESS)
    for servo_id in ids:
        reader.getData(servo_id, position, 2)
    for servo_id in ids:
        writer.addParam(servo_id, [scs.SCS_LOBYTE(target), scs.SCS_HIBYTE(target)])
    writer.txPacket()
    writer.clearParam()
    return read


def _environment(options: BusBenchOptions, robot: Robot) -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    servos = robot.dof
    return (f"python {platform.python_version()}, {os.cpu_count()} cpus, load {load}\n"
            f"armd bench bus: {robot.name}'s {servos} STS3215 servos on the emulator (a pty, "
            f"in a process of its own), "
            f"{options.cycles} cycles per client after {options.warmup}, "
            f"{_pace(options, robot)}; a cycle = one "
            f"SYNC_READ of {FAST_READ} bytes from present_position (armd: {HEALTH_READ} every "
            f"health_every cycles) + one SYNC_WRITE of goal_position; software = CPU time of "
            f"the calling thread; bytes as the emulator counts them")


def _pace(options: BusBenchOptions, robot: Robot) -> str:
    if options.rate == 0:
        return "back to back"
    return f"one every {1e3 / (options.rate or robot.rate):g} ms (a tick)"


def format_report(rows: list[BusRow], servos: int, notes: list[str]) -> str:
    """The table, the byte counts, the ratio and the goals."""
    header = (f"{'client':<16}{'cycle p50':>11}{'p99':>9}{'software p50':>14}{'p99':>9}"
              f"{'age p50':>9}{'bytes/cycle':>13}{'minimum':>9}")
    units = f"{'':<16}{'[us]':>11}{'[us]':>9}{'[us]':>14}{'[us]':>9}{'[us]':>9}"
    lines = ["", header, units, "-" * len(header)]
    for r in rows:
        n = len(r.wall)
        if r.late:
            notes = [*notes, f"{r.client}: {r.late} replies missed their deadline"]
        lines.append(f"{r.client:<16}{r.percentile_us('wall', 50):>11.1f}"
                     f"{r.percentile_us('wall', 99):>9.1f}{r.percentile_us('software', 50):>14.1f}"
                     f"{r.percentile_us('software', 99):>9.1f}{r.percentile_us('age', 50):>9.0f}"
                     f"{r.wire_bytes / n:>13.1f}{r.minimum_bytes / n:>9.1f}")
    lines += ["", *notes] if notes else []
    by = {r.client: r for r in rows}
    verdicts = []
    sdk = by.get("sdk")
    for name in (*CLIENTS.values(), WARM):
        armd = by.get(name)
        if armd is None:
            continue
        software = armd.percentile_us("software", 50)
        if name in ("armd", WARM):  # the default as it runs, and its code alone
            how = "its code on a warm CPU" if name == WARM else "as run, waking included"
            verdicts.append((f"{name} software p50 {software:.1f} us <= "
                             f"{SOFTWARE_GOAL * 1e6:g} us for {servos} servos ({how})",
                             software <= SOFTWARE_GOAL * 1e6))
        late = f" ({armd.late} late replies asked again)" if armd.late else ""
        verdicts.append((f"{name} bytes {armd.wire_bytes} == protocol minimum "
                         f"{armd.minimum_bytes}{late}", armd.wire_bytes == armd.minimum_bytes))
        if sdk is None or name == WARM:  # the warm cycles' time leaves the bus's wait out
            continue
        ratio = sdk.percentile_us("wall", 50) / max(armd.percentile_us("wall", 50), 1e-9)
        lines.append(f"sdk/{name} cycle p50: {sdk.percentile_us('wall', 50):.1f} / "
                     f"{armd.percentile_us('wall', 50):.1f} us = {ratio:.2f}x; software "
                     f"{sdk.percentile_us('software', 50):.1f} / {software:.1f} us")
        verdicts.append((f"sdk/{name} cycle p50 {ratio:.2f}x >= {RATIO_GOAL:g}x",
                         ratio >= RATIO_GOAL))
    lines += [""] + [f"{'PASS' if passed else 'MISS'}  {text}" for text, passed in verdicts]
    lines.append("(informational: timing on shared VMs is noisy; the exit code is 0 regardless; "
                 "a real 1 Mbaud bus adds 10 us per byte to every cycle)")
    return "\n".join(lines)

