"""``armd setup-servos``: a new arm's servos set up one at a time: id, baud rate, settings.

A new SO-101 kit comes with every servo at id 1, 1 Mbaud and a 500 µs return
delay, so they cannot share a bus until each has its own id.  For each joint
of the robot's ``[bus]`` map, in order, the user connects that joint's servo
alone; the tool then

1. finds it: a broadcast PING at each baud rate the family has, fastest first
   (nothing answers: it says what to check; two answer, or their replies
   collide: it asks for one servo only);
2. checks its model number against ``[bus] model``;
3. unlocks its EEPROM, writes ``[bus.settings]`` (and the joint's own table),
   then the joint's id, then the bus's baud rate (re-opening the port at the
   new rate), and locks it again, reading back every value it wrote.

A servo that fails is asked for again; ``s`` skips it, ``q`` (or the end of
input) stops.  At the end, with every servo connected, each id is pinged at the
bus's rate.  Prompts and output are injectable, as in :mod:`armd.bus.calibrate`.
"""

from __future__ import annotations

import argparse
import asyncio
from collections.abc import Sequence
from dataclasses import dataclass

from armd.bus import feetech
from armd.bus.calibrate import Aborted, Ask, Print, terminal_ask
from armd.bus.client import BusClient
from armd.bus.feetech import BROADCAST_ID, MODELS, PROTOCOLS, Protocol
from armd.bus.scan import model_name
from armd.errors import BusError, ConfigError
from armd.robot import Bus, Robot, load_robot

#: Wait for a broadcast PING's answers at each rate [s] (a factory servo waits 0.5 ms).
FIND_TIMEOUT = 0.02
#: Allowance per reply while setting up (return delay up to 0.5 ms, USB latency) [s].
SETUP_LATENCY = 0.02
#: ``lock`` values: 0 lets EEPROM writes persist, 1 protects them.
UNLOCKED, LOCKED = 0, 1


class SetupFailed(BusError):
    """One servo could not be set up; the message says why and what to do."""


@dataclass(frozen=True)
class Found:
    """The one servo that answered.

    Attributes:
        baud: the rate it answered at [bit/s].
        servo_id: its id.
        model: its model number.
    """

    baud: int
    servo_id: int
    model: int


async def find_one(port: str, protocol: Protocol, bauds: Sequence[int]) -> Found:
    """The single servo on ``port``, at whichever of ``bauds`` it answers.

    Raises:
        SetupFailed: none answers, or more than one does.
        BusError: the port cannot be opened.
    """
    for baud in bauds:
        client = BusClient(port, baud, protocol, latency=FIND_TIMEOUT, retries=1)
        await client.open()
        try:
            # waits the whole deadline for a second answer (or the garbage of a collision)
            statuses = await client.transact(feetech.ping(BROADCAST_ID), 2, feetech.MIN_PACKET)
            if len(statuses) > 1 or client.corrupted:
                ids = " and ".join(str(i) for i in sorted({s.servo_id for s in statuses}))
                how = f"ids {ids}" if len(statuses) > 1 else "their replies collide"
                raise SetupFailed(f"more than one servo answers at {baud} baud ({how}): "
                                  f"connect only the one being set up")
            if statuses:
                servo_id = statuses[0].servo_id
                values, _ = await client.read(servo_id, "model_number", 2)
                return Found(baud, servo_id, values["model_number"])
        finally:
            client.close()
    rates = ", ".join(str(b) for b in bauds)
    raise SetupFailed(f"no servo answers on {port} at {rates} baud: is it powered (its LED "
                      f"blinks at power-on), is its cable in, and is it the only one connected?")


