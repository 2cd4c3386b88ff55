"""Lesson 5: a straight line, with a trapezoidal velocity profile and with armd's jerk limit.

The seed's way: interpolate the tool along the line with a trapezoidal speed
profile (accelerate at the limit, cruise, decelerate).  Its acceleration
jumps from 0 to the limit in an instant, so its jerk (the rate of change of
acceleration) is infinite at four moments: that is the knock you hear and the
shake you see on a real arm.  armd's ``move_linear`` limits the jerk as well
(Ruckig), so the acceleration ramps.  We run armd's line on the arm, read the
commanded tool path back from its state, and plot both profiles with the
robot's Cartesian limits.

    python clients/learn/lesson5_trajectories.py      # with `armd` running
"""

from __future__ import annotations

import threading

import numpy as np
from lesson import arguments, save
from matplotlib.figure import Figure

from armd.client import Arm, ArmState
from armd.robot import load_robot

MOVE = np.array([0.0, 0.12, 0.0])  # [m]: 12 cm to the left, orientation kept


def trapezoid(length: float, speed: float, acceleration: float, dt: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """The seed's profile: time [s] and distance along the line [m], sampled every ``dt``."""
    ramp = speed / acceleration  # time to reach full speed [s]
    if acceleration * ramp**2 > length:  # too short to reach it: a triangle
        ramp = np.sqrt(length / acceleration)
        speed = acceleration * ramp
    cruise = (length - acceleration * ramp**2) / speed
    total = 2 * ramp + cruise
    t = np.arange(0.0, total + dt, dt)
    s = np.where(t < ramp, 0.5 * acceleration * t**2,
                 np.where(t < ramp + cruise, 0.5 * acceleration * ramp**2 + speed * (t - ramp),
                          length - 0.5 * acceleration * np.clip(total - t, 0, None)**2))
    return t, s


def derivatives(t: np.ndarray, s: np.ndarray) -> list[np.ndarray]:
    """Distance, speed, acceleration and jerk, by finite differences."""
    out = [s]
    for _ in range(3):
        out.append(np.gradient(out[-1], t))
    return out


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    with Arm(args.arm, args.connect) as arm:
        info = arm.info()
        limits = load_robot(info["robot"]).cartesian
        arm.home()
        start = arm.state().ee_p
        samples: list[ArmState] = []
        lock = threading.Lock()

        def keep(state: ArmState) -> None:
            with lock:
                samples.append(state)

        unsubscribe = arm.subscribe(keep)
        arm.move_linear(MOVE, relative=True, speed=1.0)
        unsubscribe()
        with lock:
            moving = [s for s in samples if s.mode == "moving"]
        poses = arm.fk(np.array([s.q_cmd for s in moving]))["poses"]  # one query for all
        commanded = np.array([pose["p"] for pose in poses])
        arm.home()

    direction = MOVE / np.linalg.norm(MOVE)
    t_armd = np.array([s.t for s in moving]) - moving[0].t
    armd = derivatives(t_armd, (commanded - start) @ direction)
    dt = float(np.median(np.diff(t_armd)))
    t_seed, s_seed = trapezoid(float(np.linalg.norm(MOVE)), limits.speed, limits.acceleration, dt)
    seed = derivatives(t_seed, s_seed)

    print(f"a {100 * np.linalg.norm(MOVE):.0f} cm line; limits: {limits.speed} m/s, "
          f"{limits.acceleration} m/s², {limits.jerk} m/s³")
    for name, t, profile in (("trapezoid", t_seed, seed), ("armd", t_armd, armd)):
        print(f"{name:10s} {t[-1]:.2f} s, peak speed {np.max(profile[1]):.3f} m/s, "
              f"peak acceleration {np.max(np.abs(profile[2])):.2f} m/s², "
              f"peak jerk {np.max(np.abs(profile[3])):.0f} m/s³")

    figure = Figure(figsize=(8, 9))
    rows = figure.subplots(4, 1, sharex=True)
    labels = ("distance [m]", "speed [m/s]", "acceleration [m/s²]", "jerk [m/s³]")
    bounds = (None, limits.speed, limits.acceleration, limits.jerk)
    for k, (axes, label, bound) in enumerate(zip(rows, labels, bounds, strict=True)):
        axes.plot(t_seed, seed[k], label="trapezoid (seed)")
        axes.plot(t_armd, armd[k], label="armd (jerk-limited)")
        if bound is not None:
            for sign in (1, -1):
                axes.axhline(sign * bound, color="grey", ls=":", lw=1)
        axes.set_ylabel(label)
    rows[3].set_ylim(-3 * limits.jerk, 3 * limits.jerk)  # the trapezoid's spikes go far beyond
    rows[0].legend()
    rows[-1].set_xlabel("time [s]")
    figure.suptitle("Lesson 5: the same line, two velocity profiles (dotted: the limits)")
    save(figure, args.out, "lesson5_profiles.png")


if __name__ == "__main__":
    main()
