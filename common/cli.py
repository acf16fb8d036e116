"""``qbfd model``: check or compile a cause-effect model file.

The other commands live with their floor (``qbfd.diagnoser.cli``,
``qbfd.agent.cli``, ``qbfd.sim.cli``, ``qbfd.common.router``,
``qbfd.common.client``); :mod:`qbfd.cli` puts them together.
"""

from __future__ import annotations

import argparse
import difflib
import math
import sys
from typing import Sequence

from qbfd.common.errors import ConfigError

EXIT_OK = 0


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


def _warn_unknown_observations(source: str, names: Sequence[str]) -> None:
    """A warning for each observation that no built-in agent metric or derived observation provides."""
    from qbfd.common.evidence import AGENT_METRICS, DERIVED, known_observation

    known = sorted({*AGENT_METRICS, *DERIVED})
    for name in names:
        if known_observation(name):
            continue
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        _err(
            f"warning: {source}: observation {name!r} is no metric the built-in agent sends nor one the "
            f"diagnoser derives, so it never has evidence unless another publisher sends it; {hint}"
            f"known: {', '.join(known)}"
        )


def cmd_model_check(args: argparse.Namespace) -> int:
    from qbfd.common.model import load_any

    loaded = load_any(args.file)
    if loaded.spec is not None:
        spec = loaded.spec
        print(
            f"{loaded.source}: ok: model {spec.model.name!r}, states {list(spec.states)}, "
            f"observations {list(spec.observations)}"
        )
        if spec.needs_baseline:
            print(f"  baseline learned during warm-up for: {list(spec.needs_baseline)}")
        names = list(spec.observations)
    else:
        m = loaded.compiled
        assert m is not None
        print(f"{loaded.source}: ok: compiled model, states {list(m.states)}, observations {list(m.observation_names)}")
        names = list(m.observation_names)
    sys.stdout.flush()  # the verdict first, then what it may miss
    _warn_unknown_observations(loaded.source, names)
    return EXIT_OK


def cmd_model_compile(args: argparse.Namespace) -> int:
    from qbfd.common.model import Baseline, load_any

    loaded = load_any(args.file)
    observations = list(loaded.spec.observations) if loaded.spec is not None else []
    for name, value in args.baseline:
        given = f"--baseline {name}={value:g}"
        if loaded.spec is None:
            raise ConfigError(f"{given}: {loaded.source} is compiled already; a baseline changes nothing")
        if name not in observations:
            raise ConfigError(
                f"{given}: model {loaded.source} has no observation {name!r}; "
                f"a baseline counts for {', '.join(loaded.needs_baseline) or 'none of them'} "
                f"(its observations: {', '.join(observations)})"
            )
        if name not in loaded.needs_baseline:
            _err(f"note: {given}: {name} has no bins relative to a baseline: the value changes nothing")
    baseline = None
    if args.baseline:
        baseline = Baseline()
        baseline.add(dict(args.baseline))
    result = loaded.compile(baseline)
    for name, why in result.dropped.items():
        _err(f"note: observation {name!r} left out: {why} (give --baseline {name}=VALUE)")
    print(result.model.to_json(indent=2))
    return EXIT_OK


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """The actions of ``qbfd model``."""
    msub = parser.add_subparsers(dest="model_command", metavar="ACTION")
    msub.required = True
    check = msub.add_parser("check", help="validate a model file (TOML) or a compiled model (JSON)")
    check.add_argument("file", help="model file, compiled JSON, or a built-in name such as 'generic'")
    check.set_defaults(model_func=cmd_model_check)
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
    comp.set_defaults(model_func=cmd_model_compile)


def run_model(args: argparse.Namespace) -> int:
    return args.model_func(args)
