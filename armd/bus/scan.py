"""``armd scan``: which serial ports exist, and which servos answer on them.

The first thing to run when "the arm does not move".  For each port, the
common baud rates are tried in turn, fastest first; at each rate every id of
the list is pinged with a short deadline, and the scan of the port stops at
the first rate where any servo answers (a pseudo-terminal, such as the
emulator's, answers at any rate, so it is found at the first one).  Every
servo that answers is asked for its model, position, voltage, temperature and
error bits.

:func:`scan_port` and :func:`list_ports` return data; :func:`main` prints it.
"""

from __future__ import annotations

import argparse
import asyncio
import grp
import os
import stat
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from armd.bus import feetech
from armd.bus.client import BusClient
from armd.bus.feetech import MODELS, PROTOCOLS, STS, Protocol, ServoError
from armd.errors import BusError, ConfigError

#: Baud rates tried, in order, when none is given [bit/s].
DEFAULT_BAUDS = (1_000_000, 500_000, 115_200, 57_600)
#: Ids pinged when none are given.
DEFAULT_IDS = tuple(range(21))
#: Time a ping may take to be answered (return delay, adapter latency) [s].
DEFAULT_TIMEOUT = 0.02
#: Once a servo answered, silent ids are pinged again with this many times the timeout.
SLOW_REPLY = 5
#: ... but never more than this [s] (unless the timeout itself is longer).
SLOW_REPLY_CAP = 0.1

Print = Callable[[str], None]
NO_ERROR = ServoError(0)


@dataclass(frozen=True)
class ServoInfo:
    """What one servo said about itself.

    Attributes:
        servo_id: its bus id.
        model_number: the model-number register (None if it could not be read).
        position: present position [ticks] (None if unread).
        voltage: supply voltage [V] (None if unread).
        temperature: internal temperature [°C] (None if unread).
        errors: error bits of its status packets.
        note: what went wrong reading it, if anything.
    """

    servo_id: int
    model_number: int | None = None
    position: int | None = None
    voltage: float | None = None
    temperature: int | None = None
    errors: ServoError = NO_ERROR
    note: str = ""

    @property
    def model(self) -> str:
        """The model's name (``STS3215``), or its number when unknown."""
        return model_name(self.model_number)


@dataclass(frozen=True)
class PortScan:
    """The result of scanning one port.

    Attributes:
        port: the device.
        baud: the rate servos answered at [bit/s], or None.
        servos: those that answered, by id.
        tried: the rates tried, in order [bit/s].
        error: why the port could not be scanned (cannot open it...), or "".
        pty: the port is a pseudo-terminal (answers at any baud rate).
    """

    port: str
    baud: int | None
    servos: tuple[ServoInfo, ...] = ()
    tried: tuple[int, ...] = ()
    error: str = ""
    pty: bool = False

    @property
    def ids(self) -> tuple[int, ...]:
        """Ids of the servos that answered."""
        return tuple(s.servo_id for s in self.servos)


@dataclass(frozen=True)
class PortInfo:
    """A serial port found on this machine, and whether this user may open it.

    Attributes:
        device: its path.
        description: what the adapter calls itself.
        vid_pid: USB vendor:product id (``1a86:55d3``), or "".
        access: this user may read and write it.
        group: the group that owns the device, or "".
        in_group: this user is in that group.
    """

    device: str
    description: str
    vid_pid: str = ""
    access: bool = True
    group: str = ""
    in_group: bool = True

    def hint(self) -> str:
        """What to do about permissions, or ""."""
        if self.access:
            return ""
        if self.group and not self.in_group:
            return (f"no permission: add yourself to group {self.group!r} "
                    f"(sudo usermod -aG {self.group} $USER), then log out and in")
        return "no permission to open it (check its mode, or a udev rule)"


def model_name(number: int | None) -> str:
    """A model number as a name; a byte-swapped known number is named with its protocol.

    An SCS servo read as STS (or the other way round) shows its model number
    with the bytes swapped, so that case is recognised and said.
    """
    if number is None:
        return "?"
    if number in MODELS:
        return MODELS[number]
    swapped = int.from_bytes(number.to_bytes(2, "little"), "big")
    if swapped in MODELS:
        return f"{MODELS[swapped]}? (bytes swapped: wrong --protocol)"
    return f"unknown ({number})"


