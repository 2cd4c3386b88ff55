"""No process outlives the daemon: its kinematics worker and multiprocessing's helpers.

Descendants are found by scanning ``/proc`` (no psutil); they are collected while
the daemon lives, because once it is killed they are re-parented to init.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import REPO, armd_command, free_port, start_daemon

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")

#: Longest a descendant may outlive the daemon [s] (the worker polls its parent every 0.5 s).
GRACE = 5.0


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # the name, in parentheses, may hold spaces
    return fields[0], int(fields[1])


def descendants(pid: int) -> set[int]:
    """The live processes below ``pid`` (children, their children...)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            parents.setdefault(stat[1], []).append(int(entry.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped, does not count)."""
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def command(pid: int) -> str:
    """A process's command line, for messages."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160]
    except OSError:
        return "?"


def survivors(pids: set[int], grace: float = GRACE) -> list[str]:
    """Those of ``pids`` still alive after ``grace`` [s] (killed then, so none leaks)."""
    deadline = time.monotonic() + grace
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [p for p in pids if alive(p)]
    described = [f"{p}: {command(p)}" for p in left]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    return described


class Watcher:
    """Collects a process's descendants every few ms until it exits."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.seen: set[int] = set()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.is_set():
            self.seen |= descendants(self.pid)
            self._done.wait(0.01)

    def stop(self) -> set[int]:
        self._done.set()
        self._thread.join()
        return self.seen


@pytest.fixture
def watched() -> Iterator[list[set[int]]]:
    """Sets of descendants the test collected; any still alive at the end is killed."""
    collected: list[set[int]] = []
    yield collected
    for pids in collected:
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


# -- (a) SIGKILL and SIGTERM ------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_no_descendant_outlives_the_daemon(sig: signal.Signals,
                                           watched: list[set[int]]) -> None:
    """Three start/stop cycles; each time the worker and the resource tracker go too."""
    for cycle in range(3):
        daemon = start_daemon("--backend", "mock")
        pids = descendants(daemon.process.pid)
        watched.append(pids)
        commands = [command(p) for p in pids]
        assert any("spawn_main" in c for c in commands), commands  # the worker was found
        daemon.process.send_signal(sig)
        code = daemon.process.wait(timeout=20)
        assert code == (0 if sig == signal.SIGTERM else -signal.SIGKILL), cycle
        assert survivors(pids) == [], f"cycle {cycle}: outlived the daemon"
        daemon.process.communicate(timeout=5)  # its pipes close once nobody holds them


def test_a_worker_ends_when_the_process_that_started_it_is_killed() -> None:
    """The portable backstop alone (no PR_SET_PDEATHSIG): the worker watches its parent's pid."""
    watch = ("import os; from armd.kinematics.service import _watch_parent; "
             "parent = os.getppid(); print(os.getpid(), flush=True); _watch_parent(parent, 0.05)")
    parent = subprocess.Popen(
        [sys.executable, "-c", "import subprocess, sys, time; "
         f"subprocess.Popen([sys.executable, '-c', {watch!r}]); time.sleep(60)"],
        cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
    finally:
        parent.kill()
        parent.wait()
    assert survivors({child}, grace=2.0) == []


# -- (b) SIGTERM at any moment after start ------------------------------------------------

#: Longest Python itself may take to start, before armd's first line runs [s]: until then
#: no process can catch a signal.  About 20-60 ms here (site's editable-install finder is
#: most of it), more on a loaded machine.
PYTHON_START = 0.1


def catches_sigterm(pid: int) -> bool:
    """True when ``pid`` has a handler for SIGTERM (its ``SigCgt`` mask in /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


@pytest.mark.parametrize("delay", [0.05, 0.1, 0.2, 0.4, 0.8, 1.5])
def test_sigterm_at_any_moment_of_start_up_exits_0(delay: float,
                                                   watched: list[set[int]]) -> None:
    """SIGTERM ``delay`` s after the process starts: a clean exit 0, nothing left behind.

    The one exception is a signal that arrives while Python itself is still
    starting (its handler is not installed yet, which only the first
    :data:`PYTHON_START` s can see): it kills the process, as it would any program.
    """
    process = subprocess.Popen(
        armd_command("--listen", f"tcp/127.0.0.1:{free_port()}", "--backend", "mock"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = Watcher(process.pid)
    time.sleep(delay)
    caught = catches_sigterm(process.pid)
    process.send_signal(signal.SIGTERM)
    try:
        code = process.wait(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
    pids = watcher.stop()
    watched.append(pids)
    _, err = process.communicate(timeout=5)
    assert survivors(pids) == []
    assert "Traceback" not in err, err
    if code == -signal.SIGTERM:  # acceptable only before any of armd's code ran
        assert not caught and delay <= PYTHON_START, (
            f"killed by SIGTERM {delay} s after the start (a handler was installed: {caught})")
    else:
        assert code == 0, err
