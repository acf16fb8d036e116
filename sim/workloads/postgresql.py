"""PostgreSQL (Debian ``postgresql``): a relational database; the watched process is one backend.

A database is many processes; the one a failure diagnosis is about here is
the backend that serves the workload's own persistent connection (found by
``pg_backend_pid()``, written to the pidfile the agent follows). Other
clients have backends of their own, and the server's log (every statement,
``log_min_duration_statement = 0``) is the log the agent counts.

PostgreSQL refuses to run as root: initdb and the server run as the
``postgres`` user the Debian package creates, so the run folder must be
reachable by that user.
"""

from __future__ import annotations

import os
import pwd
import random
import signal
import subprocess
import threading
from pathlib import Path

import psycopg

from qbfd.sim.workloads.base import Client, Program, Server, WorkloadError, ensure_debian, loopback_port
from qbfd.sim.workloads.base import wait_until, write_pidfile

ACCOUNTS = 10_000
IMPORT_ROWS = 2_000_000
LEAK_RATE = 4.0  # statements prepared (and never deallocated) per second
USER = "postgres"
# A function with a bug: its loop has no exit.
RUNAWAY = "DO $$ DECLARE n bigint := 0; BEGIN LOOP n := n + 1; END LOOP; END $$"


class PgClient(Client):
    def __init__(self, conn: psycopg.Connection, owned: bool):
        self.conn = conn
        self.owned = owned

    def request(self, rng: random.Random) -> None:
        x = rng.random()
        account = rng.randrange(ACCOUNTS)
        if x < 0.5:
            self.conn.execute("SELECT balance FROM accounts WHERE id = %s", (account,)).fetchone()
        elif x < 0.8:
            self.conn.execute("UPDATE accounts SET balance = balance + %s WHERE id = %s", (rng.randint(-50, 50), account))
        else:
            self.conn.execute("INSERT INTO events (account, payload) VALUES (%s, %s)", (account, "x" * rng.randint(10, 200)))

    def burst(self, rng: random.Random, n: int) -> None:
        with self.conn.pipeline():
            for _ in range(n):
                self.conn.execute("SELECT balance FROM accounts WHERE id = %s", (rng.randrange(ACCOUNTS),))

    def other_mode(self, rng: random.Random) -> None:
        # a reporting mode: aggregates over the table instead of point queries
        self.conn.execute("SELECT count(*), sum(balance), avg(balance) FROM accounts WHERE id %% 7 = %s",
                          (rng.randrange(7),)).fetchone()

    def close(self) -> None:
        if self.owned:
            self.conn.close()


