"""``armd replay``: a recording's motion, played on the arm again.

    armd replay FILE.mcap [--arm NAME] [--speed X]

It refuses a recording of another robot (by ``info``'s robot and joint names)
or one whose path leaves this arm's position limits.  Otherwise it brings the
arm to the recording's first commanded position with a joint goal, then
streams the commanded path (``q_cmd``) as stamped action chunks, each sent
ahead of its time, so the daemon tracks it within the limits as it would any
policy's chunks; ``--speed`` plays it faster or slower (the daemon's limits
still hold).  Ctrl-C stops the arm.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armd.api.transport import add_client_arguments, client_endpoints
from armd.client import Arm, Streamer
from armd.errors import ArmdError
from armd.recording.file import Recording, read_recording
from armd.robot import FloatArray

#: Spacing of the rows streamed [s] and rows per chunk (0.5 s of motion).
ROW_DT, CHUNK_ROWS = 0.02, 25
#: How long before its first row a chunk is sent [s].
SEND_AHEAD = 0.3
#: Joint speed of the goal to the recording's start, of the limits.
START_SPEED = 0.5
#: Slack on the position limits [rad] (a recorded arm held exactly at one).
LIMIT_SLACK = 1e-6
#: Fastest and slowest replays, of the recorded speed.
SPEEDS = (0.05, 4.0)


class ReplayError(ArmdError):
    """The recording cannot be played on this arm (which, and why)."""


def replay_path(recording: Recording, speed: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """The commanded path to play: (time from its start [s], joints [rad]) at :data:`ROW_DT`.

    Args:
        recording: what was recorded.
        speed: playback speed (2: twice as fast).
    """
    t = recording.series("t")
    q = recording.series("q_cmd")
    played = (t - t[0]) / speed
    grid = np.arange(0.0, played[-1] + ROW_DT / 2, ROW_DT)
    rows = np.column_stack([np.interp(grid, played, q[:, k]) for k in range(q.shape[1])])
    return grid, rows


def check_playable(recording: Recording, info: dict[str, Any]) -> None:
    """Refuse a recording of another robot, or one outside this arm's position limits.

    Raises:
        ReplayError: which, and why.
    """
    recorded, live = recording.info, info
    if recorded.get("robot") != live.get("robot"):
        raise ReplayError(f"the recording is of robot {recorded.get('robot')!r}; arm "
                          f"{live.get('arm')!r} is a {live.get('robot')!r}")
    names = [joint["name"] for joint in live["joints"]]
    if [joint["name"] for joint in recorded.get("joints", [])] != names:
        raise ReplayError(f"the recording's joints are not this arm's ({', '.join(names)})")
    if len(recording.states) < 2:
        raise ReplayError(f"the recording holds {len(recording.states)} state samples: "
                          f"no motion to play")
    q = recording.series("q_cmd")
    for k, joint in enumerate(live["joints"]):
        low, high = joint["position"]
        outside = np.flatnonzero((q[:, k] < low - LIMIT_SLACK) | (q[:, k] > high + LIMIT_SLACK))
        if outside.size:
            i = int(outside[0])
            raise ReplayError(f"joint {joint['name']} goes to {q[i, k]:.4f} rad at "
                              f"{recording.states[i]['t'] - recording.states[0]['t']:.2f} s, "
                              f"outside this arm's limits [{low:g}, {high:g}] rad")


def replay(arm: Arm, recording: Recording, speed: float = 1.0) -> float:
    """Play ``recording`` on ``arm``; how long the motion took [s].

    Raises:
        ReplayError: the recording cannot be played on this arm.
        GoalFailed: the arm did not reach the recording's start.
    """
    check_playable(recording, arm.info())
    t, rows = replay_path(recording, speed)
    arm.move_joints(rows[0], speed=START_SPEED, timeout=60)
    with arm.stream(timeout=1.0, stamped=True) as stream:
        start = time.monotonic() + SEND_AHEAD
        for first in range(0, len(rows), CHUNK_ROWS):
            _send_when_due(stream, rows[first:first + CHUNK_ROWS], start + t[first])
        end = start + t[-1]
        time.sleep(max(0.0, end - time.monotonic()))
        _wait_at_rest(arm, rows[-1])
    return float(t[-1])


def _send_when_due(stream: Streamer, rows: FloatArray, t0: float) -> None:
    """Send a chunk :data:`SEND_AHEAD` before its first row is due at ``t0`` [s, monotonic]."""
    time.sleep(max(0.0, t0 - SEND_AHEAD - time.monotonic()))
    stream.chunk(rows, ROW_DT, t0=t0)


def _wait_at_rest(arm: Arm, last: FloatArray, timeout: float = 5.0) -> None:
    """Until the commanded motion has come to rest at ``last`` (or ``timeout`` [s])."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = arm.state()
        if np.max(np.abs(state.dq_cmd)) < 1e-3 and np.max(np.abs(state.q_cmd - last)) < 1e-3:
            return
        time.sleep(0.02)


def main(argv: Sequence[str] | None = None) -> int:
    """``armd replay``."""
    parser = argparse.ArgumentParser(prog="armd replay", description=__doc__.split("\n")[0])
    parser.add_argument("recording", type=Path, help="an MCAP file from armd record")
    parser.add_argument("--arm", help="the arm to play it on (default: the recording's)")
    add_client_arguments(parser)
    parser.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                        help=f"playback speed, {SPEEDS[0]:g} to {SPEEDS[1]:g} (default 1)")
    args = parser.parse_args(argv)
    try:
        recording = read_recording(args.recording)
        if recording.truncated:
            print(f"armd replay: {recording.truncated}", file=sys.stderr)
        with Arm(args.arm or recording.arm, client_endpoints(args),
                 zenoh_config=args.zenoh_config) as arm:
            took = replay(arm, recording, args.speed)
    except (ArmdError, OSError, ValueError) as exc:
        print(f"armd replay: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # leaving the stream stopped the arm
        print("armd replay: interrupted; the arm was stopped", file=sys.stderr)
        return 130
    print(f"played {args.recording} ({took:.1f} s of motion at speed {args.speed:g})")
    return 0


def _speed(text: str) -> float:
    value = float(text)
    if not SPEEDS[0] <= value <= SPEEDS[1]:
        raise argparse.ArgumentTypeError(f"speed {text} is outside [{SPEEDS[0]:g}, "
                                         f"{SPEEDS[1]:g}]")
    return value
