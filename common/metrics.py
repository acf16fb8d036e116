"""The Prometheus endpoint of a qbfd service: ``--metrics HOST:PORT``.

The agent and the diagnoser each serve the Prometheus text format with
``prometheus_client`` on a thread of its own, so a scrape never waits for
their loops and their loops never wait for a scrape. What they expose is
read at scrape time by a collector of their own (``agent/metrics.py``,
``diagnoser/metrics.py``) from the state they already keep: nothing is
updated per observation, and a component that is no longer tracked has no
series any more. Each server has its own registry, never the library's
global one. ``prometheus_client`` is imported only when a server starts, so
commands that take the flag pay nothing for it unless it is given.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import socket
import threading
from typing import NamedTuple

from qbfd.common.errors import ConfigError

__all__ = ["FLAG", "MetricsServer", "add_arguments", "listen_address", "read_metric"]

FLAG = "--metrics"


class ListenAddress(NamedTuple):
    host: str
    port: int

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def listen_address(text: str) -> ListenAddress:
    """An argument type: ``HOST:PORT`` (``[::1]:PORT`` for IPv6), refused with a message naming the value.

    The host is required, so that the endpoint binds exactly where it is
    told: ``127.0.0.1:9464`` for this machine only, ``0.0.0.0:9464`` for every
    interface.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(
            f"expected HOST:PORT (e.g. 127.0.0.1:9464, 0.0.0.0:9464 or [::1]:9464), got {text!r}"
        )
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{host!r} in {text!r} is not an IPv6 address") from None
    elif ":" in host:
        raise argparse.ArgumentTypeError(f"an IPv6 address goes in brackets, e.g. [::1]:9464; got {text!r}")
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise argparse.ArgumentTypeError(f"port must be a number from 1 to 65535, got {port_text!r} in {text!r}")
    return ListenAddress(host, int(port_text))


listen_address.__name__ = "HOST:PORT"  # what argparse shows in its messages


def add_arguments(parser: argparse.ArgumentParser, example_port: int) -> None:
    """The ``--metrics`` flag (off unless given)."""
    parser.add_argument(
        FLAG,
        metavar="HOST:PORT",
        type=listen_address,
        default=None,
        help=f"serve Prometheus metrics on http://HOST:PORT/metrics (e.g. 127.0.0.1:{example_port}); off by default",
    )


class MetricsServer:
    """An HTTP server of the Prometheus text format on its own daemon thread.

    :meth:`start` binds at once, so a bad address or a port in use stops
    start-up with a :class:`ConfigError` naming the flag and the value.
    Collectors are added to :attr:`registry`, before or after the start.
    """

    def __init__(self, address: ListenAddress) -> None:
        from prometheus_client import CollectorRegistry, ProcessCollector

        self.address = address
        self.registry = CollectorRegistry()
        # the service's own CPU, memory and descriptors (process_*)
        ProcessCollector(registry=self.registry)
        self._server = None
        self._thread: threading.Thread | None = None

    @classmethod
    def start(cls, address: ListenAddress) -> "MetricsServer":
        from prometheus_client.exposition import start_http_server

        server = cls(address)
        where = f"{FLAG} {address}"
        try:
            server._server, server._thread = start_http_server(address.port, addr=address.host, registry=server.registry)
        except socket.gaierror as exc:
            raise ConfigError(f"{where}: cannot resolve host {address.host!r}: {exc.strerror}") from None
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                reason = f"port {address.port} is already in use on {address.host} (another exporter running?)"
            elif exc.errno == errno.EADDRNOTAVAIL:
                reason = f"{address.host} is not an address of this machine"
            elif exc.errno == errno.EACCES:
                reason = f"not allowed to bind port {address.port} (ports below 1024 need privileges)"
            else:
                reason = exc.strerror or str(exc)
            raise ConfigError(f"{where}: cannot serve metrics: {reason}") from None
        return server

    @property
    def url(self) -> str:
        return f"http://{self.address}/metrics"

    def close(self) -> None:
        """Stop serving and release the port."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


def read_metric(address: str, name: str, timeout: float = 5.0, **labels: str) -> float:
    """One sample of the endpoint at ``HOST:PORT``: ``name`` with ``labels`` (0 when it is not served).

    For tests and benchmarks reading a running service; raises OSError when nothing answers at ``address``.
    Asks for that name only: the page of every component's series is costly with thousands of them.
    """
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    with urllib.request.urlopen(f"http://{address}/metrics?name[]={name}", timeout=timeout) as reply:
        text = reply.read().decode()
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                return sample.value
    return 0.0
