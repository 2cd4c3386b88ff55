"""Kinematics properties on seeded random configurations: Jacobians, IK round trips, failures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from armd.client import Arm
from armd.kinematics import Kinematics
from armd.kinematics import ik as ik_module
from armd.kinematics.ik import IkOptions, IkSolver, IkTarget
from armd.kinematics.seeds import SeedTable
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


def test_the_seed_table_answers_the_configurations_nearest_a_pose_first() -> None:
    table = SeedTable(KIN, KIN.tool_id, reach=0.5, samples=512)
    rng = np.random.default_rng(31)
    for mode in ("pose", "axis", "position"):
        for i in rng.integers(0, 512, size=10):
            p, rotation = KIN.placement(table.q[i], KIN.tool_id)
            seeds = table.nearest(mode, p, rotation, 4)
            assert seeds.shape == (4, ROBOT.dof)
            np.testing.assert_array_equal(seeds[0], table.q[i])  # its own pose first
            if mode == "position":  # then by distance
                gaps = [np.linalg.norm(KIN.placement(q, KIN.tool_id)[0] - p) for q in seeds]
                assert gaps == sorted(gaps)


def test_restarts_start_from_the_table_s_nearest_configurations() -> None:
    tried: list[np.ndarray] = []
    solver = IkSolver(Kinematics(ROBOT), options=IkOptions(max_restarts=3))
    assert solver._table is not None
    solver._wrist = None  # plain LM restarts, each seed seen by _attempt
    original = solver._attempt

    def spy(task: object, q: np.ndarray, **kwargs: object) -> object:
        tried.append(q.copy())
        return original(task, q, **kwargs)  # type: ignore[arg-type]

    solver._attempt = spy  # type: ignore[method-assign]
    far = np.array([2.0, 0.0, 0.3])  # unreachable: every restart is made
    solver.solve(IkTarget(far, None, "position"), np.array(ROBOT.home))
    expected = solver._table.nearest("position", far, None, ik_module.NEAR_SEEDS)[:3]
    np.testing.assert_array_equal(np.array(tried[1:]), expected)
    assert IkSolver(KIN, options=IkOptions(max_restarts=0))._table is None  # never restarts


def test_a_smooth_attempt_never_leaves_the_limits_and_reaches_what_it_reports() -> None:
    # LM on θ, q = middle + half range · sin θ: the restarts of a redundant arm
    rng = np.random.default_rng(21)
    solver = IkSolver(Kinematics(ROBOT))
    reached = 0
    for _ in range(200):
        p, rotation = KIN.placement(random_q(rng), KIN.tool_id)
        task = ik_module._Task(IkTarget(p, rotation, "pose"))
        solver._deadline = float("inf")
        q, position_error, orientation_error, _ = solver._attempt(task, random_q(rng),
                                                                 smooth=True)
        assert np.all(q >= ROBOT.lower) and np.all(q <= ROBOT.upper)
        assert (position_error, orientation_error) == pytest.approx(
            SOLVER.error(q, IkTarget(p, rotation, "pose")), abs=1e-12)
        reached += position_error <= OPTS.position_tolerance
    assert reached > 50  # it does solve: from a random seed, a good share of the time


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


BAD_LIMITS = [
    ({"time_budget": 0}, "out_of_range", "time_budget must be > 0 and at most 0.1"),
    ({"time_budget": 5.0}, "out_of_range", "time_budget must be > 0 and at most 0.1"),
    ({"time_budget": float("inf")}, "invalid", "time_budget must be finite"),
    ({"time_budget": "fast"}, "invalid", "time_budget must be a number"),
    ({"tolerance": 1e-5}, "invalid", "tolerance must be a map"),
    ({"tolerance": {"pos": 1e-5}}, "invalid", "tolerance; fields: orientation, position"),
    ({"tolerance": {"position": -1e-5}}, "out_of_range", "tolerance.position must be > 0"),
    ({"tolerance": {"orientation": 1.0}}, "out_of_range",
     "tolerance.orientation must be > 0 and at most 0.1"),
    ({"tolerance": {"orientation": float("nan")}}, "invalid", "tolerance.orientation must be"),
]


@pytest.mark.parametrize(("fields", "code", "text"), BAD_LIMITS)
def test_bad_tolerances_and_budgets_are_refused_naming_the_field(
        fields: dict[str, object], code: str, text: str) -> None:
    from armd.api.validate import parse_ik
    from armd.errors import RequestError

    for message, where in (({"p": [0.2, 0, 0.2], **fields}, ""),
                           ({"targets": [{"p": [0.2, 0, 0.2], **fields}]}, "targets[0].")):
        with pytest.raises(RequestError) as caught:
            parse_ik(message, ROBOT, ["tool"], tuple(ROBOT.home))
        assert caught.value.to_wire()["error"] == code
        assert where + text in caught.value.to_wire()["message"]


def test_ik_requests_carry_tolerances_and_budgets_single_and_batch() -> None:
    from armd.api.validate import parse_ik

    [one], _, _ = parse_ik({"p": [0.2, 0, 0.2], "tolerance": {"position": 1e-6},
                            "time_budget": 0.005}, ROBOT, ["tool"], tuple(ROBOT.home))
    assert (one.position_tolerance, one.orientation_tolerance, one.time_budget) == (
        1e-6, None, 0.005)
    options = one.options(OPTS)
    assert options.position_tolerance == 1e-6 and options.time_budget == 0.005
    assert options.orientation_tolerance == OPTS.orientation_tolerance
    batch, _, _ = parse_ik({"targets": [{"p": [0.2, 0, 0.2]},
                                        {"p": [0.2, 0, 0.2], "time_budget": 0.01}],
                            "tolerance": {"orientation": 1e-3}, "time_budget": 0.002},
                           ROBOT, ["tool"], tuple(ROBOT.home))
    assert [(q.orientation_tolerance, q.time_budget) for q in batch] == [(1e-3, 0.002),
                                                                          (1e-3, 0.01)]
    plain, _, _ = parse_ik({"p": [0.2, 0, 0.2]}, ROBOT, ["tool"], tuple(ROBOT.home))
    assert plain[0].options(OPTS) is OPTS


def test_an_ik_request_s_budget_holds_in_the_daemon(arm: Arm) -> None:
    import time

    import msgpack

    from tests.test_kinematics_api import raw

    payload = msgpack.packb({"p": [2.0, 0.0, 0.3], "quat_xyzw": [0, 0, 0, 1],
                             "tolerance": {"position": 1e-6, "orientation": 1e-6},
                             "time_budget": 0.005})
    raw(arm, "armd/desk6/ik", payload)  # warm
    start = time.perf_counter()
    answer = raw(arm, "armd/desk6/ik", payload)["ok"]
    assert time.perf_counter() - start < 0.5  # the round trip; the solve itself is below
    assert not answer["success"] and answer["reason"].startswith("outside the workspace")
    batch = raw(arm, "armd/desk6/ik", msgpack.packb({
        "targets": [{"p": [0.3, 0.0, 0.3]}], "tolerance": {"position": 5e-3}}))["ok"]
    assert batch["results"][0]["success"]
