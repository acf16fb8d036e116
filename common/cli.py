"""The ``qbfd`` command: one entry point, one subcommand per job.

Subcommands import their modules lazily, so ``qbfd --help`` and a quick
``qbfd model check`` do not pay for zenoh or numpy start-up they do not use.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from typing import Sequence

from common.argtypes import non_negative_seconds, seconds
from common.errors import QbfdError
from common.process import die_with_parent_from_env

EXIT_OK = 0
EXIT_FAILURE = 1  # the job ran and found a problem (e.g. tests of a model)
EXIT_USAGE = 2  # bad input: flags, files, models, traces


def _key_value(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a finite number")
    return name, number


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------ model
def cmd_model_check(args: argparse.Namespace) -> int:
    from common.model import load_any

    loaded = load_any(args.file)
    if loaded.spec is not None:
        spec = loaded.spec
        print(
            f"{loaded.source}: ok: model {spec.model.name!r}, states {list(spec.states)}, "
            f"observations {list(spec.observations)}"
        )
        if spec.needs_baseline:
            print(f"  baseline learned during warm-up for: {list(spec.needs_baseline)}")
    else:
        m = loaded.compiled
        assert m is not None
        print(f"{loaded.source}: ok: compiled model, states {list(m.states)}, observations {list(m.observation_names)}")
    return EXIT_OK


def cmd_model_compile(args: argparse.Namespace) -> int:
    from common.model import Baseline, load_any

    loaded = load_any(args.file)
    baseline = None
    if args.baseline:
        baseline = Baseline()
        baseline.add(dict(args.baseline))
    result = loaded.compile(baseline)
    for name, why in result.dropped.items():
        _err(f"note: observation {name!r} left out: {why} (give --baseline {name}=VALUE)")
    print(result.model.to_json(indent=2))
    return EXIT_OK


# ----------------------------------------------------------------- replay
def cmd_replay(args: argparse.Namespace) -> int:
    from common.model import load_any
    from diagnoser.replay import replay

    loaded = load_any(args.model)
    source = args.trace
    handle = sys.stdin if source == "-" else open(source, encoding="utf-8")
    try:
        for result in replay(
            loaded,
            handle,
            source=source,
            slice_seconds=args.slice,
            warmup=args.warmup,
            plugin=args.plugin,
            notify=lambda m: _err(f"replay: {m}"),
        ):
            sys.stdout.write(json.dumps(result) + "\n")
    finally:
        if handle is not sys.stdin:
            handle.close()
    return EXIT_OK


# ------------------------------------------------------------------- eval
def cmd_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim.evaluation import main_eval

    return main_eval(
        Path(args.out), quick=args.quick, methods=args.plugin, workers=args.workers, fixture=args.fixture
    )


# ---------------------------------------------------------------- parser
def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; service modules are imported only for ``command`` (all when None)."""
    parser = argparse.ArgumentParser(
        prog="qbfd",
        description="Runtime failure detection and diagnosis for robot software components.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    model = sub.add_parser("model", help="check or compile a cause-effect model file")
    msub = model.add_subparsers(dest="model_command", metavar="ACTION")
    msub.required = True
    check = msub.add_parser("check", help="validate a model file (TOML) or a compiled model (JSON)")
    check.add_argument("file", help="model file, compiled JSON, or a built-in name such as 'generic'")
    check.set_defaults(func=cmd_model_check)
    comp = msub.add_parser("compile", help="print the compiled DBN as JSON (format qbfd-compiled/1)")
    comp.add_argument("file", help="model file or a built-in name such as 'generic'")
    comp.add_argument(
        "--baseline",
        metavar="NAME=VALUE",
        type=_key_value,
        action="append",
        default=[],
        help="baseline of a baseline-relative observation (repeatable)",
    )
    comp.set_defaults(func=cmd_model_compile)

    rep = sub.add_parser("replay", help="run the filter over a recorded trace (JSON lines)")
    rep.add_argument("--model", required=True, help="model file, compiled JSON, or built-in name")
    rep.add_argument("--trace", required=True, help="trace file (JSON lines), '-' for stdin")
    rep.add_argument("--slice", type=seconds, default=None, metavar="S", help="group lines into slices of S seconds")
    rep.add_argument(
        "--warmup",
        type=non_negative_seconds,
        default=30.0,
        metavar="S",
        help="seconds of normal operation to learn a baseline from (default 30)",
    )
    rep.add_argument(
        "--plugin",
        default="qbfd",
        help="diagnosis method: qbfd (paper), qbfd_soft, fault_signature, mmae, or an installed plug-in",
    )
    rep.set_defaults(func=cmd_replay)

    ev = sub.add_parser("eval", help="reproduce the paper's evaluation: every method over the disturbance grid")
    ev.add_argument("--out", default="out/eval", help="folder for results.json and the figures (default out/eval)")
    ev.add_argument("--quick", action="store_true", help="a coarse sub-grid that runs in well under a minute")
    ev.add_argument("--plugin", action="append", help="evaluate only these methods (repeatable)")
    ev.add_argument("--workers", type=int, default=None, help="worker processes (default: 2)")
    ev.add_argument("--fixture", default=None, help="measured process levels (default: sim/fixtures/process_states.json)")
    ev.set_defaults(func=cmd_eval)

    for name, target, help_text in SERVICES:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command is not None and command != name:
            continue  # listed for --help; its flags are only needed when it runs
        module_name, _, prefix = target.partition(":")
        module = importlib.import_module(module_name)
        add = getattr(module, f"add_{prefix}arguments" if prefix else "add_arguments")
        run = getattr(module, f"run_{prefix.rstrip('_')}" if prefix else "run")
        add(p)
        p.set_defaults(func=run)
    return parser


#: Commands that live with their service: (name, "module[:prefix_]", help).
#: Each module has add_[prefix_]arguments(parser) and run[_prefix](args),
#: and keeps heavy imports inside run so that `qbfd --help` stays quick.
SERVICES = [
    ("router", "common.router", "open a Zenoh router in-process (default tcp/127.0.0.1:7447)"),
    ("agent", "agent.cli", "sample component processes on this host and publish observations"),
    ("diagnoser", "diagnoser.cli", "diagnose every component, publish estimates and robot/fleet state"),
    ("get", "common.client:get_", "query estimates, robot or fleet state (zenoh get)"),
    ("watch", "common.client:watch_", "live terminal view of the fleet"),
    ("sim", "sim.cli", "simulated robots with real failures: run a robot, inject a failure"),
]


def main(argv: Sequence[str] | None = None) -> int:
    die_with_parent_from_env()
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in {name for name, _, _ in SERVICES} else "")
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or EXIT_OK)
    except QbfdError as exc:
        _err(f"qbfd: error: {exc}")
        return EXIT_USAGE
    except OSError as exc:
        _err(f"qbfd: error: {exc}")
        return EXIT_USAGE
    except BrokenPipeError:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
