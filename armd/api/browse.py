"""``armd echo``, ``armd list`` and ``armd info``: armd's keys for people and other programs.

armd's payloads are msgpack, which zenoh's own example programs cannot show
(they assume UTF-8 text).  ``armd echo KEY`` prints what arrives on a key
expression as JSON lines, like ``ros2 topic echo``; ``armd list`` and
``armd info`` find the arms on the network through their ``armd/<arm>/alive``
liveliness tokens and ask each its ``info``.

JSON has no bytes, no NaN and no infinities: bytes are shown as
``{"bytes": HEX}``, non-finite floats as the strings ``"NaN"``, ``"Infinity"``
and ``"-Infinity"``, map keys that are not strings as their text, so every line
is strict JSON (``jq`` reads it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import msgpack
import zenoh

from armd.api.transport import add_client_arguments, client_endpoints, client_session
from armd.trust import ask

#: How long ``list`` and ``info`` wait for the arms to answer, by default [s].
DEFAULT_TIMEOUT = 2.0
#: The liveliness tokens of every arm's daemon.
ALIVE = "armd/*/alive"

Out = Callable[[str], None]


def _print(line: str) -> None:
    print(line, flush=True)


# -- payloads as JSON ------------------------------------------------------------------


def to_json(value: Any) -> Any:
    """``value`` (decoded msgpack) as strict JSON values (see the module's docstring)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, bytes | bytearray | memoryview):
        return {"bytes": bytes(value).hex()}
    if isinstance(value, dict):
        return {k if isinstance(k, str) else json.dumps(to_json(k)): to_json(v)
                for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, msgpack.ExtType):
        return {"ext": value.code, "bytes": value.data.hex()}
    return value


def decode_payload(payload: bytes, encoding: str) -> Any:
    """A sample's payload as a Python value: msgpack, else UTF-8 text, else bytes.

    Args:
        payload: the bytes.
        encoding: the sample's zenoh encoding (``application/msgpack``, ``text/plain``...).
    """
    if not encoding.startswith(("text/", "zenoh/string", "application/json")):
        try:
            return msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError,
                TypeError):
            pass
    try:
        return payload.decode()
    except UnicodeDecodeError:
        return payload


def sample_line(key: str, payload: bytes, encoding: str, deleted: bool = False) -> str:
    """One JSON line: ``{"key", "value"}``, or ``{"key", "deleted": true}``."""
    if deleted:
        return json.dumps({"key": key, "deleted": True})
    value = to_json(decode_payload(payload, encoding))
    return json.dumps({"key": key, "value": value}, allow_nan=False)


# -- armd echo ---------------------------------------------------------------------------


def echo_parser() -> argparse.ArgumentParser:
    """``armd echo``'s command line."""
    p = argparse.ArgumentParser(
        prog="armd echo", description="Print the samples on a zenoh key expression (armd/**, "
        "armd/desk6/state...) as JSON lines {\"key\", \"value\"}, msgpack decoded; Ctrl-C "
        "stops.")
    p.add_argument("key", metavar="KEY", help="key expression to subscribe to (wildcards work)")
    p.add_argument("--count", type=_positive_int, metavar="N",
                   help="exit after N samples (default: run until interrupted)")
    p.add_argument("--get", action="store_true",
                   help="query KEY once instead (info, state, time...) and print the replies")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"with --get: wait for replies [s] (default {DEFAULT_TIMEOUT:g})")
    add_client_arguments(p)
    return p


def echo_main(argv: Sequence[str] | None = None, out: Out = _print) -> int:
    """``armd echo``: 0 after ``--count`` samples or Ctrl-C; 1 when ``--get`` got no reply."""
    ns = echo_parser().parse_args(argv)
    session = client_session(ns, "armd echo")
    try:
        if ns.get:
            return _echo_get(session, ns.key, ns.timeout, ns.count, out)
        return _echo_subscribe(session, ns.key, ns.count, out)
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _echo_subscribe(session: zenoh.Session, key: str, count: int | None, out: Out) -> int:
    subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))
    printed = 0
    while count is None or printed < count:
        sample = subscriber.try_recv()
        if sample is None:  # polled: Ctrl-C is seen at once
            time.sleep(0.005)
            continue
        out(sample_line(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                        sample.kind == zenoh.SampleKind.DELETE))
        printed += 1
    return 0


