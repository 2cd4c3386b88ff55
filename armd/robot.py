"""Robot definitions: ``robots/<name>/robot.toml`` plus one model file.

The model file (MJCF or URDF) is the single source of kinematics and position
limits for both MuJoCo and Pinocchio; ``robot.toml`` adds what a model cannot
say: velocity, acceleration and jerk limits, the home pose, the tool frame and
the loop rate.  Everything is checked on load so a typo fails at start-up with a
message naming the key, not mid-motion.

Every moving joint of the model must be listed in ``[[joints]]`` (one left out
would hang frozen at 0), except a joint that mimics another: it follows its
leader.  A URDF has no actuators: the simulation gives each joint the servo of
the ``[servo]`` table, or without one a servo as strong as the joint's URDF
effort limit (:meth:`Servo.for_effort`).
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from armd.errors import ConfigError, PacketError

FloatArray = npt.NDArray[np.float64]

#: The robots of a checkout (``robots/`` beside ``armd/``), when there is one.
REPO_ROBOTS = Path(__file__).resolve().parent.parent / "robots"
#: The robots shipped with the package: a checkout's, else the installed copy
#: (``armd/robots`` in a wheel or a plain ``pip install .``); searched for robot
#: names after ``$ARMD_ROBOT_PATH`` (colon-separated).
BUILTIN_ROBOTS = REPO_ROBOTS if REPO_ROBOTS.is_dir() else Path(__file__).resolve().parent / "robots"


@dataclass(frozen=True)
class Joint:
    """One actuated joint and its limits.

    Attributes:
        name: joint name, as in the model file.
        position: (min, max) [rad], from the model file.
        velocity: max speed [rad/s].
        acceleration: max acceleration [rad/s^2].
        jerk: max jerk [rad/s^3].
    """

    name: str
    position: tuple[float, float]
    velocity: float
    acceleration: float
    jerk: float


@dataclass(frozen=True)
class Workspace:
    """Where Cartesian goals may take the tool, in the base frame.

    Attributes:
        box_min: lowest x, y, z [m].
        box_max: highest x, y, z [m].
        floor: lowest z the tool may reach [m] (the table top plus a margin).
    """

    box_min: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    box_max: tuple[float, float, float] = (math.inf, math.inf, math.inf)
    floor: float = -math.inf

    def violation(self, p: tuple[float, ...] | FloatArray, field: str = "p") -> str:
        """Why position ``p`` [m] is outside, naming the coordinate; empty if inside."""
        if p[2] < self.floor:
            return f"{field}[2] = {p[2]:.4g} m is below the floor at z = {self.floor:g} m"
        for i, axis in enumerate("xyz"):
            if not self.box_min[i] <= p[i] <= self.box_max[i]:
                return (f"{field}[{i}] = {p[i]:.4g} m is outside the workspace: {axis} in "
                        f"[{self.box_min[i]:g}, {self.box_max[i]:g}] m")
        return ""


@dataclass(frozen=True)
class CartesianLimits:
    """Limits of straight-line moves (at speed 1).

    Attributes:
        speed: tool speed [m/s].
        acceleration: tool acceleration [m/s^2].
        jerk: tool jerk [m/s^3].
        angular_speed: tool angular speed [rad/s].
        angular_acceleration: [rad/s^2].
        angular_jerk: [rad/s^3].
        path_tolerance: how far the measured tool may stray from a straight
            line before the move is aborted [m].
    """

    speed: float = 0.2
    acceleration: float = 1.0
    jerk: float = 10.0
    angular_speed: float = 1.5
    angular_acceleration: float = 6.0
    angular_jerk: float = 60.0
    path_tolerance: float = 0.01


@dataclass(frozen=True)
class Servo:
    """How the simulation models a servo, for models that have no actuators (URDF).

    Attributes:
        kp: stiffness [N.m/rad].
        kv: damping of the position loop [N.m.s/rad].
        torque: stall torque [N.m].
        damping: joint friction [N.m.s/rad] (caps the no-load speed at torque / damping).
        armature: rotor inertia seen through the gearbox [kg.m^2].
    """

    kp: float = 60.0
    kv: float = 0.5
    torque: float = 2.9
    damping: float = 0.4
    armature: float = 0.005

    @classmethod
    def for_effort(cls, effort: float) -> Servo:
        """A servo as strong as a joint's effort limit, its other terms scaled with it.

        Full torque at 20 mrad of error (``kp``), and damping, rotor inertia and
        position-loop damping in the SO-101's proportions (no-load speed 7.2 rad/s).

        Args:
            effort: the joint's effort limit [N.m] (a prismatic joint's [N]).
        """
        return cls(kp=effort / 0.02, kv=effort * 0.17, torque=effort, damping=effort * 0.14,
                   armature=effort * 0.0017)


#: What the arm does when the client holding control vanishes, and on SIGTERM.
LOSS_POLICIES = ("hold", "decelerate", "park")
SHUTDOWN_POLICIES = ("decelerate", "park")
FAULT_POLICIES = ("hold", "park")


@dataclass(frozen=True)
class Policies:
    """What the arm does when its controller goes away (the ``[policies]`` table).

    Attributes:
        on_client_loss: when the client holding control vanishes: ``hold``
            (decelerate, then hold the pose), ``decelerate`` (to rest, idle) or
            ``park`` (move to ``park``).
        on_shutdown: on SIGTERM: ``decelerate`` or ``park``.
        on_fault: after a fault: ``hold`` (where the fault left it, until a new
            goal) or ``park`` (once the backend works again, move to ``park``;
            during the fault nothing can move).
        park: the park pose [rad] (default: home).
        park_speed: fraction of the joint limits used to park, in (0, 1].
        torque_off_when_parked: on shutdown, switch the servos' torque off once
            the arm is parked there (never before: a gravity-loaded arm must not
            drop).
    """

    on_client_loss: str = "decelerate"
    on_shutdown: str = "decelerate"
    on_fault: str = "hold"
    park: tuple[float, ...] | None = None
    park_speed: float = 0.3
    torque_off_when_parked: bool = False


#: Servo protocols a bus map may name.
BUS_PROTOCOLS = ("sts", "scs", "pwm")


#: When a bus cycle's SYNC_READ goes out: before its tick, with the goals a tick before, in it.
READ_AHEAD = ("lead", "tick", "off")


@dataclass(frozen=True)
class Bus:
    """How the robot's servos hang on a serial bus (the ``[bus]`` table).

    Attributes:
        protocol: ``sts`` (Feetech STS, e.g. STS3215), ``scs`` (Feetech SCS) or
            ``pwm`` (a PWM-serial controller of hobby servos, write-only).
        baud: bus rate [bit/s].
        ids: servo id of each joint, in joint order.
        latency: allowance per reply for return delay and adapter latency [s].
        retries: attempts after the first for a failed transaction.
        health_every: read temperature and voltage every this many bus cycles.
        read_ahead: when each cycle's SYNC_READ goes out (:data:`READ_AHEAD`):
            ``lead``, shortly before its tick, so its answers wait in the port's
            buffer and the tick spends no time waiting for them (the reading is
            as old as the lead, which follows the bus's longest round trips); ``tick``,
            with the previous cycle's goals (as old as a tick, one write fewer);
            ``off``, in the tick (the freshest reading; the tick waits for it).
        model: the servo model every joint needs (``STS3215``), or None for any.
        settings: register values (``return_delay``: 0) ``armd setup-servos``
            writes into every servo, as ``(name, value)`` pairs.
        joint_settings: per joint name, values that replace or add to ``settings``.
    """

    protocol: str
    baud: int
    ids: tuple[int, ...]
    latency: float = 0.005
    retries: int = 2
    health_every: int = 25
    read_ahead: str = "lead"
    model: str | None = None
    settings: tuple[tuple[str, int], ...] = ()
    joint_settings: tuple[tuple[str, tuple[tuple[str, int], ...]], ...] = ()

    def settings_of(self, joint: str) -> dict[str, int]:
        """The register values joint ``joint``'s servo is set up with."""
        own = dict(self.joint_settings).get(joint, ())
        return {**dict(self.settings), **dict(own)}


@dataclass(frozen=True)
class Gripper:
    """A gripper driven as one of the robot's joints.

    Attributes:
        joint: its joint name (it must not move the tool frame).
        open: joint position when open [rad].
        closed: joint position when closed [rad].
        grasp_torque: its torque limit while it moves and grasps, a fraction of
            the servo's full torque (0, 1].
        hold_torque: its torque limit once it holds a grasped object (0, grasp_torque].
    """

    joint: str
    open: float
    closed: float
    grasp_torque: float = 0.5
    hold_torque: float = 0.25


@dataclass(frozen=True)
class Collision:
    """Collision checking (the ``[collision]`` table).

    Attributes:
        enabled: on by default.
        margin: the least distance kept between two bodies, or a body and the
            floor or a scene object [m]: goals coming closer are refused,
            streams slowed to a stop there.
        allow: body pairs never checked, besides those found unable to touch.
        check: body pairs checked even where they were found unable to touch.
    """

    enabled: bool = True
    margin: float = 0.01
    allow: tuple[tuple[str, str], ...] = ()
    check: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Protection:
    """Stall and temperature protection of the servos (the ``[protection]`` table).

    Attributes:
        enabled: on by default; off only for a backend that must not be second-guessed.
        stall_load: a joint held still at this load or more, a fraction of full
            torque (0, 1], ...
        stall_time: ... for this long [s] is released: commanded where it is,
            its torque limited.
        stall_torque: the released joint's torque limit (0, 1] (raised to what
            holding the arm up takes, as measured once it is released), until
            the next motion.
        max_temperature: a servo at this temperature [°C] or over ends the goals
            that drive it, and refuses new ones until 5 °C cooler.
    """

    enabled: bool = True
    stall_load: float = 0.8
    stall_time: float = 0.5
    stall_torque: float = 0.5
    max_temperature: float = 65.0


@dataclass(frozen=True)
class Robot:
    """A checked robot definition.

    Attributes:
        name: robot name (default key prefix of its daemon).
        root: directory of ``robot.toml``.
        model_path: the model file (MJCF or URDF).
        tool_frame: frame reported as ``ee`` in state (an MJCF site or a URDF link).
        rate: default control-loop rate [Hz].
        home: home pose [rad], in joint order.
        joints: the actuated joints, in the order every vector uses.
        goal_tolerance: joint error under which a goal counts as reached [rad].
        settle_time: time allowed after a motion ends to get there [s].
        following_tolerance: largest measured-vs-commanded joint error while
            moving before the motion is aborted [rad].
        workspace: where Cartesian goals may take the tool.
        cartesian: limits of straight-line moves.
        servo: the simulated servo for URDF models (the ``[servo]`` table).
        servos: the simulated servo of each joint, in joint order: ``servo``
            for every joint when ``robot.toml`` has a ``[servo]`` table, else
            derived from the URDF's effort limits (:meth:`Servo.for_effort`).
        gripper: the gripper, if the robot has one.
        bus: its servo bus map, if it can run on real servos.
        policies: what it does when its controller goes away.
        protection: stall and temperature protection of its servos.
        collision: its collision checking (margin, body pairs).
        package_dirs: folders holding the ``package://`` packages a URDF names.
        source: the ``robot.toml`` it was loaded from.
    """

    name: str
    root: Path
    model_path: Path
    tool_frame: str
    rate: float
    home: tuple[float, ...]
    joints: tuple[Joint, ...]
    goal_tolerance: float = 0.02
    settle_time: float = 1.0
    following_tolerance: float = 0.2
    workspace: Workspace = Workspace()
    cartesian: CartesianLimits = CartesianLimits()
    servo: Servo = Servo()
    servos: tuple[Servo, ...] = ()
    gripper: Gripper | None = None
    bus: Bus | None = None
    policies: Policies = Policies()
    protection: Protection = Protection()
    collision: Collision = Collision()
    package_dirs: tuple[Path, ...] = ()
    source: Path = Path()

    @property
    def dof(self) -> int:
        """Number of actuated joints."""
        return len(self.joints)

    def servo_of(self, index: int) -> Servo:
        """The simulated servo of joint ``index`` (in joint order)."""
        return self.servos[index] if self.servos else self.servo

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in vector order."""
        return tuple(j.name for j in self.joints)

    @cached_property
    def lower(self) -> FloatArray:
        """Lower position limits [rad]."""
        return np.array([j.position[0] for j in self.joints])

    @cached_property
    def upper(self) -> FloatArray:
        """Upper position limits [rad]."""
        return np.array([j.position[1] for j in self.joints])

    @cached_property
    def max_velocity(self) -> FloatArray:
        """Velocity limits [rad/s]."""
        return np.array([j.velocity for j in self.joints])

    @cached_property
    def max_acceleration(self) -> FloatArray:
        """Acceleration limits [rad/s^2]."""
        return np.array([j.acceleration for j in self.joints])

    @cached_property
    def max_jerk(self) -> FloatArray:
        """Jerk limits [rad/s^3]."""
        return np.array([j.jerk for j in self.joints])


def find_robot(name_or_path: str) -> Path:
    """Resolve ``--robot``: a path to a robot.toml (or its folder) or a robot name.

    Raises:
        ConfigError: nothing matches; the message lists the known robot names.
    """
    candidate = Path(name_or_path).expanduser()
    if candidate.is_dir():
        candidate = candidate / "robot.toml"
    if candidate.suffix == ".toml" or os.sep in name_or_path:
        if candidate.is_file():
            return candidate
        raise ConfigError(f"robot file {str(candidate)!r} does not exist")
    for folder in robot_search_path():
        path = folder / name_or_path / "robot.toml"
        if path.is_file():
            return path
    known = ", ".join(known_robots()) or "none"
    raise ConfigError(f"unknown robot {name_or_path!r}; known robots: {known}")


def robot_search_path() -> list[Path]:
    """Folders searched for robot names: ``$ARMD_ROBOT_PATH`` then the built-in ``robots/``."""
    extra = [Path(p) for p in os.environ.get("ARMD_ROBOT_PATH", "").split(":") if p]
    return [*extra, BUILTIN_ROBOTS]


def known_robots() -> list[str]:
    """Names of the robots found on the search path."""
    names = {
        p.parent.name for folder in robot_search_path() if folder.is_dir()
        for p in folder.glob("*/robot.toml")
    }
    return sorted(names)


def load_robot(name_or_path: str) -> Robot:
    """Load and check a robot definition.

    Args:
        name_or_path: a robot name under ``robots/`` (or ``$ARMD_ROBOT_PATH``), or
            a path to a ``robot.toml`` or its folder.

    Raises:
        ConfigError: the file is missing or invalid; the message names the key.
    """
    toml_path = find_robot(name_or_path)
    try:
        raw = tomllib.loads(toml_path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{toml_path}: not valid TOML: {exc}") from exc
    return _parse_robot(raw, toml_path)


#: The keys robot.toml may have at its top level.
TOP_LEVEL_KEYS = ("name", "model", "tool_frame", "rate", "home", "goal_tolerance", "settle_time",
                  "following_tolerance", "package_dirs", "joints", "workspace", "cartesian",
                  "servo", "gripper", "bus", "policies", "protection", "collision")


class _Problems:
    """Every problem of one robot.toml, so that a user sees them all at once.

    A table's parser collects its own in one of these and raises them together
    (:meth:`raise_any`); the parser of the file takes each over as one of its own.
    """

    def __init__(self, where: str) -> None:
        self.where = where
        self.messages: list[str] = []

    def note(self, message: str) -> None:
        """Note one problem (``where``'s prefix, if given, is dropped)."""
        self.messages.append(message.removeprefix(f"{self.where}: "))

    def attempt(self, parse: Any, *args: Any, default: Any = None) -> Any:
        """``parse(*args)``, or ``default`` with its problem(s) noted."""
        try:
            return parse(*args)
        except _ManyProblems as exc:
            for message in exc.messages:
                self.note(message)
        except ConfigError as exc:
            self.note(str(exc))
        return default

    def raise_any(self) -> None:
        """Raise one ConfigError listing every problem noted, if any."""
        if len(self.messages) == 1:
            raise _ManyProblems(f"{self.where}: {self.messages[0]}", self)
        if self.messages:
            listed = "".join(f"\n  - {m}" for m in self.messages)
            raise _ManyProblems(f"{self.where}: {len(self.messages)} problems:{listed}", self)


class _ManyProblems(ConfigError):
    """The problems a :class:`_Problems` collected, raised as one ConfigError."""

    def __init__(self, text: str, problems: _Problems) -> None:
        super().__init__(text)
        self.messages = [f"{problems.where}: {m}" for m in problems.messages]


def _parse_robot(raw: dict[str, Any], toml_path: Path) -> Robot:
    where = str(toml_path)
    root = toml_path.parent
    problems = _Problems(where)
    unknown = sorted(set(raw) - set(TOP_LEVEL_KEYS))
    if unknown:
        problems.messages.append(f"unknown key(s) {', '.join(map(repr, unknown))}; "
                                 f"keys: {', '.join(TOP_LEVEL_KEYS)}")
    fields: dict[str, Any] = {
        "name": problems.attempt(_get, raw, "name", str, where),
        "tool_frame": problems.attempt(_get, raw, "tool_frame", str, where),
        "rate": problems.attempt(_positive, raw, "rate", where),
        "home": problems.attempt(_get_home, raw, where),
        "goal_tolerance": problems.attempt(_positive, raw, "goal_tolerance", where, 0.02),
        "settle_time": problems.attempt(_positive, raw, "settle_time", where, 1.0),
        "following_tolerance": problems.attempt(_positive, raw, "following_tolerance", where,
                                                0.2),
        "workspace": problems.attempt(_parse_workspace, raw.get("workspace", {}), where),
        "cartesian": problems.attempt(_parse_cartesian, raw.get("cartesian", {}), where),
        "protection": problems.attempt(_parse_protection, raw.get("protection", {}), where,
                                       default=Protection()),
        "collision": problems.attempt(_parse_collision, raw.get("collision", {}), where,
                                      default=Collision()),
        "package_dirs": problems.attempt(_get_package_dirs, raw, root, where, default=()),
    }
    model_path = problems.attempt(_get_model, raw, root, where)
    facts = None if model_path is None else problems.attempt(_read_model, model_path)
    joints = problems.attempt(_get_joints, raw, facts, problems, where) if facts else None
    if joints and facts and model_path:
        names = [j.name for j in joints]
        problems.attempt(_check_all_joints_listed, names, facts, where)
        fields["servo"], fields["servos"] = problems.attempt(
            _parse_servos, raw, names, facts, model_path, where, default=(Servo(), ()))
        fields["gripper"] = problems.attempt(_parse_gripper, raw.get("gripper"), joints, where)
        fields["bus"] = problems.attempt(_parse_bus, raw.get("bus"), names, where)
        fields["policies"] = problems.attempt(_parse_policies, raw.get("policies", {}), joints,
                                              where)
    problems.raise_any()
    assert joints is not None and model_path is not None  # else a problem was raised
    robot = Robot(root=root, model_path=model_path, joints=joints, source=toml_path, **fields)
    _check_home(robot, where)
    return robot


def _get_model(raw: dict[str, Any], root: Path, where: str) -> Path:
    model_path = _path(_get(raw, "model", str, where), root, f"{where}: model")
    if not model_path.is_file():
        raise ConfigError(f"{where}: model file {str(model_path)!r} does not exist")
    return model_path


def _get_package_dirs(raw: dict[str, Any], root: Path, where: str) -> tuple[Path, ...]:
    folders = raw.get("package_dirs", [])
    if not isinstance(folders, list) or not all(isinstance(f, str) for f in folders):
        raise ConfigError(f"{where}: package_dirs must be a list of folders, got {folders!r}")
    return tuple(_path(f, root, f"{where}: package_dirs").resolve() for f in folders)


def _path(text: str, root: Path, what: str) -> Path:
    """A path of robot.toml: relative to its folder, with ``~`` and ``$VARIABLE`` expanded."""
    unset = sorted({m.group(1) or m.group(2) for m in _VARIABLE.finditer(text)}
                   - set(os.environ))
    if unset:
        raise ConfigError(f"{what} {text!r} names environment variable(s) that are not set: "
                          f"{', '.join(unset)}")
    return root / Path(os.path.expandvars(text)).expanduser()


#: ``$NAME`` or ``${NAME}`` in a path.
_VARIABLE = re.compile(r"\$(?:([A-Za-z_][A-Za-z0-9_]*)|\{([A-Za-z_][A-Za-z0-9_]*)\})")


def _get_home(raw: dict[str, Any], where: str) -> tuple[float, ...]:
    home = _get(raw, "home", list, where)
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in home):
        raise ConfigError(f"{where}: 'home' must be numbers [rad], got {home!r}")
    return tuple(float(x) for x in home)


def _get_joints(raw: dict[str, Any], facts: _ModelFacts, problems: _Problems,
                where: str) -> tuple[Joint, ...] | None:
    """The [[joints]] tables, each checked; None (problems noted) if any is wrong."""
    tables = _get(raw, "joints", list, where)
    if not tables:
        raise ConfigError(f"{where}: 'joints' is empty")
    joints = [problems.attempt(_parse_joint, t, i, facts.limits, where)
              for i, t in enumerate(tables)]
    if any(j is None for j in joints):
        return None
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: joint names repeat: {names}")
    return tuple(joints)


def _check_all_joints_listed(names: list[str], facts: _ModelFacts, where: str) -> None:
    """Refuse a robot.toml that leaves joints of the model out (they would hang frozen at 0)."""
    left_out = [j for j in facts.moving if j not in names and j not in facts.mimic]
    if left_out:
        raise ConfigError(
            f"{where}: the model moves joints that [[joints]] does not list: "
            f"{', '.join(left_out)}; list each (joints that <mimic> another follow it "
            f"and need no entry)")


def _parse_servos(raw: dict[str, Any], names: list[str], facts: _ModelFacts, model_path: Path,
                  where: str) -> tuple[Servo, tuple[Servo, ...]]:
    """The ``[servo]`` table for every joint, else (URDF) servos as strong as its effort limits."""
    if "servo" in raw or model_path.suffix.lower() != ".urdf":
        servo: Servo = _parse_table(raw.get("servo", {}), Servo(), f"{where}: [servo]")
        return servo, ()
    weak = [name for name in names if facts.efforts.get(name, 0.0) <= 0]
    if weak:
        raise ConfigError(
            f"{where}: no [servo] table, and the URDF gives no effort limit (<limit effort=...>) "
            f"for {', '.join(weak)}: add a [servo] table (kp, kv, torque, damping, armature)")
    return Servo(), tuple(Servo.for_effort(facts.efforts[name]) for name in names)


def _parse_joint(
    table: Any, index: int, limits: dict[str, tuple[float, float]], where: str
) -> Joint:
    here = f"{where}: joints[{index}]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    name = _get(table, "name", str, here)
    if name not in limits:
        raise ConfigError(
            f"{here}: joint {name!r} is not a limited hinge joint of the model; "
            f"model joints: {sorted(limits)}"
        )
    problems = _Problems(where)
    values = {key: problems.attempt(_positive, table, key, here)
              for key in ("velocity", "acceleration", "jerk")}
    _unknown_keys(table, ("name", *values), here, problems)
    problems.raise_any()
    return Joint(name=name, position=limits[name], **values)


def _parse_workspace(table: Any, where: str) -> Workspace:
    here = f"{where}: [workspace]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    problems = _Problems(where)
    _unknown_keys(table, ("box_min", "box_max", "floor"), here, problems)
    default = Workspace()
    box_min = problems.attempt(_xyz, table.get("box_min", default.box_min), f"{here} box_min")
    box_max = problems.attempt(_xyz, table.get("box_max", default.box_max), f"{here} box_max")
    if box_min and box_max and any(low >= high for low, high in zip(box_min, box_max,
                                                                     strict=True)):
        problems.note(f"{here}: box_min {box_min} must be below box_max {box_max}")
    floor = table.get("floor", default.floor)
    if not _is_number(floor):
        problems.note(f"{here}: floor must be a number [m], got {floor!r}")
    problems.raise_any()
    return Workspace(box_min, box_max, float(floor))


def _parse_gripper(table: Any, joints: tuple[Joint, ...], where: str) -> Gripper | None:
    if table is None:
        return None
    here = f"{where}: [gripper]"
    if not isinstance(table, dict) or not {"joint", "open", "closed"} <= set(table):
        raise ConfigError(f"{here} must be a table with joint, open and closed")
    joint = next((j for j in joints if j.name == table["joint"]), None)
    if joint is None:
        raise ConfigError(f"{here}: joint {table['joint']!r} is not one of the robot's joints")
    problems = _Problems(where)
    _unknown_keys(table, sorted(Gripper.__dataclass_fields__), here, problems)
    for key in ("open", "closed"):
        value = table[key]
        low, high = joint.position
        if not _is_number(value) or not low <= value <= high:
            problems.note(f"{here}: {key} = {value!r} must be inside {joint.name}'s "
                          f"limits {list(joint.position)} rad")
    grasp = problems.attempt(_fraction, table, "grasp_torque", here, Gripper.grasp_torque)
    hold = problems.attempt(_fraction, table, "hold_torque", here, Gripper.hold_torque)
    if grasp is not None and hold is not None and hold > grasp:
        problems.note(f"{here}: hold_torque {hold} must not exceed grasp_torque {grasp}")
    problems.raise_any()
    return Gripper(joint.name, float(table["open"]), float(table["closed"]), grasp, hold)


def _parse_protection(table: Any, where: str) -> Protection:
    here = f"{where}: [protection]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    problems = _Problems(where)
    _unknown_keys(table, sorted(Protection.__dataclass_fields__), here, problems)
    enabled = _flag(table, "enabled", True, here, problems)
    values = {name: problems.attempt(_fraction, table, name, here,
                                     getattr(Protection, name))
              for name in ("stall_load", "stall_torque")}
    values["stall_time"] = problems.attempt(_positive, table, "stall_time", here,
                                            Protection.stall_time)
    values["max_temperature"] = problems.attempt(_positive, table, "max_temperature", here,
                                                 Protection.max_temperature)
    problems.raise_any()
    return Protection(enabled=enabled, **values)


def _parse_collision(table: Any, where: str) -> Collision:
    here = f"{where}: [collision]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    problems = _Problems(where)
    _unknown_keys(table, sorted(Collision.__dataclass_fields__), here, problems)
    enabled = _flag(table, "enabled", True, here, problems)
    margin = problems.attempt(_positive, table, "margin", here, Collision.margin)
    pairs = {key: problems.attempt(_body_pairs, table, key, here, default=())
             for key in ("allow", "check")}
    problems.raise_any()
    return Collision(enabled=enabled, margin=margin, **pairs)


def _body_pairs(table: dict[str, Any], key: str, here: str) -> tuple[tuple[str, str], ...]:
    """``table[key]``: a list of two-name lists (body names of the model)."""
    value = table.get(key, [])
    if not isinstance(value, list) or not all(
            isinstance(pair, list) and len(pair) == 2 and all(isinstance(n, str) for n in pair)
            for pair in value):
        raise ConfigError(f"{here}: {key} must be a list of body pairs like "
                          f"[[\"upper_arm\", \"wrist\"]], got {value!r}")
    return tuple((a, b) for a, b in value)


def _flag(table: dict[str, Any], key: str, default: bool, here: str, problems: _Problems) -> bool:
    """``table[key]`` as true or false (``default`` when absent; a problem noted if neither)."""
    value = table.get(key, default)
    if not isinstance(value, bool):
        problems.note(f"{here}: {key} must be true or false, got {value!r}")
        return default
    return value


def _fraction(table: dict[str, Any], key: str, here: str, default: float) -> float:
    """``table[key]`` as a fraction in (0, 1], or ``default`` when absent."""
    value = table.get(key, default)
    if not _is_number(value) or not 0 < value <= 1:
        raise ConfigError(f"{here}: {key} must be a fraction in (0, 1], got {value!r}")
    return float(value)


def _parse_cartesian(table: Any, where: str) -> CartesianLimits:
    limits: CartesianLimits = _parse_table(table, CartesianLimits(), f"{where}: [cartesian]")
    return limits


def _parse_policies(table: Any, joints: tuple[Joint, ...], where: str) -> Policies:
    here = f"{where}: [policies]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    problems = _Problems(where)
    _unknown_keys(table, sorted(Policies.__dataclass_fields__), here, problems)
    for name, allowed in (("on_client_loss", LOSS_POLICIES), ("on_shutdown", SHUTDOWN_POLICIES),
                          ("on_fault", FAULT_POLICIES)):
        if name in table and table[name] not in allowed:
            problems.note(f"{here}: {name} must be one of {', '.join(allowed)}, "
                          f"got {table[name]!r}")
    park = problems.attempt(_parse_park, table.get("park"), joints, here)
    speed = table.get("park_speed", 0.3)
    if not _is_number(speed) or not 0 < speed <= 1:
        problems.note(f"{here}: park_speed must be in (0, 1], got {speed!r}")
    torque_off = _flag(table, "torque_off_when_parked", False, here, problems)
    problems.raise_any()
    return Policies(table.get("on_client_loss", "decelerate"),
                    table.get("on_shutdown", "decelerate"), table.get("on_fault", "hold"), park,
                    float(speed), torque_off)


def _parse_park(park: Any, joints: tuple[Joint, ...], here: str) -> tuple[float, ...] | None:
    if park is None:
        return None
    if not isinstance(park, list) or len(park) != len(joints) or not all(map(_is_number, park)):
        raise ConfigError(f"{here}: park must be {len(joints)} numbers [rad], got {park!r}")
    for joint, q in zip(joints, park, strict=True):
        if not joint.position[0] <= q <= joint.position[1]:
            raise ConfigError(f"{here}: park of {joint.name} = {q} rad is outside "
                              f"[{joint.position[0]}, {joint.position[1]}] rad")
    return tuple(float(x) for x in park)


def _parse_bus(table: Any, joints: list[str], where: str) -> Bus | None:
    if table is None:
        return None
    here = f"{where}: [bus]"
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    problems = _Problems(where)
    fields = set(Bus.__dataclass_fields__) - {"joint_settings"}
    _unknown_keys(table, sorted(fields), here, problems)
    protocol: Any = table.get("protocol")
    if protocol not in BUS_PROTOCOLS:
        problems.note(f"{here}: protocol must be one of {', '.join(BUS_PROTOCOLS)}, "
                      f"got {protocol!r}")
    ids: Any = table.get("ids")
    if (not isinstance(ids, list) or len(ids) != len(joints)
            or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i <= 253
                       for i in ids) or len(set(ids)) != len(ids)):
        problems.note(f"{here}: ids must be {len(joints)} distinct servo ids 0..253 in joint "
                      f"order, got {ids!r}")
    numbers: dict[str, Any] = {}
    for name, kind in (("baud", int), ("retries", int), ("health_every", int),
                       ("latency", float)):
        if name in table:
            value = table[name]
            if not _is_number(value) or value < 0:
                problems.note(f"{here}: {name} must be a number >= 0, got {value!r}")
            else:
                numbers[name] = kind(value)
    from armd.bus import feetech  # here: armd.bus imports this module

    read_ahead = table.get("read_ahead", "lead")
    if isinstance(read_ahead, bool):  # as it began: a flag
        read_ahead = "tick" if read_ahead else "off"
    if read_ahead not in READ_AHEAD:
        problems.note(f"{here}: read_ahead must be one of {', '.join(READ_AHEAD)}, "
                      f"got {table['read_ahead']!r}")
    model = table.get("model")
    if model is not None and model not in feetech.MODELS.values():
        problems.note(f"{here}: model must be one of {', '.join(feetech.MODELS.values())}, "
                      f"got {model!r}")
    settings = problems.attempt(_parse_settings, table.get("settings", {}), protocol, joints,
                                f"{here}.settings", default=((), ()))
    problems.raise_any()
    numbers.setdefault("baud", 115_200 if protocol == "pwm" else 1_000_000)
    return Bus(protocol=protocol, ids=tuple(ids), read_ahead=read_ahead, model=model,
               settings=settings[0],
               joint_settings=settings[1], **numbers)