class Postgresql(Program):
    name = "postgresql"
    kind = "relational database (Debian PostgreSQL 15); the backend of the workload's persistent connection is watched"
    leak_rate = LEAK_RATE
    failures = ("deadlock", "endless_loop", "crash", "resource_leak")
    how = {
        "deadlock": "another session holds `LOCK TABLE accounts IN ACCESS EXCLUSIVE MODE`: the watched backend waits on the lock while clients keep sending; the lock holder rolls back at the end",
        "endless_loop": "a `DO` block whose loop never exits, on the watched connection; `pg_cancel_backend` at the end",
        "crash": "SIGSEGV to the watched backend (the postmaster then restarts every backend); the workload reconnects at the end",
        "resource_leak": "the watched connection prepares statements with large parameter lists and never deallocates them, 4 a second; `DEALLOCATE ALL` at the end",
        "bulk_job": "`INSERT ... SELECT` of 2 million rows, an index and `ANALYZE` on the watched connection",
        "mode_change": "point reads and updates replaced by aggregate queries over the table",
    }

    binaries: dict[str, str] = {}

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        self.data_dir = run_dir / "postgresql"
        self.server: Server | None = None
        self.main: psycopg.Connection | None = None
        self._locker: psycopg.Connection | None = None
        self._failure_thread: threading.Thread | None = None
        self._leaked = 0

    @classmethod
    def setup(cls) -> None:
        for tool in ("postgres", "initdb"):
            cls.binaries[tool] = ensure_debian("postgresql", (f"/usr/lib/postgresql/*/bin/{tool}",))

    def log_path(self) -> Path:
        return self.run_dir / "postgresql.log"

    def _as_postgres(self) -> dict[str, object]:
        try:
            entry = pwd.getpwnam(USER)
        except KeyError:
            raise WorkloadError(f"user {USER!r} is missing (the Debian postgresql package creates it)") from None
        return {"user": entry.pw_uid, "group": entry.pw_gid, "extra_groups": [], "cwd": str(self.data_dir)}

    def start(self) -> None:
        if not self.port:
            self.port = loopback_port()
        as_user = self._as_postgres()
        if not (self.data_dir / "PG_VERSION").exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            os.chown(self.data_dir, as_user["user"], as_user["group"])  # type: ignore[arg-type]
            os.chmod(self.data_dir, 0o700)
            self._check_reachable()
            result = subprocess.run(
                [self.binaries["initdb"], "-D", str(self.data_dir), "-U", USER, "-A", "trust", "-E", "UTF8",
                 "--no-sync", "--no-instructions"],
                capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL, **as_user,  # type: ignore[arg-type]
            )
            if result.returncode != 0:
                raise WorkloadError(f"initdb failed: {result.stderr.strip()[-300:]}")
        self.server = Server(
            self.name,
            [self.binaries["postgres"], "-D", str(self.data_dir), "-p", str(self.port),
             "-c", "listen_addresses=127.0.0.1", "-c", f"unix_socket_directories={self.data_dir}",
             "-c", "fsync=off", "-c", "synchronous_commit=off", "-c", "full_page_writes=off",
             "-c", "max_connections=40", "-c", "shared_buffers=64MB",
             "-c", "log_min_duration_statement=0", "-c", "log_line_prefix=%m [%p] "],
            self.log_path(),
            **as_user,
        )
        wait_until(self._connect_main, 60.0, f"postgres on 127.0.0.1:{self.port}", server=self.server)
        assert self.main is not None
        with self.main.cursor() as cur:
            cur.execute("CREATE TABLE IF NOT EXISTS accounts (id int PRIMARY KEY, balance bigint NOT NULL)")
            cur.execute("INSERT INTO accounts SELECT g, 1000 FROM generate_series(0, %s) g ON CONFLICT DO NOTHING",
                        (ACCOUNTS - 1,))
            cur.execute("CREATE TABLE IF NOT EXISTS events (id bigserial PRIMARY KEY, account int, "
                        "ts timestamptz DEFAULT now(), payload text)")
            cur.execute("CREATE TABLE IF NOT EXISTS import (id bigint, code text)")

    def _check_reachable(self) -> None:
        """postgres must be able to reach its data directory: every parent searchable by others."""
        for parent in self.data_dir.resolve().parents:
            if not os.stat(parent).st_mode & 0o001:
                raise WorkloadError(
                    f"PostgreSQL runs as user {USER!r} and cannot reach {self.data_dir}: {parent} is not "
                    f"searchable by other users (chmod o+x it, or choose another --out folder)"
                )

    def _connect(self) -> psycopg.Connection:
        return psycopg.connect(host="127.0.0.1", port=self.port, user=USER, dbname="postgres", autocommit=True,
                               connect_timeout=5)

    def _connect_main(self) -> bool:
        self.main = self._connect()
        write_pidfile(self.pidfile, self.main.info.backend_pid)
        return True

    def stop(self) -> None:
        self.stop_leak()
        for conn in (self.main, self._locker):
            if conn is not None:
                try:
                    conn.close()
                except Exception:
                    pass
        self.main = self._locker = None
        if self.server is not None:
            self.server.stop(grace=10.0)

    def client(self, primary: bool = False) -> Client:
        if primary:
            if self.main is None or self.main.closed:
                raise WorkloadError("the workload's connection is down")
            return PgClient(self.main, owned=False)
        return PgClient(self._connect(), owned=True)

    def bulk_job(self, rng: random.Random, deadline: float) -> None:
        if self.main is None:
            return
        with self.main.cursor() as cur:
            cur.execute("TRUNCATE import")
            cur.execute("INSERT INTO import SELECT g, md5(g::text) FROM generate_series(1, %s) g", (IMPORT_ROWS,))
            cur.execute("CREATE INDEX IF NOT EXISTS import_code ON import (code)")
            cur.execute("ANALYZE import")
            cur.execute("DROP INDEX import_code")
            cur.execute("TRUNCATE import")

    def _backend_pid(self) -> int:
        assert self.main is not None
        return self.main.info.backend_pid

    def inject(self, failure: str, rng: random.Random, deadline: float) -> None:
        if failure == "deadlock":
            self._locker = psycopg.connect(host="127.0.0.1", port=self.port, user=USER, dbname="postgres")
            self._locker.execute("LOCK TABLE accounts IN ACCESS EXCLUSIVE MODE")  # held until rollback
        elif failure == "endless_loop":
            main = self.main
            assert main is not None
            self._failure_thread = threading.Thread(target=self._quiet, args=(main, RUNAWAY), daemon=True)
            self._failure_thread.start()
        elif failure == "crash":
            pid = self._backend_pid()
            old, self.main = self.main, None  # the workload does not reconnect until the phase ends
            os.kill(pid, signal.SIGSEGV)
            if old is not None:
                old.close()
        elif failure == "resource_leak":
            self.start_leak()
        else:
            raise ValueError(failure)

    @staticmethod
    def _quiet(conn: psycopg.Connection, sql: str) -> None:
        try:
            conn.execute(sql)
        except psycopg.Error:
            pass  # cancelled by the operator

    def leak_once(self) -> None:
        """One more prepared statement on the watched connection, never deallocated."""
        main = self.main
        if main is None:
            return
        self._leaked += 1
        values = ",".join(str(i) for i in range(2000))
        main.execute(f"PREPARE leak_{self._leaked} AS SELECT count(*) FROM accounts "
                     f"WHERE id = ANY('{{{values}}}'::int[]) AND balance > $1")
        main.execute(f"EXECUTE leak_{self._leaked}(0)")

    def recover(self, failure: str) -> None:
        if failure == "deadlock" and self._locker is not None:
            self._locker.rollback()
            self._locker.close()
            self._locker = None
        elif failure == "endless_loop":
            admin = self._connect()
            try:
                admin.execute("SELECT pg_cancel_backend(%s)", (self._backend_pid(),))
            finally:
                admin.close()
        elif failure == "crash":
            wait_until(self._connect_main, 60.0, "postgres to accept connections after its crash recovery")
        elif failure == "resource_leak":
            self.stop_leak()
        if self._failure_thread is not None:
            self._failure_thread.join(30)
            self._failure_thread = None
        if failure == "resource_leak" and self.main is not None:
            self.main.execute("DEALLOCATE ALL")
        wait_until(lambda: self._ping(), 30.0, "postgres to answer again")

    def _ping(self) -> bool:
        conn = self._connect()
        try:
            return conn.execute("SELECT 1").fetchone() == (1,)
        finally:
            conn.close()