class ServoSetup:
    """Sets up the servos of one robot's bus on one port.

    Args:
        robot: the robot (its ``[bus]`` map, model and settings).
        port: the serial device.
        ask: prompt function.
        out: print function.
    """

    def __init__(self, robot: Robot, port: str, ask: Ask, out: Print) -> None:
        bus = robot.bus
        if bus is None or bus.protocol not in PROTOCOLS:
            raise ConfigError(f"robot {robot.name} has no sts or scs [bus] table: armd "
                              f"setup-servos sets up Feetech bus servos")
        self.robot, self.bus, self.port = robot, bus, port
        self.protocol = PROTOCOLS[bus.protocol]
        self.ask, self.out = ask, out
        others = [b for b in feetech.BAUD_RATES.values() if b != bus.baud]
        self.bauds = [bus.baud, *sorted(others, reverse=True)]

    async def run(self, joints: Sequence[str]) -> list[str]:
        """Set up the servos of ``joints`` one by one; the joints that were.

        Raises:
            Aborted: the user quit.
        """
        done = []
        for n, joint in enumerate(joints, 1):
            target = self.bus.ids[self.robot.joint_names.index(joint)]
            while True:
                answer = await self._prompt(
                    f"[{n}/{len(joints)}] {joint} -> id {target}: connect only its servo, "
                    f"powered, and press Enter (s: skip, q: quit) ")
                if answer == "s":
                    self.out(f"  {joint}: skipped")
                    break
                try:
                    await self.set_up(joint, target)
                except SetupFailed as exc:
                    self.out(f"  {joint}: {exc}; try again")
                    continue
                done.append(joint)
                break
        return done

    async def set_up(self, joint: str, target: int) -> None:
        """Find the one servo connected and make it ``joint``'s, verified.

        Raises:
            SetupFailed: it could not be found, is the wrong model, or did not take a value.
        """
        found = await find_one(self.port, self.protocol, self.bauds)
        self.out(f"  found: id {found.servo_id} at {found.baud} baud, "
                 f"{model_name(found.model)} (model {found.model})")
        self._check_model(found)
        client = BusClient(self.port, found.baud, self.protocol, latency=SETUP_LATENCY)
        await client.open()
        try:
            servo = found.servo_id
            await _write_checked(client, servo, "lock", UNLOCKED)
            settings = self.bus.settings_of(joint)
            for name, value in settings.items():
                await _write_checked(client, servo, name, value)
            if servo != target:
                await client.write(servo, "id", target)  # answered from the old id
                await _read_back(client, target, "id", target)
            if found.baud != self.bus.baud:
                await client.write(target, "baud_rate", feetech.BAUD_CODES[self.bus.baud])
                client.close()  # it listens at the new rate from now on
                client = BusClient(self.port, self.bus.baud, self.protocol,
                                   latency=SETUP_LATENCY)
                await client.open()
            await _read_back(client, target, "baud_rate", feetech.BAUD_CODES[self.bus.baud])
            await _write_checked(client, target, "lock", LOCKED)
        except BusError as exc:
            raise SetupFailed(f"the servo stopped answering while being set up ({exc})") \
                from exc
        finally:
            client.close()
        written = ", ".join(f"{k} {v}" for k, v in settings.items())
        self.out(f"  {joint}: id {target} at {self.bus.baud} baud"
                 f"{', ' + written if written else ''}, each read back: done "
                 f"(mark the servo {target})")

    async def check_all(self, joints: Sequence[str]) -> list[str]:
        """With every servo connected, the joints whose servo does not answer at its id."""
        await self._prompt(f"connect all {len(joints)} servos (daisy-chained), powered, and "
                           f"press Enter ")
        client = BusClient(self.port, self.bus.baud, self.protocol, latency=SETUP_LATENCY)
        await client.open()
        missing = []
        try:
            for joint in joints:
                servo = self.bus.ids[self.robot.joint_names.index(joint)]
                try:
                    await client.ping(servo)
                except BusError:
                    missing.append(joint)
        finally:
            client.close()
        return missing

    def _check_model(self, found: Found) -> None:
        expected = self.bus.model
        if expected is not None and MODELS.get(found.model) != expected:
            raise SetupFailed(f"this servo is {model_name(found.model)} (model {found.model}); "
                              f"{self.robot.name}'s bus needs {expected}: connect the right one")

    async def _prompt(self, text: str) -> str:
        try:
            answer = (await self.ask(text)).strip().lower()
        except EOFError:
            raise Aborted("input ended: servo set-up stopped") from None
        if answer == "q":
            raise Aborted("servo set-up stopped")
        return answer