_Settings = tuple[tuple[str, int], ...]


def _parse_settings(table: Any, protocol: str, joints: list[str], here: str
                    ) -> tuple[_Settings, tuple[tuple[str, _Settings], ...]]:
    """``[bus.settings]``: register values for every servo, and tables per joint name."""
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table of register = value")
    problems = _Problems(here)
    shared = {k: v for k, v in table.items() if not isinstance(v, dict)}
    per_joint = {k: v for k, v in table.items() if isinstance(v, dict)}
    for name in sorted(set(per_joint) - set(joints)):
        problems.note(f"{here}.{name}: {name!r} is not one of the robot's joints")
    values = problems.attempt(_setting_values, shared, protocol, here, default=())
    own = tuple((name, problems.attempt(_setting_values, per_joint[name], protocol,
                                        f"{here}.{name}", default=()))
                for name in joints if name in per_joint)
    problems.raise_any()
    return values, own


def _setting_values(table: dict[str, Any], protocol: str, here: str) -> _Settings:
    """Register values, each checked against the servo family's control table."""
    from armd.bus import feetech
    if table and protocol not in feetech.PROTOCOLS:
        raise ConfigError(f"{here}: settings need an sts or scs bus, not {protocol!r}")
    problems = _Problems(here)
    values = []
    for name, value in table.items():
        try:
            register = feetech.setting(feetech.PROTOCOLS[protocol], name)
        except PacketError as exc:
            problems.note(f"{here}: {exc}")
            continue
        low, high = register.limits
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            problems.note(f"{here}: {name} must be a whole number in [{low}, {high}], "
                          f"got {value!r}")
            continue
        values.append((name, value))
    problems.raise_any()
    return tuple(values)


