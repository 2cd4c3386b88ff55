"""Running as a systemd service: sd_notify, the watchdog, --config files, the unit files.

The daemon runs for real in a subprocess with ``$NOTIFY_SOCKET`` pointing at a
datagram socket this test binds, the way systemd runs it under ``Type=notify``.
Its control loop is stalled through the test hook ``ARMD_TEST_STALL_SIGNAL``
(SIGUSR2 blocks the daemon's event loop), so the watchdog is shown to stop
pinging while the loop is stuck, not merely to ping on a timer.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from armd.cli import CONFIG_KEYS, daemon_options, read_config
from armd.client import Arm
from armd.errors import ConfigError
from armd.notify import Notifier, watchdog, watchdog_interval
from tests.conftest import REPO, armd_command, free_port

SYSTEMD = REPO / "systemd"
#: WATCHDOG_USEC given to the daemon: pings every 0.2 s.
WATCHDOG_USEC = 400_000
#: How long SIGUSR2 blocks the daemon's event loop [s].
STALL = 2.0


class Listener:
    """A notification socket (what systemd binds), collecting datagrams with arrival times.

    Args:
        address: a filesystem path, or ``@name`` for an abstract socket.
    """

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._closed:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def lines(self, key: str) -> list[tuple[float, str]]:
        """Arrival times and values of every ``key=value`` line received so far."""
        with self._lock:
            return [(t, line.split("=", 1)[1]) for t, m in self.messages
                    for line in m.splitlines() if line.startswith(key + "=")]

    def wait_for(self, key: str, timeout: float, after: float = 0.0) -> float:
        """Wait for a ``key=`` line that arrived after ``after``; return its arrival time."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hits = [t for t, _ in self.lines(key) if t > after]
            if hits:
                return hits[0]
            time.sleep(0.02)
        raise AssertionError(f"no {key}= within {timeout} s; got {self.messages}")

    def close(self) -> None:
        self._closed = True
        self._thread.join()
        self.sock.close()


@pytest.fixture
def listener() -> Iterator[Listener]:
    """An abstract-namespace notification socket (what systemd passes as ``@...``)."""
    sock = Listener(f"@armd-test-{uuid.uuid4().hex}")
    yield sock
    sock.close()


def write_config(folder: Path, name: str, endpoint: str, extra: str = "") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(f'robot = "desk6"\nbackend = "mock"\nname = "{name}"\n'
                    f'listen = ["{endpoint}"]\n{extra}')
    return path


def run_under_notify(config: Path, address: str, stderr: Path,
                     **env: str) -> subprocess.Popen[str]:
    """``armd --config FILE`` with systemd's environment (``NOTIFY_SOCKET``...)."""
    environ = {**os.environ, "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": address, **env}
    with open(stderr, "w") as err:
        return subprocess.Popen(armd_command("--config", str(config)), cwd=REPO, text=True,
                                stdout=subprocess.DEVNULL, stderr=err, env=environ)


def stop(process: subprocess.Popen[str], sig: int = signal.SIGTERM) -> int:
    if process.poll() is None:
        process.send_signal(sig)
    try:
        return process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise


def gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(times)]


# -- the daemon under a fake systemd ----------------------------------------------------------


