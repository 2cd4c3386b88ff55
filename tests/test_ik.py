"""Kinematics properties on seeded random configurations: Jacobians, IK round trips, failures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from armd.kinematics import Kinematics
from armd.kinematics.ik import IkOptions, IkSolver, IkTarget
from armd.robot import load_robot

ROBOT = load_robot("desk6")
KIN = Kinematics(ROBOT)
SOLVER = IkSolver(Kinematics(ROBOT))
OPTS = SOLVER.options


def random_q(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(ROBOT.lower, ROBOT.upper)


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(100):
        q = random_q(rng)
        jac = KIN.jacobian(q, KIN.tool_id)
        p0, r0 = KIN.placement(q, KIN.tool_id)
        for j in range(ROBOT.dof):
            dq = np.zeros(ROBOT.dof)
            dq[j] = h
            p1, r1 = KIN.placement(q + dq, KIN.tool_id)
            np.testing.assert_allclose((p1 - p0) / h, jac[:3, j], atol=1e-5)
            np.testing.assert_allclose(pin.log3(r1 @ r0.T) / h, jac[3:, j], atol=1e-5)


@pytest.mark.parametrize("mode", ["pose", "axis", "position"])
def test_fk_ik_fk_round_trips_inside_the_limits(mode: str) -> None:
    rng = np.random.default_rng({"pose": 1, "axis": 2, "position": 3}[mode])
    failures = 0
    for _ in range(150):
        goal_q = random_q(rng)
        p, rotation = KIN.placement(goal_q, KIN.tool_id)
        result = SOLVER.solve(IkTarget(p, rotation, mode), random_q(rng))  # type: ignore[arg-type]
        if not result.success:
            failures += 1
            continue
        assert np.all(result.q >= ROBOT.lower) and np.all(result.q <= ROBOT.upper)
        p_out, r_out = KIN.placement(result.q, KIN.tool_id)
        assert np.linalg.norm(p_out - p) <= OPTS.position_tolerance * 1.0001
        if mode == "pose":
            assert np.linalg.norm(pin.log3(rotation @ r_out.T)) <= OPTS.orientation_tolerance
        if mode == "axis":
            angle = np.arccos(np.clip(r_out[:, 2] @ rotation[:, 2], -1.0, 1.0))
            assert angle <= OPTS.orientation_tolerance * 1.0001
    assert failures <= 3  # reachable by construction: nearly every target is solved


def test_the_solution_nearest_the_seed_is_preferred() -> None:
    rng = np.random.default_rng(11)
    for _ in range(50):
        seed = random_q(rng)
        nearby = np.clip(seed + rng.normal(0.0, 0.05, ROBOT.dof), ROBOT.lower, ROBOT.upper)
        p, rotation = KIN.placement(nearby, KIN.tool_id)
        result = SOLVER.solve(IkTarget(p, rotation), seed)
        assert result.success and result.attempts == 1
        # the same branch: no farther from the seed than the known solution (the wrist's
        # redundancy near j5 = 0 can give another, equally near one)
        assert np.linalg.norm(result.q - seed) <= 1.5 * np.linalg.norm(nearby - seed) + 1e-3


def test_an_unreachable_target_returns_the_nearest_pose_and_why() -> None:
    far = np.array([2.0, 0.0, 0.3])
    result = SOLVER.solve(IkTarget(far, np.eye(3), "position"), np.array(ROBOT.home))
    assert not result.success
    assert result.reason.startswith("outside the workspace")
    reach = np.linalg.norm(KIN.placement(result.q, KIN.tool_id)[0] - np.array([0, 0, 0.0]))
    assert result.position_error == pytest.approx(np.linalg.norm(far) - reach, abs=0.02)


def test_weights_can_free_an_axis() -> None:
    rng = np.random.default_rng(5)
    q = random_q(rng)
    p, rotation = KIN.placement(q, KIN.tool_id)
    target = IkTarget(p + np.array([0.0, 0.0, 0.5]), rotation, "pose",
                      weights=np.array([1.0, 1.0, 0.0, 1.0, 1.0, 1.0]))  # z free
    result = SOLVER.solve(target, q)
    p_out, r_out = KIN.placement(result.q, KIN.tool_id)
    assert np.linalg.norm((p_out - p)[:2]) < 1e-4
    assert np.linalg.norm(pin.log3(rotation @ r_out.T)) < 1e-3


def test_budget_and_restarts_are_bounded() -> None:
    solver = IkSolver(Kinematics(ROBOT), options=IkOptions(max_restarts=3))
    result = solver.solve(IkTarget(np.array([2.0, 0.0, 0.3]), None, "position"),
                          np.array(ROBOT.home))
    assert result.attempts == 4 and not result.success


def test_desk6_full_poses_are_solved_in_closed_form_in_one_attempt() -> None:
    rng = np.random.default_rng(21)
    for _ in range(200):
        p, rotation = KIN.placement(random_q(rng), KIN.tool_id)
        seed = random_q(rng)
        result = SOLVER.solve(IkTarget(p, rotation), seed)
        assert result.success and result.attempts == 1


def test_the_wrist_centre_search_solves_without_the_closed_form_arm() -> None:
    solver = IkSolver(Kinematics(ROBOT))
    assert solver._wrist is not None
    solver._wrist.shoulder = None  # as for a shoulder whose axes do not meet
    rng = np.random.default_rng(22)
    solved = 0
    for _ in range(150):
        p, rotation = KIN.placement(random_q(rng), KIN.tool_id)
        result = solver.solve(IkTarget(p, rotation), random_q(rng))
        solved += result.success
        if result.success:
            p_out, r_out = KIN.placement(result.q, KIN.tool_id)
            assert np.linalg.norm(p_out - p) <= OPTS.position_tolerance
            assert np.linalg.norm(pin.log3(rotation @ r_out.T)) <= OPTS.orientation_tolerance
    assert solved >= 148


def test_so101_axis_goals_keep_the_gripper_and_are_solved() -> None:
    robot = load_robot("so101")
    kinematics = Kinematics(robot)
    solver = IkSolver(Kinematics(robot))
    rng = np.random.default_rng(23)
    solved = 0
    for _ in range(150):
        goal = rng.uniform(robot.lower, robot.upper)
        p, rotation = kinematics.placement(goal, kinematics.tool_id)
        seed = rng.uniform(robot.lower, robot.upper)
        result = solver.solve(IkTarget(p, rotation, "axis"), seed)
        assert result.q[5] == seed[5]  # the gripper moves no tool frame: kept from the seed
        solved += result.success
    assert solved >= 147


def test_default_tolerances_meet_the_trac_ik_criterion() -> None:
    # norms within 1e-5 bound each of x, y, z [m] and roll, pitch, yaw [rad] by 1e-5
    assert IkOptions().position_tolerance <= 1e-5
    assert IkOptions().orientation_tolerance <= 1e-5


def test_the_budget_holds_inside_an_attempt(monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    import armd.kinematics.ik as ik

    monkeypatch.setattr(ik, "STALL_WINDOW", 10**9)  # no early end: only the budget stops it
    solver = IkSolver(Kinematics(ROBOT), options=IkOptions(max_iterations=10**7))
    target = IkTarget(np.array([2.0, 0.0, 0.3]), np.eye(3), "pose")  # out of reach
    solver.solve(target, np.array(ROBOT.home), IkOptions(time_budget=0.001))  # warm
    for budget in (0.001, 0.005):
        start = time.perf_counter()
        result = solver.solve(target, np.array(ROBOT.home),
                              IkOptions(max_iterations=10**7, time_budget=budget))
        elapsed = time.perf_counter() - start
        assert not result.success and result.attempts >= 1
        assert elapsed <= budget + 0.001, elapsed


def test_options_of_one_solve_replace_the_solver_s() -> None:
    rng = np.random.default_rng(11)
    goal_q = random_q(rng)
    p, rotation = KIN.placement(goal_q, KIN.tool_id)
    loose = IkOptions(position_tolerance=1e-2, orientation_tolerance=1e-1)
    result = SOLVER.solve(IkTarget(p, rotation, "axis"), random_q(rng), loose)
    assert result.success and result.position_error <= 1e-2
    assert result.orientation_error <= 1e-1
    strict = SOLVER.solve(IkTarget(p, rotation, "axis"), random_q(rng))
    assert strict.success and strict.position_error <= OPTS.position_tolerance
    assert SOLVER.options == OPTS  # the solver's own options are kept