def _parse_table(table: Any, default: Any, here: str) -> Any:
    """A table of positive numbers onto a frozen dataclass of defaults."""
    if not isinstance(table, dict):
        raise ConfigError(f"{here} must be a table")
    names = list(default.__dataclass_fields__)
    problems = _Problems(here)
    _unknown_keys(table, names, here, problems)
    values = {name: problems.attempt(_positive, table, name, here, getattr(default, name))
              for name in names}
    problems.raise_any()
    return type(default)(**values)


def _unknown_keys(table: dict[str, Any], keys: Sequence[str], here: str,
                  problems: _Problems) -> None:
    """Note the keys of ``table`` that are not ``keys``."""
    unknown = sorted(set(table) - set(keys))
    if unknown:
        problems.note(f"{here}: unknown key(s) {', '.join(map(repr, unknown))}; "
                      f"keys: {', '.join(keys)}")


def _is_number(value: Any) -> bool:
    """An int or a float (a TOML boolean is not a number)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def _xyz(value: Any, where: str) -> tuple[float, float, float]:
    if (not isinstance(value, list | tuple) or len(value) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where} must be 3 numbers [m], got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _check_home(robot: Robot, where: str) -> None:
    if len(robot.home) != robot.dof:
        raise ConfigError(f"{where}: 'home' has {len(robot.home)} values, expected {robot.dof}")
    for joint, q in zip(robot.joints, robot.home, strict=True):
        low, high = joint.position
        if not low <= q <= high:
            raise ConfigError(
                f"{where}: home of {joint.name} = {q} rad is outside [{low}, {high}] rad"
            )


@dataclass(frozen=True)
class _ModelFacts:
    """What ``robot.toml`` is checked against, read from the model file.

    Attributes:
        limits: position limits of the limited 1-DoF joints [rad or m], by name.
        efforts: effort limits of the 1-DoF joints [N.m or N], by name (0 if none).
        moving: names of the 1-DoF joints, in model order.
        mimic: joints that follow another (URDF ``<mimic>``, MJCF joint
            equality), each to the joint it follows.
    """

    limits: dict[str, tuple[float, float]]
    efforts: dict[str, float]
    moving: tuple[str, ...]
    mimic: dict[str, str]


def _read_model(model_path: Path) -> _ModelFacts:
    """The joints of the model file (MJCF or URDF), read with Pinocchio."""
    import pinocchio as pin  # deferred: only robot loading needs it here

    urdf = model_path.suffix.lower() == ".urdf"
    try:
        if urdf:
            model = pin.buildModelFromUrdf(str(model_path))
        else:
            model = pin.buildModelFromMJCF(str(model_path))
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"{model_path}: Pinocchio cannot load it: {exc}") from exc
    limits: dict[str, tuple[float, float]] = {}
    efforts: dict[str, float] = {}
    moving: list[str] = []
    for joint_id in range(1, model.njoints):
        joint, name = model.joints[joint_id], str(model.names[joint_id])
        if joint.nv != 1:
            continue
        moving.append(name)
        effort = float(model.effortLimit[joint.idx_v])
        efforts[name] = effort if math.isfinite(effort) and effort > 0 else 0.0
        if joint.nq != 1:
            continue
        low = float(model.lowerPositionLimit[joint.idx_q])
        high = float(model.upperPositionLimit[joint.idx_q])
        if math.isfinite(low) and math.isfinite(high) and low < high:
            limits[name] = (low, high)
    return _ModelFacts(limits, efforts, tuple(moving), _mimic_joints(model_path, urdf))


def _mimic_joints(model_path: Path, urdf: bool) -> dict[str, str]:
    """Joints that follow another: URDF ``<mimic joint=...>``, MJCF ``<equality><joint>``."""
    import xml.etree.ElementTree as ET  # deferred: only robot loading needs it

    try:
        root = ET.parse(model_path).getroot()
    except ET.ParseError as exc:
        raise ConfigError(f"{model_path}: not valid XML: {exc}") from exc
    if urdf:
        return {joint.get("name", ""): mimic.get("joint", "")
                for joint in root.iter("joint") if (mimic := joint.find("mimic")) is not None}
    return {eq.get("joint1", ""): eq.get("joint2", "")
            for equality in root.iter("equality") for eq in equality.iter("joint")
            if eq.get("joint2")}


def _get(table: dict[str, Any], key: str, kind: type, where: str) -> Any:
    if key not in table:
        raise ConfigError(f"{where}: missing key {key!r}")
    value = table[key]
    if not isinstance(value, kind):
        raise ConfigError(f"{where}: {key!r} must be a {kind.__name__}, got {value!r}")
    return value


def _positive(table: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}: missing key {key!r}")
        return default
    value = table[key]
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where}: {key!r} must be a finite number > 0, got {value!r}")
    return float(value)
