"""uvicorn (PyPI) serving :mod:`qbfd.sim.workloads.asgi_app`: a Python asyncio web service."""

from __future__ import annotations

import http.client
import json
import random
import signal
import socket
import sys
from pathlib import Path

from qbfd.sim.workloads.base import CLIENT_TIMEOUT, Client, Program, Server, WorkloadError, loopback_port
from qbfd.sim.workloads.base import wait_until, write_pidfile

LEAK_RATE = 2.0  # leaked export threads per second
# A code that the service's validation pattern backtracks on for hours.
RUNAWAY_CODE = "a1" * 20 + "!"


class HttpClient(Client):
    def __init__(self, port: int, timeout: float | None = CLIENT_TIMEOUT):
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)

    def call(self, method: str, path: str, body: dict | None = None) -> int:
        data = json.dumps(body).encode() if body is not None else None
        headers = {"content-type": "application/json"} if data is not None else {}
        self.conn.request(method, path, body=data, headers=headers)
        response = self.conn.getresponse()
        response.read()
        return response.status

    def request(self, rng: random.Random) -> None:
        x = rng.random()
        if x < 0.7:
            self.call("GET", f"/items/{rng.randrange(10_000)}")
        elif x < 0.9:
            self.call("POST", "/items", {"id": rng.randrange(10_000), "name": f"item-{rng.randrange(10**6)}",
                                         "stock": rng.randrange(100)})
        else:
            self.call("GET", f"/search?q=item-{rng.randrange(100)}")

    def burst(self, rng: random.Random, n: int) -> None:
        for _ in range(n):
            self.call("GET", f"/items/{rng.randrange(10_000)}")

    def other_mode(self, rng: random.Random) -> None:
        # a stock-taking mode: writes and searches instead of reads
        if rng.random() < 0.5:
            self.call("POST", "/items", {"id": rng.randrange(10_000), "name": f"item-{rng.randrange(10**6)}",
                                         "stock": rng.randrange(100)})
        else:
            self.call("GET", f"/search?q=item-{rng.randrange(1000)}")

    def close(self) -> None:
        self.conn.close()


class UvicornService(Program):
    name = "uvicorn"
    kind = "Python asyncio web service: uvicorn (PyPI) serving a small inventory ASGI app of the suite"
    leak_rate = LEAK_RATE
    failures = ("deadlock", "endless_loop", "crash", "resource_leak")
    how = {
        "deadlock": "`POST /admin/reindex`: a blocking lock on the event loop held by a worker thread that waits for the loop; restarted at the end",
        "endless_loop": "`GET /search` with a code its validation regex backtracks on for hours; restarted at the end",
        "crash": "SIGABRT (an abort); restarted",
        "resource_leak": "`GET /export?notify=1` twice a second: each leaves a thread waiting for a notifier that is down; `POST /admin/notifier` at the end",
        "bulk_job": "`POST /reports`: a report over 20 million rows in a worker thread (the loop keeps serving)",
        "mode_change": "item reads replaced by writes and searches",
    }

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        self.server: Server | None = None

    @classmethod
    def setup(cls) -> None:
        try:
            import uvicorn  # noqa: F401  (a dev dependency of the repository)
        except ImportError:
            raise WorkloadError("uvicorn is not installed: pip install -e '.[dev]'") from None

    def log_path(self) -> Path:
        return self.run_dir / "uvicorn.log"

    def start(self) -> None:
        if not self.port:
            self.port = loopback_port()
        self.server = Server(
            self.name,
            [sys.executable, "-m", "uvicorn", "qbfd.sim.workloads.asgi_app:app", "--host", "127.0.0.1",
             "--port", str(self.port), "--no-server-header", "--timeout-graceful-shutdown", "2"],
            self.log_path(),
        )
        wait_until(self._healthy, 30.0, f"uvicorn on 127.0.0.1:{self.port}", server=self.server)
        write_pidfile(self.pidfile, self.server.pid)

    def _healthy(self) -> bool:
        c = HttpClient(self.port)
        try:
            return c.call("GET", "/health") == 200
        finally:
            c.close()

    def stop(self) -> None:
        self.stop_leak()
        if self.server is not None:
            self.server.stop(grace=3.0)

    def client(self, primary: bool = False) -> Client:
        return HttpClient(self.port)

    def bulk_job(self, rng: random.Random, deadline: float) -> None:
        c = HttpClient(self.port, timeout=120.0)
        try:
            c.call("POST", "/reports?rows=20000000")
        finally:
            c.close()

    def _fire(self, method: str, path: str) -> None:
        """Send a request whose reply never comes (the connection is left to the server)."""
        s = socket.create_connection(("127.0.0.1", self.port), timeout=CLIENT_TIMEOUT)
        s.sendall(f"{method} {path} HTTP/1.1\r\nhost: 127.0.0.1\r\ncontent-length: 0\r\n\r\n".encode())
        s.close()

    def inject(self, failure: str, rng: random.Random, deadline: float) -> None:
        if failure == "deadlock":
            self._fire("POST", "/admin/reindex")
        elif failure == "endless_loop":
            self._fire("GET", f"/search?q={RUNAWAY_CODE}")
        elif failure == "crash":
            assert self.server is not None
            self.server.kill_with(signal.SIGABRT)
        elif failure == "resource_leak":
            self.start_leak()
        else:
            raise ValueError(failure)

    def leak_once(self) -> None:
        c = HttpClient(self.port)
        try:
            c.call("GET", "/export?notify=1")
        finally:
            c.close()

    def recover(self, failure: str) -> None:
        if failure in ("deadlock", "endless_loop", "crash"):
            # nothing but a restart ends a stuck event loop; a supervisor's watchdog does that
            self.stop()
            self.start()
        elif failure == "resource_leak":
            self.stop_leak()
            c = HttpClient(self.port, timeout=30.0)
            try:
                c.call("POST", "/admin/notifier")
            finally:
                c.close()
