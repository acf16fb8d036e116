"""``qbfd diagnoser`` / ``python -m qbfd.diagnoser`` (flags and start-up), ``qbfd baseline`` and ``qbfd replay``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from qbfd.common import keys, metrics, transport
from qbfd.common.argtypes import non_negative_seconds, seconds
from qbfd.common.errors import InvalidNameError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", default=None, help="diagnoser configuration (see docs)")
    parser.add_argument("--model", default="generic", help="default model: file, compiled JSON or built-in name")
    parser.add_argument("--plugin", default="qbfd", help="default plug-in (qbfd, qbfd_soft, fault_signature, mmae)")
    parser.add_argument("--warmup", type=float, default=None, metavar="S", help="seconds to learn a baseline (default 30)")
    parser.add_argument("--slice", type=float, default=None, metavar="S", help="time slice in seconds (default 1)")
    parser.add_argument(
        "--stale-after", type=float, default=None, metavar="S", help="no evidence for S seconds: STALE (default: 3 x the agent's longest recent interval, at least 15)"
    )
    state = parser.add_mutually_exclusive_group()
    state.add_argument(
        "--state-dir", metavar="DIR", type=Path, default=None,
        help="keep baselines, models and beliefs in DIR/diagnoser.state across restarts "
        "(default: $STATE_DIRECTORY, $XDG_STATE_HOME/qbfd or ~/.local/state/qbfd)",
    )
    state.add_argument("--no-state", action="store_true", help="keep nothing: every start warms up anew")
    split = parser.add_argument_group(
        "splitting a fleet over several processes (docs/performance.md)",
        "Without these flags the diagnoser diagnoses every robot and publishes the fleet. A shard takes the "
        "observations, agent tokens and baseline resets of its own robots only, publishes their estimates and "
        "states, and keeps a state file of its own (in the same --state-dir); the fleet comes from --fleet or "
        "--fleet-only.",
    )
    split.add_argument(
        "--shard", metavar="I/N", default=None,
        help="diagnose shard I of N (0 <= I < N): the robots whose name's CRC-32 is I modulo N",
    )
    split.add_argument(
        "--robots", metavar="GLOB", default=None,
        help="diagnose the robots whose name matches GLOB (fnmatch: * ? [...]; without ? and [...] the "
        "subscriptions are narrowed to those robots' keys); with --shard, the robots that match both",
    )
    fleet = split.add_mutually_exclusive_group()
    fleet.add_argument(
        "--fleet", action="store_true",
        help="with --shard or --robots: also recombine and publish qbfd/fleet from the robot states every shard "
        "publishes (several such processes may run, as hot standbys: they publish the same fleet)",
    )
    fleet.add_argument(
        "--fleet-only", action="store_true",
        help="diagnose no robot: only recombine and publish qbfd/fleet from the robot states the shards publish",
    )
    metrics.add_arguments(parser, example_port=9464)
    transport.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from qbfd.diagnoser.shards import Role

    role = Role.from_flags(args.shard, args.robots, args.fleet, args.fleet_only)  # before zenoh and numpy load

    from qbfd.diagnoser.config import load_config
    from qbfd.diagnoser.service import run_forever
    from qbfd.diagnoser.state import FILE_NAME, default_state_dir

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
            state_name = None if args.no_state else role.state_file_name(FILE_NAME)
            state_path = None if state_name is None else (args.state_dir or default_state_dir()) / state_name
            run_forever(session, config, metrics=server, state_path=state_path, role=role)
        finally:
            session.close()
    finally:
        if server is not None:
            server.close()
    return 0


def _component_target(text: str) -> tuple[str, str]:
    """An argument type: ``ROBOT/COMPONENT``, two valid names (no wildcards)."""
    robot, sep, component = text.partition("/")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected ROBOT/COMPONENT, got {text!r}")
    try:
        return keys.validate_name(robot, "robot"), keys.validate_name(component, "component")
    except InvalidNameError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_baseline_arguments(parser: argparse.ArgumentParser) -> None:
    """The actions of ``qbfd baseline``."""
    sub = parser.add_subparsers(dest="baseline_command", metavar="ACTION")
    sub.required = True
    reset = sub.add_parser(
        "reset",
        help="learn a component's baseline again, e.g. one learned while it was failing",
        description="Ask the running diagnoser to learn the baseline of ROBOT/COMPONENT again "
        f"(a query on {keys.baseline_reset_key('ROBOT', 'COMPONENT')}). Its current model keeps "
        "diagnosing meanwhile; the new warm-up learns only while that model reads no failure.",
    )
    reset.add_argument("target", type=_component_target, metavar="ROBOT/COMPONENT")
    reset.add_argument("--timeout", type=seconds, default=5.0, metavar="S", help="wait this long for the diagnoser (default 5)")
    transport.add_arguments(reset)


def run_baseline(args: argparse.Namespace) -> int:
    robot, component = args.target
    key = keys.baseline_reset_key(robot, component)
    session = transport.session_from_args(args)
    try:
        replies = list(session.get(key, timeout=args.timeout))
        answers = [(r.ok is not None, (r.ok or r.err).payload.to_string()) for r in replies]
    finally:
        session.close()
    if not answers:
        print(f"qbfd baseline: no diagnoser answered {key} within {args.timeout:g} s", file=sys.stderr)
        return 1
    for ok, text in answers:
        if ok:
            print(text)
        else:
            print(f"qbfd baseline: {text}", file=sys.stderr)
    return 0 if all(ok for ok, _ in answers) else 1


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
