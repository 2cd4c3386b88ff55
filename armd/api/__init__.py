"""The zenoh message-bus API: keys, msgpack codec, validation, the server side."""

from armd.api.codec import ENCODING, decode, decode_map, encode
from armd.api.keys import PROTOCOL, Keys
from armd.api.transport import DEFAULT_ENDPOINT, open_session, zenoh_config

__all__ = [
    "DEFAULT_ENDPOINT", "ENCODING", "PROTOCOL", "Keys", "decode", "decode_map", "encode",
    "open_session", "zenoh_config",
]
