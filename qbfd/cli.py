"""The ``qbfd`` command: one entry point, one subcommand per job.

It sits above every floor. Each subcommand is declared by the floor it
belongs to, as ``add_[prefix_]arguments(parser)`` and ``run[_prefix](args)``
in the module :data:`COMMANDS` names; that module is imported only when its
command runs, so ``qbfd --help`` and ``qbfd model check`` do not pay for
zenoh or numpy start-up they do not use. ``python -m qbfd.agent`` and
``python -m qbfd.diagnoser`` come through :func:`main` as well, so every
way in shares one error handling, and one logging set-up: every command
takes ``--log-level`` and ``--log-format`` (:mod:`qbfd.common.logs`), applied
here before it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from qbfd import __version__
from qbfd.common import logs
from qbfd.common.errors import QbfdError
from qbfd.common.process import die_with_parent_from_env

EXIT_OK = 0
EXIT_FAILURE = 1  # the job ran and found a problem (e.g. no data)
EXIT_USAGE = 2  # bad input: flags, files, models, traces
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports SIGINT

#: Every subcommand: (name, "module[:prefix_]", help), in the order of --help.
COMMANDS = [
    ("model", "qbfd.common.cli:model_", "check or compile a cause-effect model file"),
    ("replay", "qbfd.diagnoser.cli:replay_", "run the filter over a recorded trace (JSON lines)"),
    ("eval", "qbfd.sim.cli:eval_", "reproduce the paper's evaluation: every method over the disturbance grid"),
    ("router", "qbfd.common.router", "open a Zenoh router in-process (default tcp/127.0.0.1:7447)"),
    ("agent", "qbfd.agent.cli", "sample component processes on this host and publish observations"),
    ("diagnoser", "qbfd.diagnoser.cli", "diagnose every component, publish estimates and robot/fleet state"),
    ("baseline", "qbfd.diagnoser.cli:baseline_", "reset a component's learned baseline in the running diagnoser"),
    ("get", "qbfd.common.client:get_", "query estimates, robot or fleet state (zenoh get)"),
    ("watch", "qbfd.common.client:watch_", "live terminal view of the fleet"),
    ("record", "qbfd.common.record:record_", "write live observations to a trace file that replay reads"),
    ("web", "qbfd.web.cli", "live web page of the fleet, pushed from zenoh (--listen HOST:PORT)"),
    ("sim", "qbfd.sim.cli", "simulated robots with real failures: run a robot, inject a failure"),
]


def _leaves(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parsers that end a command line: ``parser``, or those of its actions (``model check``).

    Options shared by every command go on these only: on a parser with
    actions too, the action's default would overwrite the value given before it.
    """
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not actions:
        return [parser]
    unique = {id(p): p for a in actions for p in a.choices.values()}  # an alias names the same parser
    return [leaf for p in unique.values() for leaf in _leaves(p)]


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; a floor's module is imported only for ``command`` (all when None)."""
    parser = argparse.ArgumentParser(
        prog="qbfd",
        description="Runtime failure detection and diagnosis for robot software components.",
    )
    parser.add_argument("--version", action="version", version=f"qbfd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, target, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command is not None and command != name:
            continue  # listed for --help; its flags are only needed when it runs
        module_name, _, prefix = target.partition(":")
        module = importlib.import_module(module_name)
        getattr(module, f"add_{prefix}arguments")(p)
        for leaf in _leaves(p):  # the same --log-level and --log-format on every command
            logs.add_arguments(leaf)
        p.set_defaults(func=getattr(module, f"run_{prefix}".rstrip("_")))
    return parser


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    die_with_parent_from_env()
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in {name for name, _, _ in COMMANDS} else "")
    args = parser.parse_args(argv)
    logs.configure(args.log_level, args.log_format)
    try:
        return int(args.func(args) or EXIT_OK)
    except KeyboardInterrupt:  # Ctrl-C in a command that installs no handler of its own (get, replay)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader went away (`qbfd replay ... | head`): not an error of ours;
        # point stdout at /dev/null so the interpreter's final flush stays quiet
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except QbfdError as exc:
        _err(f"qbfd: error: {exc}")
        return EXIT_USAGE
    except OSError as exc:
        _err(f"qbfd: error: {exc}")
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
