"""``armd bench ik`` runs end to end (smoke runs: numbers are not judged here)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
from pathlib import Path

import numpy as np

from armd.bench.ik import BenchRow, FkCheck, format_report, make_problems
from armd.kinematics import MODES, IkTarget, Kinematics
from armd.robot import load_robot
from tests.conftest import REPO, armd_command


def _bench(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(armd_command("bench", "ik", *args), cwd=REPO, capture_output=True,
                          text=True, timeout=300, env=env)


def _table(stdout: str) -> list[tuple[str, str, str, str, int]]:
    """(robot, solver, mode, seed, n) of each table row."""
    rows = [line.split() for line in stdout.splitlines()]
    return [(r[0], r[1], r[2], r[3], int(r[4])) for r in rows
            if len(r) == 12 and r[1] in ("armd", "ikpy", "scipy") and r[4].isdigit()]


def test_bench_ik_prints_its_table() -> None:
    result = _bench("--samples", "30", "--baseline-samples", "5")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert out.startswith("python ")  # the environment line comes first
    table = _table(out)
    armd = [(mode, seed, n) for _, solver, mode, seed, n in table if solver == "armd"]
    assert armd == [(mode, seed, 30) for mode in MODES for seed in ("home", "random")]
    for baseline in ("ikpy", "scipy"):
        rows = [(mode, seed, n) for _, solver, mode, seed, n in table if solver == baseline]
        if importlib.util.find_spec(baseline) is not None:
            assert rows == [("pose", "home", 5), ("pose", "random", 5)]
            assert f"{baseline}/armd desk6 pose from home (same 5 targets)" in out
        else:
            assert rows == []
            assert f"{baseline} baseline skipped on desk6: {baseline} is not importable" in out
    assert "desk6 pose from home: success" in out  # a PASS or MISS line for the goal


def test_missing_ikpy_is_skipped_with_a_note(tmp_path: Path) -> None:
    blocked = tmp_path / "ikpy"
    blocked.mkdir()
    (blocked / "__init__.py").write_text("raise ImportError('blocked by the test')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(tmp_path), *filter(None, [os.environ.get("PYTHONPATH")])])}
    result = _bench("--samples", "5", "--modes", "pose", "--baselines", "ikpy", env=env)
    assert result.returncode == 0, result.stderr
    assert "ikpy baseline skipped on desk6: ikpy is not importable" in result.stdout
    assert [row[1] for row in _table(result.stdout)] == ["armd", "armd"]


def test_fk_check_accepts_the_sampled_configuration_and_rejects_a_nudge() -> None:
    kinematics = Kinematics(load_robot("desk6"))
    problems = make_problems(kinematics, 20, seed=3)
    check = FkCheck(kinematics)
    robot = kinematics.robot
    for i in range(20):
        q = problems.q[i]
        for mode in MODES:
            assert check.passes(q, problems.target(i, mode))
        nudged = np.clip(q + 1e-3, robot.lower, robot.upper)
        assert not check.passes(nudged, problems.target(i, "pose"))
        assert not check.passes(robot.upper + 1e-6, problems.target(i, "position"))
        assert check.passes_trac(q, problems.target(i, "pose"))
        assert not check.passes_trac(nudged, problems.target(i, "pose"))


def test_trac_criterion_is_per_component() -> None:
    kinematics = Kinematics(load_robot("desk6"))
    problems = make_problems(kinematics, 1, seed=4)
    check = FkCheck(kinematics)
    target = problems.target(0, "pose")
    q = problems.q[0]
    # 0.9e-5 m along each of x, y, z: norm 1.6e-5 m fails the norm check, passes TRAC-IK's
    moved = IkTarget(target.p + 0.9e-5, target.rotation, "pose")
    assert check.passes_trac(q, moved) and not check.passes(q, moved)
    assert not check.passes_trac(q, IkTarget(target.p + np.array([0, 0, 2e-5]), target.rotation,
                                             "pose"))


def test_bench_runs_a_robot_toml_path_from_mid_with_a_budget() -> None:
    result = _bench("--robot", str(REPO / "robots" / "so101" / "robot.toml"), "--samples", "10",
                    "--modes", "pose", "--seeds", "mid", "--time-budget", "0.005",
                    "--baselines", "none")
    assert result.returncode == 0, result.stderr
    assert [row[:4] for row in _table(result.stdout)] == [("so101", "armd", "pose", "mid")]
    assert "armd time budget 0.005 s" in result.stdout
    assert "trac = TRAC-IK's criterion" in result.stdout
    assert "armd budget so101 pose from mid: " in result.stdout


def test_a_bad_time_budget_is_refused() -> None:
    result = _bench("--time-budget", "0", "--samples", "1")
    assert result.returncode != 0 and "not a time > 0" in result.stderr


def test_the_report_counts_solves_that_overran_their_budget() -> None:
    times = np.array([0.001, 0.0052, 0.0071])
    row = BenchRow("ur5", "armd", "pose", "mid", times, np.array([True, False, False]),
                   np.array([True, False, False]), np.ones(3), {}, budget=0.005)
    report = format_report([row])
    assert ("armd budget ur5 pose from mid: 2 solves used all 5 ms, returning after it by p50 "
            "1.150 / max 2.100 ms; 1 of 3 returned more than 1 ms after it (7.1 ms)") in report
