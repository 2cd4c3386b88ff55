"""What the benchmarks share: a daemon in a subprocess, free ports, option types, limits."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import IO, Any, NamedTuple

import numpy as np

from armd.client import Arm
from armd.errors import NotConnected
from armd.robot import FloatArray

#: Longest wait for a started daemon to answer [s].
START_TIMEOUT = 30.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer > 0."""
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be an integer > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """An argparse type: a number >= 0."""
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


class Limits(NamedTuple):
    """The arm's joint limits, as the daemon's ``info`` gives them.

    Attributes:
        lower, upper: position limits [rad].
        velocity: [rad/s]; acceleration: [rad/s²]; jerk: [rad/s³].
    """

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> Limits:
        """Limits from an ``info`` reply's ``joints``."""
        joints = info["joints"]

        def column(name: str) -> FloatArray:
            return np.array([float(j[name]) for j in joints])

        positions = np.array([j["position"] for j in joints], dtype=float)
        return cls(positions[:, 0], positions[:, 1], column("velocity"),
                   column("acceleration"), column("jerk"))

    @property
    def motion(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The velocity [rad/s], acceleration [rad/s²] and jerk [rad/s³] limits."""
        return self.velocity, self.acceleration, self.jerk


@dataclass(frozen=True)
class DaemonProcess:
    """An ``armd`` subprocess listening on a loopback endpoint.

    Attributes:
        process: the subprocess.
        endpoint: its zenoh endpoint.
        arm: its arm name.
        log: its stderr.
    """

    process: subprocess.Popen[str]
    endpoint: str
    arm: str
    log: IO[str]

    def connect(self, timeout: float = 2.0) -> Arm:
        """A client, once the daemon answers.

        Raises:
            RuntimeError: it exited, or did not answer within :data:`START_TIMEOUT`.
        """
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            if self.process.poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"armd exited early ({self.process.returncode}): "
                                   f"{self.log.read()[-2000:]}")
            with contextlib.suppress(NotConnected):
                return Arm(self.arm, self.endpoint, timeout=timeout)
            if time.monotonic() > deadline:
                raise RuntimeError(f"armd did not answer on {self.endpoint} in "
                                   f"{START_TIMEOUT:g} s")
            time.sleep(0.1)


@contextlib.contextmanager
def daemon_process(arm: str, args: Sequence[str]) -> Iterator[DaemonProcess]:
    """Run ``armd --listen <free loopback port> --name ARM ARGS``; SIGTERM it at the end."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    command = [sys.executable, "-m", "armd.cli", "--listen", endpoint, "--name", arm, *args]
    with tempfile.TemporaryFile("w+") as log:
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, text=True,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            yield DaemonProcess(process, endpoint, arm, log)
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
