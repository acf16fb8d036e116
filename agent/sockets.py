"""Demand on a network server, from its TCP sockets: bytes and connections waiting for it.

``/proc/<pid>/net/tcp`` and ``tcp6`` list every TCP socket of the
process's network namespace, with ``rx_queue``: for an ESTABLISHED socket
the bytes received but not yet read by the process, for a LISTEN socket the
connections waiting to be accepted. Only the rows whose inode is one of the
process's own sockets (``readlink`` of ``/proc/<pid>/fd/*`` reads
``socket:[INODE]``) are its. Metrics:

``socket_pending_bytes``  sum of rx_queue of its ESTABLISHED sockets
``socket_connections``    number of its ESTABLISHED sockets
``listen_backlog``        sum of rx_queue of its LISTEN sockets
``listen_sockets``        number of its LISTEN sockets: a server (the diagnoser
                          judges its silence by its demand)

Listing the descriptors costs a readlink each, so the inode set is taken
again only when the number of descriptors changes or every
:data:`_REFRESH_EVERY` samples. Reading a table costs far more: the kernel
walks its whole socket hash to produce it (~0.6 ms per table on this
machine, however few sockets there are; netlink sock_diag dumps cost the
same), so one reading of a namespace's tables serves every component in it
sampled within :data:`TABLE_MAX_AGE` s (:class:`TcpTables`). Parsing is
pure; :class:`SocketFiles` reads.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Collection
from dataclasses import dataclass

__all__ = [
    "TABLE_MAX_AGE",
    "SocketFiles",
    "SocketTotals",
    "TcpTables",
    "parse_socket_link",
    "parse_tcp_rows",
    "parse_tcp_table",
    "socket_metrics",
]

# the st column of /proc/net/tcp (include/net/tcp_states.h)
_ESTABLISHED = b"01"
_LISTEN = b"0A"
_REFRESH_EVERY = 10
_CHUNK = 65536
#: seconds for which one reading of a namespace's TCP tables serves every
#: process in it: the components due in one pass of the agent's loop
TABLE_MAX_AGE = 0.1


@dataclass(frozen=True, slots=True)
class SocketTotals:
    """The TCP sockets of one process at one time."""

    pending_bytes: int
    connections: int
    listen_backlog: int
    listening: int = 0


def socket_metrics(totals: SocketTotals) -> dict[str, float]:
    """The metrics of :class:`SocketTotals`."""
    return {
        "socket_pending_bytes": float(totals.pending_bytes),
        "socket_connections": float(totals.connections),
        "listen_backlog": float(totals.listen_backlog),
        "listen_sockets": float(totals.listening),
    }


def parse_socket_link(target: str) -> int | None:
    """The inode in a descriptor's link target ``socket:[INODE]``, None for anything but a socket."""
    if target.startswith("socket:[") and target.endswith("]"):
        try:
            return int(target[8:-1])
        except ValueError:
            return None
    return None


def parse_tcp_rows(data: bytes) -> dict[int, tuple[bool, int]]:
    """The ESTABLISHED and LISTEN rows of a ``/proc/<pid>/net/tcp`` (or tcp6) table: inode -> (listening, rx_queue).

    Columns: sl, local, remote, st, tx_queue:rx_queue, tr:when, retrnsmt,
    uid, timeout, inode, ... (the first line is the header). Rows of inode
    0 (connections not accepted yet, sockets closing) belong to no process.
    """
    rows: dict[int, tuple[bool, int]] = {}
    for line in data.splitlines()[1:]:
        fields = line.split(None, 10)
        if len(fields) < 10:
            continue
        state = fields[3]
        if state != _ESTABLISHED and state != _LISTEN:
            continue
        inode = int(fields[9])
        if inode:
            rows[inode] = (state == _LISTEN, int(fields[4].partition(b":")[2], 16))
    return rows


def totals_of(rows: dict[int, tuple[bool, int]], inodes: Collection[int]) -> SocketTotals:
    """Totals over the ``rows`` of the sockets ``inodes``."""
    pending = connections = backlog = listening = 0
    for inode in inodes:
        row = rows.get(inode)
        if row is None:
            continue
        is_listening, rx_queue = row
        if is_listening:
            backlog += rx_queue
            listening += 1
        else:
            pending += rx_queue
            connections += 1
    return SocketTotals(pending, connections, backlog, listening)


