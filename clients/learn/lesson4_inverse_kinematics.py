"""Lesson 4: inverse kinematics, numerically with scipy's SLSQP, against ``arm.ik``.

IK asks the opposite of lesson 3: which joint angles put the tool at a given
pose?  The textbook way is to minimise the pose error over the joint angles
within their limits, from one guess, with a general optimiser (SLSQP).  armd
uses a dedicated solver (damped least squares on the Jacobian, with
restarts) in its daemon.  Both get the same 20 reachable targets and the same
starting guess; we count a solve as good when the tool is within 0.1 mm and
1 mrad of the target, and time both.

    python clients/learn/lesson4_inverse_kinematics.py      # with `armd` running
"""

from __future__ import annotations

import time

import numpy as np
from lesson import arguments, save
from lesson3_forward_kinematics import dh_forward_kinematics
from matplotlib.figure import Figure
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from armd.client import Arm

TARGETS = 20
POSITION_OK, ORIENTATION_OK = 1e-4, 1e-3  # [m], [rad]


def pose_errors(q: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """How far the tool at ``q`` is from the 4x4 ``target``: position [m], angle [rad]."""
    pose = dh_forward_kinematics(q)
    position = float(np.linalg.norm(pose[:3, 3] - target[:3, 3]))
    turn = target[:3, :3].T @ pose[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1.0, 1.0)))
    return position, angle


def slsqp_ik(target: np.ndarray, guess: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """The seed's IK: minimise the squared pose error within the joint limits."""

    def cost(q: np.ndarray) -> float:
        pose = dh_forward_kinematics(q)
        position = pose[:3, 3] - target[:3, 3]
        rotation = pose[:3, :3] - target[:3, :3]  # 0 when the orientations agree
        return float(position @ position + 0.01 * np.sum(rotation * rotation))

    result = minimize(cost, guess, method="SLSQP", bounds=limits,
                      options={"ftol": 1e-14, "maxiter": 500})
    return np.asarray(result.x)


def main() -> None:
    """The lesson, top to bottom."""
    args = arguments(__doc__.splitlines()[0])
    rng = np.random.default_rng(4)
    with Arm(args.arm, args.connect) as arm:
        info = arm.info()
        limits = np.array([joint["position"] for joint in info["joints"]])
        guess = np.array(info["home"])
        targets = [dh_forward_kinematics(rng.uniform(limits[:, 0], limits[:, 1]))
                   for _ in range(TARGETS)]
        results: dict[str, list[tuple[bool, float]]] = {"SLSQP": [], "armd": []}
        for target in targets:
            start = time.perf_counter()
            q = slsqp_ik(target, guess, limits)
            took = time.perf_counter() - start
            position, angle = pose_errors(q, target)
            results["SLSQP"].append((position < POSITION_OK and angle < ORIENTATION_OK, took))

            quat_xyzw = Rotation.from_matrix(target[:3, :3]).as_quat()
            start = time.perf_counter()
            answer = arm.ik(target[:3, 3], quat_xyzw, seed=guess)
            took = time.perf_counter() - start
            position, angle = pose_errors(np.array(answer["q"]), target)
            results["armd"].append((position < POSITION_OK and angle < ORIENTATION_OK, took))

    print(f"{TARGETS} reachable targets, one guess (home):")
    print(f"{'method':8s} {'solved':>8s} {'mean time':>11s}")
    for method, runs in results.items():
        solved = sum(ok for ok, _ in runs)
        mean = 1e3 * np.mean([took for _, took in runs])
        print(f"{method:8s} {solved:4d}/{TARGETS} {mean:8.2f} ms")
    print("(armd's time is a round trip over zenoh to the daemon, the solve included)")

    figure = Figure(figsize=(8, 4))
    solved_axes, time_axes = figure.subplots(1, 2)
    names = list(results)
    solved_axes.bar(names, [100 * np.mean([ok for ok, _ in results[n]]) for n in names])
    solved_axes.set_ylabel("targets solved [%]")
    solved_axes.set_ylim(0, 100)
    time_axes.bar(names, [1e3 * np.mean([took for _, took in results[n]]) for n in names])
    time_axes.set_ylabel("mean time per target [ms]")
    figure.suptitle("Lesson 4: IK from one guess, within 0.1 mm and 1 mrad")
    figure.tight_layout()
    save(figure, args.out, "lesson4_ik.png")


if __name__ == "__main__":
    main()
