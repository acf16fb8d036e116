"""What decoding one observation costs with each decoder, next to bare msgpack, in the same run.

::

    python -m qbfd.bench.decode [--payloads 2000] [--rounds 9] [--seed 1] [--quick] [--results PATH]

The payloads are the real ones, each kind a set of its own:

``agent``        what ``qbfd agent`` publishes: :meth:`Agent.sample` of live
                 processes (this one, under ``--components`` names), the
                 payloads as its publisher is handed them
``fleet``        what :class:`~qbfd.sim.fleet.FleetSimulator` publishes (the
                 soak's and the shards benchmark's load): its fields and
                 :func:`~qbfd.sim.fleet.readings`, healthy nine times in ten,
                 else deadlocked, in an endless loop or crashed
``not_msgpack``, ``bad_field``, ``bad_version``, ``too_large``
                 the poison of tests/reliability/test_floods.py that a decoder
                 refuses, one set per :attr:`DecodeError.reason` (its other
                 poison is valid to a decoder: keys, names of another
                 component, times in the future)

The machine is shared and noisy, so every round times every decoder on every
set one after the other, and each figure is a ratio to the baseline of the
same round, ``msgpack.unpackb`` of the same payloads (the least any decoder
does). CPU time (``time.process_time``) per payload, medians over rounds:

``msgpack.unpackb``         the baseline
``pydantic``                :func:`~qbfd.common.schema.decode_observation`:
                            msgpack, then the pydantic Observation (the schema of record)
``fast``                    :func:`~qbfd.common.schema.decode_observation_fast`,
                            what the diagnoser runs
``msgspec, patterns``       ``msgspec.msgpack.Decoder`` of a Struct carrying
                            every constraint of Observation, name patterns
                            included (one ``re`` call per name)
``msgspec, names apart``    the fast decoder's Struct (names length-checked
                            only) and its check of every name at once, no
                            Observation built
``msgspec + construct``     the above, then ``Observation.model_construct``
``msgspec dict + pydantic`` msgspec as the unpacker only, then pydantic

Before timing, every decoder must accept every valid payload and refuse
every poison one, and the fast decoder must give what decode_observation
gives (an equal Observation, or the same reason and message). The figures go
into the ``decode`` section of ``bench/results.json``
(:mod:`qbfd.bench.results`) and two tables.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Callable

import msgpack
import msgspec

from qbfd.agent.config import AgentConfig
from qbfd.agent.service import Agent
from qbfd.bench.results import RESULTS, record, table
from qbfd.common.errors import DecodeError
from qbfd.common.keys import MAX_NAME_LENGTH, NAME_PATTERN
from qbfd.common.schema import (
    MAX_MESSAGE_BYTES,
    MAX_METRIC,
    MAX_METRICS,
    Observation,
    decode_observation,
    decode_observation_fast,
)
# the fast decoder's own parts, to tell what its name check and building the Observation cost
from qbfd.common.schema import _WIRE_OBSERVATION, _names_valid, _WireObservation
from qbfd.sim import poison
from qbfd.sim.fleet import FAILURES, readings

VALID = ("agent", "fleet")
POISON = ("not_msgpack", "bad_field", "bad_version", "too_large")
BASELINE = "msgpack.unpackb"

_Name = Annotated[str, msgspec.Meta(pattern=rf"^(?!\.\.?\Z){NAME_PATTERN}\Z", max_length=MAX_NAME_LENGTH)]
_MetricName = Annotated[str, msgspec.Meta(pattern=rf"^{NAME_PATTERN}\Z")]  # \Z: $ would let a final newline in


class _PatternObservation(_WireObservation):
    """The fast decoder's Struct with the names checked by msgspec too: the plain way to write it."""

    robot: _Name
    component: _Name
    metrics: Annotated[
        dict[_MetricName, Annotated[float, msgspec.Meta(ge=0, le=MAX_METRIC)]], msgspec.Meta(max_length=MAX_METRICS)
    ]


_PATTERNS = msgspec.msgpack.Decoder(_PatternObservation)
_UNTYPED = msgspec.msgpack.Decoder()


def _names_apart(data: bytes) -> Any:
    wire = _WIRE_OBSERVATION.decode(data)
    if not _names_valid(wire):
        raise ValueError("invalid name")
    return wire


