"""Key expressions of one arm: ``armd/<arm>/...`` (the contract in docs/api.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields

from armd.errors import ConfigError

#: Protocol version reported in ``info``; bumped on incompatible changes.
PROTOCOL = 1

_ARM_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class Keys:
    """The key expressions of the arm named ``arm``: each attribute is ``armd/<arm>/<name>``.

    Raises:
        ConfigError: ``arm`` is not usable as one key chunk.
    """

    arm: str
    state: str = field(init=False)  # publisher: state samples
    event: str = field(init=False)  # publisher: goal, mode and fault events
    info: str = field(init=False)  # queryable: the arm's description
    goal: str = field(init=False)  # queryable: submit a goal
    stop: str = field(init=False)  # subscriber: any payload stops the arm
    stream: str = field(init=False)  # subscriber: streaming targets
    ik: str = field(init=False)  # queryable: inverse kinematics
    fk: str = field(init=False)  # queryable: forward kinematics
    alive: str = field(init=False)  # liveliness token
    control: str = field(init=False)  # queryable: take, release or show the control lease
    status: str = field(init=False)  # queryable: a goal's outcome, from the daemon itself
    time: str = field(init=False)  # queryable: the daemon's clock (loop time [s])
    scene: str = field(init=False)  # queryable: objects beside the arm, for collision checks
    clients: str = field(init=False)  # prefix of the clients' liveliness tokens (<prefix>/<id>)

    def __post_init__(self) -> None:
        if not _ARM_NAME.match(self.arm):
            raise ConfigError(
                f"arm name {self.arm!r} is not a valid key chunk; "
                "use letters, digits, '_', '.', '-'"
            )
        for key in fields(self):
            if key.name != "arm":
                object.__setattr__(self, key.name, f"armd/{self.arm}/{key.name}")
