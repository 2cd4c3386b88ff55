"""``armd bench bus``: it runs armd's three read-ahead modes and the SDK, and counts every byte."""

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
    armd = ("armd", "armd-in-tick", "armd-tick-ahead", "armd-warm")
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.startswith(tuple(f"{client} " for client in (*armd, "sdk")))}
    assert set(rows) == {*armd, "sdk"}
    for client in armd:
        bytes_per_cycle, minimum = float(rows[client][6]), float(rows[client][7])
        if f"{client} bytes" in out and "late replies asked again" in out:
            assert bytes_per_cycle >= minimum  # a stalled host: retries, and said so
        else:
            assert bytes_per_cycle == minimum, out  # accounting: exact
    assert float(rows["armd-in-tick"][5]) == 0  # asked in the tick: its reading has no age
    assert 0 < float(rows["armd"][5]) < float(rows["armd-tick-ahead"][5])  # asked ahead
    # the SDK's bytes are the emulator's count too, but on a loaded host a reply it gave up
    # on can spill into its next cycle: only armd's are held to the minimum here
    assert float(rows["sdk"][6]) > 0
    for client in armd[:3]:
        assert f"{client} bytes" in out and f"sdk/{client} cycle p50:" in out
    assert "armd-warm software p50" in out and "right after 4 ms idle" in out
