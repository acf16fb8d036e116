"""``qbfd diagnoser`` / ``python -m qbfd.diagnoser`` (flags and start-up) and ``qbfd replay``."""

from __future__ import annotations

import argparse
import json
import sys

from qbfd.common import metrics, transport
from qbfd.common.argtypes import non_negative_seconds, seconds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", default=None, help="diagnoser configuration (see docs)")
    parser.add_argument("--model", default="generic", help="default model: file, compiled JSON or built-in name")
    parser.add_argument("--plugin", default="qbfd", help="default plug-in (qbfd, qbfd_soft, fault_signature, mmae)")
    parser.add_argument("--warmup", type=float, default=None, metavar="S", help="seconds to learn a baseline (default 30)")
    parser.add_argument("--slice", type=float, default=None, metavar="S", help="time slice in seconds (default 1)")
    parser.add_argument(
        "--stale-after", type=float, default=None, metavar="S", help="no evidence for S seconds: STALE (default: 3 x the agent's longest recent interval, at least 15)"
    )
    metrics.add_arguments(parser, example_port=9464)
    transport.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from qbfd.diagnoser.config import load_config
    from qbfd.diagnoser.service import run_forever

    config = load_config(
        args.config,
        overrides={"warmup": args.warmup, "slice": args.slice, "stale_after": args.stale_after},
        default_model=args.model,
        default_plugin=args.plugin,
    )
    # bound before zenoh starts: a port in use is reported at once
    server = metrics.MetricsServer.start(args.metrics) if args.metrics else None
    try:
        session = transport.session_from_args(args)
        try:
            run_forever(session, config, metrics=server)
        finally:
            session.close()
    finally:
        if server is not None:
            server.close()
    return 0


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``qbfd replay``."""
    parser.add_argument("--model", required=True, help="model file, compiled JSON, or built-in name")
    parser.add_argument("--trace", required=True, help="trace file (JSON lines), '-' for stdin")
    parser.add_argument("--slice", type=seconds, default=None, metavar="S", help="group lines into slices of S seconds")
    parser.add_argument(
        "--warmup",
        type=non_negative_seconds,
        default=30.0,
        metavar="S",
        help="seconds of normal operation to learn a baseline from (default 30)",
    )
    parser.add_argument(
        "--plugin",
        default="qbfd",
        help="diagnosis method: qbfd (paper), qbfd_soft, fault_signature, mmae, or an installed plug-in",
    )
    parser.add_argument(
        "--summary", action="store_true",
        help="print only the summary, on stdout (default: one JSON line per slice on stdout, the summary on stderr)",
    )


def run_replay(args: argparse.Namespace) -> int:
    from qbfd.common.model import load_any
    from qbfd.diagnoser.replay import Summary, replay

    loaded = load_any(args.model)
    source = args.trace
    summary = Summary()
    handle = sys.stdin if source == "-" else open(source, encoding="utf-8")
    try:
        for result in replay(
            loaded,
            handle,
            source=source,
            slice_seconds=args.slice,
            warmup=args.warmup,
            plugin=args.plugin,
            notify=lambda m: print(f"replay: {m}", file=sys.stderr, flush=True),
            summary=summary,
        ):
            if not args.summary:
                sys.stdout.write(json.dumps(result) + "\n")
    finally:
        if handle is not sys.stdin:
            handle.close()
    if not summary.lines:
        print(f"replay: {source}: no trace lines, nothing replayed (docs/traces.md has the format)", file=sys.stderr)
        return 1  # no data, as `qbfd get` without replies
    sys.stdout.flush()
    out = sys.stdout if args.summary else sys.stderr
    print(f"replay: summary of {source}, model {loaded.source}, plug-in {args.plugin}", file=out)
    for row in summary.format().splitlines():
        print(f"  {row}", file=out)
    return 0
