"""``armd doctor``: is this machine ready to run armd on a real arm, and what to fix.

Each check is a function of the :class:`Context` (the command line) that
returns :class:`Result` records: a level (OK, WARN, FAIL), what was found and
how to fix it, a command to run where there is one.  The printed lines, the
``--json`` output and the exit code (0 without a FAIL, 1 with one) are all
derived from those records, so tests call the checks directly.

The checks, in order: Python and the packages armd imports, the timerfd clock,
the robot definition; the serial ports (permissions, the USB adapter, the FTDI
latency timer, the ``/dev/armd-bus`` udev link); real-time limits (advice
only: armd runs without real-time scheduling, but ``chrt -f 50 armd ...``
needs them); the daemon over zenoh; the arm's calibration; with ``--scan``,
the servos that answer on the bus.

The sysfs, procfs and /dev roots are options (hidden from ``--help``) so tests
can feed fake trees: the FTDI latency timer, the CPU governor.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import enum
import functools
import grp
import importlib
import importlib.metadata
import json
import os
import pwd
import resource
import socket
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from armd.bus.calibration import Calibration
    from armd.bus.scan import PortScan
    from armd.robot import Robot

__all__ = ["CHECKS", "Context", "Level", "Result", "exit_code", "main", "render", "run_checks"]

#: The daemon's default robot (``armd --robot``), so ``armd doctor`` right after the
#: quick start checks the daemon the quick start started.
DEFAULT_ROBOT = "desk6"
#: Backends that drive no servos, so use no calibration.
NO_CALIBRATION_BACKENDS = ("sim", "mock")
#: How long the daemon may take to answer, and a state sample to arrive [s].
DEFAULT_TIMEOUT = 2.0
#: Groups that own serial devices (Debian/Ubuntu/Fedora, Arch).
SERIAL_GROUPS = ("dialout", "uucp")
#: The udev link a rule may give the arm's adapter.
BUS_LINK = "armd-bus"
#: (module, distribution) of each package armd imports.
PACKAGES = (
    ("zenoh", "eclipse-zenoh"), ("numpy", "numpy"), ("pinocchio", "pin"),
    ("ruckig", "ruckig"), ("mujoco", "mujoco"), ("msgpack", "msgpack"),
    ("serial", "pyserial"), ("serial_asyncio", "pyserial-asyncio"),
)
#: USB vendor:product ids of common servo-bus adapters.
ADAPTERS = {
    "0403:6001": "FTDI FT232R", "0403:6010": "FTDI FT2232", "0403:6011": "FTDI FT4232",
    "0403:6014": "FTDI FT232H", "0403:6015": "FTDI FT-X",
    "1a86:7523": "CH340", "1a86:5523": "CH341", "1a86:55d3": "CH343 (Feetech/Waveshare board)",
    "1a86:55d4": "CH9102", "10c4:ea60": "CP210x", "10c4:ea70": "CP2105",
}
#: A loop missing more than this fraction of its ticks is worth a warning.
MISSED_WARN = 0.01
#: FTDI latency timers up to this are fine [ms].
LATENCY_OK_MS = 2
UDEV_LATENCY_RULE = ('ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", '
                     'ATTR{latency_timer}="1"')
LIMITS_FILE = "/etc/security/limits.d/99-armd.conf"


class Level(enum.StrEnum):
    """How a finding stands: OK, worth a look (WARN), or in the way (FAIL)."""

    OK = "OK"
    WARN = "WARN"
    FAIL = "FAIL"


@dataclass(frozen=True)
class Result:
    """The outcome of one check.

    Attributes:
        name: what was checked (``python``, ``port /dev/ttyACM0``...).
        level: OK, WARN or FAIL.
        finding: what was found.
        fix: what to do about it (a command where possible), or "".
    """

    name: str
    level: Level
    finding: str
    fix: str = ""


@dataclass(frozen=True)
class Context:
    """What to check (the command line).

    Attributes:
        robot: robot name or robot.toml path.
        arm: the arm's name (key prefix), default the robot's name.
        port: a serial device to check (and scan), or None.
        connect: the daemon's zenoh endpoint.
        calibration: a calibration file to check instead of the arm's default.
        scan: ping the servos on the bus.
        timeout: wait for the daemon [s].
        robot_given: ``--robot`` was on the command line.
        sysfs, procfs, dev: roots of /sys, /proc and /dev (fake trees in tests).
        seen: what earlier checks found that later ones use (``backend``: the
            daemon's, once it answered); not part of the comparison.
    """

    robot: str = DEFAULT_ROBOT
    arm: str | None = None
    port: str | None = None
    connect: str = "tcp/127.0.0.1:7447"
    calibration: str | None = None
    scan: bool = False
    timeout: float = DEFAULT_TIMEOUT
    robot_given: bool = False
    sysfs: Path = Path("/sys")
    procfs: Path = Path("/proc")
    dev: Path = Path("/dev")
    seen: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False, hash=False)

    @property
    def arm_name(self) -> str:
        """The arm's name: ``--arm``, else the robot's name (or the name given)."""
        if self.arm:
            return self.arm
        robot = load(self.robot)
        return robot.name if robot is not None else Path(self.robot).stem


Check = Callable[[Context], list[Result]]


# -- python and packages ---------------------------------------------------------------


def check_python(ctx: Context) -> list[Result]:
    """The interpreter and armd's version (older Pythons cannot import this module)."""
    from armd import __version__

    version = ".".join(str(v) for v in sys.version_info[:3])
    return [Result("python", Level.OK, f"{version} ({sys.executable}), armd {__version__} "
                   f"({Path(__file__).resolve().parent})")]


def check_packages(ctx: Context) -> list[Result]:
    """Each package armd imports: importable, and its version."""
    return [_package(module, dist) for module, dist in PACKAGES]


def _package(module: str, dist: str) -> Result:
    name = f"package {module}"
    try:
        imported = importlib.import_module(module)
    except Exception as exc:  # an ImportError, or a broken native extension
        return Result(name, Level.FAIL, f"cannot import {module}: {exc}",
                      f"{sys.executable} -m pip install '{dist}' (or: pip install -e . in "
                      "the armd checkout)")
    try:
        version = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        version = str(getattr(imported, "__version__", "?"))
    return Result(name, Level.OK, f"{dist} {version}")


def check_clock(ctx: Context) -> list[Result]:
    """The timerfd clock the control loop runs on: it works, and how late it wakes."""
    try:
        lateness = asyncio.run(_clock_lateness())
    except (OSError, AttributeError, RuntimeError) as exc:
        return [Result("clock", Level.FAIL, f"the timerfd clock does not work here: {exc}",
                       "armd needs Linux timerfd (kernel >= 2.6.25); `armd --clock sleep` "
                       "runs with ~1 ms worse timing")]
    return [Result("clock", Level.OK, f"timerfd works: median wake-up {lateness:.0f} µs late "
                   "(20 ticks at 500 Hz)")]


async def _clock_lateness(ticks: int = 20, rate: float = 500.0) -> float:
    """Median lateness of ``ticks`` timerfd wake-ups [µs]."""
    from armd.clock import make_clock

    clock = make_clock(rate, "timerfd")
    try:
        clock.start()
        late = [(await clock.wait()).lateness for _ in range(ticks)]
    finally:
        clock.close()
    return statistics.median(late) * 1e6


# -- the robot -------------------------------------------------------------------------


@functools.cache
def _load(robot: str) -> tuple[Robot | None, str]:
    """(the robot, or None and why it does not load); loaded once per name."""
    from armd.errors import ArmdError
    from armd.robot import load_robot

    try:
        return load_robot(robot), ""
    except (ArmdError, OSError, ImportError) as exc:
        return None, str(exc)


def load(robot: str) -> Robot | None:
    """The robot definition ``robot`` names, or None when it does not load."""
    return _load(robot)[0]


def check_robot(ctx: Context) -> list[Result]:
    """The robot definition loads (robot.toml and its model file)."""
    robot, error = _load(ctx.robot)
    if robot is None:
        from armd.robot import known_robots

        return [Result("robot", Level.FAIL, f"{ctx.robot!r} does not load: {error}",
                       f"armd doctor --robot NAME (known: {', '.join(known_robots())}) or "
                       "--robot path/to/robot.toml")]
    bus = robot.bus
    wiring = ("no [bus] table (simulation only)" if bus is None else
              f"{bus.protocol} bus at {bus.baud} baud, ids {_ids(bus.ids)}")
    return [Result("robot", Level.OK, f"{robot.name}: {robot.dof} joints, "
                   f"{robot.rate:g} Hz, {wiring}")]


def _ids(ids: Iterable[int]) -> str:
    from armd.bus.scan import _ids_text

    return _ids_text(list(ids))


# -- serial ports ----------------------------------------------------------------------


@dataclass(frozen=True)
class Port:
    """A serial device to check.

    Attributes:
        device: its path as given or listed.
        vid_pid: USB ``vendor:product`` id, or "".
        description: what the adapter calls itself, or "".
        given: named with ``--port`` (problems with it are FAILs).
    """

    device: str
    vid_pid: str = ""
    description: str = ""
    given: bool = False

    @property
    def adapter(self) -> str:
        """The known adapter's name, or ""."""
        return ADAPTERS.get(self.vid_pid, "")


def ports(ctx: Context) -> list[Port]:
    """The ports to check: ``--port``, else every port found (and the udev link)."""
    listed = _listed_ports()
    by_path = {os.path.realpath(p.device): p for p in listed}
    if ctx.port:
        known = by_path.get(os.path.realpath(ctx.port))
        return [dataclasses.replace(known, device=ctx.port, given=True) if known
                else Port(ctx.port, given=True)]
    link = ctx.dev / BUS_LINK
    if link.exists() and os.path.realpath(link) not in by_path:
        listed.append(Port(str(link)))
    return listed


def _listed_ports() -> list[Port]:
    try:
        from armd.bus.scan import list_ports
    except ImportError:
        return []
    return [Port(p.device, p.vid_pid, p.description) for p in list_ports()]


def check_serial_group(ctx: Context) -> list[Result]:
    """Membership of the group that owns serial devices (dialout or uucp)."""
    if os.geteuid() == 0:
        return [Result("serial group", Level.OK, "running as root: any port opens (a normal "
                       "user needs group dialout)")]
    groups = [g for g in SERIAL_GROUPS if _group_exists(g)]
    if not groups:
        return [Result("serial group", Level.OK, "no dialout/uucp group on this system")]
    active = {grp.getgrgid(gid).gr_name for gid in os.getgroups() if _gid_exists(gid)}
    user = pwd.getpwuid(os.getuid()).pw_name
    if any(g in active for g in groups):
        return [Result("serial group", Level.OK, f"{user} is in group "
                       f"{next(g for g in groups if g in active)}")]
    if any(user in grp.getgrnam(g).gr_mem for g in groups):
        return [Result("serial group", Level.WARN, f"{user} was added to {groups[0]} but this "
                       "login does not have it yet", "log out and in (or run `newgrp "
                       f"{groups[0]}` in this shell)")]
    return [Result("serial group", Level.WARN, f"{user} is not in group {groups[0]}: "
                   "serial ports will not open", f"sudo usermod -aG {groups[0]} $USER, then "
                   "log out and in")]


def _group_exists(name: str) -> bool:
    try:
        grp.getgrnam(name)
    except KeyError:
        return False
    return True


def _gid_exists(gid: int) -> bool:
    try:
        grp.getgrgid(gid)
    except KeyError:
        return False
    return True


def check_ports(ctx: Context) -> list[Result]:
    """Each serial port: can this user open it, which adapter, its latency timer."""
    found = ports(ctx)
    if not found:
        return [Result("serial ports", Level.WARN, "no serial port found",
                       "plug in the bus adapter, then see `dmesg | tail` and `lsusb`")]
    results = []
    for port in found:
        results.append(_port_access(port))
        users = port_users(port.device, ctx.procfs)
        if users:
            results.append(Result(f"in use {port.device}", Level.WARN, f"open in {_users(users)}",
                                  "stop it before starting armd on this port (a port has one "
                                  "user at a time)"))
        latency = check_latency(port.device, ctx.sysfs)
        if latency is not None:
            results.append(latency)
    return results


def _port_access(port: Port) -> Result:
    name = f"port {port.device}"
    what = _describe_port(port)
    if not os.path.exists(port.device):
        return Result(name, Level.FAIL if port.given else Level.WARN, "no such device",
                      "`armd scan` lists the ports; after plugging in, `dmesg | tail` "
                      "names the new one")
    if os.access(port.device, os.R_OK | os.W_OK):
        return Result(name, Level.OK, f"{what}: this user can open it")
    level = Level.FAIL if port.given or port.adapter else Level.WARN
    return Result(name, level, f"{what}: this user cannot open it", _access_fix(port.device))


def port_users(device: str, procfs: Path) -> list[tuple[int, str]]:
    """(pid, command) of the other processes that hold ``device`` open (those we may see)."""
    target = os.path.realpath(device)
    users = []
    for fd_dir in procfs.glob("[0-9]*/fd"):
        pid = int(fd_dir.parent.name)
        if pid == os.getpid():
            continue
        try:
            held = any(os.path.realpath(fd) == target for fd in fd_dir.iterdir())
            if held:
                users.append((pid, (fd_dir.parent / "comm").read_text().strip()))
        except OSError:  # not ours to look at, or gone meanwhile
            continue
    return users


def _users(users: Sequence[tuple[int, str]]) -> str:
    return ", ".join(f"{command} (pid {pid})" for pid, command in users)


def check_port_grabbers(ctx: Context) -> list[Result]:
    """Services that take serial ports away: brltty (CH340 adapters), ModemManager (ttyACM)."""
    running = {_comm(p) for p in ctx.procfs.glob("[0-9]*/comm")}
    results = []
    if "brltty" in running:
        results.append(Result("brltty", Level.WARN, "brltty is running: it claims CH340 "
                              "adapters, whose port then vanishes", "sudo apt remove brltty "
                              "(unless you use a braille display)"))
    if "ModemManager" in running:
        results.append(Result("ModemManager", Level.WARN, "ModemManager is running: it "
                              "probes new ttyACM ports with AT commands", "sudo systemctl "
                              "disable --now ModemManager (or a udev rule with "
                              'ENV{ID_MM_DEVICE_IGNORE}="1")'))
    return results


def _comm(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _describe_port(port: Port) -> str:
    from armd.bus.scan import is_pty

    if port.vid_pid:
        name = port.adapter or port.description or "USB serial"
        return f"{name} [{port.vid_pid}]"
    if is_pty(port.device):
        return "a pseudo-terminal (the emulator?)"
    return port.description or "not a USB adapter"


def _access_fix(device: str) -> str:
    try:
        group = grp.getgrgid(os.stat(device).st_gid).gr_name
    except (OSError, KeyError):
        return f"check its owner and mode: ls -l {device} (or write a udev rule)"
    if group in SERIAL_GROUPS or group == "tty":
        return f"sudo usermod -aG {group} $USER, then log out and in"
    return f"it belongs to group {group}: sudo usermod -aG {group} $USER, or a udev rule"


def check_latency(device: str, sysfs: Path) -> Result | None:
    """The FTDI latency timer of ``device`` (None when it has none: not an FTDI adapter).

    An FTDI adapter holds received bytes up to its latency timer (16 ms by
    default) before passing them on, so every servo reply waits that long.
    """
    tty = _usb_serial_name(device, sysfs)
    if tty is None:
        return None
    path = sysfs / "bus" / "usb-serial" / "devices" / tty / "latency_timer"
    name = f"latency {device}"
    try:
        ms = int(path.read_text().strip())
    except (OSError, ValueError) as exc:
        return Result(name, Level.WARN, f"cannot read {path}: {exc}")
    if ms <= LATENCY_OK_MS:
        return Result(name, Level.OK, f"FTDI latency timer {ms} ms")
    real = Path("/sys/bus/usb-serial/devices") / tty / "latency_timer"
    return Result(name, Level.WARN, f"FTDI latency timer {ms} ms: every servo reply waits up "
                  f"to {ms} ms", f"echo 1 | sudo tee {real} (until unplugged); for good: "
                  f"echo '{UDEV_LATENCY_RULE}' | sudo tee /etc/udev/rules.d/99-armd.rules")


def _usb_serial_name(device: str, sysfs: Path) -> str | None:
    """The usb-serial name of ``device`` (``ttyUSB0``) if sysfs has its latency timer."""
    for candidate in (Path(device).name, Path(os.path.realpath(device)).name):
        if (sysfs / "bus" / "usb-serial" / "devices" / candidate / "latency_timer").exists():
            return candidate
    return None


def check_udev_link(ctx: Context) -> list[Result]:
    """The ``/dev/armd-bus`` link a udev rule may give the arm's adapter."""
    link = ctx.dev / BUS_LINK
    if link.is_symlink() and not link.exists():
        return [Result("udev link", Level.WARN, f"{link} points to {os.readlink(link)}, which "
                       "is gone", "plug the adapter in, or fix the udev rule's match")]
    if link.exists():
        return [Result("udev link", Level.OK, f"{link} -> {os.path.realpath(link)}")]
    adapters = [p for p in ports(ctx) if p.adapter]
    if not adapters:
        return []
    vendor, product = adapters[0].vid_pid.split(":")
    rule = (f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vendor}", ATTRS{{idProduct}}=="{product}",'
            f' SYMLINK+="{BUS_LINK}"')
    return [Result("udev link", Level.OK, f"no {link} (optional: a stable name for the "
                   "adapter)", f"echo '{rule}' | sudo tee /etc/udev/rules.d/99-armd.rules "
                   "&& sudo udevadm control --reload && sudo udevadm trigger")]


# -- real-time limits (advice) ---------------------------------------------------------


def check_rtprio(ctx: Context) -> list[Result]:
    """RLIMIT_RTPRIO: how high a real-time priority this user may take."""
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    text = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    if soft == resource.RLIM_INFINITY or soft >= 50 or os.geteuid() == 0:
        return [Result("rtprio", Level.OK, f"RLIMIT_RTPRIO {text}"
                       + (" (root: CAP_SYS_NICE)" if os.geteuid() == 0 else ""))]
    return [Result("rtprio", Level.WARN, f"RLIMIT_RTPRIO {text}: `chrt -f 50 armd ...` is "
                   "refused (real-time scheduling is optional)",
                   f"echo '@dialout - rtprio 95' | sudo tee -a {LIMITS_FILE}, then log in "
                   "again (under systemd: LimitRTPRIO=95, CPUSchedulingPolicy=fifo)")]


def check_memlock(ctx: Context) -> list[Result]:
    """RLIMIT_MEMLOCK: what a real-time process may lock in RAM (no page faults in a tick)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft == resource.RLIM_INFINITY or os.geteuid() == 0:
        text = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft >> 20} MiB (root)"
        return [Result("memlock", Level.OK, f"RLIMIT_MEMLOCK {text}")]
    return [Result("memlock", Level.WARN, f"RLIMIT_MEMLOCK {soft >> 20} MiB: too little to "
                   "lock armd (~110 MB) in RAM", f"echo '@dialout - memlock unlimited' | sudo "
                   f"tee -a {LIMITS_FILE}, then log in again (systemd: LimitMEMLOCK=infinity)")]


def check_rt_runtime(ctx: Context) -> list[Result]:
    """sched_rt_runtime_us: how much of each second real-time tasks may take."""
    path = ctx.procfs / "sys" / "kernel" / "sched_rt_runtime_us"
    try:
        runtime = int(path.read_text().strip())
    except (OSError, ValueError) as exc:
        return [Result("rt runtime", Level.WARN, f"cannot read {path}: {exc}")]
    if runtime < 0:
        return [Result("rt runtime", Level.OK, "sched_rt_runtime_us -1: RT tasks unthrottled")]
    if runtime >= 950_000:
        return [Result("rt runtime", Level.OK, f"sched_rt_runtime_us {runtime}: RT tasks may "
                       f"take {runtime / 1e4:g} % of each second")]
    return [Result("rt runtime", Level.WARN, f"sched_rt_runtime_us {runtime}: RT tasks are "
                   f"throttled to {runtime / 1e4:g} % of each second",
                   "sudo sysctl kernel.sched_rt_runtime_us=950000")]


def check_fifo(ctx: Context) -> list[Result]:
    """SCHED_FIFO can be set: tried on a throwaway thread, then restored."""
    error = _try_fifo()
    if not error:
        return [Result("sched_fifo", Level.OK, "SCHED_FIFO can be set (e.g. chrt -f 50 armd)")]
    return [Result("sched_fifo", Level.WARN, f"SCHED_FIFO is refused: {error} (optional: "
                   "armd runs without it)", "raise RLIMIT_RTPRIO (see rtprio), or run the "
                   "daemon under systemd with CPUSchedulingPolicy=fifo")]


def _try_fifo() -> str:
    """Why SCHED_FIFO priority 1 cannot be set on a new thread ("" when it can)."""
    if not hasattr(os, "sched_setscheduler"):
        return "no sched_setscheduler on this platform"
    errors: list[str] = []

    def trial() -> None:
        try:
            policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))  # this thread only
            os.sched_setscheduler(0, policy, param)
        except OSError as exc:
            errors.append(exc.strerror or str(exc))

    thread = threading.Thread(target=trial, name="armd-doctor-fifo", daemon=True)
    thread.start()
    thread.join(5.0)
    return errors[0] if errors else ""


def check_governor(ctx: Context) -> list[Result]:
    """The CPU frequency governor: ``performance`` keeps the clock up between ticks."""
    files = sorted((ctx.sysfs / "devices" / "system" / "cpu").glob(
        "cpu[0-9]*/cpufreq/scaling_governor"))
    governors: dict[str, int] = {}
    for path in files:
        try:
            name = path.read_text().strip()
        except OSError:
            continue
        governors[name] = governors.get(name, 0) + 1
    if not governors:
        return [Result("cpu governor", Level.OK, "no frequency scaling (a VM, or a fixed "
                       "clock)")]
    text = ", ".join(f"{g} on {n} CPU{'s' if n > 1 else ''}" for g, n in governors.items())
    if set(governors) == {"performance"}:
        return [Result("cpu governor", Level.OK, text)]
    return [Result("cpu governor", Level.WARN, f"{text}: ticks may start on a slow clock",
                   "sudo cpupower frequency-set -g performance (or: echo performance | sudo "
                   "tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor)")]


# -- the daemon over zenoh -------------------------------------------------------------


def check_daemon(ctx: Context) -> list[Result]:
    """The daemon answers for the arm on ``--connect``: its info and a state sample."""
    arm = ctx.arm_name
    unreachable = _tcp_unreachable(ctx.connect)
    if unreachable:
        return [Result("daemon", Level.FAIL, f"nothing listens on {ctx.connect} "
                       f"({unreachable})", _start_fix(ctx, arm))]
    from armd.client import Arm
    from armd.errors import ArmdError

    try:
        client = Arm(arm, ctx.connect, timeout=ctx.timeout)
    except ArmdError as exc:
        return [_no_arm(ctx, arm, exc)]
    with client:
        return _daemon_report(ctx, client)


def _tcp_unreachable(endpoint: str) -> str:
    """Why a ``tcp/host:port`` endpoint refuses a connection ("" if it accepts, or not tcp)."""
    proto, _, address = endpoint.partition("/")
    if proto != "tcp":
        return ""
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
            return ""
    except ValueError:
        return f"not host:port: {address!r}"
    except OSError as exc:
        return exc.strerror or str(exc)


def _start_fix(ctx: Context, arm: str) -> str:
    robot = load(ctx.robot)
    name = f" --name {arm}" if robot is None or arm != robot.name else ""
    port = ctx.port or "/dev/ttyACM0"
    return (f"start the daemon: armd --robot {ctx.robot}{name} --backend serial --port {port} "
            f"(or `armd --robot {ctx.robot}` for the simulation); a daemon on another machine "
            f"must --listen on an address this one reaches (check --listen/--connect, and "
            f"that the firewall lets the port through)")


def _no_arm(ctx: Context, arm: str, error: Exception) -> Result:
    """Something listens, but no daemon of this arm answers: say which arms do."""
    others = [a for a in _alive_arms(ctx) if a != arm]
    if others:
        from armd.robot import known_robots

        robot = f" --robot {others[0]}" if others[0] in known_robots() else ""
        return Result("daemon", Level.FAIL, f"no armd for arm {arm!r} on {ctx.connect}; "
                      f"running there: {', '.join(others)}",
                      f"armd doctor --arm {others[0]}{robot} --connect {ctx.connect}, or "
                      f"start armd --name {arm}")
    return Result("daemon", Level.FAIL, f"{ctx.connect} accepts connections but no armd for "
                  f"arm {arm!r} answers ({error})", _start_fix(ctx, arm))


def _alive_arms(ctx: Context) -> list[str]:
    """Names of the arms whose liveliness tokens the endpoint shows."""
    from armd.api.transport import open_session, zenoh_config
    from armd.errors import ArmdError

    try:
        session = open_session(zenoh_config(listen=[], connect=[ctx.connect]), "armd doctor")
    except ArmdError:
        return []
    deadline = time.monotonic() + ctx.timeout
    keys: list[str] = []
    try:
        while not keys and (left := deadline - time.monotonic()) > 0:
            replies = session.liveliness().get("armd/*/alive", timeout=left)
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
            if not keys:
                time.sleep(0.1)  # the session may still be connecting
    finally:
        session.close()
    return sorted({k.split("/")[1] for k in keys if k.count("/") == 2})


def _daemon_report(ctx: Context, client: Any) -> list[Result]:
    from armd.errors import ArmdError

    info = client.info()
    ctx.seen["backend"] = info.get("backend")
    found = (f"armd {info.get('version', '?')} on {ctx.connect}: arm {info.get('arm')}, "
             f"robot {info.get('robot')}, backend {info.get('backend')}, "
             f"{info.get('rate', 0):g} Hz")
    if ctx.robot_given and (robot := load(ctx.robot)) and info.get("robot") != robot.name:
        return [Result("daemon", Level.WARN, f"{found}: not the robot {robot.name}",
                       f"armd doctor --arm NAME for the arm that runs {robot.name}")]
    try:
        state = client.state(timeout=ctx.timeout)
    except ArmdError as exc:
        return [Result("daemon", Level.WARN, f"{found}; no state sample: {exc}",
                       "see the daemon's log: is its loop stuck?")]
    return [Result("daemon", Level.OK, found), _loop_result(state)]


def _loop_result(state: Any) -> Result:
    """The loop's health from one state sample: mode, faults, missed ticks."""
    loop = state.loop
    ticks, missed = int(loop.get("ticks", 0)), int(loop.get("missed", 0))
    late = loop.get("lateness_us", {})
    found = (f"mode {state.mode}, {missed} of {ticks} ticks missed, lateness p50 "
             f"{late.get('p50', 0):.0f} µs, p99 {late.get('p99', 0):.0f} µs")
    if state.faults:
        return Result("loop", Level.WARN, f"{found}; faults: {'; '.join(state.faults)}",
                      "fix what the faults name, then send a new goal")
    if ticks and missed > MISSED_WARN * ticks:
        return Result("loop", Level.WARN, f"{found}: more than {MISSED_WARN:.0%} missed",
                      "a quieter machine, a lower --rate, or real-time scheduling "
                      "(chrt -f 50 armd ..., see rtprio)")
    return Result("loop", Level.OK, found)


# -- calibration -----------------------------------------------------------------------


def check_calibration(ctx: Context) -> list[Result]:
    """The arm's calibration exists, loads and matches the robot's bus map."""
    robot = load(ctx.robot)
    if robot is None:
        return [Result("calibration", Level.WARN, "not checked: the robot does not load")]
    if robot.bus is None:
        return [Result("calibration", Level.OK, f"{robot.name} has no [bus]: nothing to "
                       "calibrate")]
    simulated = _simulated(ctx)
    if simulated:
        return [simulated]
    if ctx.calibration == "nominal":
        return [Result("calibration", Level.WARN, "nominal (servo zero at mid-turn): for "
                       "the emulator, not a real arm", _calibrate_fix(ctx, robot))]
    return [_calibration_file(ctx, robot)]


def _simulated(ctx: Context) -> Result | None:
    """OK when the daemon found runs a backend without servos and no file or port was named.

    Returns:
        The calibration's result, or None when the calibration file is to be checked.
    """
    backend = ctx.seen.get("backend")
    if backend not in NO_CALIBRATION_BACKENDS or ctx.calibration or ctx.port:
        return None
    return Result("calibration", Level.OK, f"the daemon on {ctx.connect} runs backend "
                  f"{backend}: no calibration used (for the real arm: armd doctor --robot "
                  f"{ctx.robot} --port DEV)")


def _calibration_file(ctx: Context, robot: Robot) -> Result:
    from armd.bus import calibration as cal
    from armd.errors import ConfigError

    path = Path(ctx.calibration) if ctx.calibration else cal.default_path(ctx.arm_name)
    if not path.exists():
        level = Level.FAIL if ctx.calibration else Level.WARN
        return Result("calibration", level, f"no calibration at {path}",
                      _calibrate_fix(ctx, robot))
    try:
        loaded = cal.load(path, _ticks_per_turn(robot), robot.name)
    except ConfigError as exc:
        return Result("calibration", Level.FAIL, str(exc), _calibrate_fix(ctx, robot))
    return _match_bus(path, loaded, robot, ctx)


def _ticks_per_turn(robot: Robot) -> int:
    if robot.bus is not None and robot.bus.protocol == "pwm":
        from armd.backends.pwm import TICKS_PER_TURN

        return TICKS_PER_TURN
    return 4096


def _match_bus(path: Path, calibration: Calibration, robot: Robot, ctx: Context) -> Result:
    """The calibration names every joint, with the servo ids of the bus map."""
    assert robot.bus is not None
    missing = [j for j in robot.joint_names if j not in calibration.joints]
    if missing:
        return Result("calibration", Level.FAIL, f"{path} has no joint {', '.join(missing)} "
                      f"of {robot.name}", _calibrate_fix(ctx, robot))
    wrong = [f"{name}: id {calibration.joints[name].servo_id}, the bus map {servo_id}"
             for name, servo_id in zip(robot.joint_names, robot.bus.ids, strict=True)
             if calibration.joints[name].servo_id != servo_id]
    if wrong:
        return Result("calibration", Level.FAIL, f"{path}: servo ids differ from {robot.name}'s "
                      f"bus map ({'; '.join(wrong)})", _calibrate_fix(ctx, robot)
                      + " (or renumber the servos)")
    note = "" if calibration.robot == robot.name else f", made for robot {calibration.robot}"
    return Result("calibration", Level.OK, f"{path} ({calibration.source}{note}): "
                  f"{len(robot.joint_names)} joints, ids match the bus map")


def _calibrate_fix(ctx: Context, robot: Robot) -> str:
    if robot.bus is not None and robot.bus.protocol == "pwm":
        return ("PWM servos cannot be measured: run the daemon with --calibration nominal "
                "(500-2500 µs for 0-180°), or write the file by hand (µs as ticks)")
    name = f" --name {ctx.arm}" if ctx.arm and ctx.arm != robot.name else ""
    port = ctx.port or "/dev/ttyACM0"
    return (f"armd calibrate --robot {robot.name}{name} --port {port}, or armd calibrate "
            f"--robot {robot.name}{name} --import-lerobot FILE.json")


# -- the bus (--scan) --------------------------------------------------------------------


def check_scan(ctx: Context) -> list[Result]:
    """Ping the robot's servos on the bus and compare with its bus map."""
    robot = load(ctx.robot)
    if robot is None or robot.bus is None:
        return [Result("scan", Level.WARN, "not scanned: no robot with a [bus] table")]
    from armd.bus.feetech import PROTOCOLS

    if robot.bus.protocol not in PROTOCOLS:
        return [Result("scan", Level.OK, f"{robot.name} drives {robot.bus.protocol} servos, "
                       "which cannot answer: nothing to scan")]
    targets = [p.device for p in ports(ctx)
               if p.given or p.vid_pid or Path(p.device).name == BUS_LINK]
    if not targets:
        return [Result("scan", Level.WARN, "no USB bus adapter to scan",
                       "plug it in, or name the port: armd doctor --scan --port DEV")]
    return [_scan_one(p, robot, ctx) for p in targets]


def _scan_one(port: str, robot: Robot, ctx: Context) -> Result:
    users = port_users(port, ctx.procfs)
    if users:
        return Result(f"scan {port}", Level.WARN, f"not scanned: open in {_users(users)}",
                      "stop it first (a running armd has the bus to itself)")
    return _scan_result(_scan(port, robot), robot)


def _scan(port: str, robot: Robot) -> PortScan:
    from armd.bus import scan
    from armd.bus.feetech import PROTOCOLS

    assert robot.bus is not None
    bauds = (robot.bus.baud, *(b for b in scan.DEFAULT_BAUDS if b != robot.bus.baud))
    return asyncio.run(scan.scan_port(port, bauds, robot.bus.ids, PROTOCOLS[robot.bus.protocol]))


def _scan_result(result: PortScan, robot: Robot) -> Result:
    from armd.bus.scan import compare

    assert robot.bus is not None
    name, expected = f"scan {result.port}", robot.bus.ids
    if result.error:
        return Result(name, Level.FAIL, result.error, "see the port checks above")
    if result.baud is None:
        return Result(name, Level.FAIL, f"no servo answered ids {_ids(expected)}",
                      "power the servos (their own supply), check the cable, then "
                      f"armd scan --port {result.port} --ids 0-253")
    missing, _ = compare([result], expected)
    found = f"ids {_ids(result.ids)} answered at {result.baud} baud"
    if missing:
        return Result(name, Level.FAIL, f"{found}; {robot.name}'s bus map expects "
                      f"{_ids(missing)} too", "check those servos' cable and power; a new "
                      "servo needs its id set (it ships as id 1)")
    if result.baud != robot.bus.baud and not result.pty:
        return Result(name, Level.WARN, f"{found}, the bus map says {robot.bus.baud}",
                      "set the servos' baud rate, or [bus] baud in robot.toml")
    return Result(name, Level.OK, f"{found}: all of {robot.name}'s bus map")


# -- running and printing ----------------------------------------------------------------

CHECKS: tuple[Check, ...] = (
    check_python, check_packages, check_clock, check_robot, check_serial_group, check_ports,
    check_port_grabbers, check_udev_link, check_rtprio, check_memlock, check_rt_runtime, check_fifo,
    check_governor, check_daemon, check_calibration,
)


def run_checks(ctx: Context, checks: Sequence[Check] = CHECKS) -> list[Result]:
    """Every check's results, in order; a check that crashes is a FAIL naming the error."""
    results: list[Result] = []
    for check in (*checks, *((check_scan,) if ctx.scan else ())):
        try:
            results += check(ctx)
        except Exception as exc:
            name = check.__name__.removeprefix("check_")
            results.append(Result(name, Level.FAIL, f"the check crashed: {exc!r}",
                                  "report this as an armd bug"))
    return results


def exit_code(results: Iterable[Result]) -> int:
    """0 when nothing FAILed, else 1."""
    return 1 if any(r.level is Level.FAIL for r in results) else 0


def render(results: Iterable[Result]) -> str:
    """One line per result: level, name, finding and the fix."""
    lines = []
    for r in results:
        fix = f"  -> fix: {r.fix}" if r.fix else ""
        lines.append(f"{r.level.value:<4}  {r.name}: {r.finding}{fix}")
    return "\n".join(lines)


def to_json(results: Sequence[Result]) -> str:
    """The results as a JSON document: ``{"ok": bool, "results": [{name, level, ...}]}``."""
    return json.dumps({"ok": exit_code(results) == 0,
                       "results": [dataclasses.asdict(r) for r in results]}, indent=2)


def parser() -> argparse.ArgumentParser:
    """``armd doctor``'s command line."""
    p = argparse.ArgumentParser(
        prog="armd doctor", description="Check this machine for running armd on a real arm: "
        "packages, serial ports, real-time limits, the daemon, the calibration. One line per "
        "check (OK, WARN, FAIL) with the fix; exit 1 when anything FAILs.")
    p.add_argument("--robot", help=f"robot name or robot.toml (default {DEFAULT_ROBOT})")
    p.add_argument("--arm", help="the arm's name (default: the robot's name)")
    p.add_argument("--port", help="serial device to check (default: every port found)")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the daemon's zenoh endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--calibration", metavar="FILE",
                   help="calibration file to check (default: the arm's file)")
    p.add_argument("--scan", action="store_true", help="also ping the servos on the bus")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"wait for the daemon [s] (default {DEFAULT_TIMEOUT:g})")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    for root in ("sys", "proc", "dev"):
        p.add_argument(f"--{root}fs-root" if root != "dev" else "--dev-root", type=Path,
                       default=Path(f"/{root}"), help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None, out: Callable[[str], None] = print) -> int:
    """``armd doctor``: print the results; 0 when nothing FAILed, 1 otherwise."""
    ns = parser().parse_args(argv)
    ctx = Context(robot=ns.robot or DEFAULT_ROBOT, arm=ns.arm, port=ns.port,
                  connect=ns.connect, calibration=ns.calibration, scan=ns.scan,
                  timeout=ns.timeout, robot_given=ns.robot is not None,
                  sysfs=ns.sysfs_root, procfs=ns.procfs_root, dev=ns.dev_root)
    started = time.monotonic()
    results = run_checks(ctx)
    if ns.json:
        out(to_json(results))
    else:
        out(render(results))
        failed = sum(r.level is Level.FAIL for r in results)
        warned = sum(r.level is Level.WARN for r in results)
        out(f"{len(results)} checks in {time.monotonic() - started:.1f} s: {failed} FAIL, "
            f"{warned} WARN")
    return exit_code(results)


if __name__ == "__main__":
    sys.exit(main())
