"""An ideal arm for tests: it is wherever it was last commanded."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from armd.backends.base import Backend, JointState
from armd.errors import BackendError
from armd.robot import FloatArray


class MockBackend(Backend):
    """Perfect tracking: the measured state is the last setpoint written.

    Args:
        initial_q: where the arm stands at connect [rad].
    """

    kind = "mock"

    def __init__(self, initial_q: Sequence[float]) -> None:
        self._q = np.array(initial_q, dtype=float)
        self._dq = np.zeros_like(self._q)
        self._open = False
        self.writes = 0
        #: set to an exception to make reads (or writes) fail: fault injection
        self.fail_reads: BackendError | None = None
        self.fail_writes: BackendError | None = None
        #: joint index -> position [rad] where that joint is stuck (a blocked joint)
        self.stuck: dict[int, float] = {}

    async def connect(self) -> JointState:  # noqa: D102
        self._open = True
        return JointState(self._q.copy(), self._dq.copy())

    async def read(self, t: float) -> JointState:  # noqa: D102
        if not self._open:
            raise BackendError("mock backend is not connected")
        if self.fail_reads is not None:
            raise self.fail_reads
        return JointState(self._q.copy(), self._dq.copy())

    async def write(self, q: FloatArray, dq: FloatArray) -> None:  # noqa: D102
        if not self._open:
            raise BackendError("mock backend is not connected")
        if self.fail_writes is not None:
            raise self.fail_writes
        self._q[:] = q
        self._dq[:] = dq
        for joint, position in self.stuck.items():
            self._q[joint], self._dq[joint] = position, 0.0
        self.writes += 1

    def displace(self, q: Sequence[float]) -> None:
        """Move the arm behind the loop's back (someone pushed it while it was unpowered)."""
        self._q[:] = q
        self._dq[:] = 0.0

    def stop(self) -> None:  # noqa: D102
        self._dq[:] = 0.0

    def close(self) -> None:  # noqa: D102
        self._open = False
