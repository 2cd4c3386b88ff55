"""The MuJoCo simulation backend (the default: no hardware needed).

Physics runs on the model's own timestep (1 ms for desk6), stepped until the
simulated clock reaches the tick's time, so a control tick advances exactly
the time that passed, and a late or missed tick is caught up, not lost.
Servos are the model's position actuators: the loop writes their targets.
Their force against its limit (``forcerange``) is the load state reports, and
the loop's torque limits scale that range.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from armd.backends.base import Backend, JointState
from armd.backends.model import compile_model
from armd.errors import BackendError, ConfigError
from armd.robot import FloatArray, Robot

log = logging.getLogger(__name__)

#: Longest simulated catch-up in one tick [s]; beyond this the sim skips time
#: rather than stall the loop (only after a pause of the whole process).
MAX_CATCH_UP = 0.1
#: Viewer refresh period [s].
VIEWER_PERIOD = 1 / 60
#: Longest wait for the viewer's window to close [s].
VIEWER_CLOSE_TIMEOUT = 2.0


class SimBackend(Backend):
    """A MuJoCo model of the robot, driven through its position actuators.

    Args:
        robot: the robot definition; its model file is compiled by MuJoCo.
        initial_q: start pose [rad]; default the robot's home.
        viewer: open MuJoCo's passive viewer (needs a display).
    """

    kind = "sim"

    def __init__(
        self, robot: Robot, initial_q: Sequence[float] | None = None, viewer: bool = False
    ) -> None:
        self.model = compile_model(robot)
        self.data = mujoco.MjData(self.model)
        self._qpos = _index([self._joint(name).qposadr[0] for name in robot.joint_names])
        self._qvel = _index([self._joint(name).dofadr[0] for name in robot.joint_names])
        self._ctrl = _index([self._actuator_for(name) for name in robot.joint_names])
        self._timestep = float(self.model.opt.timestep)
        limited = self.model.actuator_forcelimited[self._ctrl].astype(bool)
        #: each actuator's full force [N.m], inf where the model sets no forcerange
        self._full_force = np.where(limited, np.abs(self.model.actuator_forcerange[self._ctrl, 1]),
                                    np.inf)
        self._initial = np.array(robot.home if initial_q is None else initial_q, dtype=float)
        self._want_viewer = viewer
        self._viewer: Any = None
        self._viewer_threads: list[threading.Thread] = []  # MuJoCo does not expose its own
        self._last_sync = 0.0
        self._time_offset: float | None = None
        self.skipped_time = 0.0  # simulated time dropped after long pauses [s]

    async def connect(self) -> JointState:  # noqa: D102
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos] = self._initial
        self.data.ctrl[self._ctrl] = self._initial
        mujoco.mj_forward(self.model, self.data)
        if self._want_viewer:
            before = set(threading.enumerate())
            self._viewer = _open_viewer(self.model, self.data)
            self._viewer_threads = [t for t in threading.enumerate() if t not in before]
        return self._state()

    async def read(self, t: float) -> JointState:  # noqa: D102
        if self._time_offset is None:
            self._time_offset = t - self.data.time
        target = t - self._time_offset
        behind = target - self.data.time
        if behind > MAX_CATCH_UP:
            self.skipped_time += behind - MAX_CATCH_UP
            self._time_offset += behind - MAX_CATCH_UP
            target = t - self._time_offset
        before = self.data.time
        steps = int((target - before) / self._timestep + 0.5)
        if steps > 0:
            mujoco.mj_step(self.model, self.data, steps)
            if self.data.time < before + 0.5 * self._timestep:  # MuJoCo reset it: diverged
                self._time_offset = t - self.data.time
                raise BackendError("simulation diverged: MuJoCo reset it after bad accelerations")
        self._sync_viewer(t)
        return self._state()

    async def write(self, q: FloatArray, dq: FloatArray) -> None:  # noqa: D102
        self.data.ctrl[self._ctrl] = q

    def limit_torque(self, joint: int, fraction: float) -> bool:  # noqa: D102
        full = self._full_force[joint]
        if not np.isfinite(full):
            return False
        actuator = np.arange(self.model.nu)[self._ctrl][joint]
        self.model.actuator_forcerange[actuator] = (-full * fraction, full * fraction)
        return True

    def stop(self) -> None:  # noqa: D102
        try:
            self.data.ctrl[self._ctrl] = self.data.qpos[self._qpos]
        except Exception:
            log.exception("sim stop failed")

    def close(self) -> None:  # noqa: D102
        if self._viewer is not None:
            viewer, self._viewer = self._viewer, None
            viewer.close()
            # Its render thread must be gone before the process exits, or it draws
            # into a destroyed window (an X error, then a crash at exit).
            for thread in self._viewer_threads:
                thread.join(VIEWER_CLOSE_TIMEOUT)

    @property
    def sim_time(self) -> float:
        """Simulated time since connect [s]."""
        return float(self.data.time)

    def _state(self) -> JointState:
        load = self.data.actuator_force[self._ctrl] / self._full_force
        return JointState(self.data.qpos[self._qpos].copy(), self.data.qvel[self._qvel].copy(),
                          load)

    def _sync_viewer(self, t: float) -> None:
        if self._viewer is None or t - self._last_sync < VIEWER_PERIOD:
            return
        self._last_sync = t
        if self._viewer.is_running():
            self._viewer.sync()

    def _joint(self, name: str) -> Any:
        try:
            return self.model.joint(name)
        except KeyError as exc:
            raise ConfigError(f"joint {name!r} is not in the MuJoCo model") from exc

    def _actuator_for(self, joint_name: str) -> int:
        joint_id = self._joint(joint_name).id
        for a in range(self.model.nu):
            if (self.model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                    and self.model.actuator_trnid[a, 0] == joint_id):
                return a
        raise ConfigError(f"joint {joint_name!r} has no actuator in the MuJoCo model")


def _index(indices: list[int]) -> slice | np.ndarray:
    """Indices into MuJoCo's arrays: a slice when contiguous (cheaper than fancy indexing)."""
    first = indices[0]
    if indices == list(range(first, first + len(indices))):
        return slice(first, first + len(indices))
    return np.array(indices)


def _open_viewer(model: mujoco.MjModel, data: mujoco.MjData) -> Any:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError(
            "--viewer needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set"
        )
    import mujoco.viewer

    return mujoco.viewer.launch_passive(model, data, show_left_ui=False, show_right_ui=False)
