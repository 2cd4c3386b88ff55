"""Lesson 6: teleoperation and streaming: the keyboard, then a circle in a few lines.

Goals (lessons 2-5) plan a whole motion to rest.  Teleoperation and learned
policies instead send a stream of targets, 10 to 100 a second, and the arm
follows them smoothly within its limits.  From the keyboard:

    armd-teleop          # arrows and w/a/s/d jog the tool, space stops, q quits

Here a program streams: the tool's targets on a 4 cm circle, 50 a second for
one turn of 4 s (joint targets from one IK batch), and we compare the path the
tool took with the circle.  If the program died mid-stream, the daemon's
watchdog would bring the arm to rest within its stream timeout.

    python clients/learn/lesson6_streaming.py      # with `armd` running
"""

from __future__ import annotations

import threading

import numpy as np
from lesson import arguments, save
from matplotlib.figure import Figure

from armd.client import Arm, ArmState

RADIUS, PERIOD, RATE = 0.04, 4.0, 50.0  # [m], [s], [Hz]


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    with Arm(args.arm, args.connect) as arm:
        arm.home()
        home = arm.state()
        centre = home.ee_p - np.array([RADIUS, 0.0, 0.0])  # the circle passes through the tool
        angles = np.linspace(0.0, 2 * np.pi, int(PERIOD * RATE) + 1)
        circle = centre + RADIUS * np.stack([np.cos(angles), np.sin(angles),
                                             np.zeros_like(angles)], axis=1)
        solutions = arm.ik_batch([{"p": p.tolist(), "quat_xyzw": home.ee_quat_xyzw.tolist()}
                                  for p in circle], seed=home.q_cmd.tolist())
        if not all(s["success"] for s in solutions):
            raise SystemExit("some of the circle is out of reach: " + next(
                s["reason"] for s in solutions if not s["success"]))
        targets = [np.array(s["q"]) for s in solutions]

        path: list[np.ndarray] = []
        lock = threading.Lock()

        def keep(state: ArmState) -> None:
            with lock:
                path.append(state.ee_p)

        unsubscribe = arm.subscribe(keep)
        with arm.stream(timeout=0.5) as stream:  # the stream ends (and the arm rests) on exit
            for k in stream.ticks(RATE):
                if k >= len(targets):
                    break
                stream.joints(targets[k])
        unsubscribe()
        arm.home()

    with lock:
        tool = np.array(path)
    distance = np.abs(np.linalg.norm(tool[:, :2] - centre[:2], axis=1) - RADIUS)
    moved = np.linalg.norm(tool - home.ee_p, axis=1) > 1e-3
    print(f"streamed {len(targets)} joint targets at {RATE:g} Hz; the tool stayed within "
          f"{1e3 * np.max(distance[moved]):.2f} mm of the circle "
          f"(median {1e3 * np.median(distance[moved]):.2f} mm)")

    figure = Figure(figsize=(6, 6))
    axes = figure.add_subplot()
    axes.plot(1e3 * circle[:, 0], 1e3 * circle[:, 1], label="the circle streamed")
    axes.plot(1e3 * tool[:, 0], 1e3 * tool[:, 1], "--", label="the tool (measured)")
    axes.set_aspect("equal")
    axes.set_xlabel("x [mm]")
    axes.set_ylabel("y [mm]")
    axes.legend()
    axes.set_title("Lesson 6: a streamed circle, seen from above")
    save(figure, args.out, "lesson6_circle.png")


if __name__ == "__main__":
    main()
