"""Zenoh sessions for every qbfd process: one way to configure them.

Every command takes ``--connect ENDPOINT`` (repeatable; default the local
router ``tcp/127.0.0.1:7447``) and ``--zenoh-config FILE.json5``; the file is
read first and the flags override it. Multicast scouting is off unless the
file turns it on: qbfd finds its router by endpoint, and on a shared network
scouting would make robots join whatever zenoh happens to be around.
A secret the configuration names or holds (password, private key) that
others can read stops it (:mod:`qbfd.common.secure`).
"""

from __future__ import annotations

import argparse
import errno
import json
import re
import socket
from pathlib import Path
from typing import Sequence

import zenoh

from qbfd.common.errors import ConfigError
from qbfd.common.secure import check_secrets

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Protocols whose address is HOST:PORT.
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
# zenoh's messages end their parts with the Rust source location ("at /root/.cargo/...rs:61.")
_RUST_LOCATION = re.compile(r"\s*\bat /\S+?\.rs:\d+\.?")
# ... and a bad configuration value comes wrapped in a debug dump: Json5Err(Message { msg: "..." ...
_DEBUG_MESSAGE = re.compile(r'msg: "((?:[^"\\]|\\.)*)"')
# "Can not create a new TCP listener bound to tcp/H:P: [H:P: Address already in use (os error 98) ...]"
_LISTEN_FAILURE = re.compile(r"bound to (\S+?): \[.*?: (.+?) \(os error (\d+)\)")
#: How a client or peer retries its router after losing it: zenoh's default
#: backs off to 4 s, so a session came back up to 4 s after its router; at
#: most 1 s here, so that delivery resumes within about a second.
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's own words for ``exc``, without its Rust source locations and debug wrapping."""
    text = str(exc)
    wrapped = _DEBUG_MESSAGE.search(text)
    if wrapped:
        text = wrapped.group(1)
    return _RUST_LOCATION.sub("", text).strip().rstrip("!").strip()


def _host_port(address: str) -> tuple[str, str] | None:
    """``("host", "port")`` of ``host:port`` or ``[v6]:port``; None without a port."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or (host.count(":") and not host.startswith("[")):
        return None  # no colon, or a bare IPv6 address
    return host.strip("[]"), port


def endpoint_problem(text: str, listen: bool = False) -> str | None:
    """What is wrong with the zenoh endpoint ``text``, and what would work; None if nothing is seen."""
    example = "tcp/127.0.0.1:7447"
    if not text.strip():
        return f"empty endpoint: give PROTOCOL/ADDRESS, e.g. {example}"
    protocol, sep, rest = text.partition("/")
    if not sep:
        suggestion = f"tcp/{text}" if _host_port(text) else example
        return f"endpoint {text!r} has no protocol: give PROTOCOL/ADDRESS, e.g. {suggestion}"
    if protocol not in _HOST_PORT_PROTOCOLS:
        return None  # zenoh knows more (unixsock-stream/PATH, serial/...): it judges those itself
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    parts = _host_port(address)
    if parts is None:
        return f"endpoint {text!r} has no port: give {protocol}/HOST:PORT, e.g. {protocol}/{address or '127.0.0.1'}:7447"
    host, port = parts
    lowest = 0 if listen else 1  # port 0 asks the kernel for a free one, which only a listener can do
    if not port.isdigit() or not lowest <= int(port) <= 65535:
        return f"endpoint {text!r}: port {port!r} is not a number from {lowest} to 65535, e.g. {protocol}/{host}:7447"
    return None


def _endpoint_type(listen: bool):
    def parse(text: str) -> str:
        problem = endpoint_problem(text, listen)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return text

    parse.__name__ = "endpoint"  # what argparse shows in its messages
    return parse


#: Argument types of ``--connect`` and ``--listen``: a malformed endpoint is a usage error naming it.
connect_endpoint = _endpoint_type(listen=False)
listen_endpoint = _endpoint_type(listen=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh flags every qbfd command shares."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        type=connect_endpoint,
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    group.add_argument("--zenoh-config", metavar="FILE.json5", default=None, help="zenoh configuration file")


def make_config(
    mode: str = "client",
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh configuration: the file (if any), then mode, endpoints, scouting and reconnection."""
    if config_file is not None:
        path = Path(config_file)
        if not path.exists():
            raise ConfigError(f"{path}: zenoh configuration file not found")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            raise ConfigError(f"{path}: invalid zenoh configuration: {zenoh_reason(exc)}") from None
        # unset fields read as null, so only an explicit true/false counts as the file's choice
        scouting_from_file = json.loads(config.get_json("scouting/multicast/enabled")) is not None
        retry_from_file = json.loads(config.get_json("connect/retry")) is not None
    else:
        config = zenoh.Config()
        scouting_from_file = retry_from_file = False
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
        if mode != "router" and not retry_from_file:
            config.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
    except Exception as exc:
        problems = [p for e in connect or () if (p := endpoint_problem(e))]
        problems += [p for e in listen or () if (p := endpoint_problem(e, listen=True))]
        raise ConfigError("; ".join(problems) or f"invalid zenoh endpoint: {zenoh_reason(exc)}") from None
    check_secrets(config, config_file, _endpoints(config, "connect") + _endpoints(config, "listen"))
    return config