# -- ports -------------------------------------------------------------------


def list_ports() -> list[PortInfo]:
    """The serial ports of this machine (USB adapters, built-in UARTs)."""
    from serial.tools import list_ports as lp  # deferred: walks sysfs

    found = []
    for port in sorted(lp.comports(), key=lambda p: p.device):
        vid_pid = f"{port.vid:04x}:{port.pid:04x}" if port.vid is not None else ""
        description = port.description if port.description != "n/a" else ""
        found.append(PortInfo(port.device, description, vid_pid, *_permissions(port.device)))
    return found


def _permissions(device: str) -> tuple[bool, str, bool]:
    """(may this user open it, its group, is the user in that group)."""
    access = os.access(device, os.R_OK | os.W_OK)
    try:
        gid = os.stat(device).st_gid
        group = grp.getgrgid(gid).gr_name
    except (OSError, KeyError):
        return access, "", True
    return access, group, gid in os.getgroups() or os.getegid() == gid


def is_pty(port: str) -> bool:
    """True if ``port`` is a pseudo-terminal (the emulator's, for example)."""
    path = os.path.realpath(port)
    if path.startswith("/dev/pts/"):
        return True
    try:
        mode = os.stat(path).st_rdev
        return stat.S_ISCHR(os.stat(path).st_mode) and 136 <= os.major(mode) <= 143
    except OSError:
        return False


# -- scanning ------------------------------------------------------------------


async def scan_port(port: str, bauds: Sequence[int] = DEFAULT_BAUDS,
                    ids: Sequence[int] = DEFAULT_IDS, protocol: Protocol = STS,
                    timeout: float = DEFAULT_TIMEOUT) -> PortScan:
    """Find the servos on one port.

    Args:
        port: the serial device.
        bauds: rates to try, in order [bit/s]; the scan stops at the first
            rate at which any servo answers.
        ids: servo ids to ping.
        protocol: STS or SCS (the byte order of the values read).
        timeout: how long each ping waits for its answer [s].

    Returns:
        What answered; ``error`` says why the port could not be opened.
    """
    pty, tried = is_pty(port), []
    for baud in bauds:
        tried.append(baud)
        bus = BusClient(port, baud, protocol, latency=timeout, retries=0)
        try:
            await bus.open()
        except BusError as exc:
            return PortScan(port, None, tried=tuple(tried), error=str(exc), pty=pty)
        try:
            found = await _ping_all(bus, ids)
            if found:
                servos = [await _describe(bus, i, found[i]) for i in sorted(found)]
                return PortScan(port, baud, tuple(servos), tuple(tried), pty=pty)
        except BusError as exc:
            return PortScan(port, None, tried=tuple(tried), error=str(exc), pty=pty)
        finally:
            bus.close()
    return PortScan(port, None, tried=tuple(tried), pty=pty)


async def _ping_all(bus: BusClient, ids: Sequence[int]) -> dict[int, ServoError]:
    """Ping each id; once one answered, ping the silent ones again, waiting longer.

    The second pass (:data:`SLOW_REPLY` times the deadline, at most
    :data:`SLOW_REPLY_CAP`) finds a servo whose reply was late (a slow
    adapter, a busy host) without slowing the common case, where nothing
    answers at a wrong baud rate.
    """
    found: dict[int, ServoError] = {}
    latency = bus.latency
    try:
        for attempt in range(2):
            for servo_id in ids:
                if servo_id in found:
                    continue
                try:
                    found[servo_id] = (await bus.ping(servo_id)).error
                except TimeoutError:
                    continue
            if not found or attempt:
                break
            bus.latency = max(latency, min(latency * SLOW_REPLY, SLOW_REPLY_CAP))
    finally:
        bus.latency = latency
    return found