def _construct(data: bytes) -> Observation:
    wire = _names_apart(data)
    return Observation.model_construct(
        robot=wire.robot, component=wire.component, seq=wire.seq, t=wire.t, interval=wire.interval,
        alive=wire.alive, metrics=wire.metrics, incarnation=None if wire.incarnation is msgspec.UNSET else wire.incarnation,
    )


def _untyped_then_pydantic(data: bytes) -> Observation:
    fields = _UNTYPED.decode(data)
    # decode_observation's own check: pydantic's Literal[1] takes True and 1.0, and a missing v as its default
    version = fields.get("v") if isinstance(fields, dict) else None
    if type(version) is not int or version != 1:
        raise ValueError("unknown schema version")
    return Observation.model_validate(fields)


DECODERS: dict[str, Callable[[bytes], Any]] = {
    BASELINE: msgpack.unpackb,
    "pydantic": decode_observation,
    "fast": decode_observation_fast,
    "msgspec, patterns": _PATTERNS.decode,
    "msgspec, names apart": _names_apart,
    "msgspec + construct": _construct,
    "msgspec dict + pydantic": _untyped_then_pydantic,
}


# ------------------------------------------------------------------ payloads
class _Capture:
    """A publisher that keeps what it is handed."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def agent_payloads(n: int, components: int, rng: random.Random) -> list[bytes]:
    """``n`` payloads of :meth:`Agent.sample` of this process under ``components`` names, 1 s of clock apart."""
    config = AgentConfig.model_validate(
        {"robot": "r1", "components": {f"c{i}": {"watch": f"pid:{os.getpid()}"} for i in range(components)}}
    )
    clock = [1000.0]
    # no session: nothing is declared before start(), and the publishers are ours
    agent = Agent(config, None, monotonic=lambda: clock[0], wall=lambda: 1.7e9 + clock[0])  # type: ignore[arg-type]
    agent.incarnation = rng.getrandbits(63)
    capture = _Capture()
    for component in agent.components:
        component.publisher = capture  # type: ignore[assignment]
    try:
        agent.prime()
        while len(capture.payloads) < n:
            clock[0] += 1.0
            before = len(capture.payloads)
            for component in agent.components:
                agent.sample(component, clock[0])
            if len(capture.payloads) == before:  # the agent counts and logs a failed sample, and publishes nothing
                raise RuntimeError(f"the agent published no sample of process {os.getpid()}")
    finally:
        for component in agent.components:
            component.publisher = None
        agent.close()
    return capture.payloads[:n]


def fleet_payloads(n: int, rng: random.Random) -> list[bytes]:
    """``n`` payloads as FleetSimulator.step puts them: 100 robots, healthy nine times in ten."""
    incarnation = rng.getrandbits(63)
    out = []
    for i in range(n):
        state = "ok" if rng.random() < 0.9 else rng.choice(FAILURES)
        alive, metrics = readings(state, rng)
        out.append(msgpack.packb({"v": 1, "robot": f"r{i % 100}", "component": f"c{i}", "seq": i // 100,
                                  "t": 1.7e9 + i / 100, "interval": 1.0, "alive": alive, "metrics": metrics,
                                  "incarnation": incarnation}))
    return out


def poison_payloads(n: int, rng: random.Random) -> dict[str, list[bytes]]:
    """``n`` payloads of each reason decoding refuses, of the flood test's poison (qbfd.sim.poison)."""
    kinds = poison.payload_kinds(rng, clock=lambda: 1.7e9)
    return {reason: [rng.choice(makers)() for _ in range(n)] for reason, makers in kinds.items()}


# ----------------------------------------------------------------- measuring
def _outcome(decode: Callable[[bytes], Any], data: bytes) -> Any:
    """What ``decode`` makes of ``data``: its result, or ("refused", reason, message) for a DecodeError."""
    try:
        return decode(data)
    except DecodeError as exc:
        return ("refused", exc.reason, str(exc))


def disagreements(sets: dict[str, list[bytes]]) -> list[str]:
    """Where a decoder accepts poison or refuses a valid payload, or the fast one departs from pydantic's."""
    problems = []
    for name, payloads in sets.items():
        valid = name in VALID
        for decoder, decode in DECODERS.items():
            if decoder == BASELINE:
                continue
            accepted = 0
            for data in payloads:
                try:
                    decode(data)
                    accepted += 1
                except Exception:
                    pass
            if accepted != (len(payloads) if valid else 0):
                problems.append(f"{decoder} accepts {accepted} of {len(payloads)} {name} payloads")
        for data in payloads:
            ours, theirs = _outcome(decode_observation_fast, data), _outcome(decode_observation, data)
            if ours != theirs or (not valid and theirs[1] != name):
                problems.append(f"{name}: fast gives {ours!r:.200}, decode_observation {theirs!r:.200}")
                break
    return problems


