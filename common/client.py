"""Client tools: ``qbfd get`` (one query) and ``qbfd watch`` (a live view of the fleet).

Both exit with status 1 when no data came (no estimate, robot or fleet
state), 0 otherwise. ``qbfd watch`` is :class:`WatchView` (pure: messages
and liveliness in, a frame of a given width out) fed from zenoh.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import threading
import time
from collections import deque
from typing import Any, Iterable, Mapping, Sequence

import zenoh

from qbfd.common import keys, transport
from qbfd.common.argtypes import seconds
from qbfd.common.errors import DecodeError, InvalidNameError
from qbfd.common.schema import Estimate, FleetState, RobotState, decode

LEVEL_STYLE = {"OK": "\033[32m", "WARN": "\033[33m", "ERROR": "\033[31m", "STALE": "\033[35m"}
RESET = "\033[0m"
#: Worst first: a known failure, then the unknown, then a doubt, then OK.
LEVEL_RANK = {"ERROR": 0, "STALE": 1, "WARN": 2, "OK": 3}
_EXAMPLES = f"e.g. '{keys.PREFIX}/r1/*/estimate', '{keys.PREFIX}/r1/planner/estimate?history=10', " \
            f"'{keys.PREFIX}/r1/state' or '{keys.FLEET_KEY}'"
_ESCAPE = re.compile(r"\033\[[0-9;]*m")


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


def _plain(text: str) -> str:
    return _ESCAPE.sub("", text)


def clip(line: str, width: int | None) -> str:
    """``line`` cut to ``width`` visible characters (colour codes kept whole), "…" marking the cut."""
    if width is None or len(_plain(line)) <= width:
        return line
    out, visible, coloured = [], 0, False
    for part in re.split(f"({_ESCAPE.pattern})", line):
        if _ESCAPE.fullmatch(part):
            out.append(part)
            coloured = part != RESET
            continue
        room = width - 1 - visible
        out.append(part[: max(0, room)])
        visible += len(part)
        if visible > width - 1:
            break
    return "".join(out) + (RESET if coloured else "") + "…"


def _table(rows: list[list[str]], header: list[str], width: int | None = None) -> str:
    """Columns two spaces apart; beyond ``width`` the last column is cut first, then whole lines."""
    widths = [max(len(_plain(r[i])) for r in [header, *rows]) for i in range(len(header))]
    if width is not None:
        others = sum(widths[:-1]) + 2 * (len(widths) - 1)
        last = max(4, width - others)
        if last < widths[-1]:
            widths[-1] = last
            header = [*header[:-1], clip(header[-1], last)]
            rows = [[*r[:-1], clip(r[-1], last)] for r in rows]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    for r in rows:
        lines.append("  ".join(c + " " * (w - len(_plain(c))) for c, w in zip(r, widths)).rstrip())
    return "\n".join(clip(line, width) for line in lines)


def _clock(t: float) -> str:
    """A wall-clock stamp as the local time of day, to the tenth of a second."""
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 10) % 10}"


def render(
    messages: Iterable[Any],
    now: float,
    colour: bool = False,
    *,
    width: int | None = None,
    worst_first: bool = False,
    times: bool = False,
    robot_notes: Mapping[str, str] | None = None,
) -> str:
    """The readable form of replies: one table for estimates, one for robots, one line for the fleet.

    ``width`` cuts every line to that many characters (the messages first);
    ``worst_first`` orders robots and components by level (ERROR, STALE,
    WARN, OK), then by p_failure, instead of by name; ``times`` adds the
    time stamp of each estimate (a ``?history`` query answers several per
    component); ``robot_notes`` adds a note to a robot's row (e.g. its agent left).
    """
    messages = list(messages)
    if worst_first:
        def order(m: Any) -> tuple:
            return (LEVEL_RANK.get(m.level, -1), -m.p_failure, m.robot, getattr(m, "component", ""), m.t)
    else:
        def order(m: Any) -> tuple:
            return (m.robot, getattr(m, "component", ""), m.t)
    estimates = sorted((m for m in messages if isinstance(m, Estimate)), key=order)
    robots = sorted((m for m in messages if isinstance(m, RobotState)), key=order)
    fleets = [m for m in messages if isinstance(m, FleetState)]
    notes = robot_notes or {}
    out = []
    if fleets:
        f = fleets[-1]
        out.append(clip(
            f"fleet: {_colour(f.level, colour)}  p_failure {f.p_failure:.3f}  expected failed robots "
            f"{f.expected_failed:.2f}  ({len(f.robots) + f.omitted} robots)", width
        ))
    if robots:
        header = ["ROBOT", "LEVEL", "P_FAILURE", "FAILED", "STALE"]
        rows = [
            [r.robot, _colour(r.level, colour), f"{r.p_failure:.3f}", ",".join(r.failed) or "-", ",".join(r.stale) or "-"]
            for r in robots
        ]
        if any(r.robot in notes for r in robots):
            header.append("NOTE")
            rows = [[*row, notes.get(r.robot, "")] for row, r in zip(rows, robots)]
        out.append(_table(rows, header, width))
    if estimates:
        header = ["ROBOT", "COMPONENT", *(["TIME"] if times else []),
                  "LEVEL", "DIAGNOSIS", "P_FAILURE", "EVIDENCE AGE", "MESSAGE"]
        rows = [
            [
                e.robot,
                e.component,
                *([_clock(e.t)] if times else []),
                _colour(e.level, colour),
                e.diagnosis,
                f"{e.p_failure:.3f}",
                _age(now, e.evidence_t),
                e.message,
            ]
            for e in estimates
        ]
        out.append(_table(rows, header, width))
    return "\n\n".join(out) if out else "(no replies)"


def has_data(messages: Iterable[Any]) -> bool:
    """Is any of ``messages`` an estimate, a robot state or the fleet's (not an error or other bytes)?"""
    return any(isinstance(m, (Estimate, RobotState, FleetState)) for m in messages)