async def _write_checked(client: BusClient, servo: int, name: str, value: int) -> None:
    await client.write(servo, name, value)
    await _read_back(client, servo, name, value)


async def _read_back(client: BusClient, servo: int, name: str, value: int) -> None:
    """Read ``name`` of ``servo``; it must hold ``value``.

    Raises:
        SetupFailed: it holds something else.
    """
    size = feetech.register_of(client.protocol, name).size
    values, _ = await client.read(servo, name, size)
    if values[name] != value:
        raise SetupFailed(f"servo {servo} did not take {name} = {value} (reads "
                          f"{values[name]}): its EEPROM may be locked or worn")


def parser() -> argparse.ArgumentParser:
    """The ``armd setup-servos`` command line."""
    p = argparse.ArgumentParser(
        prog="armd setup-servos",
        description="Set up a new arm's servos, one at a time: each gets its joint's id and "
                    "the bus's baud rate from the robot's [bus] map, and the [bus.settings] "
                    "values, each read back.")
    p.add_argument("--robot", required=True, help="robot name or robot.toml path (so101)")
    p.add_argument("--port", required=True, help="the serial device (see `armd scan`)")
    p.add_argument("--joint", action="append", default=None, metavar="NAME",
                   help="set up only this joint's servo (repeatable; default: every joint)")
    return p


def main(argv: Sequence[str] | None = None, ask: Ask = terminal_ask,
         out: Print = print) -> int:
    """``armd setup-servos``: 0 when every servo asked for is set up and answers, else 1.

    Raises:
        ConfigError: a bad robot or option (``armd`` exits 2 with its message).
    """
    ns = parser().parse_args(argv)
    robot = load_robot(ns.robot)
    joints = ns.joint or list(robot.joint_names)
    unknown = [j for j in joints if j not in robot.joint_names]
    if unknown:
        raise ConfigError(f"--joint {', '.join(unknown)}: {robot.name}'s joints are "
                          f"{', '.join(robot.joint_names)}")
    setup = ServoSetup(robot, ns.port, ask, out)
    bus: Bus = setup.bus
    out(f"armd setup-servos: {len(joints)} servo(s) of {robot.name} on {ns.port}, "
        f"{bus.protocol} at {bus.baud} baud. Each is set up alone: connect only the servo "
        f"named, then press Enter.")
    try:
        done = asyncio.run(_run(setup, joints))
    except (Aborted, BusError) as exc:
        out(f"armd setup-servos: {exc}")
        return 1
    except KeyboardInterrupt:
        out("armd setup-servos: interrupted")
        return 1
    return _report(done, joints, robot, ns.port, out)


async def _run(setup: ServoSetup, joints: Sequence[str]) -> tuple[list[str], list[str]]:
    done = await setup.run(joints)
    missing = await setup.check_all(done) if done else []
    return done, missing


def _report(result: tuple[list[str], list[str]], joints: Sequence[str], robot: Robot,
            port: str, out: Print) -> int:
    done, missing = result
    skipped = [j for j in joints if j not in done]
    if missing:
        out(f"set up but not answering with the others: {', '.join(missing)}: check the "
            f"daisy-chain cables, and that no servo on the chain still has its factory id "
            f"(1), then `armd scan --robot {robot.name}`")
    if skipped:
        out(f"not set up: {', '.join(skipped)}")
    if missing or skipped:
        return 1
    out(f"all {len(done)} servos answer at their ids. Next: armd calibrate --robot "
        f"{robot.name} --port {port}")
    return 0