def cpu_per_payload(decode: Callable[[bytes], Any], payloads: list[bytes]) -> float:
    """CPU seconds per payload of decoding every one (a refusal is caught, as the diagnoser catches it)."""
    start = time.process_time()
    for data in payloads:
        try:
            decode(data)
        except Exception:
            pass
    return (time.process_time() - start) / len(payloads)


def measure(sets: dict[str, list[bytes]], rounds: int) -> dict[str, dict[str, list[float]]]:
    """CPU per payload of every decoder on every set, round by round; the order turns each round."""
    times: dict[str, dict[str, list[float]]] = {s: {d: [] for d in DECODERS} for s in sets}
    names = list(DECODERS)
    for r in range(rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name, payloads in sets.items():
            for decoder in order:
                times[name][decoder].append(cpu_per_payload(DECODERS[decoder], payloads))
    return times


def figures(times: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Per decoder: median µs per payload, median per-round ratio to the baseline and to pydantic."""
    out = {}
    for decoder, samples in times.items():
        out[decoder] = {
            "us": statistics.median(samples) * 1e6,
            "vs_unpack": statistics.median(a / b for a, b in zip(samples, times[BASELINE])),
            "vs_pydantic": statistics.median(a / b for a, b in zip(samples, times["pydantic"])),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.decode", description=__doc__.splitlines()[0])
    parser.add_argument("--payloads", type=int, default=2000, help="payloads per set")
    parser.add_argument("--components", type=int, default=100, help="names the agent samples this process under")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="a smoke test: 200 payloads per set, 3 rounds")
    parser.add_argument("--results", type=Path, default=RESULTS, help="results file (merged; default bench/results.json)")
    args = parser.parse_args(argv)
    if args.quick:
        args.payloads, args.components, args.rounds = 200, 50, 3
    for flag, value in (("--payloads", args.payloads), ("--components", args.components), ("--rounds", args.rounds)):
        if value < 1:
            parser.error(f"{flag} must be at least 1, got {value}")
    command = " ".join(["python -m qbfd.bench.decode", *(sys.argv[1:] if argv is None else argv)])
    rng = random.Random(args.seed)
    sets = {
        "agent": agent_payloads(args.payloads, args.components, rng),
        "fleet": fleet_payloads(args.payloads, rng),
        **poison_payloads(args.payloads // len(POISON) or 1, rng),
    }
    problems = disagreements(sets)
    if problems:
        print("decoders disagree:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 1
    times = measure(sets, args.rounds)
    results = {name: figures(t) for name, t in times.items()}
    data = {
        "command": command,
        "rounds": args.rounds,
        "msgspec": msgspec.__version__,
        "unit": "µs of CPU per payload, median over rounds; vs_*: median of the per-round ratios",
        "sets": {
            name: {
                "payloads": len(payloads),
                "bytes_median": statistics.median(map(len, payloads)),
                "metrics_median": statistics.median(len(decode_observation(p).metrics) for p in payloads)
                if name in VALID else None,
                "decoders": results[name],
            }
            for name, payloads in sets.items()
        },
        "fast_vs_pydantic": {name: results[name]["fast"]["vs_pydantic"] for name in sets},
        "max_message_bytes": MAX_MESSAGE_BYTES,
    }
    path = record("decode", data, args.results)

    names = list(sets)
    print(f"decoding an observation, {args.payloads} payloads per valid set, {args.rounds} rounds "
          f"(median µs of CPU per payload)")
    print(table([["decoder", *names], *([d, *(results[s][d]["us"] for s in names)] for d in DECODERS)]))
    print(f"\nratio to {BASELINE} of the same payloads (median of per-round ratios)")
    print(table([["decoder", *names], *([d, *(results[s][d]["vs_unpack"] for s in names)] for d in DECODERS)]))
    fast = ", ".join(f"{s} x{data['fast_vs_pydantic'][s]:.2f}" for s in names)
    print(f"\nfast / pydantic: {fast}; written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
