"""Client tools: ``qbfd get`` (one query) and ``qbfd watch`` (a live view of the fleet)."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any, Iterable

import zenoh

from qbfd.common import keys, transport
from qbfd.common.errors import DecodeError, InvalidNameError
from qbfd.common.schema import Estimate, FleetState, RobotState, decode

LEVEL_STYLE = {"OK": "\033[32m", "WARN": "\033[33m", "ERROR": "\033[31m", "STALE": "\033[35m"}
RESET = "\033[0m"


def decode_reply(key: str, payload: bytes) -> Any:
    """The message on a qbfd key, or a short description of why it is not one."""
    try:
        kind = keys.parse_key(key).kind
        if kind in ("obs", "estimate", "state", "fleet", "hint"):
            return decode(payload, kind)
    except (InvalidNameError, DecodeError) as exc:
        return f"undecodable: {exc}"
    return f"{len(payload)} bytes"


def _age(now: float, t: float | None) -> str:
    return "-" if t is None else f"{max(0.0, now - t):.1f}s"


def _colour(level: str, enabled: bool) -> str:
    return f"{LEVEL_STYLE.get(level, '')}{level}{RESET}" if enabled else level


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(_plain(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    for r in rows:
        lines.append("  ".join(c + " " * (w - len(_plain(c))) for c, w in zip(r, widths)))
    return "\n".join(lines)


def _plain(text: str) -> str:
    for code in [*LEVEL_STYLE.values(), RESET]:
        text = text.replace(code, "")
    return text


def render(messages: Iterable[Any], now: float, colour: bool = False) -> str:
    """The readable form of replies: one table for estimates, one for robots, one line for the fleet."""
    messages = list(messages)
    estimates = sorted((m for m in messages if isinstance(m, Estimate)), key=lambda e: (e.robot, e.component, e.t))
    robots = sorted((m for m in messages if isinstance(m, RobotState)), key=lambda r: r.robot)
    fleets = [m for m in messages if isinstance(m, FleetState)]
    out = []
    if fleets:
        f = fleets[-1]
        out.append(
            f"fleet: {_colour(f.level, colour)}  p_failure {f.p_failure:.3f}  expected failed robots "
            f"{f.expected_failed:.2f}  ({len(f.robots)} robots)"
        )
    if robots:
        rows = [
            [r.robot, _colour(r.level, colour), f"{r.p_failure:.3f}", ",".join(r.failed) or "-", ",".join(r.stale) or "-"]
            for r in robots
        ]
        out.append(_table(rows, ["ROBOT", "LEVEL", "P_FAILURE", "FAILED", "STALE"]))
    if estimates:
        rows = [
            [
                e.robot,
                e.component,
                _colour(e.level, colour),
                e.diagnosis,
                f"{e.p_failure:.3f}",
                _age(now, e.evidence_t),
                e.message,
            ]
            for e in estimates
        ]
        out.append(_table(rows, ["ROBOT", "COMPONENT", "LEVEL", "DIAGNOSIS", "P_FAILURE", "EVIDENCE AGE", "MESSAGE"]))
    return "\n\n".join(out) if out else "(no replies)"


def query(session: Any, selector: str, timeout: float = 2.0) -> list[tuple[str, Any]]:
    """All replies to a get, decoded (blocking: call from a thread in async code)."""
    out = []
    # no consolidation: a ?history=N query answers N samples on the same key
    for reply in session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            out.append(("<error>", reply.err.payload.to_string() if reply.err else "error"))
            continue
        key = str(reply.ok.key_expr)
        out.append((key, decode_reply(key, reply.ok.payload.to_bytes())))
    return out


def _to_json(key: str, msg: Any) -> str:
    body = msg.model_dump(mode="json") if hasattr(msg, "model_dump") else {"error": str(msg)}
    return json.dumps({"key": key, **body})


# ------------------------------------------------------------------- get
def add_get_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("selector", help="key expression, e.g. 'qbfd/r1/*/estimate' or 'qbfd/r1/planner/estimate?history=10'")
    parser.add_argument("--json", action="store_true", help="one JSON object per reply")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies (default 2)")
    transport.add_arguments(parser)


def run_get(args: argparse.Namespace) -> int:
    session = transport.session_from_args(args)
    try:
        replies = query(session, args.selector, args.timeout)
    finally:
        session.close()
    if args.json:
        for key, msg in replies:
            print(_to_json(key, msg))
    else:
        print(render([m for _, m in replies], time.time(), colour=sys.stdout.isatty()))
    return 0 if replies else 1


# ----------------------------------------------------------------- watch
def add_watch_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="*", help="only this robot (default all)")
    parser.add_argument("--period", type=float, default=1.0, help="refresh period in seconds")
    parser.add_argument("--once", action="store_true", help="print one frame and exit")
    transport.add_arguments(parser)


def run_watch(args: argparse.Namespace) -> int:
    keys.validate_name(args.robot, "robot") if args.robot != "*" else None
    latest: dict[str, Any] = {}
    lock = threading.Lock()

    def remember(sample: Any) -> None:
        key = str(sample.key_expr)
        msg = decode_reply(key, sample.payload.to_bytes())
        with lock:
            latest[key] = msg

    session = transport.session_from_args(args)
    try:
        subs = [
            session.declare_subscriber(f"{keys.PREFIX}/{args.robot}/*/estimate", remember),
            session.declare_subscriber(f"{keys.PREFIX}/{args.robot}/state", remember),
            session.declare_subscriber(keys.FLEET_KEY, remember),
        ]
        for key, msg in query(session, f"{keys.PREFIX}/{args.robot}/**"):
            latest[key] = msg
        if args.robot == "*":
            for key, msg in query(session, keys.FLEET_KEY):
                latest[key] = msg
        while True:
            with lock:
                frame = render(list(latest.values()), time.time(), colour=sys.stdout.isatty())
            if args.once:
                print(frame)
                break
            sys.stdout.write("\033[H\033[2J" + time.strftime("%H:%M:%S  qbfd watch\n\n") + frame + "\n")
            sys.stdout.flush()
            time.sleep(args.period)  # a display refresh, not synchronisation
        for s in subs:
            s.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0
