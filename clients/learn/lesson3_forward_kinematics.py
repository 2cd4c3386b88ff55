"""Lesson 3: forward kinematics from desk6's Denavit-Hartenberg table, against ``arm.fk``.

Each row of the table (d, a, α, with θ the joint angle) is one homogeneous
transform; their product is the tool's pose in the base frame.  armd computes
the same pose with Pinocchio from the robot's model file: the two agree to a
nanometre.  The figure draws the arm's joint frames as the table places them.

    python clients/learn/lesson3_forward_kinematics.py      # with `armd` running
"""

from __future__ import annotations

import numpy as np
from lesson import arguments, save
from matplotlib.figure import Figure

from armd.client import Arm

#: desk6's standard DH table, one row per joint: d [m], a [m], α [rad]; θ_i = q_i.
DH_TABLE = np.array([
    [0.100, 0.000, np.pi / 2],
    [0.000, 0.200, 0.0],
    [0.000, 0.200, 0.0],
    [0.150, 0.000, np.pi / 2],
    [0.000, 0.000, -np.pi / 2],
    [0.080, 0.000, 0.0],
])


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """One DH row as a 4x4 transform: rotate θ about z, move d along z, a along x, rotate α."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """The base frame and every joint's frame after it, at joint angles ``q`` [rad]."""
    frames = [np.eye(4)]
    for theta, (d, a, alpha) in zip(q, DH_TABLE, strict=True):
        frames.append(frames[-1] @ dh_transform(theta, d, a, alpha))
    return frames


def dh_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """The tool's pose (4x4) at joint angles ``q`` [rad]."""
    return dh_frames(q)[-1]


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    rng = np.random.default_rng(3)
    with Arm(args.arm, args.connect) as arm:
        limits = np.array([joint["position"] for joint in arm.info()["joints"]])
        worst = 0.0
        for _ in range(5):
            q = rng.uniform(limits[:, 0], limits[:, 1])
            ours = dh_forward_kinematics(q)[:3, 3]
            armds = np.array(arm.fk(q)["p"])
            error = float(np.max(np.abs(ours - armds)))
            worst = max(worst, error)
            print(f"q = {np.round(q, 3)}\n  DH   p = {np.round(ours, 6)} m"
                  f"\n  armd p = {np.round(armds, 6)} m   difference {error:.1e} m")
        home = np.array(arm.info()["home"])
    print(f"largest difference: {worst:.1e} m")
    if worst > 1e-9:
        raise SystemExit("the DH table and armd disagree: is the arm desk6?")

    points = np.array([frame[:3, 3] for frame in dh_frames(home)])
    figure = Figure(figsize=(6, 6))
    axes = figure.add_subplot(projection="3d")
    axes.plot(points[:, 0], points[:, 1], points[:, 2], "o-", lw=3)
    for frame in dh_frames(home):
        for column, colour in zip(range(3), "rgb", strict=True):  # each frame's x, y, z axis
            end = frame[:3, 3] + 0.04 * frame[:3, column]
            axes.plot(*zip(frame[:3, 3], end, strict=True), colour)
    axes.set_xlabel("x [m]")
    axes.set_ylabel("y [m]")
    axes.set_zlabel("z [m]")
    axes.set_box_aspect((1, 1, 1))
    axes.set_title("Lesson 3: desk6's DH frames at home (x red, y green, z blue)")
    save(figure, args.out, "lesson3_frames.png")


if __name__ == "__main__":
    main()
