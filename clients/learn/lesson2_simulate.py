"""Lesson 2: simulate first: move one joint of the simulated arm and watch its state.

Start the simulated arm in another terminal first (MuJoCo, no hardware):

    armd

Then this lesson moves the base joint 0.6 rad and back, prints the state ten
times a second and plots the joint's angle and speed, commanded and measured.
The same program drives the real arm: only the daemon's ``--backend`` changes.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from lesson import arguments, save
from matplotlib.figure import Figure

from armd.client import Arm, ArmState


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    with Arm(args.arm, args.connect) as arm:
        info = arm.info()
        print(f"arm {info['arm']}: robot {info['robot']}, {info['backend']} backend, "
              f"{info['rate']:g} Hz")
        for joint in info["joints"]:
            low, high = joint["position"]
            print(f"  {joint['name']}: {low:+.2f} .. {high:+.2f} rad, "
                  f"up to {joint['velocity']:.1f} rad/s")
        arm.home(speed=0.5)

        samples: list[ArmState] = []
        lock = threading.Lock()

        def keep(state: ArmState) -> None:  # called for every state sample
            with lock:
                samples.append(state)

        unsubscribe = arm.subscribe(keep)
        start = arm.state().q
        for target in (start[0] + 0.6, start[0]):
            q = start.copy()
            q[0] = target
            goal = arm.move_joints(q, speed=0.5, wait=False)  # returns at once
            while goal.status not in ("succeeded", "aborted", "canceled", "preempted"):
                state = arm.state()
                print(f"t={state.t:9.3f} s  mode={state.mode:8s} q1={state.q[0]:+.3f} rad  "
                      f"dq1={state.dq[0]:+.3f} rad/s  goal {goal.status}")
                time.sleep(0.1)
            print(f"goal {goal.id}: {goal.wait()}")
        unsubscribe()

    with lock:
        t = np.array([s.t for s in samples]) - samples[0].t
        q = np.array([s.q[0] for s in samples])
        q_cmd = np.array([s.q_cmd[0] for s in samples])
        dq = np.array([s.dq[0] for s in samples])
        dq_cmd = np.array([s.dq_cmd[0] for s in samples])
    print(f"{len(samples)} state samples; largest tracking error "
          f"{1e3 * np.max(np.abs(q_cmd - q)):.1f} mrad")
    figure = Figure(figsize=(8, 5))
    top, bottom = figure.subplots(2, 1, sharex=True)
    top.plot(t, q_cmd, label="commanded")
    top.plot(t, q, "--", label="measured (simulated)")
    top.set_ylabel("j1 angle [rad]")
    top.legend()
    bottom.plot(t, dq_cmd, label="commanded")
    bottom.plot(t, dq, "--", label="measured")
    bottom.set_ylabel("j1 speed [rad/s]")
    bottom.set_xlabel("time [s]")
    figure.suptitle("Lesson 2: one joint, there and back")
    save(figure, args.out, "lesson2_joint.png")


if __name__ == "__main__":
    main()
