"""``qbfd sim`` (simulated robots with real failures, the live demo) and ``qbfd eval``."""

from __future__ import annotations

import argparse

from qbfd.common import transport
from qbfd.common.argtypes import seconds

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
    demo.set_defaults(sim_func="qbfd.sim.demo:run_demo")


def run(args: argparse.Namespace) -> int:
    import importlib

    module, _, name = args.sim_func.partition(":")
    return int(getattr(importlib.import_module(module), name)(args))


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``qbfd eval``."""
    parser.add_argument("--out", default="out/eval", help="folder for results.json and the figures (default out/eval)")
    parser.add_argument("--quick", action="store_true", help="a coarse sub-grid that runs in well under a minute")
    parser.add_argument("--plugin", action="append", help="evaluate only these methods (repeatable)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: 2)")
    parser.add_argument("--fixture", default=None, help="measured process levels (default: sim/fixtures/process_states.json)")


def run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from qbfd.sim.evaluation import main_eval

    return main_eval(
        Path(args.out), quick=args.quick, methods=args.plugin, workers=args.workers, fixture=args.fixture
    )
