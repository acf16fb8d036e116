"""Zenoh sessions for every qbfd process: one way to configure them.

Every command takes ``--connect ENDPOINT`` (repeatable; default the local
router ``tcp/127.0.0.1:7447``) and ``--zenoh-config FILE.json5``; the file is
read first and the flags override it. Multicast scouting is off unless the
file turns it on: qbfd finds its router by endpoint, and on a shared network
scouting would make robots join whatever zenoh happens to be around.
"""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path
from typing import Sequence

import zenoh

from qbfd.common.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh flags every qbfd command shares."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    group.add_argument("--zenoh-config", metavar="FILE.json5", default=None, help="zenoh configuration file")


def make_config(
    mode: str = "client",
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh configuration: the file (if any), then mode, endpoints and scouting."""
    if config_file is not None:
        path = Path(config_file)
        if not path.exists():
            raise ConfigError(f"{path}: zenoh configuration file not found")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            raise ConfigError(f"{path}: invalid zenoh configuration: {exc}") from None
        # unset fields read as null, so only an explicit true/false counts as the file's choice
        scouting_from_file = json.loads(config.get_json("scouting/multicast/enabled")) is not None
    else:
        config = zenoh.Config()
        scouting_from_file = False
    try:
        config.insert_json5("mode", json.dumps(mode))
        if connect is None and mode == "client" and config_file is None:
            connect = [DEFAULT_ENDPOINT]
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if not scouting_from_file:
            config.insert_json5("scouting/multicast/enabled", "false")
    except Exception as exc:
        raise ConfigError(f"invalid zenoh endpoint in {list(connect or []) + list(listen or [])}: {exc}") from None
    return config


def open_session(
    mode: str = "client",
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session; a refused or unreachable endpoint is a :class:`ConfigError` naming it."""
    config = make_config(mode, connect, listen, config_file)
    try:
        return zenoh.open(config)
    except Exception as exc:
        raise ConfigError(
            f"cannot open a zenoh {mode} session (connect {list(connect or [DEFAULT_ENDPOINT])}): {exc}"
        ) from None


def session_from_args(args: argparse.Namespace, mode: str = "client") -> zenoh.Session:
    return open_session(mode, connect=args.connect, config_file=args.zenoh_config)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A port the kernel says is free right now (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
