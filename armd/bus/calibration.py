"""Calibration of one physical arm: servo ticks <-> joint radians.

Each joint has a servo id, an offset (the ticks read when the joint is at the
model's zero), a direction (+1 when ticks grow with the joint angle, -1 when
the servo is mounted the other way) and the range of ticks the joint can
physically reach.  Then

    q = direction * (ticks - offset) * 2π / ticks_per_turn.

A calibration belongs to an arm, not to its robot definition: two SO-101s
differ by how their horns were fitted.  It lives in a JSON file per arm
(:func:`default_path`); a LeRobot SO-101 calibration (``id``, ``drive_mode``,
``homing_offset``, ``range_min``, ``range_max`` per motor) can be imported,
its zero being the middle of each range, as LeRobot's is.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from armd.errors import ArmdError, ConfigError
from armd.robot import FloatArray

FORMAT = "armd-calibration"
VERSION = 1


@dataclass(frozen=True)
class JointCalibration:
    """How one joint's servo counts.

    Attributes:
        servo_id: the servo's bus id.
        offset: ticks at the joint's zero [ticks] (may be fractional).
        direction: +1 or -1.
        range: lowest and highest ticks the joint reaches [ticks].
        homing_offset: the servo's homing-offset register this calibration
            assumes (LeRobot writes one into each servo), or None.
    """

    servo_id: int
    offset: float
    direction: int
    range: tuple[int, int]
    homing_offset: int | None = None


@dataclass(frozen=True)
class Calibration:
    """The calibration of one arm.

    Attributes:
        arm: the physical arm's name.
        robot: the robot definition it was made for.
        ticks_per_turn: servo resolution [ticks/rev].
        joints: per joint name.
        source: how it was made (``armd calibrate``, ``lerobot``...).
    """

    arm: str
    robot: str
    ticks_per_turn: int
    joints: dict[str, JointCalibration] = field(default_factory=dict)
    source: str = "armd calibrate"

    def mapping(self, joint_names: Sequence[str]) -> TickMap:
        """Vectorised conversion for these joints, in this order.

        Raises:
            ConfigError: a joint has no calibration.
        """
        missing = [name for name in joint_names if name not in self.joints]
        if missing:
            raise ConfigError(f"the calibration of arm {self.arm!r} has no joint "
                              f"{', '.join(missing)} (it has {', '.join(self.joints)})")
        rows = [self.joints[name] for name in joint_names]
        return TickMap(
            ids=tuple(j.servo_id for j in rows),
            offset=np.array([j.offset for j in rows], dtype=float),
            scale=np.array([j.direction for j in rows], dtype=float)
            * (2 * math.pi / self.ticks_per_turn),
            low=np.array([j.range[0] for j in rows], dtype=float),
            high=np.array([j.range[1] for j in rows], dtype=float),
        )


@dataclass(frozen=True)
class TickMap:
    """Ticks <-> radians for a list of joints.

    Attributes:
        ids: servo ids, in joint order.
        offset: ticks at zero [ticks].
        scale: radians per tick, signed by direction [rad/tick].
        low, high: calibrated tick range [ticks].
    """

    ids: tuple[int, ...]
    offset: FloatArray
    scale: FloatArray
    low: FloatArray
    high: FloatArray

    def to_radians(self, ticks: FloatArray) -> FloatArray:
        """Joint positions [rad] of servo positions [ticks]."""
        q: FloatArray = (ticks - self.offset) * self.scale
        return q

    def speed_to_radians(self, ticks_per_second: FloatArray) -> FloatArray:
        """Joint velocities [rad/s] of servo speeds [ticks/s]."""
        dq: FloatArray = ticks_per_second * self.scale
        return dq

    def to_ticks(self, q: FloatArray) -> FloatArray:
        """Servo positions [ticks] (unrounded) of joint positions [rad]."""
        ticks: FloatArray = self.offset + q / self.scale
        return ticks

    def range_radians(self) -> tuple[FloatArray, FloatArray]:
        """The calibrated range as joint positions [rad]: (lower, upper)."""
        ends = np.stack([self.to_radians(self.low), self.to_radians(self.high)])
        return ends.min(axis=0), ends.max(axis=0)


def default_path(arm: str) -> Path:
    """Where the calibration of ``arm`` is kept.

    ``$ARMD_CALIBRATION_DIR``, else systemd's ``$STATE_DIRECTORY/calibration``,
    else ``~/.local/state/armd/calibration``; the file is ``<arm>.json``.
    """
    if os.environ.get("ARMD_CALIBRATION_DIR"):
        folder = Path(os.environ["ARMD_CALIBRATION_DIR"])
    elif os.environ.get("STATE_DIRECTORY"):
        folder = Path(os.environ["STATE_DIRECTORY"].split(":")[0]) / "calibration"
    else:
        folder = Path.home() / ".local" / "state" / "armd" / "calibration"
    return folder / f"{arm}.json"


class SaveError(ArmdError, OSError):
    """A calibration could not be written; the previous file, if any, is unchanged."""


def save(calibration: Calibration, path: Path, backup: bool = False) -> Path | None:
    """Write ``calibration`` as JSON, atomically and durably.

    The file is written under a temporary name in the same folder, flushed to
    disk (``fsync``) and renamed over ``path``, and the folder is synced so the
    rename survives a power cut.  A failure (disk full, file-size limit, no
    permission) removes the temporary file and leaves ``path`` as it was.

    Args:
        calibration: what to write.
        path: the file; its folder is created if need be.
        backup: keep the previous file as ``<path>.bak`` (a hard link, or a
            copy where links are not possible): the previous file itself is
            never moved or removed before the new one is in place.

    Returns:
        The backup's path, or None when none was made (no previous file, or
        ``backup`` false).

    Raises:
        SaveError: the new file could not be written (why, in one line).
    """
    message = {
        "format": FORMAT, "version": VERSION, "arm": calibration.arm,
        "robot": calibration.robot, "ticks_per_turn": calibration.ticks_per_turn,
        "source": calibration.source,
        "joints": {name: _joint_to_json(j) for name, j in calibration.joints.items()},
    }
    data = (json.dumps(message, indent=2) + "\n").encode()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SaveError(f"cannot create the folder {path.parent}: {_why(exc)}") from exc
    partial = _write_partial(path, data)
    kept, doing = None, f"keep a backup of {path}"
    try:
        if backup and path.exists():
            kept = _keep_backup(path)
        doing = f"replace {path}"
        os.replace(partial, path)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise SaveError(f"cannot {doing}: {_why(exc)}; {_unchanged(path)}") from exc
    _sync_folder(path.parent)
    return kept


def _write_partial(path: Path, data: bytes) -> Path:
    """``data`` in a new, synced file beside ``path``; its path.

    Raises:
        SaveError: the file could not be written (it is removed again).
    """
    partial = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        raise SaveError(f"cannot write the calibration to {path}: {_why(exc)}; "
                        f"{_unchanged(path)}") from exc
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise SaveError(f"cannot write the calibration to {path}: {_why(exc)}; "
                        f"{_unchanged(path)}") from exc
    return partial


def _keep_backup(path: Path) -> Path:
    """Keep the current ``path`` as ``<path>.bak`` without touching ``path``; the backup.

    A hard link (no space needed); a synced copy where the filesystem has none.

    Raises:
        OSError: neither worked (a partial backup is removed again).
    """
    backup = path.with_name(path.name + ".bak")
    staged = path.with_name(f".{backup.name}.{secrets.token_hex(4)}.tmp")
    try:
        try:
            os.link(path, staged)
        except OSError:  # no hard links here (FAT, some network filesystems): copy
            with open(path, "rb") as source, open(staged, "xb") as copy:
                shutil.copyfileobj(source, copy)
                copy.flush()
                os.fsync(copy.fileno())
        os.replace(staged, backup)
    except OSError:
        staged.unlink(missing_ok=True)
        raise
    return backup


def _sync_folder(folder: Path) -> None:
    """Flush a folder's entries to disk (best effort: not every platform can)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except (OSError, AttributeError):
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # the file's data is synced; only the rename's durability is at stake
    finally:
        os.close(fd)