def _echo_get(session: zenoh.Session, key: str, timeout: float, count: int | None,
              out: Out) -> int:
    printed = 0
    deadline = time.monotonic() + timeout
    while not printed and (left := deadline - time.monotonic()) > 0:
        for reply in session.get(key, timeout=left):
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is None or (count is not None and printed >= count):
                continue
            if reply.ok is None and "Timeout" in sample.payload.to_bytes().decode(errors="ignore"):
                continue  # zenoh's own timeout, not a reply
            line = sample_line(str(getattr(sample, "key_expr", key)), sample.payload.to_bytes(),
                               str(sample.encoding))
            out(line if reply.ok is not None else line.replace('"value"', '"error"', 1))
            printed += 1
        if not printed:
            time.sleep(0.1)  # the session may still be connecting
    return 0 if printed else 1


# -- armd list / armd info ---------------------------------------------------------------


def find_arms(session: zenoh.Session, timeout: float) -> list[str]:
    """Names of the arms whose daemons' liveliness tokens are present, sorted.

    Asks again until one shows or ``timeout`` [s] passes: a new session may
    still be connecting.
    """
    deadline = time.monotonic() + timeout
    names: set[str] = set()
    while not names and (left := deadline - time.monotonic()) > 0:
        replies = session.liveliness().get(ALIVE, timeout=left)
        keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        names = {k.split("/")[1] for k in keys if k.count("/") == 2}
        if not names:
            time.sleep(0.1)
    return sorted(names)


def arm_info(session: zenoh.Session, arm: str, timeout: float) -> dict[str, Any] | None:
    """The first ``info`` reply of ``arm``'s daemon, or None when none answers in time."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        answer = ask(session, f"armd/{arm}/info", None, left,
                     zenoh.SourceInfo(session.id, 0), None)
        reply = answer.reply
        if reply is not None and reply.ok is not None:
            try:
                info = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            except (ValueError, msgpack.ExtraData, msgpack.FormatError):
                return None
            return info if isinstance(info, dict) else None
        time.sleep(0.1)
    return None


def list_line(arm: str, info: dict[str, Any] | None) -> str:
    """``NAME ROBOT BACKEND ENDPOINTS`` for ``armd list`` (``?`` and ``-`` when unknown)."""
    if info is None:
        return f"{arm:<16} {'?':<12} {'?':<7} -  (its alive token shows, no info answers)"
    endpoints = ",".join(info.get("endpoints") or []) or "-"
    return f"{arm:<16} {info.get('robot', '?'):<12} {info.get('backend', '?'):<7} {endpoints}"


def _lookup_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"wait for the arms to answer [s] (default {DEFAULT_TIMEOUT:g})")
    add_client_arguments(p)
    return p


def list_main(argv: Sequence[str] | None = None, out: Out = _print) -> int:
    """``armd list``: one line per arm found; 1 when none is."""
    ns = _lookup_parser("armd list", "The arms on the zenoh network, one line each: name, "
                        "robot, backend, the daemon's listening endpoints.").parse_args(argv)
    session = client_session(ns, "armd list")
    try:
        arms = find_arms(session, ns.timeout)
        for arm in arms:
            out(list_line(arm, arm_info(session, arm, ns.timeout)))
    finally:
        session.close()
    if not arms:
        _nothing_found(ns, "no armd found")
    return 0 if arms else 1


def info_main(argv: Sequence[str] | None = None, out: Out = _print) -> int:
    """``armd info [ARM]``: the arm's info as JSON (every arm's, by name, without ARM)."""
    p = _lookup_parser("armd info", "An arm's info (robot, backend, rate, joints and limits, "
                       "frames...) as JSON; without ARM, every arm found, by name.")
    p.add_argument("arm", metavar="ARM", nargs="?", help="the arm's name (default: every arm)")
    ns = p.parse_args(argv)
    session = client_session(ns, "armd info")
    try:
        arms = [ns.arm] if ns.arm else find_arms(session, ns.timeout)
        infos = {arm: info for arm in arms
                 if (info := arm_info(session, arm, ns.timeout)) is not None}
    finally:
        session.close()
    if not infos:
        _nothing_found(ns, f"no armd for arm {ns.arm!r} answers" if ns.arm else "no armd found")
        return 1
    document = infos[ns.arm] if ns.arm else infos
    out(json.dumps(to_json(document), indent=2, allow_nan=False))
    return 0


def _nothing_found(ns: argparse.Namespace, what: str) -> None:
    where = ", ".join(client_endpoints(ns)) or "the zenoh config file's endpoints"
    print(f"armd: {what} on {where} within {ns.timeout:g} s; is the daemon running, and "
          "is --connect its endpoint?", file=sys.stderr)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value
