"""The view's status panel: what state says, as Markdown a person reads at a glance."""

from __future__ import annotations

from typing import Any

from armd.client import ArmState

#: State older than this is shown as stale: the daemon may be gone [s].
STALE_AFTER = 1.0


def waiting_markdown(arm: str, where: str, problem: str) -> str:
    """The panel before any daemon answered.

    Args:
        arm: the arm's name.
        where: the endpoints tried.
        problem: why not yet (the client's error), or empty.
    """
    lines = [f"**Waiting for armd** (arm `{arm}`) on {where}…"]
    if problem:
        lines.append(f"\n{problem}")
    return "\n".join(lines)


def status_markdown(info: dict[str, Any], state: ArmState | None, age: float,
                    notice: str = "") -> str:
    """The panel: arm, mode, goal, faults, loop timing, stream, servos.

    Args:
        info: the daemon's ``info``.
        state: the latest state sample, or None before the first.
        age: how long ago it arrived (before the first: since the view connected) [s].
        notice: the outcome of the last command sent from the view, if worth saying.
    """
    head = f"**{info['arm']}** · {info['robot']} · {info['backend']}"
    blocks = [head]
    if age > STALE_AFTER:
        blocks.append(f"⚠ **no state for {age:.0f} s**: is the daemon running?")
    if state is None:
        return "\n\n".join([*blocks, "no state yet"])
    gripper = "" if state.gripper_goal is None else " · " + _goal(state.gripper_goal, "gripper")
    blocks += [f"mode **{state.mode}** · {_goal(state.goal, 'goal')}{gripper}",
               "faults: " + ("; ".join(state.faults) if state.faults else "none"),
               _loop(state.loop), _stream(state.stream), _nearest(state.collision)]
    if notice:
        blocks.append(notice)
    if state.backend and state.backend.get("servos"):
        blocks.append("\n".join(_servo_table(state.backend["servos"])))
    return "\n\n".join(blocks)


def _goal(goal: dict[str, Any] | None, what: str) -> str:
    return f"no {what}" if goal is None else f"{what} {goal['id']} {goal['status']}"


def _loop(loop: dict[str, Any]) -> str:
    lateness = loop.get("lateness_us") or {}
    compute = loop.get("compute_us") or {}
    return (f"loop {loop.get('rate', 0):g} Hz · late p50 {lateness.get('p50', 0):.0f} µs, "
            f"p99 {lateness.get('p99', 0):.0f} µs · compute p50 {compute.get('p50', 0):.0f} µs"
            f" · missed {loop.get('missed', 0)}")


def _stream(stream: dict[str, Any] | None) -> str:
    if stream is None:
        return "stream: none"
    if stream.get("active"):
        held = f" · **held**: {stream['held']}" if stream.get("held") else ""
        return (f"stream: **{stream['type']}** from {str(stream['session'])[:8]} · "
                f"{stream['received']} received · last {1e3 * stream['age']:.0f} ms ago{held}")
    return f"stream: ended ({stream.get('reason') or 'idle'})"


def _nearest(collision: dict[str, Any] | None) -> str:
    if collision is None:
        return "collisions: not checked"
    a, b = collision["bodies"]
    warning = " ⚠" if collision["distance"] < collision["margin"] else ""
    return f"nearest: {a} – {b}, {1e3 * collision['distance']:.0f} mm{warning}"


def _servo_table(servos: list[dict[str, Any]]) -> list[str]:
    rows = ["| servo | joint | °C | V | load |", "|---|---|---|---|---|"]
    for servo in servos:
        rows.append(f"| {servo['id']} | {servo['joint']} | {_number(servo['temperature'], 0)} | "
                    f"{_number(servo['voltage'], 1)} | {_percent(servo['load'])} |")
    return rows


def _number(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f} %"