def _endpoints(config: zenoh.Config, which: str) -> list[str]:
    """The ``connect`` or ``listen`` endpoints ``config`` really holds (flags and file together)."""
    try:
        value = json.loads(config.get_json(f"{which}/endpoints"))
    except Exception:  # zenoh's ZError: not set
        return []
    if isinstance(value, dict):  # per mode: {router: [...], peer: [...]}
        value = [e for v in value.values() for e in (v or [])]
    return [str(e) for e in value or []]


def _why_unreachable(endpoint: str) -> tuple[str, str]:
    """What a plain TCP connection to ``endpoint`` finds, and what to do about it ("" when not TCP)."""
    router_hint = (f"is a zenoh router running at {endpoint}? `qbfd router --listen {endpoint}` starts one "
                   f"on that host; or give --connect PROTOCOL/HOST:PORT of a running one")
    protocol, _, rest = endpoint.partition("/")
    parts = _host_port(re.split(r"[?#]", rest, maxsplit=1)[0]) if protocol in ("tcp", "tls", "ws") else None
    if parts is None:
        return "", router_hint
    host, port = parts
    try:
        with socket.create_connection((host, int(port)), timeout=1.0):
            pass
    except socket.gaierror as exc:
        return (f"the host name {host!r} is not known ({exc.strerror})",
                f"give --connect with a host name that resolves or an address, e.g. {protocol}/127.0.0.1:{port}")
    except ConnectionRefusedError:
        return "nothing listens there (connection refused)", router_hint
    except TimeoutError:
        return "no answer within 1 s (the host is down, or a firewall drops the connection)", router_hint
    except (OSError, ValueError) as exc:
        return str(getattr(exc, "strerror", None) or exc), router_hint
    return ("something listens there but did not answer as a zenoh router",
            "is it another program's port, or a router that wants TLS or credentials (give them with --zenoh-config)?")


def _open_failure(mode: str, config: zenoh.Config, exc: BaseException) -> str:
    """One line for a session that did not open: the endpoint, what went wrong, what would work."""
    reason = zenoh_reason(exc)
    listening = _LISTEN_FAILURE.search(reason)
    if listening:
        endpoint, what, code = listening.group(1), listening.group(2), int(listening.group(3))
        protocol, _, address = endpoint.partition("/")
        host, port = _host_port(address) or (address, "7447")
        if code == errno.EADDRINUSE:
            other = f"{protocol}/{host}:{int(port) + 1 if port.isdigit() and int(port) < 65535 else 7448}"
            return (f"cannot listen on {endpoint}: the port is in use (another router or program holds it); "
                    f"stop that one, or listen on a free port, e.g. {other}")
        if code == errno.EADDRNOTAVAIL:
            return (f"cannot listen on {endpoint}: {host} is not an address of this host; listen on one of its "
                    f"addresses, e.g. {protocol}/127.0.0.1:{port} (this host only) or {protocol}/0.0.0.0:{port} (all)")
        if code == errno.EACCES:
            return f"cannot listen on {endpoint}: {what} (ports below 1024 need privileges; e.g. {protocol}/{host}:7447)"
        return f"cannot listen on {endpoint}: {what}"
    connect = _endpoints(config, "connect")
    if mode == "client" and reason.startswith("Unable to connect"):
        found = [(e, *_why_unreachable(e)) for e in connect or [DEFAULT_ENDPOINT]]
        default = " (the default)" if connect == [DEFAULT_ENDPOINT] else ""
        where = "; ".join(f"{e}{default}: {why}" if why else e for e, why, _ in found)
        return f"no router at {where}; {found[0][2]}"
    listen = _endpoints(config, "listen")
    described = [f"{what} {', '.join(es)}" for what, es in (("connect", connect), ("listen", listen)) if es]
    return f"cannot open a zenoh {mode} session ({'; '.join(described) or 'no endpoints'}): {reason}"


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
        raise ConfigError(_open_failure(mode, config, exc)) from None


def session_from_args(args: argparse.Namespace, mode: str = "client") -> zenoh.Session:
    return open_session(mode, connect=args.connect, config_file=args.zenoh_config)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A port the kernel says is free right now (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
