#!/usr/bin/env python3
"""Move the arm through a few poses and print its state.

Run a daemon first (``armd``), then: ``python clients/example.py``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from armd.client import Arm, ArmState


def show(label: str, state: ArmState) -> None:
    """Print one line of state: mode, joints [rad], tool position [m], loop timing."""
    q = np.array2string(state.q, precision=3, suppress_small=True)
    p = np.array2string(state.ee_p, precision=3, suppress_small=True)
    lateness = state.loop["lateness_us"]["p50"]
    print(f"{label:<12} mode={state.mode:<8} q={q} tool={p} m  lateness p50={lateness} us")


def main() -> None:
    """Connect, move, print."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--arm", default="desk6", help="arm name (default desk6)")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="daemon endpoint")
    args = parser.parse_args()

    with Arm(args.arm, args.connect) as arm:
        info = arm.info()
        print(f"connected to {info['arm']}: {info['robot']} on {info['backend']} "
              f"at {info['rate']:g} Hz, joints {[j['name'] for j in info['joints']]}")
        show("start", arm.state())

        home = np.array(info["home"])
        reach = home + np.array([0.6, -0.3, 0.3, 0.0, 0.0, 0.8])
        arm.move_joints(reach, speed=0.6)  # blocks until reached
        show("reached", arm.state())

        goal = arm.home(wait=False)  # returns at once; the arm moves on
        time.sleep(0.5)
        show("on the way", arm.state())
        goal.wait(timeout=20)
        show("home", arm.state())


if __name__ == "__main__":
    main()
