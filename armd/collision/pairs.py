"""Which body pairs are never checked: found once from sampled configurations, and cached.

As MoveIt's setup assistant does for its "allowed collision matrix", a pair
is left out when checking it could only ever raise false alarms or cost time:

* ``adjacent``: a joint joins the two bodies (they overlap at the joint by
  design), or nothing moves between them (both fixed to the same joint);
* ``always``: they touch in the home pose and in at least
  :data:`ALWAYS_SHARE` of the samples (a shape that wraps another);
* ``never``: they never come within :data:`NEVER_NEAR` of each other in
  :data:`SAMPLES` random configurations within the joint limits.

Then ``[collision] allow`` removes pairs and ``check`` puts pairs back.  The
result is kept in ``.collision-pairs.json`` beside ``robot.toml`` (or in the
state folder when that one is not writable), keyed by a digest of the model,
the robot's joints, floor and collision table: a changed robot computes it
again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin

from armd.collision.model import FLOOR, CollisionModel
from armd.errors import ConfigError
from armd.kinematics import Kinematics
from armd.robot import Robot

log = logging.getLogger(__name__)

#: Random configurations sampled.
SAMPLES = 3000
#: Pairs touching in this share of the samples (and at home) touch by design.
ALWAYS_SHARE = 0.95
#: Pairs never closer than this in any sample are not checked [m].
NEVER_NEAR = 0.1
#: Bump when the rules above change: every cache is computed again.
RULES = 1
CACHE_NAME = ".collision-pairs.json"


def excluded_pairs(robot: Robot, kinematics: Kinematics | None = None,
                   cache: bool = True) -> dict[frozenset[str], str]:
    """The body pairs not checked, each with why (``adjacent``, ``always``, ``never``, ``allow``).

    Raises:
        ConfigError: ``[collision]`` names a body the model does not have.
    """
    model = CollisionModel(robot, kinematics)  # every pair, to measure them
    _check_names(robot, model.bodies)
    digest = _digest(robot)
    found = _load(robot, digest) if cache else None
    if found is None:
        found = _find(model)
        if cache:
            _store(robot, digest, found)
    for a, b in robot.collision.allow:
        found[frozenset((a, b))] = "allow"
    for a, b in robot.collision.check:
        found.pop(frozenset((a, b)), None)
    return found


def collision_model(robot: Robot, kinematics: Kinematics | None = None) -> CollisionModel:
    """The robot's collision model with its pairs not to check left out."""
    kinematics = kinematics or Kinematics(robot)
    return CollisionModel(robot, kinematics, set(excluded_pairs(robot, kinematics)))


def _find(model: CollisionModel) -> dict[frozenset[str], str]:
    """Sample configurations and classify every body pair."""
    found = dict.fromkeys(_adjacent(model), "adjacent")
    robot = model.robot
    rng = np.random.default_rng(0)
    lower, upper = np.array(robot.lower), np.array(robot.upper)
    home = model.distances(np.array(robot.home))
    closest = dict(home)
    touching = dict.fromkeys(home, 0)
    for _ in range(SAMPLES):
        for pair, distance in model.distances(rng.uniform(lower, upper)).items():
            closest[pair] = min(closest[pair], distance)
            touching[pair] += distance <= 0
    for pair in home:
        if pair in found:
            continue
        if home[pair] <= 0 and touching[pair] >= ALWAYS_SHARE * SAMPLES:
            found[pair] = "always"
        elif closest[pair] >= NEVER_NEAR:
            found[pair] = "never"
    return found


def _adjacent(model: CollisionModel) -> set[frozenset[str]]:
    """Body pairs a single joint joins, or that no joint separates."""
    pin_model = model.kinematics.model
    bodies = [body for body in model.bodies if body != FLOOR]  # the floor is no link
    joint_of = {body: 0 if body == "world" else
                pin_model.frames[pin_model.getFrameId(body, pin.BODY)].parentJoint
                for body in bodies}
    pairs = set()
    for a in bodies:
        for b in bodies:
            ja, jb = joint_of[a], joint_of[b]
            if a < b and (ja == jb or pin_model.parents[ja] == jb or pin_model.parents[jb] == ja):
                pairs.add(frozenset((a, b)))
    return pairs


def _check_names(robot: Robot, bodies: list[str]) -> None:
    named = {name for pair in (*robot.collision.allow, *robot.collision.check) for name in pair}
    unknown = sorted(named - set(bodies))
    if unknown:
        raise ConfigError(f"{robot.source}: [collision] names bod(ies) {', '.join(unknown)} that "
                          f"the model does not have; bodies: {', '.join(bodies)}")


def _digest(robot: Robot) -> str:
    """What the pairs depend on: the model file, the joints' limits, the floor, the rules."""
    facts = hashlib.sha256(robot.model_path.read_bytes())
    facts.update(json.dumps([RULES, SAMPLES, NEVER_NEAR, robot.workspace.floor,
                             robot.collision.margin,
                             [(j.name, list(j.position)) for j in robot.joints],
                             list(robot.home)]).encode())
    return facts.hexdigest()


def _places(robot: Robot) -> list[Path]:
    """Where the cache may be: beside robot.toml, then in the state folder."""
    state = Path(os.environ.get("STATE_DIRECTORY", "").split(":")[0] or
                 Path.home() / ".local" / "state" / "armd")
    return [robot.root / CACHE_NAME, state / "collision" / f"{robot.name}.json"]


def _load(robot: Robot, digest: str) -> dict[frozenset[str], str] | None:
    for path in _places(robot):
        try:
            cached = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(cached, dict) and cached.get("digest") == digest:
            return {frozenset(pair): why for *pair, why in cached["excluded"]}
    return None


def _store(robot: Robot, digest: str, found: dict[frozenset[str], str]) -> None:
    text = json.dumps({"robot": robot.name, "digest": digest,
                       "excluded": sorted([*sorted(pair), why] for pair, why in found.items())},
                      indent=1)
    for path in _places(robot):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False,
                                             suffix=".tmp") as file:
                file.write(text)
            Path(file.name).replace(path)
            return
        except OSError:
            continue
    log.warning("could not keep the collision pairs of %s anywhere; they are found again at "
                "each start", robot.name)