async def _describe(bus: BusClient, servo_id: int, errors: ServoError) -> ServoInfo:
    """Read model, position, voltage and temperature of a servo that answered a ping."""
    bus.retries = 2
    values: dict[str, int] = {}
    notes = []
    for first, length in (("model_number", 2), ("present_position", 8)):
        try:
            block, status = await bus.read(servo_id, first, length)
        except BusError as exc:
            notes.append(f"cannot read {first}: {exc}")
            continue
        values.update(block)
        errors |= status.error
    bus.retries = 0
    voltage = values.get("present_voltage")
    return ServoInfo(servo_id, values.get("model_number"), values.get("present_position"),
                     None if voltage is None else voltage / 10,
                     values.get("present_temperature"), errors, "; ".join(notes))


async def scan(ports: Sequence[str], bauds: Sequence[int] = DEFAULT_BAUDS,
               ids: Sequence[int] = DEFAULT_IDS, protocol: Protocol = STS,
               timeout: float = DEFAULT_TIMEOUT) -> list[PortScan]:
    """:func:`scan_port` on each port in turn (one bus adapter at a time)."""
    return [await scan_port(p, bauds, ids, protocol, timeout) for p in ports]


# -- printing ------------------------------------------------------------------

HEADERS = ("port", "baud", "id", "model", "position [ticks]", "voltage [V]",
           "temperature [C]", "errors")


def table(rows: Sequence[Sequence[str]], headers: Sequence[str]) -> str:
    """Rows of text as aligned columns under ``headers``."""
    widths = [max(len(str(c)) for c in column) for column in zip(headers, *rows, strict=True)]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
             for row in (headers, *rows)]
    return "\n".join(lines)


def servo_rows(results: Sequence[PortScan]) -> list[list[str]]:
    """One row per servo that answered."""
    rows = []
    for result in results:
        for s in result.servos:
            errors = s.errors.describe() + (f" ({s.note})" if s.note else "")
            rows.append([result.port, str(result.baud), str(s.servo_id), s.model,
                         _text(s.position), _text(s.voltage, "{:.1f}"),
                         _text(s.temperature), errors])
    return rows


def _text(value: float | None, form: str = "{}") -> str:
    return "?" if value is None else form.format(value)


def print_ports(ports: Sequence[PortInfo], out: Print) -> None:
    """The serial ports of the machine, with permission hints."""
    if not ports:
        out("no serial ports found: is the USB adapter plugged in? (see `dmesg | tail`, "
            "`lsusb`)")
        return
    out("serial ports:")
    for p in ports:
        vid = f" [{p.vid_pid}]" if p.vid_pid else ""
        hint = p.hint()
        out(f"  {p.device}: {p.description or 'no description'}{vid}"
            + (f" - {hint}" if hint else ""))


def print_results(results: Sequence[PortScan], ids: Sequence[int], out: Print) -> None:
    """The table of servos found, per-port notes, and advice when nothing answered."""
    for r in results:
        if r.error:
            out(f"{r.port}: {r.error}")
        elif r.baud is None:
            out(f"{r.port}: no servo answered {_ids_phrase(ids)} at "
                f"{', '.join(str(b) for b in r.tried)} baud")
        elif r.pty:
            out(f"{r.port}: a pseudo-terminal: it answers at any baud rate, so the scan "
                f"stopped at the first rate tried ({r.baud})")
    rows = servo_rows(results)
    if rows:
        out(table(rows, HEADERS))
        return
    out("nothing answered. Check:\n"
        "  - power: the servos need their own supply (the USB cable does not power them);\n"
        "  - baud rate: try --baud with the rate the servos were set to;\n"
        "  - ids: try --ids 0-253 if the servos were renumbered;\n"
        "  - adapter: the right port, data wire to the bus, a shared ground;\n"
        "  - permissions: can this user open the port (group dialout)?")


def compare(results: Sequence[PortScan], expected: Sequence[int]) -> tuple[list[int], list[int]]:
    """(ids the robot's bus map expects that no port had, ids found that it does not expect)."""
    found = {i for r in results for i in r.ids}
    missing = [i for i in expected if i not in found]
    extra = sorted(found - set(expected))
    return missing, extra


def _ids_phrase(ids: Sequence[int]) -> str:
    """``id 4`` or ``ids 1..6``."""
    return f"{'id' if len(ids) == 1 else 'ids'} {_ids_text(ids)}"


def _ids_text(ids: Sequence[int]) -> str:
    ordered = sorted(ids)
    if len(ordered) > 2 and ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"{ordered[0]}..{ordered[-1]}"
    return ",".join(str(i) for i in ordered)


