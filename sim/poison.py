"""Poison: observations a diagnoser must refuse, each with the reason it must count them under, seeded.

What the flood test (``tests/reliability/test_floods.py``) mixes into a
valid stream, and what the decoder benchmark (``bench/decode.py``) times
refusals on: the same kinds in one place, so that the benchmark measures
the poison the test proves harmless. Each payload is a healthy observation
of ``r1/poisoned`` with one thing wrong.
"""

from __future__ import annotations

import math
import random
import time
from typing import Any, Callable

import msgpack

from qbfd.common import keys

ROBOT = "r1"
COMPONENT = "poisoned"
#: readings of a healthy server, each jittered by ±10 % a sample
HEALTHY = {"cpu": 3.0, "memory": 3.0e7, "threads": 4.0, "ctx_voluntary_rate": 50.0, "ctx_involuntary_rate": 2.0,
           "threads_running": 0.0}
#: a field left off the wire altogether
ABSENT = object()


def observation(rng: random.Random, stamp: float, **changes: Any) -> bytes:
    """A healthy observation stamped ``stamp``, with ``changes`` (``ABSENT`` leaves a field out)."""
    metrics = {k: v * rng.uniform(0.9, 1.1) for k, v in HEALTHY.items()}
    fields = dict(v=1, robot=ROBOT, component=COMPONENT, seq=10**6, t=stamp, interval=0.1, alive=True, metrics=metrics)
    fields.update(changes)
    return msgpack.packb({k: v for k, v in fields.items() if v is not ABSENT})


def not_msgpack(rng: random.Random) -> bytes:
    """Random bytes that msgpack itself refuses (the oracle: msgpack.unpackb raises)."""
    while True:
        data = rng.randbytes(rng.randint(1, 200))
        try:
            msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception:
            return data


def payload_kinds(rng: random.Random, clock: Callable[[], float] = time.time) -> dict[str, list[Callable[[], bytes]]]:
    """Reason -> makers of payloads that decoding alone refuses for it."""

    def obs(**changes: Any) -> bytes:
        return observation(rng, clock(), **changes)

    return {
        "not_msgpack": [lambda: not_msgpack(rng)],
        "bad_field": [
            lambda: obs(seq=str(rng.randint(0, 99))),
            lambda: obs(metrics=[1.0, 2.0]),
            lambda: obs(alive=1),
            lambda: obs(metrics={"cpu": rng.choice([math.nan, math.inf, -math.inf])}),
            lambda: obs(t=math.nan),
            lambda: obs(metrics={"memory": 1e300}),
            lambda: obs(interval=1e300),
            lambda: obs(seq=1e30),
            lambda: obs(robot=".."),
        ],
        "bad_version": [lambda: obs(v=rng.choice([0, 2, "1", True, 1.0])), lambda: obs(v=ABSENT)],
        "too_large": [lambda: obs(message="x" * (65 * 1024))],
    }


def samples(rng: random.Random, n: int, clock: Callable[[], float] = time.time) -> list[tuple[str, bytes, str]]:
    """``n`` poison samples as (key, payload, reason), in random order: the payload kinds, and what the
    diagnoser refuses after decoding (a stamp from far ahead, a bad key, a payload naming another component)."""
    own = keys.obs_key(ROBOT, COMPONENT)

    def obs(**changes: Any) -> bytes:
        return observation(rng, clock(), **changes)

    kinds: list[Callable[[], tuple[str, bytes, str]]] = [
        (lambda make=make, reason=reason: (own, make(), reason))
        for reason, makers in payload_kinds(rng, clock).items() for make in makers
    ]
    kinds += [
        lambda: (own, obs(t=1e300), "future_time"),
        lambda: (f"qbfd/{ROBOT}/*/obs", obs(), "bad_key"),
        lambda: (f"qbfd/{ROBOT}/po$*/obs", obs(), "bad_key"),
        lambda: ("qbfd/*/poisoned/obs", obs(), "bad_key"),
        lambda: (own, obs(component="clean"), "key_mismatch"),
        lambda: (own, obs(robot="r2"), "key_mismatch"),
    ]
    return [rng.choice(kinds)() for _ in range(n)]
