"""Spherical-wrist detection and the closed-form wrist, on seeded random configurations."""

from __future__ import annotations

import numpy as np

from armd.kinematics import Kinematics
from armd.kinematics.wrist import SphericalWrist, within_limits
from armd.robot import load_robot

DESK6 = Kinematics(load_robot("desk6"))


def _moving(kinematics: Kinematics) -> np.ndarray:
    rng = np.random.default_rng(0)
    robot = kinematics.robot
    moved = np.zeros(robot.dof, dtype=bool)
    for q in rng.uniform(robot.lower, robot.upper, size=(10, robot.dof)):
        moved |= np.linalg.norm(kinematics.jacobian(q, kinematics.tool_id), axis=0) > 1e-12
    return moved


def test_desk6_has_a_spherical_wrist_80_mm_behind_the_tool() -> None:
    wrist = SphericalWrist.detect(DESK6, DESK6.tool_id, _moving(DESK6))
    assert wrist is not None
    assert wrist.arm.tolist() == [0, 1, 2] and wrist.wrist.tolist() == [3, 4, 5]
    np.testing.assert_allclose(wrist.offset, [0.0, 0.0, -0.08], atol=1e-12)


def test_so101_has_none() -> None:
    kinematics = Kinematics(load_robot("so101"))
    assert SphericalWrist.detect(kinematics, kinematics.tool_id, _moving(kinematics)) is None


def test_the_centre_does_not_move_with_the_wrist_and_its_jacobian_matches() -> None:
    wrist = SphericalWrist.detect(DESK6, DESK6.tool_id, _moving(DESK6))
    assert wrist is not None
    rng = np.random.default_rng(3)
    robot = DESK6.robot
    for _ in range(50):
        q = rng.uniform(robot.lower, robot.upper)
        p, rotation, jac = DESK6.placement_and_jacobian(q, DESK6.tool_id)
        center, rows = wrist.center_rows(p.copy(), rotation.copy(), jac.copy())
        other = q.copy()
        other[wrist.wrist] = rng.uniform(robot.lower, robot.upper)[wrist.wrist]
        np.testing.assert_allclose(wrist.center(*DESK6.placement(other, DESK6.tool_id)), center,
                                   atol=1e-12)
        np.testing.assert_allclose(rows[:, wrist.wrist], 0.0, atol=1e-12)
        h = 1e-7
        for j in wrist.arm:
            dq = np.zeros(robot.dof)
            dq[j] = h
            moved = wrist.center(*DESK6.placement(q + dq, DESK6.tool_id))
            np.testing.assert_allclose((moved - center) / h, rows[:, j], atol=1e-5)


def test_the_wrist_solutions_reach_the_rotation_and_include_the_original() -> None:
    wrist = SphericalWrist.detect(DESK6, DESK6.tool_id, _moving(DESK6))
    assert wrist is not None
    rng = np.random.default_rng(4)
    robot = DESK6.robot
    for _ in range(200):
        q = rng.uniform(robot.lower, robot.upper)
        p, rotation = DESK6.placement(q, DESK6.tool_id)
        solutions = wrist.wrist_solutions(q[wrist.arm], rotation, float(q[wrist.wrist[0]]))
        assert 1 <= len(solutions) <= 2
        for angles in solutions:
            trial = q.copy()
            trial[wrist.wrist] = angles
            p_out, r_out = DESK6.placement(trial, DESK6.tool_id)
            np.testing.assert_allclose(p_out, p, atol=1e-9)
            np.testing.assert_allclose(r_out, rotation, atol=1e-9)
        wrapped = [np.abs((angles - q[wrist.wrist] + np.pi) % (2 * np.pi) - np.pi).max()
                   for angles in solutions]
        assert min(wrapped) < 1e-6


def test_desk6_has_a_closed_form_arm_whose_solutions_include_the_original() -> None:
    wrist = SphericalWrist.detect(DESK6, DESK6.tool_id, _moving(DESK6))
    assert wrist is not None and wrist.shoulder is not None
    np.testing.assert_allclose(wrist.shoulder, [0.0, 0.0, 0.1], atol=1e-12)
    rng = np.random.default_rng(5)
    robot = DESK6.robot
    for _ in range(200):
        q = rng.uniform(robot.lower, robot.upper)
        p, rotation = DESK6.placement(q, DESK6.tool_id)
        center = wrist.center(p, rotation)
        arms = wrist.arm_solutions(center, 0.0)
        assert 1 <= len(arms) <= 4
        for arm in arms:
            np.testing.assert_allclose(wrist.arm_center(arm), center, atol=1e-9)
        assert min(np.abs((arm - q[wrist.arm] + np.pi) % (2 * np.pi) - np.pi).max()
                   for arm in arms) < 1e-6
        seed = rng.uniform(robot.lower, robot.upper)
        found = wrist.solutions(p, rotation, seed, robot.lower, robot.upper)
        assert found, "the sampled configuration is one of the solutions"
        distances = [np.linalg.norm(x - seed) for x in found]
        assert distances == sorted(distances)
        assert min(np.abs(x - q).max() for x in found) < 1e-6
        for x in found:
            assert np.all(x >= robot.lower) and np.all(x <= robot.upper)
            p_out, r_out = DESK6.placement(x, DESK6.tool_id)
            np.testing.assert_allclose(p_out, p, atol=1e-9)
            np.testing.assert_allclose(r_out, rotation, atol=1e-9)


def test_within_limits_shifts_by_whole_turns_towards_the_reference() -> None:
    lower, upper = np.array([-4.0, -1.0]), np.array([4.0, 1.0])
    out = within_limits(np.array([3.0, 0.5]), lower, upper, near=np.array([-3.0, 0.0]))
    assert out is not None
    np.testing.assert_allclose(out, [3.0 - 2 * np.pi, 0.5])
    assert within_limits(np.array([0.0, 2.0]), lower, upper, near=np.zeros(2)) is None