# -- command line ----------------------------------------------------------------


def parse_ids(text: str) -> list[int]:
    """``1-6,10`` -> [1, 2, 3, 4, 5, 6, 10].

    Raises:
        argparse.ArgumentTypeError: not ids in 0..253.
    """
    ids: list[int] = []
    try:
        for part in text.split(","):
            low, _, high = part.partition("-")
            ids += range(int(low), int(high or low) + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"ids must look like 1-6,10, got {text!r}") from None
    if not ids or not all(0 <= i <= feetech.MAX_ID for i in ids):
        raise argparse.ArgumentTypeError(f"ids must be in 0..{feetech.MAX_ID}, got {text!r}")
    return ids


def parser() -> argparse.ArgumentParser:
    """``armd scan``'s command line."""
    p = argparse.ArgumentParser(
        prog="armd scan", description="List serial ports and find the Feetech servos that "
        "answer on them: id, model, position, voltage, temperature, errors.")
    p.add_argument("--port", action="append", default=[], metavar="PORT",
                   help="port to scan (repeatable; default: every serial port found)")
    p.add_argument("--baud", type=int, action="append", metavar="BAUD",
                   help="baud rate to try (repeatable; default: "
                   f"{', '.join(str(b) for b in DEFAULT_BAUDS)}, stopping at the first "
                   "that answers)")
    p.add_argument("--ids", type=parse_ids, default=list(DEFAULT_IDS),
                   help="ids to ping, e.g. 1-6,10 (default 0-20)")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default=None,
                   help="sts (STS3215...) or scs (default: the robot's, else sts)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT * 1000, metavar="MS",
                   help=f"wait per ping [ms] (default {DEFAULT_TIMEOUT * 1000:g})")
    p.add_argument("--robot", help="compare the ids found with this robot's bus map")
    return p


def main(argv: Sequence[str] | None = None, out: Print = print) -> int:
    """``armd scan``: exit 0 if any servo answered, 1 if none did."""
    ns = parser().parse_args(argv)
    expected, protocol_name = _robot_bus(ns.robot)
    protocol = PROTOCOLS[ns.protocol or protocol_name]
    ports = ns.port
    if not ports:
        found = list_ports()
        print_ports(found, out)
        ports = [p.device for p in found]
        if not ports:
            return 1
    ids = sorted(set(ns.ids) | set(expected or ()))
    results = asyncio.run(scan(ports, ns.baud or DEFAULT_BAUDS, ids, protocol,
                               ns.timeout / 1000))
    print_results(results, ids, out)
    if expected is not None:
        _print_comparison(results, expected, ns.robot, out)
    return 0 if any(r.servos for r in results) else 1


def _robot_bus(name: str | None) -> tuple[tuple[int, ...] | None, str]:
    """(the robot's servo ids or None, its protocol name)."""
    if name is None:
        return None, "sts"
    from armd.robot import load_robot  # deferred: loads the model (Pinocchio)

    robot = load_robot(name)
    if robot.bus is None:
        raise ConfigError(f"robot {robot.name!r} has no [bus] table: nothing to compare")
    if robot.bus.protocol not in PROTOCOLS:
        raise ConfigError(f"robot {robot.name!r} drives {robot.bus.protocol!r} servos, which "
                          f"do not answer; scan knows {', '.join(sorted(PROTOCOLS))}")
    return robot.bus.ids, robot.bus.protocol


def _print_comparison(results: Sequence[PortScan], expected: Sequence[int], robot: str,
                      out: Print) -> None:
    missing, extra = compare(results, expected)
    if not missing and not extra:
        out(f"all {len(expected)} servos of {robot}'s bus map answered: "
            f"{_ids_phrase(expected)}")
        return
    if missing:
        out(f"missing: {robot}'s bus map expects {_ids_phrase(missing)}, which did not "
            "answer (cable, power, or an id/baud not yet set on a new servo)")
    if extra:
        out(f"extra: {_ids_phrase(extra)} answered but {'is' if len(extra) == 1 else 'are'} "
            f"not in {robot}'s bus map "
            f"({_ids_text(expected)})")


if __name__ == "__main__":
    sys.exit(main())
