"""``armd scan`` against the STS emulator on a real pty, and a pty nobody answers on."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

from armd.bus import scan
from armd.bus.emulator import VirtualBus
from armd.bus.feetech import ServoError
from tests.conftest import REPO

SO101_IDS = (1, 2, 3, 4, 5, 6)
REMOVED = 4


@pytest.fixture
def bus() -> Iterator[VirtualBus]:
    """The six servos of an SO-101, the wrist-flex one (id 4) unplugged."""
    with VirtualBus(SO101_IDS, initial_ticks={1: 1000, 2: 3000}) as virtual:
        virtual.remove(REMOVED)
        yield virtual


@pytest.fixture
def silent_port() -> Iterator[str]:
    """A pty with nothing behind it: requests go nowhere, nothing answers."""
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave)
    finally:
        os.close(slave)
        os.close(master)


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "armd.cli", "scan", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def test_scan_finds_servos_at_the_first_rate(bus: VirtualBus) -> None:
    bus.set_error(6, ServoError.OVERHEAT)
    result = asyncio.run(scan.scan_port(bus.port))
    assert result.error == ""
    assert result.baud == 1_000_000 and result.tried == (1_000_000,)
    assert result.pty
    assert result.ids == (1, 2, 3, 5, 6)
    by_id = {s.servo_id: s for s in result.servos}
    assert {s.model for s in result.servos} == {"STS3215"}
    assert by_id[1].position == 1000 and by_id[2].position == 3000
    assert by_id[3].position == 2048
    assert by_id[1].voltage == pytest.approx(12.0)
    assert by_id[1].temperature == 30 and by_id[1].errors == ServoError(0)
    assert ServoError.OVERHEAT in by_id[6].errors
    assert by_id[6].temperature is not None and by_id[6].temperature > 70
    missing, extra = scan.compare([result], SO101_IDS)
    assert missing == [REMOVED] and extra == []


def test_printed_table_and_comparison(bus: VirtualBus) -> None:
    lines: list[str] = []
    code = scan.main(["--port", bus.port, "--ids", "0-8", "--robot", "so101"], out=lines.append)
    text = "\n".join(lines)
    assert code == 0
    assert "position [ticks]" in text and "STS3215" in text
    assert "any baud rate" in text
    assert "missing: so101's bus map expects id 4," in text
    rows = [line.split() for line in text.splitlines() if line.startswith(bus.port + " ")]
    assert [row[2] for row in rows] == ["1", "2", "3", "5", "6"]
    assert rows[0][:6] == [bus.port, "1000000", "1", "STS3215", "1000", "12.0"]


def test_extra_ids_are_named(bus: VirtualBus) -> None:
    bus.restore(REMOVED)
    results = asyncio.run(scan.scan([bus.port], ids=range(8)))
    assert scan.compare(results, (1, 2, 3)) == ([], [4, 5, 6])


def test_cli_subprocess_prints_the_table(bus: VirtualBus) -> None:
    result = run_cli("--port", bus.port, "--robot", "so101")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "STS3215" in result.stdout and "voltage [V]" in result.stdout
    assert "expects id 4," in result.stdout


def test_silent_port_exits_1_with_advice(silent_port: str) -> None:
    result = run_cli("--port", silent_port, "--ids", "1-6", "--timeout", "10")
    assert result.returncode == 1, result.stdout + result.stderr
    assert "no servo answered ids 1..6" in result.stdout
    assert "1000000, 500000, 115200, 57600 baud" in result.stdout
    for word in ("power", "baud", "ids", "adapter", "permissions"):
        assert word in result.stdout


def test_missing_port_is_reported() -> None:
    lines: list[str] = []
    code = scan.main(["--port", "/dev/does-not-exist", "--ids", "1"], out=lines.append)
    assert code == 1
    assert "cannot open /dev/does-not-exist" in "\n".join(lines)


def test_parse_ids() -> None:
    assert scan.parse_ids("1-3,10") == [1, 2, 3, 10]
    with pytest.raises(Exception, match="ids must"):
        scan.parse_ids("1-x")
    with pytest.raises(Exception, match=r"0\.\.253"):
        scan.parse_ids("300")


def test_model_names() -> None:
    assert scan.model_name(777) == "STS3215"
    assert "bytes swapped" in scan.model_name(int.from_bytes((777).to_bytes(2, "big"), "little"))
    assert scan.model_name(None) == "?"
    assert scan.model_name(1) == "unknown (1)"


def test_list_ports_runs() -> None:
    ports = scan.list_ports()
    lines: list[str] = []
    scan.print_ports(ports, lines.append)
    assert lines
