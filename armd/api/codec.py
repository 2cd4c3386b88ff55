"""msgpack on the wire: maps with string keys, SI units, lists of floats.

Decoding is where untrusted bytes enter the daemon, so it is bounded and every
failure becomes a :class:`RequestError` naming what was wrong.
"""

from __future__ import annotations

from typing import Any

import msgpack

from armd.errors import RequestError

#: MIME type of every armd payload.
ENCODING = "application/msgpack"
#: Largest request accepted [bytes]; a goal is a few hundred.
MAX_REQUEST_BYTES = 1 << 20


_packer = msgpack.Packer(use_bin_type=True)


def encode(message: Any) -> bytes:
    """Pack a message (maps, lists, str, numbers, None) into msgpack bytes.

    Not thread-safe (one shared packer, reused to spare an allocation per tick):
    call it from the event loop's thread, or use ``msgpack.packb`` elsewhere.
    """
    return _packer.pack(message)  # type: ignore[no-any-return]


def decode(payload: bytes, limit: int | None = MAX_REQUEST_BYTES) -> Any:
    """Unpack a request (bounded by ``limit`` bytes) or a reply (``limit=None``).

    Raises:
        RequestError: ``malformed`` when the bytes are not (exactly one) msgpack object,
            or the payload is larger than ``limit``.
    """
    if limit is not None and len(payload) > limit:
        raise RequestError("malformed", f"payload is {len(payload)} bytes; the limit is {limit}")
    if not payload:
        raise RequestError("malformed", "payload is empty; expected a msgpack map")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except msgpack.StackError as exc:
        raise RequestError("malformed", "payload is nested too deeply") from exc
    except (msgpack.ExtraData, msgpack.FormatError, ValueError) as exc:
        raise RequestError("malformed", f"payload is not valid msgpack ({exc})") from exc
    except TypeError as exc:  # e.g. a map keyed by a list: valid msgpack, no Python dict
        raise RequestError("malformed", f"payload cannot be decoded ({exc})") from exc


def decode_map(payload: bytes, what: str) -> dict[str, Any]:
    """Unpack a request that must be a map with string keys.

    Raises:
        RequestError: ``malformed`` or ``invalid`` (not a map, non-string keys).
    """
    message = decode(payload)
    if not isinstance(message, dict):
        raise RequestError(
            "invalid", f"{what} must be a msgpack map, got {type(message).__name__}"
        )
    bad_keys = [k for k in message if not isinstance(k, str)]
    if bad_keys:
        raise RequestError("invalid", f"{what} keys must be strings, got {bad_keys[0]!r}")
    return message
