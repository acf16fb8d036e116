"""``qbfd sim`` (simulated robots with real failures, the live demo) and ``qbfd eval``."""

from __future__ import annotations

import argparse

from qbfd.common import transport
from qbfd.common.argtypes import existing_file, positive, positive_int, seconds
from qbfd.common.metrics import listen_address

COMMANDS = ("deadlock", "endless_loop", "crash", "recover")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="ACTION")
    sub.required = True
    robot = sub.add_parser("robot", help="run a simulated robot of real component processes")
    robot.add_argument("--robot", required=True, help="robot name")
    robot.add_argument("--run-dir", default="out/sim", help="where component console logs go (default out/sim)")
    robot.add_argument("--schedule", type=seconds, default=None, metavar="S", help="alternate ok and failures, S s each")
    robot.add_argument("--schedule-offset", type=int, default=0, help="start the schedule at this failure")
    robot.add_argument("--schedule-start", type=float, default=0.0, metavar="S", help="all ok for the first S s")
    robot.add_argument("--duration", type=seconds, default=None, metavar="S", help="stop after S s (default: until Ctrl-C)")
    transport.add_arguments(robot)
    robot.set_defaults(sim_func="qbfd.sim.robot:run_robot")

    inject = sub.add_parser("inject", help="inject a failure into a simulated component, or recover it")
    inject.add_argument("robot")
    inject.add_argument("component")
    inject.add_argument("command", choices=COMMANDS)
    transport.add_arguments(inject)
    inject.set_defaults(sim_func="qbfd.sim.robot:run_inject")

    demo = sub.add_parser("demo", help="router, two simulated robots, agents, diagnoser, failures and the live view")
    demo.add_argument("--duration", type=seconds, default=240.0, metavar="S", help="seconds to run (default 240)")
    demo.add_argument("--state-seconds", type=seconds, default=30.0, metavar="S", help="length of each state (default 30)")
    demo.add_argument("--warmup", type=seconds, default=20.0, metavar="S", help="diagnoser warm-up (default 20)")
    demo.add_argument("--robots", type=int, default=2, help="number of simulated robots (default 2)")
    demo.add_argument("--run-dir", default="out/demo", help="logs and results (default out/demo)")
    demo.add_argument("--no-view", action="store_true", help="do not draw the live view")
    demo.add_argument("--port", type=int, default=None, help="router port (default: a free one)")
    demo.add_argument("--web", type=listen_address, default=None, metavar="HOST:PORT",
                      help="also serve the live web page there (qbfd web), e.g. 127.0.0.1:8080")
    demo.set_defaults(sim_func="qbfd.sim.demo:run_demo")


def run(args: argparse.Namespace) -> int:
    import importlib

    module, _, name = args.sim_func.partition(":")
    return int(getattr(importlib.import_module(module), name)(args))


_minutes = positive("minutes")


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``qbfd eval``."""
    parser.add_argument("--out", default="out/eval", help="folder for results.json and the figures (default out/eval)")
    parser.add_argument("--quick", action="store_true", help="a coarse sub-grid that runs in well under a minute")
    parser.add_argument("--plugin", action="append", help="evaluate only these methods (repeatable)")
    parser.add_argument("--workers", type=positive_int("worker processes"), default=None,
                        help="worker processes (default: 2)")
    parser.add_argument("--fixture", type=existing_file, default=None,
                        help="measured process levels, JSON (default: sim/fixtures/process_states.json)")
    workloads = parser.add_argument_group("workload suite of real programs (--workloads)")
    workloads.add_argument("--workloads", action="store_true",
                           help="run real third-party programs through healthy phases and real failures, then evaluate")
    workloads.add_argument("--programs", default=None, metavar="A,B",
                           help="programs of the suite (default all: redis,postgresql,mosquitto,uvicorn)")
    workloads.add_argument("--healthy-minutes", type=_minutes, default=None, metavar="M",
                           help="minutes of healthy phases per program (default 30; --quick 2.5)")
    workloads.add_argument("--phase-seconds", type=seconds, default=None, metavar="S",
                           help="mean length of a healthy phase (default 75; --quick 20)")
    workloads.add_argument("--failure-seconds", type=seconds, default=None, metavar="S",
                           help="length of a failure phase (default 30; --quick 20)")
    workloads.add_argument("--seed", type=int, default=2014, help="seed of the schedules and the load (default 2014)")
    workloads.add_argument("--traces-from", default=None, metavar="DIR",
                           help="evaluate the traces already recorded in DIR instead of recording")


def run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    if args.workloads:
        from qbfd.sim.workloads.suite import main_workloads, parse_programs

        return main_workloads(
            Path(args.out), programs=parse_programs(args.programs), quick=args.quick,
            healthy_minutes=args.healthy_minutes, phase_seconds=args.phase_seconds,
            failure_seconds=args.failure_seconds, methods=args.plugin, seed=args.seed,
            traces_from=Path(args.traces_from) if args.traces_from else None,
        )
    workload_only = [f for f, v in (("--programs", args.programs), ("--healthy-minutes", args.healthy_minutes),
                                    ("--traces-from", args.traces_from)) if v is not None]
    if workload_only:
        from qbfd.common.errors import ConfigError

        raise ConfigError(f"only with --workloads: {', '.join(workload_only)}")
    from qbfd.sim.evaluation import main_eval

    return main_eval(
        Path(args.out), quick=args.quick, methods=args.plugin, workers=args.workers, fixture=args.fixture
    )
