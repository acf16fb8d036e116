"""A small inventory service as a plain ASGI application, served by uvicorn in the workload suite.

Endpoints of normal operation: ``GET /health``, ``GET /items/<id>``,
``POST /items`` (JSON), ``GET /search?q=<code>``, ``POST /reports`` (a
large report computed in a worker thread: legitimately busy).

It carries the kinds of bugs asyncio services really have, each reached
through an ordinary request:

* ``POST /admin/reindex``: a synchronous lock taken on the event loop while a
  worker thread that holds it waits for the loop: a lock-order deadlock that
  never ends;
* ``GET /search`` validates the code with a regular expression that
  backtracks catastrophically on a long code that does not match: the event
  loop runs it for hours;
* ``GET /export?notify=1`` starts a thread that waits for an acknowledgement
  from a notifier that never comes: a thread (and memory) leak, one per
  request, until ``POST /admin/notifier`` brings the notifier back.
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
from typing import Any, Awaitable, Callable
from urllib.parse import parse_qs

ITEMS = 10_000
#: Codes are words of letters and digits joined by dashes. Nested quantifiers:
#: a long code with a bad last character takes exponential time.
CODE = re.compile(r"^([a-z0-9]+-?)+$")

_items: dict[int, dict[str, Any]] = {i: {"id": i, "name": f"item-{i}", "stock": i % 97} for i in range(ITEMS)}
_index_lock = threading.Lock()
_notifier_up = threading.Event()
_waiting: list[threading.Thread] = []

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


async def _reply(send: Send, status: int, body: Any) -> None:
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]})
    await send({"type": "http.response.body", "body": data})


async def _body(receive: Receive) -> bytes:
    chunks = []
    while True:
        message = await receive()
        chunks.append(message.get("body", b""))
        if not message.get("more_body"):
            return b"".join(chunks)


def _report(rows: int) -> dict[str, float]:
    """A CPU-heavy aggregate over the inventory (runs in a worker thread)."""
    total = 0.0
    for r in range(rows):
        item = _items[r % ITEMS]
        total += (item["stock"] * 31 + r) % 1013 / 7.0
    return {"rows": rows, "total": total}


def _await_ack(buffer: bytes) -> None:
    _notifier_up.wait()  # the bug: no timeout, so a notifier that is down keeps every export thread
    del buffer


async def _reindex() -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    handed_over = threading.Event()

    async def install() -> None:
        pass

    def rebuild() -> None:
        with _index_lock:
            handed_over.set()
            # hand the new index to the loop and wait until it is installed
            asyncio.run_coroutine_threadsafe(install(), loop).result()

    loop.run_in_executor(None, rebuild)
    handed_over.wait()
    with _index_lock:  # a blocking lock on the loop: the worker that holds it waits for the loop
        return {"reindexed": len(_items)}


async def app(scope: Scope, receive: Receive, send: Send) -> None:
    """The ASGI entry point."""
    if scope["type"] == "lifespan":
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return
    if scope["type"] != "http":
        return
    method, path = scope["method"], scope["path"]
    query = parse_qs(scope.get("query_string", b"").decode())
    if path == "/health":
        await _reply(send, 200, {"status": "ok", "waiting_exports": sum(t.is_alive() for t in _waiting)})
    elif path.startswith("/items/") and method == "GET":
        try:
            item = _items.get(int(path[len("/items/"):]))
        except ValueError:
            item = None
        await _reply(send, 200 if item else 404, item or {"error": "no such item"})
    elif path == "/items" and method == "POST":
        try:
            item = json.loads(await _body(receive))
            item_id = int(item["id"]) % ITEMS
        except (ValueError, KeyError, TypeError):
            await _reply(send, 400, {"error": "expected {\"id\": N, ...}"})
            return
        _items[item_id] = {**item, "id": item_id}
        await _reply(send, 201, {"id": item_id})
    elif path == "/search":
        q = query.get("q", [""])[0]
        if not CODE.match(q):
            await _reply(send, 400, {"error": "not a code"})
            return
        hits = [i for i in _items.values() if q in i.get("name", "")][:20]
        await _reply(send, 200, {"hits": hits})
    elif path == "/reports" and method == "POST":
        rows = min(int(query.get("rows", ["1000000"])[0]), 50_000_000)
        result = await asyncio.get_running_loop().run_in_executor(None, _report, rows)
        await _reply(send, 200, result)
    elif path == "/export":
        if query.get("notify", ["0"])[0] == "1" and not _notifier_up.is_set():
            t = threading.Thread(target=_await_ack, args=(bytes(256 * 1024),), daemon=True)
            t.start()
            _waiting.append(t)
        await _reply(send, 200, {"exported": len(_items)})
    elif path == "/admin/notifier" and method == "POST":
        _notifier_up.set()
        for t in _waiting:
            t.join()
        _waiting.clear()
        _notifier_up.clear()
        await _reply(send, 200, {"notifier": "up"})
    elif path == "/admin/reindex" and method == "POST":
        await _reply(send, 200, await _reindex())
    else:
        await _reply(send, 404, {"error": "not found"})
