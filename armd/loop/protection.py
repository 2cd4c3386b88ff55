"""Stall, grasp and temperature protection of the servos, from the load and heat they report.

Burnt grippers and stripped gears come from a servo held against something at
full torque.  Each tick the loop hands the measured state to a :class:`Protector`:

* **Stall**: an arm joint held still at ``stall_load`` or more for ``stall_time``
  is *released*: the loop commands it where it is (the push ends) and, once
  it has settled, its torque is limited to ``stall_torque`` or to what holding
  the arm up takes, whichever is more, until the next motion.
* **Grasp**: the gripper moves at ``grasp_torque``; closing on an object (still,
  at most of that torque) is a grasp, then held at ``hold_torque``.
* **Heat**: a servo at ``max_temperature`` ends the goals that drive it and
  refuses new ones until it is :data:`COOL_BY` cooler.

The protector decides and limits torque through the backend; the loop ends goals
and re-anchors commands.  A backend that measures no load (the mock) gets no
stall or early-grasp detection; one without thermometers (the sim) no heat check.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from armd.backends.base import Backend, JointState
from armd.robot import FloatArray, Robot

#: Slower than this a joint counts as held still [rad/s].
STILL = 0.05
#: Time after a release before the load holding the joint up is measured [s].
RELEASE_SETTLE = 0.2
#: Torque a released joint keeps above what holds it up [fraction of full].
HOLD_MARGIN = 0.15
#: Share of ``grasp_torque`` the gripper's load reaches when it is stopped by an object.
GRASP_SHARE = 0.8
#: Time the gripper must stay so before it counts as a grasp [s].
GRASP_TIME = 0.15
#: Cooling below ``max_temperature`` before a hot servo may drive goals again [°C].
COOL_BY = 5.0


class Protector:
    """Watches load and temperature per joint; limits torque through the backend.

    Args:
        robot: the robot (its ``[protection]`` and ``[gripper]`` tables).
        backend: where torque limits go.
        event: called with each protection event (``kind`` ``protection``).
    """

    def __init__(self, robot: Robot, backend: Backend,
                 event: Callable[[dict[str, Any]], None]) -> None:
        self.config = robot.protection
        self.names = robot.joint_names
        self.backend = backend
        self.event = event
        gripper = robot.gripper
        self.gripper = None if gripper is None else self.names.index(gripper.joint)
        self.grasp_torque = 1.0 if gripper is None else gripper.grasp_torque
        self.hold_torque = 1.0 if gripper is None else gripper.hold_torque
        self.limits: FloatArray = np.ones(robot.dof)  # torque limits asked for [fraction]
        self._still_since: FloatArray = np.full(robot.dof, math.nan)  # held loaded since [s]
        self._timing = False  # some joint's time held loaded is being counted
        self._released: dict[int, float | None] = {}  # joint -> release time, None once limited
        self._hot: set[int] = set()
        self._grasp_since: float | None = None
        self.holding = False  # the gripper holds a grasped object at hold_torque

    # -- torque limits ---------------------------------------------------------

    def start(self) -> None:
        """Set every limit at start-up: full torque, the gripper at its grasp torque.

        Written even where unchanged, so a limit a previous run left is lifted.
        """
        for joint in range(len(self.names)):
            full = self.grasp_torque if joint == self.gripper else 1.0
            self.limits[joint] = full
            self.backend.limit_torque(joint, full)

    def _limit(self, joint: int, fraction: float) -> None:
        if self.limits[joint] != fraction:
            self.limits[joint] = fraction
            self.backend.limit_torque(joint, fraction)

    def arm_moves(self) -> None:
        """A new arm goal or stream: released joints get their full torque back."""
        for joint in self._released:
            self._limit(joint, 1.0)
        self._released.clear()
        self._still_since[:] = math.nan
        self._timing = False

    def gripper_moves(self) -> None:
        """A new gripper goal: it moves and grasps at its grasp torque."""
        if self.gripper is not None:
            self.holding = False
            self._grasp_since = None
            self._limit(self.gripper, self.grasp_torque)

    def hold_grasp(self) -> None:
        """The gripper holds what it grasped: at its holding torque."""
        if self.gripper is not None:
            self.holding = True
            self._limit(self.gripper, self.hold_torque)

    # -- per tick --------------------------------------------------------------

    def stalled(self, t: float, measured: JointState) -> list[int]:
        """Arm joints newly stalled at ``t`` [s]: to be commanded where they are."""
        load = measured.load
        if load is None or not self.config.enabled:
            return []
        loaded = np.abs(load) >= self.config.stall_load
        if self.gripper is not None:
            loaded[self.gripper] = False  # a grasp is a stall on purpose
        if not loaded.any():  # the common case, every tick: nothing more to do
            if self._timing:
                self._still_since[:] = math.nan
                self._timing = False
            return []
        loaded &= np.abs(measured.dq) < STILL
        self._timing = True
        self._still_since[~loaded] = math.nan
        fresh = loaded & np.isnan(self._still_since)
        self._still_since[fresh] = t
        stalled = [int(j) for j in np.flatnonzero(loaded) if int(j) not in self._released
                   and t - self._still_since[j] >= self.config.stall_time]
        for joint in stalled:
            self._released[joint] = t
        return stalled

    def stall_reason(self, joint: int, measured: JointState) -> str:
        """Why ``joint`` was released: its load, temperature and for how long."""
        assert measured.load is not None
        degrees = temperature_of(measured, joint)
        where = "" if degrees is None else f", {degrees:.0f} °C"
        return (f"joint {self.names[joint]} stalled: held still at "
                f"{abs(measured.load[joint]):.0%} load{where} for "
                f"{self.config.stall_time:g} s (stall_load {self.config.stall_load:.0%}); "
                f"commanded where it is")

    def settle(self, t: float, measured: JointState) -> None:
        """Limit the torque of joints released long enough ago to have settled."""
        if not self._released:
            return
        assert measured.load is not None
        for joint, since in self._released.items():
            if since is None or t - since < RELEASE_SETTLE:
                continue
            assert measured.load is not None
            holding = abs(float(measured.load[joint]))
            limit = min(1.0, max(self.config.stall_torque, holding + HOLD_MARGIN))
            self._released[joint] = None
            self._limit(joint, limit)
            note = (" (still that loaded at rest: is the arm too heavy for the servo?)"
                    if holding >= self.config.stall_load else "")
            self.event({"kind": "protection", "t": t, "status": "limited",
                        "joint": self.names[joint], "load": round(holding, 3),
                        "torque_limit": round(limit, 3),
                        "message": f"joint {self.names[joint]} torque limited to {limit:.0%} "
                                   f"until its next motion; {holding:.0%} holds it{note}"})

    def grasped(self, t: float, measured: JointState) -> bool:
        """Whether the gripper has been stopped by an object for :data:`GRASP_TIME`."""
        joint, load = self.gripper, measured.load
        if joint is None or load is None or not self.config.enabled:
            return False
        pressing = (abs(load[joint]) >= GRASP_SHARE * self.limits[joint]
                    and abs(measured.dq[joint]) < STILL)
        if not pressing:
            self._grasp_since = None
            return False
        if self._grasp_since is None:
            self._grasp_since = t
        return t - self._grasp_since >= GRASP_TIME

    def heat(self, t: float, measured: JointState) -> list[int]:
        """Joints whose servo newly reached ``max_temperature``; cooled ones are forgiven."""
        temperature = measured.temperature
        if temperature is None or not self.config.enabled:
            return []
        limit = self.config.max_temperature
        hot = []
        for joint, degrees in enumerate(temperature):
            if degrees >= limit and joint not in self._hot:
                self._hot.add(joint)
                hot.append(joint)
            elif degrees < limit - COOL_BY and joint in self._hot:
                self._hot.discard(joint)
                self.event({"kind": "protection", "t": t, "status": "cooled",
                            "joint": self.names[joint], "temperature": float(degrees),
                            "message": f"joint {self.names[joint]}'s servo cooled to "
                                       f"{degrees:.0f} °C: it drives goals again"})
        return hot

    def too_hot(self, gripper: bool) -> str:
        """Why a goal may not drive the arm (``gripper`` False) or the gripper now, or ''."""
        joints = [j for j in sorted(self._hot) if (j == self.gripper) == gripper]
        if not joints:
            return ""
        names = ", ".join(self.names[j] for j in joints)
        return (f"the servo of {names} is at or over max_temperature "
                f"{self.config.max_temperature:g} °C; it drives goals again "
                f"{COOL_BY:g} °C cooler")

    def report(self) -> dict[str, Any]:
        """Protection's part of state: torque limits, released and hot joints, the grasp."""
        return {"torque_limit": [round(float(x), 3) for x in self.limits],
                "released": [self.names[j] for j in sorted(self._released)],
                "hot": [self.names[j] for j in sorted(self._hot)],
                "holding": self.holding}


def temperature_of(measured: JointState, joint: int) -> float | None:
    """A joint's servo temperature [°C], or None where not measured."""
    temperature = measured.temperature
    if temperature is None or math.isnan(temperature[joint]):
        return None
    return float(temperature[joint])
