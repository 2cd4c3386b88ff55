"""An ideal arm for tests: it is wherever it was last commanded.

With ``measure_load`` it reports load as a position servo would: a joint held
away from its command (stuck) pushes in proportion, up to its torque limit.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from armd.backends.base import Backend, JointState
from armd.errors import BackendError
from armd.robot import FloatArray

#: Command error at which a mock servo pushes with its full torque [rad].
FULL_LOAD_ERROR = 0.05


class MockBackend(Backend):
    """Perfect tracking: the measured state is the last setpoint written.

    Args:
        initial_q: where the arm stands at connect [rad].
        measure_load: report each joint's load (and :attr:`temperature`).
    """

    kind = "mock"

    def __init__(self, initial_q: Sequence[float], measure_load: bool = False) -> None:
        self._q = np.array(initial_q, dtype=float)
        self._dq = np.zeros_like(self._q)
        self._command = self._q.copy()
        self.measure_load = measure_load
        #: each joint's torque limit, as the loop last set it [fraction of full]
        self.torque_limits = np.ones_like(self._q)
        #: each joint's servo temperature [°C], reported with ``measure_load``
        self.temperature = np.full_like(self._q, 30.0)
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
        if not self.measure_load:
            return JointState(self._q.copy(), self._dq.copy())
        push = np.clip((self._command - self._q) / FULL_LOAD_ERROR, -1.0, 1.0)
        load = np.clip(push, -self.torque_limits, self.torque_limits)
        return JointState(self._q.copy(), self._dq.copy(), load, self.temperature.copy())

    async def write(self, q: FloatArray, dq: FloatArray) -> None:  # noqa: D102
        if not self._open:
            raise BackendError("mock backend is not connected")
        if self.fail_writes is not None:
            raise self.fail_writes
        self._q[:] = q
        self._dq[:] = dq
        self._command[:] = q
        for joint, position in self.stuck.items():
            self._q[joint], self._dq[joint] = position, 0.0
        self.writes += 1

    def limit_torque(self, joint: int, fraction: float) -> bool:  # noqa: D102
        self.torque_limits[joint] = fraction
        return True

    def displace(self, q: Sequence[float]) -> None:
        """Move the arm behind the loop's back (someone pushed it while it was unpowered)."""
        self._q[:] = q
        self._dq[:] = 0.0

    def stop(self) -> None:  # noqa: D102
        self._dq[:] = 0.0

    def close(self) -> None:  # noqa: D102
        self._open = False
