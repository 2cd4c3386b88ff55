"""``armd plot``: a recording's motion as PNG figures.

    armd plot FILE.mcap [--out DIR]

One figure per joint (position, velocity, acceleration and jerk over time,
each against the joint's limits), the tool's path (in 3D, seen from above
and from the side), the tracking error (commanded minus measured, per joint)
and the loop's timing (lateness and compute time per tick).  Commanded
values are the daemon's (``q_cmd``, ``dq_cmd``, ``ddq_cmd``; jerk is the
change of ``ddq_cmd`` between samples); measured ones are what the backend
read (``q``, ``dq``).  Every axis says its unit.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed (a headless arm computer)

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from armd.recording.file import Recording, read_recording
from armd.robot import FloatArray

#: Figure size [in] and resolution [dpi] of the PNGs.
SIZE, DPI = (11.0, 8.5), 100
COMMANDED, MEASURED, LIMIT = "tab:blue", "tab:orange", "tab:red"


def make_figures(recording: Recording) -> dict[str, Figure]:
    """Every figure of ``recording``, by name.

    Raises:
        ValueError: it holds fewer than two state samples.
    """
    if len(recording.states) < 2:
        raise ValueError(f"the recording holds {len(recording.states)} state samples: "
                         f"nothing to plot")
    t = recording.series("t")
    t = t - t[0]
    figures = {f"joint_{name}": _joint_figure(recording, t, k, name)
               for k, name in enumerate(_names(recording))}
    figures["tool_path"] = _tool_figure(recording)
    figures["tracking"] = _tracking_figure(recording, t)
    figures["loop"] = _loop_figure(recording, t)
    return figures


def _names(recording: Recording) -> list[str]:
    joints = recording.info.get("joints", [])
    dof = recording.series("q").shape[1]
    names = [str(joint.get("name", k)) for k, joint in enumerate(joints)]
    return names if len(names) == dof else [f"joint {k}" for k in range(dof)]


def _joint_figure(recording: Recording, t: FloatArray, k: int, name: str) -> Figure:
    figure, (position, velocity, acceleration, jerk) = plt.subplots(
        4, 1, sharex=True, figsize=SIZE, layout="constrained")
    figure.suptitle(f"{recording.arm}: joint {name}")
    position.plot(t, recording.series("q_cmd")[:, k], color=COMMANDED, label="commanded")
    position.plot(t, recording.series("q")[:, k], color=MEASURED, label="measured", lw=0.8)
    joints = recording.info.get("joints", [])
    if k < len(joints) and len(joints[k].get("position", ())) == 2:
        for bound in joints[k]["position"]:
            position.axhline(bound, color=LIMIT, ls="--", lw=0.8)
    position.set_ylabel("position [rad]")
    position.legend(loc="upper right")
    velocity.plot(t, recording.series("dq_cmd")[:, k], color=COMMANDED)
    velocity.plot(t, recording.series("dq")[:, k], color=MEASURED, lw=0.8)
    velocity.set_ylabel("velocity [rad/s]")
    ddq = recording.series("ddq_cmd")[:, k]
    acceleration.plot(t, ddq, color=COMMANDED)
    acceleration.set_ylabel("acceleration [rad/s²]")
    dt = np.diff(t)
    jerk.plot(t[1:], np.diff(ddq) / np.where(dt > 0, dt, np.nan), color=COMMANDED)
    jerk.set_ylabel("jerk [rad/s³]")
    jerk.set_xlabel("time [s]")
    for axis, limit in ((velocity, "velocity"), (acceleration, "acceleration"), (jerk, "jerk")):
        bound = recording.joint_limits(limit)[k] if k < len(joints) else np.nan
        if np.isfinite(bound):
            for sign in (-1, 1):
                axis.axhline(sign * bound, color=LIMIT, ls="--", lw=0.8,
                             label="limit" if sign > 0 else None)
    velocity.legend(["commanded", "measured", "limit"], loc="upper right")
    for axis in (position, velocity, acceleration, jerk):
        axis.grid(alpha=0.3)
    return figure


def _tool_figure(recording: Recording) -> Figure:
    p = np.array([sample["ee"]["p"] for sample in recording.states], dtype=float)
    figure = plt.figure(figsize=SIZE, layout="constrained")
    figure.suptitle(f"{recording.arm}: tool path (measured)")
    space = figure.add_subplot(2, 2, (1, 3), projection="3d")  # the left half; planes right
    space.plot(p[:, 0], p[:, 1], p[:, 2], color=MEASURED)
    space.scatter(*p[0], color="green", label="start")
    space.scatter(*p[-1], color="black", label="end")
    space.set_xlabel("x [m]")
    space.set_ylabel("y [m]")
    space.set_zlabel("z [m]")
    space.legend()
    for cell, (first, second) in ((2, (0, 1)), (4, (0, 2))):
        plane = figure.add_subplot(2, 2, cell)
        plane.plot(p[:, first], p[:, second], color=MEASURED)
        plane.plot(*p[0, [first, second]], "o", color="green")
        plane.plot(*p[-1, [first, second]], "o", color="black")
        plane.set_xlabel(f"{'xyz'[first]} [m]")
        plane.set_ylabel(f"{'xyz'[second]} [m]")
        plane.set_title("from above" if second == 1 else "from the side")
        plane.set_aspect("equal", adjustable="datalim")
        plane.grid(alpha=0.3)
    return figure


def _tracking_figure(recording: Recording, t: FloatArray) -> Figure:
    error = (recording.series("q_cmd") - recording.series("q")) * 1e3
    figure, axis = plt.subplots(figsize=SIZE, layout="constrained")
    figure.suptitle(f"{recording.arm}: tracking error (commanded - measured)")
    for k, name in enumerate(_names(recording)):
        axis.plot(t, error[:, k], label=name, lw=0.9)
    axis.set_xlabel("time [s]")
    axis.set_ylabel("error [mrad]")
    axis.legend(loc="upper right")
    axis.grid(alpha=0.3)
    return figure


def _loop_figure(recording: Recording, t: FloatArray) -> Figure:
    figure, (lateness, compute) = plt.subplots(2, 1, sharex=True, figsize=SIZE,
                                               layout="constrained")
    figure.suptitle(f"{recording.arm}: control loop (over the last 2000 ticks at each sample)")
    for axis, field in ((lateness, "lateness_us"), (compute, "compute_us")):
        for statistic in ("p50", "p99", "max"):
            values = [sample.get("loop", {}).get(field, {}).get(statistic, np.nan)
                      for sample in recording.states]
            axis.plot(t, np.array(values, dtype=float), label=statistic)
        axis.legend(loc="upper right")
        axis.grid(alpha=0.3)
    lateness.set_ylabel("tick lateness [µs]")
    compute.set_ylabel("tick compute [µs]")
    compute.set_xlabel("time [s]")
    return figure


def save_figures(figures: dict[str, Figure], folder: Path, stem: str) -> list[Path]:
    """Write each figure as ``<stem>_<name>.png`` in ``folder``; the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, figure in figures.items():
        path = folder / f"{stem}_{name}.png"
        figure.savefig(path, dpi=DPI)
        plt.close(figure)
        paths.append(path)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """``armd plot``."""
    parser = argparse.ArgumentParser(prog="armd plot", description=__doc__.split("\n")[0])
    parser.add_argument("recording", type=Path, help="an MCAP file from armd record")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="where the PNGs go (default: the recording's folder)")
    args = parser.parse_args(argv)
    try:
        recording = read_recording(args.recording)
        figures = make_figures(recording)
    except (OSError, ValueError) as exc:
        print(f"armd plot: {exc}", file=sys.stderr)
        return 1
    if recording.truncated:
        print(f"armd plot: {recording.truncated}", file=sys.stderr)
    axes = [len(figure.axes) for figure in figures.values()]  # saving closes the figures
    paths = save_figures(figures, args.out or args.recording.parent, args.recording.stem)
    for path, count in zip(paths, axes, strict=True):
        print(f"{path} ({count} axes)")
    return 0
