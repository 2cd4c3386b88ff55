"""msgpack on the wire: maps with string keys, SI units, lists of floats.

Decoding is where untrusted bytes enter the daemon, so it is bounded and every
failure becomes a :class:`RequestError` naming what was wrong.
"""

from __future__ import annotations

import reprlib
from typing import Any

import msgpack

from armd.errors import RequestError

#: MIME type of every armd payload.
ENCODING = "application/msgpack"
#: Largest request accepted [bytes]: an fk/ik batch (answered in the worker).
MAX_REQUEST_BYTES = 1 << 20
#: Largest goal or control request [bytes] (a goal is a few hundred).
MAX_COMMAND_BYTES = 1 << 16
#: Largest stream message [bytes] (a joint target is about 150); a larger one is
#: dropped unread, before any decoding.
MAX_STREAM_BYTES = 1 << 14
#: Most entries one list or map of a goal, stream or control request may have: the
#: decoder refuses more before building them, so a command costs little to decode.
MAX_COMMAND_ITEMS = 1024
#: Deepest nesting of maps and lists a request may have (armd's are 3 deep).
MAX_DEPTH = 16

_short = reprlib.Repr()  # (keyword arguments only from Python 3.12)
_short.maxlevel, _short.maxstring, _short.maxother = 2, 40, 160
_short.maxlist = _short.maxtuple = 6
_short.maxdict = 4


_packer = msgpack.Packer(use_bin_type=True)


def encode(message: Any) -> bytes:
    """Pack a message (maps, lists, str, numbers, None) into msgpack bytes.

    Not thread-safe (one shared packer, reused to spare an allocation per tick):
    call it from the event loop's thread, or use ``msgpack.packb`` elsewhere.
    """
    return _packer.pack(message)  # type: ignore[no-any-return]


def decode(payload: bytes, limit: int | None = MAX_REQUEST_BYTES,
           items: int | None = None) -> Any:
    """Unpack a request (bounded by ``limit`` bytes) or a reply (``limit=None``).

    Args:
        payload: the bytes.
        limit: largest payload [bytes], or None for a reply.
        items: most entries a list or map may have (and characters a string), or None.

    Raises:
        RequestError: ``malformed`` when the bytes are not (exactly one) msgpack object,
            or the payload is larger than ``limit``.
    """
    if limit is not None and len(payload) > limit:
        raise RequestError("malformed", f"payload is {len(payload)} bytes; the limit is {limit}")
    if not payload:
        raise RequestError("malformed", "payload is empty; expected a msgpack map")
    try:
        if items is None:
            message = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        else:
            message = msgpack.unpackb(payload, raw=False, strict_map_key=False,
                                      max_array_len=items, max_map_len=items,
                                      max_str_len=4 * items, max_bin_len=4 * items)
    except msgpack.StackError as exc:
        raise RequestError("malformed", "payload is nested too deeply") from exc
    except (msgpack.ExtraData, msgpack.FormatError, ValueError) as exc:
        raise RequestError("malformed", f"payload is not valid msgpack ({exc})") from exc
    except TypeError as exc:  # e.g. a map keyed by a list: valid msgpack, no Python dict
        raise RequestError("malformed", f"payload cannot be decoded ({exc})") from exc
    if limit is not None and _depth(message) > MAX_DEPTH:
        raise RequestError("malformed", f"payload is nested more than {MAX_DEPTH} deep")
    return message


def _depth(message: Any) -> int:
    """How deep maps and lists nest in ``message`` (iteratively: no recursion limit)."""
    deepest, stack = 0, [(message, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict):
            children: Any = value.values()
        elif isinstance(value, list | tuple):
            children = value
        else:
            continue
        deepest = max(deepest, depth)
        if deepest > MAX_DEPTH:
            return deepest
        stack.extend((child, depth + 1) for child in children)
    return deepest


def show(value: Any) -> str:
    """A short, safe repr of a request's value for an error message (never the whole value)."""
    try:
        return _short.repr(value)
    except Exception:  # a value whose repr fails must not turn an error into a crash
        return f"<{type(value).__name__}>"


def decode_map(payload: bytes, what: str, limit: int = MAX_REQUEST_BYTES,
               items: int | None = None) -> dict[str, Any]:
    """Unpack a request of at most ``limit`` bytes that must be a map with string keys.

    ``items`` bounds the entries of each list or map (see :func:`decode`).

    Raises:
        RequestError: ``malformed`` or ``invalid`` (not a map, non-string keys).
    """
    message = decode(payload, limit, items)
    if not isinstance(message, dict):
        raise RequestError(
            "invalid", f"{what} must be a msgpack map, got {type(message).__name__}"
        )
    bad_keys = [k for k in message if not isinstance(k, str)]
    if bad_keys:
        raise RequestError("invalid", f"{what} keys must be strings, got {show(bad_keys[0])}")
    return message