def _unchanged(path: Path) -> str:
    """What a failed save left: the previous file, or nothing."""
    if path.exists():
        return "the previous calibration there is unchanged"
    return "nothing was written"


def _why(exc: OSError) -> str:
    """An OSError in a few words (``No space left on device``), without the file name."""
    return exc.strerror or str(exc)


#: How to get a calibration when there is none: for a bus that reads positions,
#: and for a PWM controller (write-only hobby servos: ``armd calibrate`` cannot measure them).
MAKE_ONE = {
    "bus": "run `armd calibrate` or pass --calibration FILE (an armd or LeRobot JSON file)",
    "pwm": ("pass --calibration nominal (1500 us at each joint's zero, 500-2500 us) or a "
            "file you write with each joint's pulse at zero (docs/real-arm.md: its "
            "ticks are us); `armd calibrate` measures bus servos only"),
}


def load(path: Path, ticks_per_turn: int = 4096, robot: str = "so101",
         kind: str = "bus") -> Calibration:
    """Read an armd calibration, or import a LeRobot one (recognised by its fields).

    Args:
        path: the JSON file.
        ticks_per_turn: resolution assumed for a LeRobot file [ticks/rev].
        robot: the robot a LeRobot file is for (an armd file names its own).
        kind: ``bus`` or ``pwm``: what a missing file's message advises (:data:`MAKE_ONE`).

    Raises:
        ConfigError: missing, unreadable, or wrong fields (the message names them).
    """
    try:
        message = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no calibration at {path}: {MAKE_ONE[kind]}") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read the calibration {path}: {exc}") from exc
    if not isinstance(message, dict):
        raise ConfigError(f"{path}: a calibration is a JSON object")
    if message.get("format") == FORMAT:
        return _from_armd(message, path)
    return from_lerobot(message, arm=path.stem, robot=robot, ticks_per_turn=ticks_per_turn,
                        where=str(path))


