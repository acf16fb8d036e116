"""``qbfd diagnoser`` / ``python -m diagnoser``: flags and start-up."""

from __future__ import annotations

import argparse
import logging

from common import transport


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", default=None, help="diagnoser configuration (see docs)")
    parser.add_argument("--model", default="generic", help="default model: file, compiled JSON or built-in name")
    parser.add_argument("--plugin", default="qbfd", help="default plug-in (qbfd, qbfd_soft, fault_signature, mmae)")
    parser.add_argument("--warmup", type=float, default=None, metavar="S", help="seconds to learn a baseline (default 30)")
    parser.add_argument("--slice", type=float, default=None, metavar="S", help="time slice in seconds (default 1)")
    parser.add_argument(
        "--stale-after", type=float, default=None, metavar="S", help="no evidence for S seconds: STALE (default: 3 x the agent's longest recent interval, at least 15)"
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    transport.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from diagnoser.config import load_config
    from diagnoser.service import run_forever

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = load_config(
        args.config,
        overrides={"warmup": args.warmup, "slice": args.slice, "stale_after": args.stale_after},
        default_model=args.model,
        default_plugin=args.plugin,
    )
    session = transport.session_from_args(args)
    try:
        run_forever(session, config)
    finally:
        session.close()
    return 0
