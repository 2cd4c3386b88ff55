"""Key expressions of one arm: ``armd/<arm>/...`` (the contract in DESIGN.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from armd.errors import ConfigError

#: Protocol version reported in ``info``; bumped on incompatible changes.
PROTOCOL = 1

_ARM_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class Keys:
    """The key expressions of the arm named ``arm``."""

    arm: str

    def __post_init__(self) -> None:
        if not _ARM_NAME.match(self.arm):
            raise ConfigError(
                f"arm name {self.arm!r} is not a valid key chunk; "
                "use letters, digits, '_', '.', '-'"
            )

    def _key(self, leaf: str) -> str:
        return f"armd/{self.arm}/{leaf}"

    @property
    def state(self) -> str:  # noqa: D102
        return self._key("state")

    @property
    def event(self) -> str:  # noqa: D102
        return self._key("event")

    @property
    def info(self) -> str:  # noqa: D102
        return self._key("info")

    @property
    def goal(self) -> str:  # noqa: D102
        return self._key("goal")

    @property
    def stop(self) -> str:  # noqa: D102
        return self._key("stop")

    @property
    def stream(self) -> str:  # noqa: D102
        return self._key("stream")

    @property
    def ik(self) -> str:  # noqa: D102
        return self._key("ik")

    @property
    def fk(self) -> str:  # noqa: D102
        return self._key("fk")

    @property
    def alive(self) -> str:  # noqa: D102
        return self._key("alive")
