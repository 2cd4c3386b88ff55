"""``armd bench bus``: it runs both clients on the emulated bus and counts every byte."""

from __future__ import annotations

import subprocess

from armd.bench.bus import minimum_cycle_bytes
from tests.conftest import REPO, armd_command


def test_the_minimum_is_the_protocol_s() -> None:
    # SYNC_READ of 6 bytes from 6 servos: 8 + 6 request bytes, 6 replies of 6 + 6 bytes;
    # SYNC_WRITE of 6 goals: 8 + 6 x (id + 2 bytes)
    assert minimum_cycle_bytes(6, 6) == (8 + 6) + 6 * 12 + (8 + 6 * 3)


def test_bench_bus_runs_armd_and_the_sdk_and_armd_sends_no_byte_too_many() -> None:
    result = subprocess.run(armd_command("bench", "bus", "--cycles", "60", "--warmup", "5"),
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.startswith(("armd ", "armd-ahead ", "sdk "))}
    assert set(rows) == {"armd", "armd-ahead", "sdk"}
    for client in ("armd", "armd-ahead"):
        bytes_per_cycle, minimum = float(rows[client][5]), float(rows[client][6])
        if f"{client} bytes" in out and "late replies asked again" in out:
            assert bytes_per_cycle >= minimum  # a stalled host: retries, and said so
        else:
            assert bytes_per_cycle == minimum, out  # accounting: exact
    # the SDK's bytes are the emulator's count too, but on a loaded host a reply it gave up
    # on can spill into its next cycle: only armd's are held to the minimum here
    assert float(rows["sdk"][5]) > 0
    assert "armd bytes" in out and "sdk/armd cycle p50:" in out
    assert "sdk/armd-ahead cycle p50:" in out
