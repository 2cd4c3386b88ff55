"""zenoh session configuration shared by the daemon, the client and the tools.

Default: peer mode on loopback, multicast and gossip scouting off, so nothing
leaves the machine and test sessions never find each other by accident.  A
``--zenoh-config`` file is the way to reach further (routers, TLS, access
control); explicit ``--listen``/``--connect`` override its endpoints.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import zenoh

from armd.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A peer-mode zenoh config.

    Args:
        listen: endpoints to listen on; None keeps the file's (or none).
        connect: endpoints to connect to; None keeps the file's (or none).
        config_file: a zenoh JSON5 config used as the base.

    Raises:
        ConfigError: the file cannot be read or an endpoint is malformed.
    """
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except Exception as exc:
            raise ConfigError(f"cannot load zenoh config {str(config_file)!r}: {exc}") from exc
    else:
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", "[]")
    for key, endpoints in (("listen", listen), ("connect", connect)):
        if endpoints is not None:
            for endpoint in endpoints:
                _check_endpoint(endpoint)
            config.insert_json5(f"{key}/endpoints", json.dumps(list(endpoints)))
    return config


def client_config(endpoints: Sequence[str], config_file: str | Path | None = None
                  ) -> zenoh.Config:
    """A client's zenoh config: it connects to ``endpoints`` and listens on nothing.

    Args:
        endpoints: the daemon's (or a router's) endpoints; with a config file,
            empty keeps the file's.
        config_file: a zenoh JSON5 config used as the base (TLS, credentials).
    """
    if config_file is not None:
        return zenoh_config(connect=list(endpoints) or None, config_file=config_file)
    return zenoh_config(listen=[], connect=list(endpoints))


def add_client_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect ENDPOINT`` (repeatable) and ``--zenoh-config FILE`` of a client tool."""
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint of the daemon or a router, repeatable (default: "
                        f"{DEFAULT_ENDPOINT}, or the config file's)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file")


def client_session(args: argparse.Namespace, what: str) -> zenoh.Session:
    """Open the session :func:`add_client_arguments`' flags describe.

    Raises:
        ConfigError: a bad endpoint or config file, or zenoh cannot open it.
    """
    return open_session(client_config(client_endpoints(args), args.zenoh_config), what)


def client_endpoints(args: argparse.Namespace) -> list[str]:
    """The endpoints :func:`add_client_arguments`' flags name (default: the local daemon's)."""
    if args.connect:
        return list(args.connect)
    return [] if args.zenoh_config is not None else [DEFAULT_ENDPOINT]


def open_session(config: zenoh.Config, what: str) -> zenoh.Session:
    """Open a zenoh session, turning zenoh's errors into a clear ConfigError."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            raise ConfigError(
                f"{what}: cannot listen, the address is already in use: is another armd "
                f"running on it? (zenoh: {text.split(' at ')[0]})"
            ) from exc
        raise ConfigError(f"{what}: cannot open the zenoh session: {text}") from exc


def is_loopback(endpoint: str) -> bool:
    """True when a ``proto/host:port`` endpoint stays on this machine."""
    address = endpoint.partition("/")[2]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_endpoint(endpoint: str) -> None:
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address:
        raise ConfigError(f"endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
