"""``qbfd web``'s server: zenoh in, HTTP and server-sent events out, on one asyncio loop.

Zenoh delivers estimates, robot and fleet states, and the diagnoser's
liveliness token, on its own threads; their callbacks only append the raw
bytes, with the time they arrived, to a bounded deque. Every
``push_period`` the loop decodes what came, folds it into the
:class:`~qbfd.web.board.Board` and sends one ``update`` event with what
changed to every connected page, so a burst of estimates costs one event per
page, not one per estimate. A ``status`` event (is the diagnoser alive) goes
out every second and whenever it changes; it also tells a page that the
server itself is still there.

HTTP is the standard library's asyncio streams: one request per connection,
``GET`` only, and the few routes of :data:`ROUTES`. A page that cannot keep
up (its queue of events is full, or a write blocks for ``WRITE_TIMEOUT`` s) is
disconnected; its ``EventSource`` reconnects and starts again from a fresh
snapshot, so a slow browser never holds memory here or delays the others.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Callable

import zenoh

from qbfd.common import keys
from qbfd.common.client import decode_reply, query
from qbfd.common.schema import Estimate
from qbfd.web.board import Board

log = logging.getLogger("qbfd.web")

#: URL path -> (packaged file, content type).
ROUTES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}
#: What the page subscribes to: everything the diagnoser publishes for it.
SUBSCRIPTIONS = (keys.ALL_ESTIMATES, keys.ALL_STATES, keys.FLEET_KEY)

MAX_REQUEST_HEAD = 8 * 1024
REQUEST_TIMEOUT = 10.0
WRITE_TIMEOUT = 10.0
MAX_PAGES = 64  # event streams at once; one more is answered 503
EVENTS_PER_PAGE = 256  # queued events a page may fall behind by before it is disconnected
INTAKE_LIMIT = 100_000  # samples waiting for the loop; beyond, the oldest are dropped (and counted)
STATUS_PERIOD = 1.0

_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed", 503: "Service Unavailable"}
_SECURITY_HEADERS = (
    "X-Content-Type-Options: nosniff\r\n"
    "Content-Security-Policy: default-src 'self'; img-src 'self' data:\r\n"
    "Referrer-Policy: no-referrer\r\n"
)


def static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files from the package data: URL path -> (body, content type)."""
    folder = resources.files("qbfd.web") / "static"
    return {path: ((folder / name).read_bytes(), ctype) for path, (name, ctype) in ROUTES.items()}


def sse_event(name: str, data: Any) -> bytes:
    """One server-sent event; JSON on a single ``data:`` line (json.dumps never emits a newline)."""
    return f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


@dataclass(eq=False)  # compared and hashed by identity: pages are kept in a set
class _Page:
    """One connected event stream: the events waiting for it."""

    events: deque[bytes] = field(default_factory=deque)
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    dropped: bool = False

    def push(self, event: bytes) -> None:
        if len(self.events) >= EVENTS_PER_PAGE:
            self.dropped = True  # fallen too far behind: it reconnects and gets a snapshot
        else:
            self.events.append(event)
        self.ready.set()


