"""``qbfd record``: live observations into a trace file that ``qbfd replay`` reads.

A zenoh subscriber on the given key expression (default ``qbfd/**``) writes
every observation an agent publishes as one line of the trace format
(:mod:`qbfd.common.trace`, docs/traces.md), in the order they arrive, into
one file: each line names its robot and component. Where a simulated robot
puts its ground truth (``sim/<robot>/<component>/truth``), each line carries
the state its component was in at the observation's source time.

It runs until Ctrl-C or SIGTERM, or for ``--duration`` seconds; then the
file is flushed and closed, a one-line account goes to stderr and the exit
status is 0, or 1 if no observation came (no data, as ``qbfd get`` without
replies).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any, TextIO

import zenoh

from qbfd.common import keys, transport
from qbfd.common.argtypes import seconds
from qbfd.common.errors import DecodeError, InvalidNameError
from qbfd.common.schema import decode_observation
from qbfd.common.trace import TRUTH_KEYS, TruthHistory, dumps, observation_line, parse_truth

__all__ = ["TraceRecorder", "add_record_arguments", "run_record"]

EXIT_OK = 0
EXIT_NO_DATA = 1


def _observation_keys(text: str) -> str:
    """An argument type: a zenoh key expression that can match observation keys."""
    try:
        key_expr = zenoh.KeyExpr(text)
    except zenoh.ZError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not a key expression: {transport.zenoh_reason(exc)}") from None
    if not key_expr.intersects(keys.ALL_OBS):
        raise argparse.ArgumentTypeError(
            f"{text!r} matches no observation key ({keys.PREFIX}/<robot>/<component>/obs); "
            f"for example '{keys.PREFIX}/r1/**' or '{keys.PREFIX}/*/planner/obs'"
        )
    return text


class TraceRecorder:
    """Writes every observation on ``key_expr`` to ``out`` as a trace line, labelled with its truth.

    Zenoh's callbacks run on its threads: each line is written whole under
    a lock. The file is line-buffered, so a trace being recorded can be
    followed (``tail -f``) and a recorder killed outright loses at most the
    line being written.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, out: TextIO, truth_keys: str = TRUTH_KEYS):
        self.out = out
        self._lock = threading.Lock()
        self._truth: dict[tuple[str, str], TruthHistory] = {}
        #: lines written, per "robot/component"
        self.counts: dict[str, int] = {}
        #: lines written with a truth
        self.labelled = 0
        #: samples on the key expression that were not observations of the key they came on
        self.refused = 0
        self._closed = False
        # truth first: an observation that arrives before any truth is unlabelled
        self._subscribers = [
            session.declare_subscriber(truth_keys, self._on_truth),
            session.declare_subscriber(key_expr, self._on_observation),
        ]

    @property
    def lines(self) -> int:
        return sum(self.counts.values())

    def _on_truth(self, sample: Any) -> None:
        truth = parse_truth(str(sample.key_expr), sample.payload.to_bytes())
        if truth is None:
            return
        with self._lock:
            history = self._truth.get((truth.robot, truth.component))
            if history is None:
                history = self._truth[(truth.robot, truth.component)] = TruthHistory()
            history.add(truth)

    def _on_observation(self, sample: Any) -> None:
        try:
            parsed = keys.parse_key(str(sample.key_expr))
        except InvalidNameError:
            return  # not a qbfd key at all: '**' matched something else
        if parsed.kind != "obs":
            return  # estimates, states, hints under the same prefix
        try:
            obs = decode_observation(sample.payload.to_bytes())
        except DecodeError:
            self.refused += 1
            return
        if (obs.robot, obs.component) != (parsed.robot, parsed.component):
            self.refused += 1  # as the diagnoser: a payload must be about the key it is put on
            return
        with self._lock:
            if self._closed:
                return
            history = self._truth.get((obs.robot, obs.component))
            truth = history.at(obs.t) if history is not None else None
            self.out.write(dumps(observation_line(obs, truth)))
            name = f"{obs.robot}/{obs.component}"
            self.counts[name] = self.counts.get(name, 0) + 1
            self.labelled += truth is not None

    def close(self) -> None:
        """Stop listening; what was received is written and flushed."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        with self._lock:
            self._closed = True
            self.out.flush()


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``qbfd record``."""
    parser.add_argument(
        "key_expr", metavar="KEYEXPR", nargs="?", default=f"{keys.PREFIX}/**", type=_observation_keys,
        help=f"observations to record, e.g. '{keys.PREFIX}/r1/**' (default '{keys.PREFIX}/**': every robot)",
    )
    parser.add_argument("--out", metavar="FILE", default="-", help="trace file to write (JSON lines; default '-': stdout)")
    parser.add_argument("--duration", type=seconds, default=None, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    transport.add_arguments(parser)


def run_record(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # the file first: a path that cannot be written is said before anything starts
    out = sys.stdout if args.out == "-" else open(args.out, "w", encoding="utf-8", buffering=1)
    try:
        session = transport.session_from_args(args)
        try:
            recorder = TraceRecorder(session, args.key_expr, out)
            try:
                stop.wait(args.duration)
            finally:
                recorder.close()
        finally:
            session.close()
    finally:
        if out is not sys.stdout:
            out.close()
    where = "stdout" if args.out == "-" else args.out
    if not recorder.lines:
        print(
            f"record: no observations on {args.key_expr!r}: is an agent publishing, "
            f"through a router at {', '.join(args.connect or [transport.DEFAULT_ENDPOINT])}?",
            file=sys.stderr,
        )
        return EXIT_NO_DATA
    refused = f"; {recorder.refused} samples refused (not an observation of their key)" if recorder.refused else ""
    print(
        f"record: {recorder.lines} observations of {len(recorder.counts)} components "
        f"({', '.join(sorted(recorder.counts))}) to {where}, {recorder.labelled} with ground truth{refused}",
        file=sys.stderr,
    )
    return EXIT_OK