def parse_tcp_table(data: bytes, inodes: Collection[int]) -> SocketTotals:
    """Totals over the rows of a table whose inode is in ``inodes``."""
    return totals_of(parse_tcp_rows(data), inodes)


class TcpTables:
    """The TCP rows of each network namespace, read at most once per :data:`TABLE_MAX_AGE` s.

    Shared by the watches of one agent: a namespace's tables list every
    socket in it, whichever process's ``/proc/<pid>/net`` they were read from.
    """

    def __init__(self, max_age: float = TABLE_MAX_AGE) -> None:
        self.max_age = max_age
        self._rows: dict[object, tuple[float, dict[int, tuple[bool, int]]]] = {}

    def fresh(self, namespace: object, now: float) -> dict[int, tuple[bool, int]] | None:
        entry = self._rows.get(namespace)
        if entry is None or not 0 <= now - entry[0] <= self.max_age:
            return None
        return entry[1]

    def store(self, namespace: object, now: float, rows: dict[int, tuple[bool, int]]) -> None:
        self._rows[namespace] = (now, rows)


class SocketFiles:
    """The socket inodes and TCP tables of one process, kept open and re-read.

    :meth:`sample` returns None when the descriptors or the tables cannot
    be read (another user, hidepid): then the metrics are absent.
    """

    def __init__(self, process_folder: str, tables: TcpTables | None = None) -> None:
        self._fd_folder = f"{process_folder}/fd"
        self._shared = tables if tables is not None else TcpTables()
        try:
            # the network namespace, named by its inode (a recorded tree has none: its folder then)
            self._namespace: object = os.stat(f"{process_folder}/ns/net").st_ino
        except OSError:
            self._namespace = process_folder
        self._tables: list[int] = []
        self._denied = False
        for name in ("net/tcp", "net/tcp6"):  # tcp6 is missing where IPv6 is off
            try:
                self._tables.append(os.open(f"{process_folder}/{name}", os.O_RDONLY | os.O_CLOEXEC))
            except FileNotFoundError:
                continue
            except OSError:  # denied, or out of descriptors: the metrics are absent
                self._denied = True
        if not self._tables:
            self._denied = True
        self._inodes: frozenset[int] = frozenset()
        self._inodes_at_fds: int | None = None
        self._since_refresh = 0

    def _socket_inodes(self) -> frozenset[int]:
        inodes = set()
        for name in os.listdir(self._fd_folder):
            try:
                inode = parse_socket_link(os.readlink(f"{self._fd_folder}/{name}"))
            except OSError:
                continue  # closed between the listing and the readlink
            if inode is not None:
                inodes.add(inode)
        return frozenset(inodes)

    def _read_table(self, fd: int) -> bytes:
        # the table spans the whole namespace; a read returns about a page
        # of it, so a short read is not its end: only an empty one is
        chunks = []
        offset = 0
        while chunk := os.pread(fd, _CHUNK, offset):
            chunks.append(chunk)
            offset += len(chunk)
        return b"".join(chunks)

    def _rows(self, now: float) -> dict[int, tuple[bool, int]]:
        rows = self._shared.fresh(self._namespace, now)
        if rows is None:
            rows = {}
            for fd in self._tables:
                rows.update(parse_tcp_rows(self._read_table(fd)))
            self._shared.store(self._namespace, now, rows)
        return rows

    def sample(self, fds: int | None, now: float) -> SocketTotals | None:
        """The totals at ``now`` (monotonic s), given the process's number of descriptors (None if unknown)."""
        if self._denied or fds is None:
            return None
        self._since_refresh += 1
        if fds != self._inodes_at_fds or self._since_refresh >= _REFRESH_EVERY:
            try:
                self._inodes = self._socket_inodes()
            except PermissionError:
                return None
            self._inodes_at_fds = fds
            self._since_refresh = 0
        if not self._inodes:
            return SocketTotals(0, 0, 0)  # no socket at all: nothing can be waiting
        try:
            return totals_of(self._rows(now), self._inodes)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM):
                return None
            raise

    def close(self) -> None:
        for fd in self._tables:
            try:
                os.close(fd)
            except OSError:
                pass
        self._tables.clear()