def query(session: Any, selector: str | Sequence[str], timeout: float = 2.0) -> list[tuple[str, Any]]:
    """All replies to a get, decoded (blocking: call from a thread in async code).

    Several selectors are asked at once, so the wait is one ``timeout``, not one each.
    """
    out = []
    selectors = [selector] if isinstance(selector, str) else list(selector)
    # no consolidation: a ?history=N query answers N samples on the same key
    pending = [session.get(s, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE) for s in selectors]
    for reply in (r for replies in pending for r in replies):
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
def key_selector(text: str) -> str:
    """An argument type: a zenoh selector (a key expression, maybe ``?parameters``), refused naming it."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"empty key expression: give one, {_EXAMPLES}")
    try:
        zenoh.Selector(text)
    except zenoh.ZError as exc:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a key expression: {transport.zenoh_reason(exc)}; {_EXAMPLES}"
        ) from None
    return text


def _no_data(selector: str) -> str:
    """Why a query may have had no answer, for the message of ``qbfd get``."""
    key_expr = zenoh.Selector(selector).key_expr
    if not key_expr.intersects(zenoh.KeyExpr(f"{keys.PREFIX}/**")):
        return f"it matches no qbfd key; {_EXAMPLES}"
    return "is `qbfd diagnoser` running, connected to the same router, and has it seen that robot or component?"


def add_get_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("selector", type=key_selector,
                        help="key expression, e.g. 'qbfd/r1/*/estimate' or 'qbfd/r1/planner/estimate?history=10'")
    parser.add_argument("--json", action="store_true", help="one JSON object per reply")
    parser.add_argument("--timeout", type=seconds, default=2.0, metavar="S", help="seconds to wait for replies (default 2)")
    transport.add_arguments(parser)


def run_get(args: argparse.Namespace) -> int:
    session = transport.session_from_args(args)
    try:
        replies = query(session, args.selector, args.timeout)
    finally:
        session.close()
    messages = [m for _, m in replies]
    if args.json:
        for key, msg in replies:
            print(_to_json(key, msg))
    else:
        if has_data(messages):
            print(render(messages, time.time(), colour=sys.stdout.isatty(), times=True))
        for key, msg in replies:  # what is not a qbfd message: an error reply, or other bytes
            if not has_data([msg]):
                print(f"error reply: {msg}" if key == "<error>" else f"{key}: {msg}")
    if has_data(messages):
        return 0
    why = "the replies above are no estimate, robot or fleet state" if replies else f"no replies: {_no_data(args.selector)}"
    print(f"qbfd get: no data for {args.selector!r}; {why}", file=sys.stderr)
    return 1


# ----------------------------------------------------------------- watch
class WatchView:
    """What ``qbfd watch`` shows: the latest messages, whether the diagnoser is there, which agents left.

    Pure: fed messages and liveliness changes with the monotonic time they
    arrived, it renders a frame for a given width. The diagnoser counts as
    gone when its liveliness token left (or none was ever seen and nothing
    came), and as silent when nothing came for ``silent_after`` s, raised to
    three times the longest of the recent gaps between arrivals (a diagnoser
    with a long slice publishes seldom).

    Parameters
    ----------
    started:
        When watching started (monotonic s).
    silent_after:
        Seconds without any message after which the frame says "no update".
    """

    def __init__(self, started: float, silent_after: float = 5.0) -> None:
        self.started = started
        self.silent_after = silent_after
        #: latest message per key
        self.latest: dict[str, Any] = {}
        #: when the last message arrived (monotonic s), None before the first
        self.arrived: float | None = None
        self._gaps: deque[float] = deque(maxlen=10)
        #: the diagnoser's token: True present, False seen leaving, None never seen
        self.diagnoser: bool | None = None
        self._diagnoser_left: float | None = None
        #: the tokens present were asked for (a one-shot view): none for the diagnoser means none is there
        self.asked = False
        #: when the agent of each robot that left was seen leaving (monotonic s)
        self.agents_left: dict[str, float] = {}
        #: the routers this view's session is connected to, and since when it has none (monotonic s)
        self.routers: set[str] = set()
        self._router_lost: float | None = None

    def add(self, key: str, msg: Any, now: float) -> None:
        """A message on ``key`` arrived at ``now``."""
        self.latest[key] = msg
        if self.arrived is not None and now > self.arrived:
            self._gaps.append(now - self.arrived)
        self.arrived = now

    def token(self, key: str, present: bool, now: float) -> None:
        """A liveliness token (the diagnoser's or an agent's) appeared or left at ``now``."""
        if key == keys.DIAGNOSER_KEY:
            self.diagnoser = present
            self._diagnoser_left = None if present else now
            return
        try:
            parsed = keys.parse_key(key)
        except InvalidNameError:
            return
        if parsed.kind == "agent" and parsed.robot is not None:
            if present:
                self.agents_left.pop(parsed.robot, None)
            else:
                self.agents_left[parsed.robot] = now

    def router(self, zid: str, connected: bool, now: float) -> None:
        """The connection to router ``zid`` opened or closed at ``now``."""
        had = bool(self.routers)
        (self.routers.add if connected else self.routers.discard)(zid)
        if had and not self.routers:
            self._router_lost = now
        elif self.routers:
            self._router_lost = None

    def status(self, now: float) -> str:
        """One line: is the router there, is the diagnoser, and how old is what is shown."""
        limit = max([self.silent_after, *(3.0 * g for g in self._gaps)])
        age = None if self.arrived is None else max(0.0, now - self.arrived)
        shown = "" if age is None else f"; showing what it published {age:.0f} s ago"
        if self._router_lost is not None:
            # the diagnoser's token and every agent's left with the router: they say nothing of those
            return f"disconnected: no router for {max(0.0, now - self._router_lost):.0f} s{shown}"
        if self.diagnoser is False:
            assert self._diagnoser_left is not None
            return f"diagnoser gone: it left {max(0.0, now - self._diagnoser_left):.0f} s ago{shown}"
        if age is None:
            waited = max(0.0, now - self.started)
            if self.diagnoser is None and (self.asked or waited > limit):
                heard = "no token, no replies" if self.asked else f"nothing heard for {waited:.0f} s"
                return f"diagnoser gone or not started: {heard}"
            return "waiting for the diagnoser"
        if age > limit:
            why = " (its liveliness token is still there: stuck, or its messages are lost)" if self.diagnoser else ""
            return f"no update for {age:.0f} s{why}"
        return f"diagnoser up, last update {age:.1f} s ago"

    def robot_notes(self, now: float) -> dict[str, str]:
        """A note for each robot whose agent was seen leaving, or that the fleet no longer lists."""
        fleet = self.latest.get(keys.FLEET_KEY)
        notes = {}
        for msg in self.latest.values():
            if not isinstance(msg, RobotState):
                continue
            # a fleet too large for one message does not list every robot: then absence says nothing
            if isinstance(fleet, FleetState) and not fleet.omitted and msg.robot not in fleet.robots:
                notes[msg.robot] = "left: no longer in the fleet"
            elif msg.robot in self.agents_left:
                notes[msg.robot] = f"left: its agent went {max(0.0, now - self.agents_left[msg.robot]):.0f} s ago"
        return notes

    def has_data(self) -> bool:
        return has_data(self.latest.values())

    def frame(self, now: float, wall: float, width: int | None = None, colour: bool = False) -> str:
        """The whole frame at monotonic ``now`` (wall clock ``wall``), cut to ``width`` characters."""
        head = clip(f"{time.strftime('%H:%M:%S', time.localtime(wall))}  qbfd watch  {self.status(now)}", width)
        body = render(self.latest.values(), wall, colour, width=width, worst_first=True,
                      robot_notes=self.robot_notes(now))
        return f"{head}\n\n{body}"


def add_watch_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="*", help="only this robot (default all)")
    parser.add_argument("--period", type=seconds, default=1.0, metavar="S", help="refresh period in seconds (default 1)")
    parser.add_argument("--once", action="store_true", help="print one frame and exit (status 1 if no data)")
    transport.add_arguments(parser)


def _width() -> int:
    return shutil.get_terminal_size().columns


def run_watch(args: argparse.Namespace) -> int:
    keys.validate_name(args.robot, "robot") if args.robot != "*" else None
    view = WatchView(time.monotonic())
    lock = threading.Lock()

    def remember(sample: Any) -> None:
        key = str(sample.key_expr)
        msg = decode_reply(key, sample.payload.to_bytes())
        with lock:
            view.add(key, msg, time.monotonic())

    def liveliness(sample: Any) -> None:
        with lock:
            view.token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.monotonic())

    def transport_event(event: Any) -> None:
        if event.transport.whatami == zenoh.WhatAmI.ROUTER:
            with lock:
                view.router(str(event.transport.zid), event.kind == zenoh.SampleKind.PUT, time.monotonic())

    session = transport.session_from_args(args)
    try:
        agents = keys.ALL_AGENTS if args.robot == "*" else keys.agent_key(args.robot)
        subs = [
            session.info.declare_transport_events_listener(transport_event, history=True),
            session.declare_subscriber(f"{keys.PREFIX}/{args.robot}/*/estimate", remember),
            session.declare_subscriber(f"{keys.PREFIX}/{args.robot}/state", remember),
            session.declare_subscriber(keys.FLEET_KEY, remember),
            session.liveliness().declare_subscriber(keys.DIAGNOSER_KEY, liveliness, history=True),
            session.liveliness().declare_subscriber(agents, liveliness, history=True),
        ]
        # leaf patterns: what an access control list lets a viewer ask (deploy/zenoh/secure)
        selectors = [f"{keys.PREFIX}/{args.robot}/*/estimate", f"{keys.PREFIX}/{args.robot}/state"]
        for key, msg in query(session, selectors + ([keys.FLEET_KEY] if args.robot == "*" else [])):
            if has_data([msg]):
                with lock:
                    view.add(key, msg, time.monotonic())
        if args.once:
            # the subscribers' history may not have come yet: ask for the tokens present now
            for token in (keys.DIAGNOSER_KEY, agents):
                for reply in session.liveliness().get(token, timeout=2.0):
                    if reply.ok is not None:
                        with lock:
                            view.token(str(reply.ok.key_expr), True, time.monotonic())
            view.asked = True
        while True:
            with lock:
                frame = view.frame(time.monotonic(), time.time(), _width(), colour=sys.stdout.isatty())
            if args.once:
                print(frame)
                break
            sys.stdout.write("\033[H\033[2J" + frame + "\n")
            sys.stdout.flush()
            time.sleep(args.period)  # a display refresh, not synchronisation
        for s in subs:
            s.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    if args.once and not view.has_data():
        print("qbfd watch: no data: no estimate, robot or fleet state came; is `qbfd diagnoser` running, "
              "connected to the same router?", file=sys.stderr)
        return 1
    return 0