class WebServer:
    """The board, its zenoh intake, and the pages it pushes to.

    ``session`` may be None (tests feed :meth:`intake` directly); the server
    does not close it.
    """

    def __init__(
        self,
        board: Board,
        session: Any = None,
        push_period: float = 0.5,
        history: int = 300,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.board = board
        self.session = session
        self.push_period = push_period
        self.history = history
        self.clock = clock
        self.files = static_files()
        self.pages: set[_Page] = set()
        self.intake_dropped = 0
        self.history_loads = 0  # answered ?history queries: at start, and after each return of the diagnoser
        self.pushed_state: str | None = None  # the diagnoser's state the pages were last told
        self._intake: deque[tuple[float, str, bytes | None]] = deque(maxlen=INTAKE_LIMIT)  # None: the token left
        self._server: asyncio.AbstractServer | None = None
        self._declared: list[Any] = []
        self._tasks: list[asyncio.Task] = []
        self._stopping = False
        self._handlers: set[asyncio.Task] = set()  # requests being served, finished before run() returns

    # --------------------------------------------------------- zenoh side
    def intake(self, key: str, payload: bytes | None, arrived: float | None = None) -> None:
        """Runs on zenoh's threads: a bounded append, nothing else (on the diagnoser's token key: b"" it is
        there, None it left)."""
        if len(self._intake) == INTAKE_LIMIT:
            self.intake_dropped += 1
        self._intake.append((self.clock() if arrived is None else arrived, key, payload))

    def _on_sample(self, sample: Any) -> None:
        self.intake(str(sample.key_expr), sample.payload.to_bytes())

    def _on_token(self, sample: Any) -> None:
        self.intake(str(sample.key_expr), b"" if sample.kind == zenoh.SampleKind.PUT else None)

    def _fold_intake(self) -> None:
        while self._intake:
            arrived, key, payload = self._intake.popleft()
            if key == keys.DIAGNOSER_KEY:
                self.board.diagnoser_token(payload is not None, arrived)
            elif payload is not None:
                self.board.apply(decode_reply(key, payload), arrived)

    async def load_history(self) -> None:
        """Ask the diagnoser for the latest states and the past estimates (``?history=N``), then resend snapshots.

        The query blocks, so it runs on a thread; live samples keep arriving
        meanwhile and the board merges both by their stamps.
        """
        if self.session is None:
            return
        # one selector per subscription, leaf patterns: what an access control list lets a viewer ask
        selectors = [f"{k}?history={self.history}" for k in SUBSCRIPTIONS]
        try:
            replies = await asyncio.to_thread(query, self.session, selectors, 5.0)
        except Exception as exc:  # the page still fills from the live samples
            log.warning("history query %s failed: %s", ", ".join(selectors), exc)
            return
        arrived = self.clock()
        past = [m for _, m in replies if isinstance(m, Estimate)]
        self._fold_intake()
        self.board.merge_history(past)
        for _, msg in replies:
            if not isinstance(msg, Estimate):
                self.board.apply(msg, arrived)  # a reply is as fresh as a sample
        self.history_loads += 1
        log.info("history: %d past estimates of %d components", len(past), len({(e.robot, e.component) for e in past}))
        self.board.take_changes()  # every page gets all of it in the snapshot below
        self._broadcast_snapshots()

    # ------------------------------------------------------------ pushing
    def _broadcast(self, event: bytes) -> None:
        for page in list(self.pages):
            page.push(event)

    def _broadcast_snapshots(self) -> None:
        event = sse_event("snapshot", self.board.snapshot(self.clock()))
        self._broadcast(event)

    async def _pump(self) -> None:
        next_status = 0.0
        while True:
            await asyncio.sleep(self.push_period)  # the push cadence, not synchronisation
            self._fold_intake()
            changes = self.board.take_changes()
            if changes is not None:
                self._broadcast(sse_event("update", changes))
            now = self.clock()
            status = self.board.diagnoser_status(now)
            if status["state"] != self.pushed_state or now >= next_status:
                status["intake_dropped"] = self.intake_dropped
                self._broadcast(sse_event("status", status))
                next_status = now + STATUS_PERIOD
                if self.pushed_state in ("gone", "silent") and status["state"] == "alive":
                    # back after a gap (restart, router outage): fill the series it missed
                    self._tasks.append(asyncio.create_task(self.load_history()))
                self.pushed_state = status["state"]

    # --------------------------------------------------------------- HTTP
    async def _respond(self, writer: asyncio.StreamWriter, status: int, body: bytes, ctype: str) -> None:
        head = (
            f"HTTP/1.1 {status} {_REASONS[status]}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
            f"Cache-Control: no-cache\r\nConnection: close\r\n{_SECURITY_HEADERS}\r\n"
        )
        writer.write(head.encode() + body)
        await asyncio.wait_for(writer.drain(), WRITE_TIMEOUT)

    async def _stream(self, writer: asyncio.StreamWriter) -> None:
        page = _Page()
        # registered and given its snapshot with no await in between: every
        # update it gets afterwards is newer than its snapshot
        self.pages.add(page)
        page.push(b"retry: 2000\n\n")
        page.push(sse_event("snapshot", self.board.snapshot(self.clock())))
        try:
            writer.write(
                b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-cache\r\n"
                b"Connection: close\r\n" + _SECURITY_HEADERS.encode() + b"\r\n"
            )
            while not page.dropped:
                await page.ready.wait()
                page.ready.clear()
                while page.events and not page.dropped:
                    writer.write(page.events.popleft())
                await asyncio.wait_for(writer.drain(), WRITE_TIMEOUT)
            if not self._stopping:
                log.info("an event stream fell behind and was closed (it reconnects)")
        finally:
            self.pages.discard(page)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT)
                method, target, _version = head.split(b"\r\n", 1)[0].decode("latin-1").split(" ")
            except (asyncio.LimitOverrunError, asyncio.IncompleteReadError, asyncio.TimeoutError, ValueError):
                await self._respond(writer, 400, b"bad request\n", "text/plain")
                return
            path = target.split("?", 1)[0]
            if method != "GET":
                await self._respond(writer, 405, b"only GET\n", "text/plain")
            elif path == "/events":
                if len(self.pages) >= MAX_PAGES:
                    await self._respond(writer, 503, b"too many pages open\n", "text/plain")
                else:
                    await self._stream(writer)
            elif path == "/api/state":
                server = {"pages": len(self.pages), "intake_dropped": self.intake_dropped,
                          "history_loads": self.history_loads, "pushed_state": self.pushed_state}
                body = json.dumps({**self.board.snapshot(self.clock()), "server": server}).encode()
                await self._respond(writer, 200, body, "application/json")
            elif path in self.files:
                body, ctype = self.files[path]
                await self._respond(writer, 200, body, ctype)
            else:
                await self._respond(writer, 404, b"not found\n", "text/plain")
        except (ConnectionError, asyncio.TimeoutError):
            pass  # the browser went away or stopped reading
        except Exception:  # one bad connection never stops the server
            log.exception("while serving a request")
        finally:
            writer.close()
            self._handlers.discard(task)

    # ---------------------------------------------------------- lifecycle
    async def listen(self, host: str, port: int) -> tuple[str, int]:
        """Bind (OSError if the address is taken or not ours); returns the bound host and port."""
        self._server = await asyncio.start_server(self._handle, host, port, limit=MAX_REQUEST_HEAD)
        bound = self._server.sockets[0].getsockname()
        return bound[0], bound[1]

    async def run(self, stop: asyncio.Event) -> None:
        """Subscribe, load the history, push until ``stop`` is set."""
        if self.session is not None:
            self._declared = [self.session.declare_subscriber(k, self._on_sample) for k in SUBSCRIPTIONS]
            self._declared.append(
                self.session.liveliness().declare_subscriber(keys.DIAGNOSER_KEY, self._on_token, history=True)
            )
        self._tasks = [asyncio.create_task(self._pump()), asyncio.create_task(self.load_history())]
        try:
            await stop.wait()
        finally:
            for d in self._declared:
                d.undeclare()
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            self._stopping = True
            if self._server is not None:
                self._server.close()
            for page in list(self.pages):
                page.dropped = True
                page.ready.set()
            if self._handlers:
                # let every stream end by itself (a cancelled one is logged by asyncio as an error)
                await asyncio.wait(list(self._handlers), timeout=WRITE_TIMEOUT)
