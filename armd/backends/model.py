"""Compile a robot's model file for MuJoCo: MJCF as it is, URDF with servos added.

A URDF has no actuators, and ROS users' URDFs name meshes as
``package://<pkg>/...`` and keep fixed links MuJoCo would merge away.  So a
URDF is read into an ``MjSpec`` with static bodies kept and visual geometry
loaded, ``package://`` paths resolved against the folders given, a position
actuator (servo) added per joint (``Robot.servo_of``: ``[servo]``, else from the
URDF's effort limits), a
site for the tool frame and a floor; then compiled.  COLLADA (``.dae``) meshes,
which MuJoCo cannot decode, are converted on the way (:mod:`armd.backends.meshes`).
"""

from __future__ import annotations

import re
from pathlib import Path

import mujoco

from armd.backends.meshes import load_foreign_meshes
from armd.errors import ConfigError
from armd.robot import Robot

_PACKAGE_URI = re.compile(r'package://([^/"\']+)/')
_ROBOT_TAG = re.compile(r"<robot\b[^>]*>")
_URDF_OPTIONS = ('<mujoco><compiler fusestatic="false" discardvisual="false" '
                 'strippath="false" autolimits="true"/></mujoco>')


def compile_model(robot: Robot) -> mujoco.MjModel:
    """The robot's MuJoCo model.

    Raises:
        ConfigError: MuJoCo cannot compile it; the message says why.
    """
    path = robot.model_path
    try:
        if path.suffix.lower() != ".urdf":
            return mujoco.MjModel.from_xml_path(str(path))
        return _compile_urdf(robot)
    except ValueError as exc:
        raise ConfigError(f"{path}: MuJoCo cannot compile it: {exc}") from exc


def resolve_package_uris(text: str, package_dirs: list[Path]) -> str:
    """Replace ``package://<pkg>/`` with the folder holding ``<pkg>``."""
    def replace(match: re.Match[str]) -> str:
        package = match.group(1)
        for folder in package_dirs:
            if (folder / package).is_dir():
                return f"{(folder / package).resolve()}/"
            if folder.name == package:
                return f"{folder.resolve()}/"
        raise ConfigError(f"package {package!r} of the URDF is not in any of "
                          f"{[str(d) for d in package_dirs]}; set package_dirs in robot.toml")

    return _PACKAGE_URI.sub(replace, text)


def _compile_urdf(robot: Robot) -> mujoco.MjModel:
    text = resolve_package_uris(robot.model_path.read_text(), list(robot.package_dirs))
    # MuJoCo's URDF reader takes its options from a <mujoco> element: keep fixed
    # links (the tool frame is often one), keep visual geometry, keep mesh paths.
    text, found = _ROBOT_TAG.subn(r"\g<0>" + _URDF_OPTIONS, text, count=1)
    if not found:
        raise ConfigError(f"{robot.model_path} has no <robot> element")
    spec = mujoco.MjSpec.from_string(text)
    spec.meshdir = str(robot.model_path.parent)
    load_foreign_meshes(spec, robot.model_path.parent)
    for index, name in enumerate(robot.joint_names):
        servo = robot.servo_of(index)
        joint = spec.joint(name)
        if joint is None:
            raise ConfigError(f"joint {name!r} of robot.toml is not in {robot.model_path}")
        joint.damping = [servo.damping, 0.0, 0.0]  # MuJoCo 4 takes a 3-vector
        joint.armature = servo.armature
        actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=servo.kp, kv=servo.kv)
        actuator.forcelimited = True
        actuator.forcerange = [-servo.torque, servo.torque]
        actuator.inheritrange = 1.0
    tool = spec.body(robot.tool_frame)
    if tool is not None:
        tool.add_site(name="tool", size=[0.006, 0, 0], rgba=[1, 0.3, 0.1, 1])
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01],
                            rgba=[0.3, 0.32, 0.35, 1], contype=0, conaffinity=0)
    spec.worldbody.add_light(pos=[0, 0, 1.5], dir=[0, 0, -1])
    for geom in _all_geoms(spec):
        geom.contype, geom.conaffinity = 0, 0  # visual only, like desk6
    return spec.compile()


def _all_geoms(spec: mujoco.MjSpec) -> list[mujoco.MjsGeom]:
    return list(spec.geoms)