def from_lerobot(motors: Mapping[str, Any], arm: str, robot: str = "so101",
                 ticks_per_turn: int = 4096, where: str = "the LeRobot calibration",
                 zero_at_start: Collection[str] = ("gripper",)) -> Calibration:
    """A calibration from LeRobot's per-motor map.

    A joint's zero is the middle of its motor's range (LeRobot's convention
    for joints in degrees), its direction -1 where ``drive_mode`` is 1.  The
    motors in ``zero_at_start`` (the gripper, which LeRobot scales 0..100 from
    closed) have their zero at the start of the range instead, as the SO-101
    model's gripper is closed at 0 rad.

    Raises:
        ConfigError: a motor entry lacks a field or has a wrong value.
    """
    joints = {}
    for name, entry in motors.items():
        fields = ("id", "drive_mode", "homing_offset", "range_min", "range_max")
        values = _ints(entry, fields, f"{where}: motor {name!r}")
        low, high = values["range_min"], values["range_max"]
        if values["drive_mode"] not in (0, 1) or not low < high:
            raise ConfigError(f"{where}: motor {name!r} needs drive_mode 0 or 1 and "
                              f"range_min < range_max, got {dict(entry)}")
        direction = -1 if values["drive_mode"] else 1
        start = low if direction == 1 else high
        offset = start if name in zero_at_start else (low + high) / 2
        joints[name] = JointCalibration(values["id"], offset, direction, (low, high),
                                        values["homing_offset"])
    if not joints:
        raise ConfigError(f"{where}: no motors")
    return Calibration(arm, robot, ticks_per_turn, joints, source="lerobot")


def _from_armd(message: dict[str, Any], path: Path) -> Calibration:
    where = str(path)
    missing = [key for key in ("arm", "robot", "ticks_per_turn", "joints") if key not in message]
    if missing:
        raise ConfigError(f"{where}: an armd calibration needs {', '.join(missing)}")
    try:
        joints = {}
        for name, entry in message["joints"].items():
            absent = [key for key in ("id", "offset", "direction", "range")
                      if not isinstance(entry, dict) or key not in entry]
            if absent:
                raise ConfigError(f"{where}: joint {name!r} is missing {', '.join(absent)}")
            values = _ints(entry, ("id", "direction"), f"{where}: joint {name!r}")
            low, high = (int(x) for x in entry["range"])
            if values["direction"] not in (-1, 1) or not low < high:
                raise ConfigError(f"{where}: joint {name!r} needs direction 1 or -1 and "
                                  f"range [low, high] with low < high, got {entry}")
            homing = entry.get("homing_offset")
            joints[name] = JointCalibration(values["id"], float(entry["offset"]),
                                            values["direction"], (low, high),
                                            None if homing is None else int(homing))
        return Calibration(str(message["arm"]), str(message["robot"]),
                           int(message["ticks_per_turn"]), joints,
                           str(message.get("source", "armd calibrate")))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: not a valid armd calibration ({exc!r})") from exc


def _joint_to_json(joint: JointCalibration) -> dict[str, Any]:
    entry: dict[str, Any] = {"id": joint.servo_id, "offset": joint.offset,
                             "direction": joint.direction, "range": list(joint.range)}
    if joint.homing_offset is not None:
        entry["homing_offset"] = joint.homing_offset
    return entry


def _ints(entry: Any, names: Sequence[str], where: str) -> dict[str, int]:
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{where} must be a JSON object")
    values = {}
    for name in names:
        value = entry.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {name} must be an integer, got {value!r}")
        values[name] = value
    return values
