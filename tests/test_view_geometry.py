"""The view's robot geometry: the simulator's own model, posed by its own kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from armd.robot import load_robot
from armd.view.geometry import RobotGeometry
from tests.test_urdf import collada, urdf_robot_with_meshes


@pytest.mark.parametrize("name", ["desk6", "so101"])
def test_every_visible_geom_is_a_mesh_that_follows_its_joints(name: str) -> None:
    robot = load_robot(name)
    geometry = RobotGeometry(robot)
    assert len(geometry.parts) >= robot.dof  # the base and every moving link
    for part in geometry.parts:
        assert part.vertices.shape[1] == 3 and len(part.faces) > 0
        assert part.faces.max() < len(part.vertices)
    home = np.array(robot.home)
    at_home = geometry.poses(home)
    turned = home.copy()
    turned[0] += 0.5  # the first joint carries every part after the base
    moved = [float(np.linalg.norm(a[0] - b[0])) + float(np.linalg.norm(a[1] - b[1]))
             for a, b in zip(at_home, geometry.poses(turned), strict=True)]
    assert moved[0] == 0.0  # the base stays
    assert sum(m > 1e-6 for m in moved) >= robot.dof - 1
    again = geometry.poses(home)  # the same joints, the same places
    for (p, wxyz), (p2, wxyz2) in zip(at_home, again, strict=True):
        np.testing.assert_allclose(p, p2)
        np.testing.assert_allclose(wxyz, wxyz2)


def test_a_users_urdf_with_collada_visuals_is_drawn_with_them(tmp_path: Path) -> None:
    robot = load_robot(str(urdf_robot_with_meshes(tmp_path, collada(0.001, 10.0))))
    parts = RobotGeometry(robot).parts
    tips = [part for part in parts if len(part.faces) == 4]  # the .dae tetrahedron
    assert len(tips) == 1
    edges = np.linalg.norm(tips[0].vertices[:, None] - tips[0].vertices[None], axis=2)
    np.testing.assert_allclose(edges.max(), 0.01 * np.sqrt(2), rtol=1e-5)  # 10 mm, in metres
