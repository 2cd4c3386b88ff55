"""fk and ik over zenoh, through the daemon and the client; IK never delays a tick."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np
import pytest

from armd.client import Arm
from armd.errors import RequestError
from armd.kinematics import Kinematics
from armd.robot import load_robot

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)
UNREACHABLE = [2.0, 0.0, 0.3]


def test_fk_matches_the_model(arm: Arm) -> None:
    rng = np.random.default_rng(3)
    qs = rng.uniform(ROBOT.lower, ROBOT.upper, size=(20, ROBOT.dof))
    reply = arm.fk(qs)
    assert reply["frame"] == "tool" and len(reply["poses"]) == 20
    for q, pose in zip(qs, reply["poses"], strict=True):
        expected = KIN.fk(q)
        np.testing.assert_allclose(pose["p"], expected.p, atol=1e-12)
        np.testing.assert_allclose(pose["quat_xyzw"], expected.quat_xyzw, atol=1e-12)
    single = arm.fk(qs[0], frame="link3")
    np.testing.assert_allclose(single["p"], KIN.fk(qs[0], "link3").p, atol=1e-12)


def test_ik_round_trips_and_starts_from_the_arm(arm: Arm) -> None:
    rng = np.random.default_rng(4)
    goal_q = np.clip(np.array(ROBOT.home) + rng.normal(0, 0.2, ROBOT.dof), ROBOT.lower,
                     ROBOT.upper)
    pose = arm.fk(goal_q)
    reply = arm.ik(pose["p"], pose["quat_xyzw"])  # seed: the commanded pose (home)
    assert reply["success"] and reply["reason"] == ""
    back = KIN.fk(np.array(reply["q"]))
    assert np.linalg.norm(back.p - pose["p"]) <= 1e-5
    position_only = arm.ik(pose["p"])
    assert position_only["success"] and position_only["orientation_error"] == 0.0


def test_ik_batch_and_unreachable_targets(arm: Arm) -> None:
    rng = np.random.default_rng(5)
    qs = rng.uniform(ROBOT.lower, ROBOT.upper, size=(30, ROBOT.dof))
    poses = arm.fk(qs)["poses"]
    targets: list[dict[str, Any]] = [{"p": p["p"], "quat_xyzw": p["quat_xyzw"]} for p in poses]
    targets.append({"p": UNREACHABLE})
    results = arm.ik_batch(targets, timeout=30)
    assert len(results) == 31
    assert sum(r["success"] for r in results[:30]) >= 27  # success rates: armd bench ik
    assert not results[30]["success"]
    assert results[30]["reason"].startswith("outside the workspace")
    assert results[30]["position_error"] > 1.0


def raw(arm: Arm, key: str, payload: bytes) -> dict[str, Any]:
    for reply in arm.session.get(key, payload=payload, timeout=10):
        if reply.ok is not None:
            return {"ok": msgpack.unpackb(reply.ok.payload.to_bytes())}
        return msgpack.unpackb(reply.err.payload.to_bytes())  # type: ignore[no-any-return]
    raise AssertionError("no reply")


BAD_KINEMATICS = [
    ("fk", b"\xc1", "malformed", "not valid msgpack"),
    ("fk", msgpack.packb({}), "invalid", "fk needs 'q'"),
    ("fk", msgpack.packb({"q": [0.0] * 5}), "invalid", "q has 5 values"),
    ("fk", msgpack.packb({"q": [[0.0] * 6, [0.0] * 4]}), "invalid", "q[1] has 4 values"),
    ("fk", msgpack.packb({"q": [0.0, 9.0, 0, 0, 0, 0]}), "out_of_range", "joint j2"),
    ("fk", msgpack.packb({"q": [0.0] * 6, "frame": "nose"}), "invalid", "frame 'nose'"),
    ("ik", msgpack.packb({"quat_xyzw": [0, 0, 0, 1]}), "invalid", "p is missing"),
    ("ik", msgpack.packb({"p": [0.2, 0.0]}), "invalid", "p must be a list of 3"),
    ("ik", msgpack.packb({"p": [0.2, 0.0, float("nan")]}), "invalid", "p[2] must be finite"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "quat_xyzw": [0, 0, 0, 2]}), "invalid",
     "unit quaternion"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "mode": "pose"}), "invalid",
     "quat_xyzw is needed in pose mode"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "mode": "fly"}), "unknown_type",
     "mode 'fly' is not one of pose, axis, position"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "seed": [0.0] * 6 + [1.0]}), "invalid",
     "seed has 7 values"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "weights": [0.0] * 6}), "out_of_range",
     "at least one > 0"),
    ("ik", msgpack.packb({"targets": []}), "invalid", "non-empty list"),
    ("ik", msgpack.packb({"targets": [{"p": [0.2, 0, 0.2]}, 3]}), "invalid",
     "targets[1] must be a map"),
    ("ik", msgpack.packb({"targets": [{"p": [0.2, 0, 0.2]}] * 10_001}), "out_of_range",
     "the limit is 10000"),
    ("ik", msgpack.packb({"p": [0.2, 0, 0.2], "speed": 1}), "invalid", "unknown field 'speed'"),
]


@pytest.mark.parametrize(("leaf", "payload", "code", "text"), BAD_KINEMATICS)
def test_bad_kinematics_queries_are_answered(arm: Arm, leaf: str, payload: bytes, code: str,
                                             text: str) -> None:
    answer = raw(arm, f"armd/desk6/{leaf}", payload)
    assert answer.get("error") == code, answer
    assert text in answer["message"]


def test_heavy_ik_runs_beside_the_loop_without_delaying_it(arm: Arm) -> None:
    before = arm.state()
    started = time.monotonic()
    results = arm.ik_batch([{"p": UNREACHABLE}] * 200, timeout=60)  # ~8 ms of restarts each
    busy = time.monotonic() - started
    after = arm.state()
    assert len(results) == 200 and busy > 0.5  # it really worked the solver
    ticks = after.loop["ticks"] - before.loop["ticks"]
    missed = after.loop["missed"] - before.loop["missed"]
    assert ticks >= 0.8 * busy * 500  # the loop kept ticking all along
    # accounting, wide margin: a noisy host misses a few (0-7 % measured); a worker at the
    # loop's priority and Python's 5 ms GIL switch interval missed up to 24 %
    assert missed <= 0.10 * ticks
    assert after.loop["lateness_us"]["p50"] < 2000


def test_pose_goal_is_reached_in_the_simulation(arm: Arm) -> None:
    goal_q = np.array(ROBOT.home) + np.array([0.4, -0.2, 0.25, -0.1, 0.2, 0.3])
    target = KIN.fk(goal_q)
    goal = arm.move_pose(target.p, target.quat_xyzw, speed=0.8)
    assert goal.status == "succeeded" and goal.type == "pose"
    state = arm.state()
    commanded = KIN.fk(state.q_cmd)
    assert np.linalg.norm(commanded.p - target.p) <= 1e-5  # the IK solution, exactly
    assert abs(abs(float(commanded.quat_xyzw @ target.quat_xyzw)) - 1.0) < 1e-8
    # the servos settle within the goal tolerance of those joints: a few mm at the tool
    assert np.linalg.norm(state.ee_p - target.p) < 0.01


def test_unreachable_pose_goal_is_rejected_with_the_reason(arm: Arm) -> None:
    with pytest.raises(RequestError) as rejected:
        arm.move_pose([0.6, 0.3, 0.5], [0.0, 0.0, 0.0, 1.0])
    assert rejected.value.code == "unreachable"
    assert rejected.value.details["reason"].startswith("outside the workspace")
    assert rejected.value.details["position_error"] > 0.05
    assert arm.state().mode == "idle"  # nothing moved


def test_pose_goal_outside_the_workspace_names_the_coordinate(arm: Arm) -> None:
    with pytest.raises(RequestError) as below:
        arm.move_pose([0.25, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    assert below.value.code == "out_of_range"
    assert below.value.message == "p[2] = 0 m is below the floor at z = 0.02 m"
    with pytest.raises(RequestError, match=r"p\[1\] = 0.9 m is outside the workspace"):
        arm.move_pose([0.1, 0.9, 0.2])
