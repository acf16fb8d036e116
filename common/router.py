"""``qbfd router``: a Zenoh router opened in-process, so one machine needs nothing installed.

Across hosts, run ``zenohd`` with ``deploy/zenoh/router.json5`` instead: it
is the same configuration.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from qbfd.common.transport import DEFAULT_ENDPOINT, connect_endpoint, listen_endpoint, open_session

log = logging.getLogger("qbfd.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        type=listen_endpoint,
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--config", "--zenoh-config", dest="config", metavar="FILE.json5", default=None,
        help="zenoh router configuration file (e.g. deploy/zenoh/router.json5)",
    )
    parser.add_argument(
        "--connect", metavar="ENDPOINT", action="append", default=None, type=connect_endpoint,
        help="other routers to peer with",
    )


def run(args: argparse.Namespace) -> int:
    listen = args.listen or ([] if args.config else [DEFAULT_ENDPOINT])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session("router", connect=args.connect or [], listen=listen, config_file=args.config)
    try:
        print(f"qbfd router {session.zid()} listening on {', '.join(listen) or 'the configured endpoints'}", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0
