"""The desk6 model agrees with its Denavit-Hartenberg spec, in MuJoCo and in Pinocchio.

The DH product here is written from the spec alone (no armd code), so a drift
between desk6.xml, Pinocchio's reading of it and the published table fails.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt
import pytest

from armd.errors import ConfigError
from armd.kinematics import Kinematics
from armd.robot import Robot, load_robot

FloatArray = npt.NDArray[np.float64]

#: Standard DH table of desk6: (d [m], a [m], alpha [rad]) per joint; theta_i = q_i.
DH_TABLE = (
    (0.100, 0.0, math.pi / 2),
    (0.0, 0.200, 0.0),
    (0.0, 0.200, 0.0),
    (0.150, 0.0, math.pi / 2),
    (0.0, 0.0, -math.pi / 2),
    (0.080, 0.0, 0.0),
)
N_CONFIGS = 300
TOL = 1e-9
DESK6_TOML = Path(__file__).resolve().parent.parent / "robots" / "desk6" / "robot.toml"


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("desk6")


# --- an independent DH product ------------------------------------------------------------------


def _dh(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha) as a 4x4 homogeneous matrix."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _dh_fk(q: FloatArray) -> FloatArray:
    """Tool pose of the DH table at ``q`` (4x4)."""
    pose = np.eye(4)
    for theta, (d, a, alpha) in zip(q, DH_TABLE, strict=True):
        pose = pose @ _dh(float(theta), d, a, alpha)
    return pose


def test_dh_helper_matches_hand_computed_pose() -> None:
    # At q = 0 the frame turns by Rx(pi/2) Rx(pi/2) Rx(-pi/2) = Rx(pi/2): up d1 = 0.1, out
    # a2 + a3 = 0.4 along x, then d4 and d6 both along z = -y of the base.
    pose = _dh_fk(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3], [0.4, -(0.15 + 0.08), 0.1], atol=1e-12)
    rx_half_pi = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(pose[:3, :3], rx_half_pi, atol=1e-12)


# --- the two implementations under test ---------------------------------------------------------


def _quat_xyzw_to_matrix(quat: FloatArray) -> FloatArray:
    x, y, z, w = quat / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


class _MujocoFk:
    """Tool-site pose in MuJoCo, with q given in the robot's joint order."""

    def __init__(self, robot: Robot) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(robot.model_path))
        self.data = mujoco.MjData(self.model)
        self.adr = [int(self.model.joint(n).qposadr[0]) for n in robot.joint_names]
        self.site = robot.tool_frame

    def __call__(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        self.data.qpos[self.adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        site = self.data.site(self.site)
        return site.xpos.copy(), site.xmat.reshape(3, 3).copy()


def _random_configs(robot: Robot, n: int, seed: int) -> FloatArray:
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.lower, robot.upper, size=(n, robot.dof))


def _assert_same_pose(
    p: FloatArray, rot: FloatArray, ref: FloatArray, what: str, q: FloatArray
) -> None:
    dp = float(np.max(np.abs(p - ref[:3, 3])))
    dr = float(np.max(np.abs(rot - ref[:3, :3])))
    assert dp <= TOL, f"{what}: position differs by {dp:.3g} m at q={q.tolist()}"
    assert dr <= TOL, f"{what}: rotation differs by {dr:.3g} at q={q.tolist()}"


def test_mujoco_pinocchio_and_dh_agree(robot: Robot) -> None:
    mj_fk = _MujocoFk(robot)
    kin = Kinematics(robot)
    configs = _random_configs(robot, N_CONFIGS, seed=20240601)
    configs[0] = robot.home
    configs[1] = robot.lower
    configs[2] = robot.upper
    for q in configs:
        ref = _dh_fk(q)
        p_mj, rot_mj = mj_fk(q)
        _assert_same_pose(p_mj, rot_mj, ref, "MuJoCo vs DH", q)
        pose = kin.fk(q)
        assert np.isclose(np.linalg.norm(pose.quat_xyzw), 1.0, atol=TOL)
        _assert_same_pose(pose.p, _quat_xyzw_to_matrix(pose.quat_xyzw), ref, "Pinocchio vs DH", q)


def test_joint_order_matters(robot: Robot) -> None:
    """Guard against a comparison that passes for any order: swapping joints must differ."""
    mj_fk = _MujocoFk(robot)
    q = _random_configs(robot, 1, seed=7)[0]
    swapped = q[[1, 0, 2, 3, 4, 5]]
    p, _ = mj_fk(swapped)
    assert np.max(np.abs(p - _dh_fk(q)[:3, 3])) > 1e-3


# --- robot.toml loading --------------------------------------------------------------------------


def test_desk6_loads(robot: Robot) -> None:
    assert robot.name == "desk6"
    assert robot.dof == 6
    assert robot.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")
    model = mujoco.MjModel.from_xml_path(str(robot.model_path))
    for joint in robot.joints:
        low, high = model.joint(joint.name).range
        assert joint.position == (float(low), float(high))
        assert low < high
        assert joint.velocity > 0 and joint.acceleration > 0 and joint.jerk > 0
    home = np.array(robot.home)
    assert home.shape == (6,)
    assert np.all(robot.lower <= home) and np.all(home <= robot.upper)
    assert robot.model_path.is_file()
    assert robot.tool_frame == "tool"


def _broken_copy(tmp_path: Path, old: str, new: str) -> Path:
    """Write desk6's robot.toml to tmp_path with ``old`` replaced by ``new`` (once)."""
    text = DESK6_TOML.read_text()
    assert text.count(old) >= 1, f"fixture text {old!r} not in robot.toml"
    (tmp_path / "desk6.xml").write_text((DESK6_TOML.parent / "desk6.xml").read_text())
    path = tmp_path / "robot.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_unmodified_copy_loads(tmp_path: Path) -> None:
    """The broken-file cases below start from a copy that is itself valid."""
    path = _broken_copy(tmp_path, 'name = "desk6"', 'name = "desk6"')
    assert load_robot(str(path)).dof == 6


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        ('tool_frame = "tool"\n', "", "missing key 'tool_frame'"),
        ('model = "desk6.xml"\n', "", "missing key 'model'"),
        ("name = \"j1\"\nvelocity = 2.0               # [rad/s]\n", 'name = "j1"\n',
         r"joints\[0\].*'velocity'"),
        ('name = "j3"', 'name = "elbow"', r"joints\[2\].*'elbow'"),
        ("velocity = 2.0               # [rad/s]", "velocity = -2.0",
         r"joints\[0\].*'velocity'.*-2\.0"),
        ("jerk = 100.0", "jerk = 0", r"joints\[3\].*'jerk'"),
        ("home = [0.0, 1.2,", "home = [0.0, 3.2,", r"home of j2 = 3\.2 rad"),
        ("home = [0.0, 1.2, -1.5,", "home = [0.0, 1.2,", r"'home'.*5.*6"),
        ("rate = 500.0", "rate = \"fast\"", "'rate'"),
    ],
    ids=[
        "missing-tool_frame", "missing-model", "missing-velocity", "unknown-joint",
        "negative-velocity", "zero-jerk", "home-outside-limits", "home-wrong-length",
        "rate-not-a-number",
    ],
)
def test_broken_robot_toml_names_the_key(tmp_path: Path, old: str, new: str, named: str) -> None:
    path = _broken_copy(tmp_path, old, new)
    with pytest.raises(ConfigError, match=named):
        load_robot(str(path))


def test_unknown_robot_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match="desk6"):
        load_robot("no-such-robot")
