"""Headless Chromium for tests: Debian's ``chromium``, installed by the set-up when missing, driven over DevTools.

The DevTools protocol is JSON over a WebSocket: :class:`Browser` starts
Chromium with ``--remote-debugging-port=0``, reads the port it chose from
``DevToolsActivePort`` in its profile folder, and talks to its one page.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import signal
import subprocess
import urllib.request
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from websockets.sync.client import connect

from tests.live import debian_tool, wait_for


def chromium_binary() -> str:
    """The path of ``chromium``, Debian's package installed by the set-up first when it is missing."""
    return debian_tool("chromium", "chromium")


class Browser:
    """One headless Chromium with one page, driven over the DevTools protocol (a context manager)."""

    def __init__(self, binary: str, profile: Path, width: int = 1400, height: int = 900):
        self.binary = binary
        self.profile = profile
        self.size = (width, height)
        self._ids = itertools.count(1)
        self.proc: subprocess.Popen | None = None
        self._closing = ExitStack()
        self.ws: Any = None

    def __enter__(self) -> "Browser":
        self.profile.mkdir(parents=True, exist_ok=True)
        active = self.profile / "DevToolsActivePort"
        active.unlink(missing_ok=True)  # a profile used before keeps the port of its last browser
        self.log = open(self.profile / "chromium.log", "w")
        self.proc = subprocess.Popen(
            [self.binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--no-first-run", "--no-default-browser-check", "--remote-debugging-port=0",
             "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self.profile}",
             f"--window-size={self.size[0]},{self.size[1]}", "about:blank"],
            stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        try:
            port = wait_for(lambda: active.exists() and active.read_text().split("\n")[0].strip(), 60,
                            "Chromium's DevToolsActivePort", interval=0.1)
            targets = wait_for(lambda: [t for t in self._json(port, "list") or () if t["type"] == "page"], 20,
                               "a page target", interval=0.1)
            self.ws = self._closing.enter_context(
                connect(targets[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=20)
            )
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    @staticmethod
    def _json(port: str, what: str) -> Any:
        """The DevTools HTTP endpoint's answer, or None while it does not answer yet."""
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/{what}", timeout=5) as r:
                return json.load(r)
        except OSError:
            return None

    def __exit__(self, *exc: Any) -> None:
        self._closing.close()
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log.close()

    def send(self, method: str, timeout: float = 30.0, **params: Any) -> dict[str, Any]:
        """One DevTools command and its result (events that come in between are skipped)."""
        call_id = next(self._ids)
        self.ws.send(json.dumps({"id": call_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=timeout))
            if msg.get("id") == call_id:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg["result"]

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-serialisable values)."""
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"in the page: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        data = self.send("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.chromium URL OUT.png``: a screenshot of a live page once ``--when`` holds in it.

    ``chromium --headless --screenshot`` shoots at the load event, before an
    event stream has delivered anything, and ``--virtual-time-budget`` never
    runs out while the stream is open; this waits for the page's own state
    instead, then takes the same capture over DevTools.
    """
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(prog="python -m tests.chromium", description=main.__doc__.split("\n")[0])
    parser.add_argument("url")
    parser.add_argument("out", type=Path)
    parser.add_argument("--when", default="document.querySelectorAll('tr.component').length > 0",
                        help="JavaScript expression to wait for (default: the page shows a component)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for --when (default 300)")
    parser.add_argument("--size", default="1400x900", help="window size WIDTHxHEIGHT (default 1400x900)")
    args = parser.parse_args(argv)
    width, height = (int(x) for x in args.size.split("x"))
    with tempfile.TemporaryDirectory() as profile, Browser(chromium_binary(), Path(profile), width, height) as page:
        page.navigate(args.url)
        wait_for(lambda: page.evaluate(args.when), args.timeout, args.when, interval=0.5)
        page.screenshot(args.out)
    print(f"{args.out}: {args.url} at {width}x{height}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
