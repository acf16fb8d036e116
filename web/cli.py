"""``qbfd web --listen 127.0.0.1:8080``: serve the live page of the fleet.

A separate process, just another zenoh client: it subscribes to what the
diagnoser publishes and asks it for ``?history``, so the diagnoser's hot path
serves no HTTP and the page can run on any host that reaches the router.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import signal
import socket
import time

from qbfd.common import transport
from qbfd.common.argtypes import seconds
from qbfd.common.errors import ConfigError
from qbfd.common.metrics import ListenAddress, listen_address
from qbfd.web.board import Board
from qbfd.web.server import WebServer

DEFAULT_LISTEN = "127.0.0.1:8080"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen", type=listen_address, default=listen_address(DEFAULT_LISTEN), metavar="HOST:PORT",
        help=f"address of the page (default {DEFAULT_LISTEN}). "
        "The page has no authentication: beyond loopback, serve it through a proxy that adds it",
    )
    parser.add_argument("--window", type=seconds, default=300.0, metavar="S",
                        help="seconds of p_failure drawn per component (default 300)")
    parser.add_argument("--silent-after", type=seconds, default=5.0, metavar="S",
                        help="'no update for N s' after S s without a fleet state from the diagnoser, or three of "
                        "its longest recent gaps if longer (default 5); 'diagnoser gone' when its liveliness token "
                        "leaves")
    parser.add_argument("--history", type=int, default=300, metavar="N",
                        help="past estimates per component asked from the diagnoser at start (default 300)")
    transport.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.history < 1:
        raise ConfigError(f"--history {args.history}: must be at least 1")
    asyncio.run(_serve(args))
    return 0


async def _serve(args: argparse.Namespace) -> None:
    address: ListenAddress = args.listen
    board = Board(window=args.window, silent_after=args.silent_after, started=time.monotonic())
    server = WebServer(board, history=args.history)
    # bind before zenoh: a taken port is the commonest mistake and costs no connection attempt
    try:
        await server.listen(address.host, address.port)
    except socket.gaierror as exc:
        raise ConfigError(f"--listen {address}: cannot resolve host {address.host!r}: {exc.strerror}") from None
    except OSError as exc:
        hint = " (another server there? choose another port)" if exc.errno == errno.EADDRINUSE else ""
        raise ConfigError(f"--listen {address}: cannot serve the page: {exc.strerror or exc}{hint}") from None
    server.session = transport.session_from_args(args)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        print(f"qbfd web: serving http://{address}/", flush=True)
        await server.run(stop)
    finally:
        server.session.close()