def test_ready_watchdog_stall_and_stopping(listener: Listener, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = write_config(tmp_path, "svc", endpoint)
    process = run_under_notify(config, listener.address, tmp_path / "err",
                               WATCHDOG_USEC=str(WATCHDOG_USEC), ARMD_TEST_STALL_SIGNAL=str(STALL))
    try:
        listener.wait_for("READY", timeout=60)
        # READY means usable: the very first client connects and gets answers.
        with Arm("svc", endpoint, timeout=5.0) as arm:
            assert arm.info()["arm"] == "svc"
        assert "arm svc at 500 Hz" in listener.lines("STATUS")[0][1]

        first = listener.wait_for("WATCHDOG", timeout=5)
        time.sleep(1.5)
        before = [t for t, _ in listener.lines("WATCHDOG")]
        assert len(before) >= 3, before
        assert sorted(gaps(before))[len(before) // 2 - 1] < 0.5  # median ~0.2 s

        stalled_at = time.monotonic()
        process.send_signal(signal.SIGUSR2)
        time.sleep(STALL + 1.5)
        after = [t for t, _ in listener.lines("WATCHDOG") if t > stalled_at]
        assert len(after) >= 2, "pings did not resume after the stall"
        all_pings = [t for t, _ in listener.lines("WATCHDOG")]
        assert max(gaps(all_pings)) >= 0.9 * STALL, "pings went on while the loop was stalled"
        assert first <= stalled_at

        stopping_after = time.monotonic()
        assert stop(process) == 0, (tmp_path / "err").read_text()
        listener.wait_for("STOPPING", timeout=2, after=stopping_after - 0.01)
    finally:
        stop(process, signal.SIGKILL)
    err = (tmp_path / "err").read_text()
    assert "test hook ARMD_TEST_STALL_SIGNAL" in err
    assert "stopped cleanly" in err


def test_watchdog_pid_of_another_process_means_no_pings(listener: Listener,
                                                        tmp_path: Path) -> None:
    config = write_config(tmp_path, "other", f"tcp/127.0.0.1:{free_port()}")
    process = run_under_notify(config, listener.address, tmp_path / "err",
                               WATCHDOG_USEC=str(WATCHDOG_USEC), WATCHDOG_PID="1")
    try:
        listener.wait_for("READY", timeout=60)
        time.sleep(1.0)
        assert listener.lines("WATCHDOG") == []
        assert stop(process) == 0
    finally:
        stop(process, signal.SIGKILL)


def test_stall_hook_absent_without_its_variable(tmp_path: Path, listener: Listener) -> None:
    """SIGUSR2 without the test hook keeps its default action: the process dies."""
    config = write_config(tmp_path, "nohook", f"tcp/127.0.0.1:{free_port()}")
    process = run_under_notify(config, listener.address, tmp_path / "err")
    try:
        listener.wait_for("READY", timeout=60)
        process.send_signal(signal.SIGUSR2)
        assert process.wait(timeout=10) == -signal.SIGUSR2
    finally:
        stop(process, signal.SIGKILL)


# -- sd_notify and the watchdog, in process -----------------------------------------------------


def test_notifier_sends_to_a_path_socket() -> None:
    folder = tempfile.mkdtemp(prefix="armd-", dir="/tmp")  # short: sun_path is 108 bytes
    try:
        sock = Listener(os.path.join(folder, "notify"))
        try:
            notifier = Notifier({"NOTIFY_SOCKET": sock.address})
            assert notifier.enabled
            assert notifier.ready("up") and notifier.watchdog() and notifier.stopping()
            sock.wait_for("STOPPING", timeout=2)
            assert [m for _, m in sock.messages] == [
                "READY=1\nSTATUS=up", "WATCHDOG=1", "STOPPING=1\nSTATUS=stopping the arm"]
        finally:
            sock.close()
    finally:
        shutil.rmtree(folder)


def test_notifier_is_a_no_op_without_a_socket_and_never_raises() -> None:
    assert not Notifier({}).enabled
    assert Notifier({}).ready() is False
    assert Notifier({"NOTIFY_SOCKET": "relative/path"}).notify("READY=1") is False
    gone = Notifier({"NOTIFY_SOCKET": "/nonexistent/armd/notify"})
    assert gone.enabled
    assert gone.ready() is False and gone.watchdog() is False  # logged once, not raised
    assert Notifier({"NOTIFY_SOCKET": f"@armd-nobody-{uuid.uuid4().hex}"}).watchdog() is False


def test_watchdog_interval_honours_usec_and_pid() -> None:
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "3000000"}) == pytest.approx(3.0)
    mine = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_interval(mine) == pytest.approx(3.0)
    assert watchdog_interval({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None


class CountingNotifier(Notifier):
    def __init__(self) -> None:
        super().__init__({})
        self.pings: list[float] = []

    def watchdog(self) -> bool:
        self.pings.append(time.monotonic())
        return True


def test_watchdog_pings_only_while_ticks_advance() -> None:
    async def scenario() -> tuple[int, int, int]:
        ticks = 0
        notifier = CountingNotifier()
        task = asyncio.create_task(watchdog(notifier, 0.1, lambda: ticks))
        for _ in range(20):  # 0.4 s of ticking
            ticks += 1
            await asyncio.sleep(0.02)
        ticking = len(notifier.pings)
        await asyncio.sleep(0.4)  # ticks stuck, event loop free
        stuck = len(notifier.pings) - ticking
        time.sleep(0.3)  # event loop blocked outright, then ticks resume
        blocked = len(notifier.pings)
        ticks += 1
        await asyncio.sleep(0.01)
        first_after_block = len(notifier.pings) - blocked
        task.cancel()
        return ticking, stuck, first_after_block

    ticking, stuck, first_after_block = asyncio.run(scenario())
    assert ticking >= 4
    assert stuck <= 1  # at most the check that saw the last ticks
    assert first_after_block == 0  # a late check re-baselines instead of pinging


# -- --config files -------------------------------------------------------------------------


def test_config_values_are_used(tmp_path: Path) -> None:
    config = tmp_path / "arm.toml"
    config.write_text('robot = "so101"\nbackend = "mock"\nrate = 250\nname = "left"\n'
                      'listen = ["tcp/127.0.0.1:7500"]\nconnect = "tcp/10.0.0.2:7447"\n'
                      'zenoh_config = "z.json5"\nstate_decimation = 5\nspin_us = 100\n'
                      'initial_q = [0, 1, 2, 3, 4, 5]\n'
                      'sched_fifo = 70\nmlockall = true\ngc_freeze = true\n')
    o = daemon_options(["--config", str(config)])
    assert (o.robot, o.backend, o.rate, o.name) == ("so101", "mock", 250.0, "left")
    assert o.listen == ("tcp/127.0.0.1:7500",) and o.connect == ("tcp/10.0.0.2:7447",)
    assert o.zenoh_config == tmp_path / "z.json5"  # relative to the file
    assert o.state_decimation == 5 and o.spin == pytest.approx(100e-6)
    assert o.initial_q == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
    assert (o.realtime.sched_fifo, o.realtime.mlockall, o.realtime.gc_freeze) == (70, True, True)


def test_flags_override_the_config(tmp_path: Path) -> None:
    config = write_config(tmp_path, "cfg", "tcp/127.0.0.1:7500", "rate = 250\n")
    o = daemon_options(["--config", str(config), "--rate", "100", "--name", "flag",
                        "--listen", "tcp/127.0.0.1:7600", "--sched-fifo", "5"])
    assert (o.rate, o.name, o.backend) == (100.0, "flag", "mock")
    assert o.listen == ("tcp/127.0.0.1:7600",)  # replaced, not appended
    assert o.realtime.sched_fifo == 5
    assert daemon_options([]).listen is None and daemon_options([]).connect == ()


@pytest.mark.parametrize(("text", "message"), [
    ("colour = 1\n", "unknown key 'colour'; valid keys: robot"),
    ("rate = 'fast'\n", "rate must be a number"),
    ("listen = [1]\n", "listen must be a list of strings"),
    ("mlockall = 1\n", "mlockall must be true or false"),
    ("backend = 'lego'\n", "backend 'lego' is not one of sim"),
    ("sched_fifo = 100\n", "bad.toml: sched_fifo = 100 is outside 1..99"),
    ("rate = \n", "not valid TOML"),
])
def test_bad_config_is_refused(tmp_path: Path, text: str, message: str) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(message)):
        daemon_options(["--config", str(config)])


def test_config_errors_exit_2(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text("colour = 1\n")
    done = subprocess.run(armd_command("--config", str(config)), cwd=REPO, text=True,
                          capture_output=True, timeout=60)
    assert done.returncode == 2
    assert "unknown key 'colour'" in done.stderr
    missing = subprocess.run(armd_command("--config", str(tmp_path / "none.toml")), cwd=REPO,
                             text=True, capture_output=True, timeout=60)
    assert missing.returncode == 2 and "No such file" in missing.stderr
    config.write_text("rate = 20000.0\n")  # checked once the robot is known: still the file's
    fast = subprocess.run(armd_command("--config", str(config)), cwd=REPO, text=True,
                          capture_output=True, timeout=60)
    assert fast.returncode == 2
    assert f"{config}: rate = 20000 Hz is outside (0, 5000] Hz" in fast.stderr, fast.stderr
    flag = subprocess.run(armd_command("--config", str(config), "--rate", "9000"), cwd=REPO,
                          text=True, capture_output=True, timeout=60)
    assert "--rate 9000 Hz is outside" in flag.stderr  # the flag's value: the flag is named


def test_example_config_is_valid() -> None:
    values = read_config(SYSTEMD / "armd.toml.example")
    assert values["backend"] == "serial" and values["port"] == "/dev/armd-bus"
    commented = re.findall(r"^# (\w+) = ", (SYSTEMD / "armd.toml.example").read_text(), re.M)
    assert set(values) | set(commented) <= set(CONFIG_KEYS)


# -- the unit files ----------------------------------------------------------------------------


def installed_armd() -> str:
    script = Path(sys.executable).parent / "armd"
    return str(script) if script.exists() else shutil.which("armd") or sys.executable


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_units_verify(tmp_path: Path) -> None:
    for unit in ("armd.service", "armd@.service"):
        text = (SYSTEMD / unit).read_text()
        assert "ExecStart=/usr/local/bin/armd --config /etc/armd/" in text
        (tmp_path / unit).write_text(text.replace("/usr/local/bin/armd", installed_armd()))
    (tmp_path / "armd@so101.service").symlink_to(tmp_path / "armd@.service")
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(tmp_path / "armd.service"),
         str(tmp_path / "armd@so101.service")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "Unknown" not in done.stderr and "ignoring" not in done.stderr, done.stderr


def test_units_are_what_the_docs_say() -> None:
    for unit in ("armd.service", "armd@.service"):
        text = (SYSTEMD / unit).read_text()
        for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=armd",
                     "NoNewPrivileges=yes", "ProtectSystem=strict", "ProtectHome=yes",
                     "PrivateTmp=yes", "StateDirectory=armd", "SupplementaryGroups=dialout",
                     "DeviceAllow=char-ttyUSB rw", "DeviceAllow=char-ttyACM rw",
                     "DeviceAllow=/dev/armd-bus rw", "CapabilityBoundingSet=\n"):
            assert line in text, (unit, line)
    assert "--config /etc/armd/%i.toml" in (SYSTEMD / "armd@.service").read_text()
    dropin = (SYSTEMD / "realtime.conf").read_text()
    assert "RestrictRealtime=no" in dropin and "LimitRTPRIO=" in dropin


def test_udev_rules_cover_the_adapters() -> None:
    rules = [line for line in (SYSTEMD / "99-armd.rules").read_text().splitlines()
             if line and not line.startswith("#")]
    ids = {tuple(re.findall(r'ATTRS\{id(?:Vendor|Product)\}=="(\w+)"', r)) for r in rules}
    assert {("0403", "6001"), ("0403", "6014"), ("1a86", "7523"), ("1a86", "55d4")} <= ids
    assert all('SYMLINK+="armd-bus"' in r for r in rules if "idVendor" in r)
    assert any('DRIVER=="ftdi_sio"' in r and 'ATTR{latency_timer}="1"' in r for r in rules)
    for rule in rules:  # every clause is KEY op "value"
        for clause in rule.split(", "):
            assert re.fullmatch(r'[A-Z_]+(\{\w+\})?(==|!=|\+=|=)"[^"]*"', clause), clause
