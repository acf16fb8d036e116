"""redis-server (Debian ``redis-server``): an in-memory key-value store, single-threaded event loop."""

from __future__ import annotations

import random
import threading
import time
from pathlib import Path

import redis

from qbfd.sim.workloads.base import (
    CLIENT_TIMEOUT,
    Client,
    Program,
    Server,
    ensure_debian,
    loopback_port,
    wait_until,
    write_pidfile,
)

KEYS = 10_000
IMPORT_KEYS = 1_000_000
LEAK_VALUE = 128 * 1024  # bytes per leaked key
LEAK_RATE = 4.0  # leaked keys per second: ~0.5 MiB/s
# A Lua script with a bug: it never ends (redis runs scripts on its only thread).
RUNAWAY_SCRIPT = "local n = 0 while true do n = n + 1 end"


class RedisClient(Client):
    def __init__(self, port: int):
        self.r = redis.Redis(
            host="127.0.0.1", port=port, socket_timeout=CLIENT_TIMEOUT, socket_connect_timeout=CLIENT_TIMEOUT,
            single_connection_client=True,
        )

    def request(self, rng: random.Random) -> None:
        key = f"user:{rng.randrange(KEYS)}"
        x = rng.random()
        if x < 0.6:
            self.r.get(key)
        elif x < 0.85:
            self.r.set(key, rng.randbytes(rng.randint(16, 512)))
        elif x < 0.95:
            self.r.incr(f"counter:{rng.randrange(100)}")
        else:
            self.r.hset(f"session:{rng.randrange(1000)}", mapping={"seen": time.time(), "page": rng.randrange(50)})

    def burst(self, rng: random.Random, n: int) -> None:
        pipe = self.r.pipeline(transaction=False)
        for _ in range(n):
            pipe.get(f"user:{rng.randrange(KEYS)}")
        pipe.execute()

    def other_mode(self, rng: random.Random) -> None:
        # a leaderboard and an activity feed instead of the cache traffic
        pipe = self.r.pipeline(transaction=False)
        pipe.zincrby("leaderboard", rng.randint(1, 100), f"player:{rng.randrange(5000)}")
        pipe.zrevrange("leaderboard", 0, 9, withscores=True)
        pipe.lpush("feed", rng.randbytes(200))
        pipe.ltrim("feed", 0, 999)
        pipe.execute()

    def close(self) -> None:
        self.r.close()


class RedisServer(Program):
    name = "redis"
    kind = "in-memory key-value store (Debian redis-server 7, one event-loop thread, jemalloc)"
    leak_rate = LEAK_RATE
    failures = ("deadlock", "endless_loop", "crash", "resource_leak")
    how = {
        "deadlock": "`DEBUG SLEEP <phase length>` from one client while the others keep sending: the server blocks in one command",
        "endless_loop": "`EVAL` of a Lua script that never ends (other clients get BUSY); ended with `SCRIPT KILL`",
        "crash": "`DEBUG SEGFAULT` (the server's crash report, then SIGSEGV); restarted on the same port",
        "resource_leak": "a client stores 128 KiB keys without expiry, 4 a second; deleted at the end",
        "bulk_job": "bulk import of 1,000,000 keys in pipelined `MSET`s of 1,000",
        "mode_change": "cache GET/SET traffic replaced by a leaderboard (sorted set) and a capped feed (list)",
    }

    binary: str = "redis-server"

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        self.data_dir = run_dir / "redis"
        self.server: Server | None = None
        self._failure_thread: threading.Thread | None = None
        self._leaked = 0

    @classmethod
    def setup(cls) -> None:
        cls.binary = ensure_debian("redis-server", ("redis-server",))

    def log_path(self) -> Path:
        return self.data_dir / "redis.log"

    def start(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        if not self.port:
            self.port = loopback_port()
        self.server = Server(
            self.name,
            [
                self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--protected-mode", "yes",
                "--dir", str(self.data_dir), "--logfile", str(self.log_path()), "--loglevel", "verbose",
                "--save", "", "--appendonly", "no", "--daemonize", "no",
                # DEBUG SLEEP / SEGFAULT provoke the failures; local connections only
                "--enable-debug-command", "local",
            ],
            self.data_dir / "stdout.log",
        )
        wait_until(self._ping, 20.0, f"redis-server on 127.0.0.1:{self.port}", server=self.server)
        write_pidfile(self.pidfile, self.server.pid)

    def stop(self) -> None:
        self.stop_leak()
        if self.server is not None:
            self.server.stop()

    def _ping(self) -> bool:
        r = self._admin()
        try:
            return bool(r.ping())
        finally:
            r.close()

    def _admin(self, timeout: float | None = CLIENT_TIMEOUT) -> redis.Redis:
        return redis.Redis(host="127.0.0.1", port=self.port, socket_timeout=timeout, single_connection_client=True)

    def client(self, primary: bool = False) -> Client:
        return RedisClient(self.port)

    def bulk_job(self, rng: random.Random, deadline: float) -> None:
        r = self._admin(timeout=30.0)
        try:
            value = rng.randbytes(100)
            for start in range(0, IMPORT_KEYS, 1000):
                if time.monotonic() >= deadline:
                    break
                r.mset({f"import:{i}": value for i in range(start, start + 1000)})
        finally:
            r.close()

    def inject(self, failure: str, rng: random.Random, deadline: float) -> None:
        if failure == "deadlock":
            seconds = max(1, round(deadline - time.monotonic()))
            self._in_thread(lambda: self._quiet(lambda r: r.execute_command("DEBUG", "SLEEP", seconds)))
        elif failure == "endless_loop":
            self._in_thread(lambda: self._quiet(lambda r: r.eval(RUNAWAY_SCRIPT, 0)))
        elif failure == "crash":
            self._quiet(lambda r: r.execute_command("DEBUG", "SEGFAULT"))
            assert self.server is not None
            self.server.proc.wait(60)  # its crash report first, then SIGSEGV; reaped here
        elif failure == "resource_leak":
            self.start_leak()
        else:
            raise ValueError(failure)

    def _quiet(self, command) -> None:
        r = self._admin(timeout=None)
        try:
            command(r)
        except redis.RedisError:
            pass  # the reply of a killed script, or none from a crashed server
        finally:
            r.close()

    def _in_thread(self, target) -> None:
        self._failure_thread = threading.Thread(target=target, name="redis-failure", daemon=True)
        self._failure_thread.start()

    def leak_once(self) -> None:
        self._leaked += 1
        self._quiet(lambda r: r.set(f"leak:{self._leaked}", b"x" * LEAK_VALUE))

    def recover(self, failure: str) -> None:
        if failure == "endless_loop":
            wait_until(lambda: self._quiet(lambda r: r.script_kill()) or True, 20.0, "SCRIPT KILL")
        elif failure == "crash":
            self.stop()
            self.start()
        elif failure == "resource_leak":
            self.stop_leak()
        if self._failure_thread is not None:
            self._failure_thread.join(60)
            self._failure_thread = None
        if failure == "resource_leak":
            r = self._admin(timeout=30.0)
            try:
                keys = list(r.scan_iter("leak:*", count=1000))
                for i in range(0, len(keys), 1000):
                    r.unlink(*keys[i : i + 1000])
            finally:
                r.close()
        wait_until(self._ping, 30.0, "redis-server to answer again")
