"""Demand on a network server, from its TCP sockets: bytes, connections and requests waiting for it.

Every TCP socket of the process's network namespace is listed either by a
netlink ``sock_diag`` dump (:mod:`.tcpdiag`: for the agent's own
namespace) or by ``/proc/<pid>/net/tcp`` and ``tcp6`` (any namespace, and
a recorded tree). Only the rows whose inode is one of the process's own
sockets (``readlink`` of ``/proc/<pid>/fd/*`` reads ``socket:[INODE]``) are
its. A connection is *served* when its local port is a listening port of
the namespace: the process accepted it, or was handed it (a database
backend forked per connection holds no listener of its own). Metrics:

``socket_pending_bytes``  bytes received and not read yet, over its ESTABLISHED sockets
``socket_connections``    number of its ESTABLISHED sockets
``listen_backlog``        connections waiting to be accepted on its LISTEN sockets
``listen_sockets``        number of its LISTEN sockets: a server
``connections_served``    its served connections, open or closed by the peer only
                          (CLOSE_WAIT): it answers requests (the diagnoser then
                          judges its silence by its demand)
``requests_unanswered``   served connections on which data came in after the
                          last data went out, or which the peer closed while
                          the process has not noticed: requests waiting for a
                          reply. Needs ``sock_diag``: absent where the rows
                          come from ``/proc`` (another namespace)

Listing the descriptors costs a readlink each, so the inode set is taken
again only when the number of descriptors changes or every
:data:`_REFRESH_EVERY` samples. Listing the sockets costs far more: the
kernel walks its whole socket hash to produce either listing (a netlink
dump of both families about 1.3 ms of system time on this machine,
however few sockets there are), so one listing of a namespace serves
every component in it sampled within :data:`TABLE_MAX_AGE` s
(:class:`TcpTables`). Parsing is pure; :class:`SocketFiles` reads.
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Collection, Mapping
from dataclasses import dataclass

from qbfd.agent.tcpdiag import TCP_CLOSE_WAIT, TCP_ESTABLISHED, TCP_LISTEN, DiagRow, DiagUnavailable, TcpDiag

__all__ = [
    "TABLE_MAX_AGE",
    "SocketFiles",
    "SocketRows",
    "SocketTotals",
    "TcpTables",
    "parse_socket_link",
    "parse_tcp_rows",
    "parse_tcp_table",
    "socket_metrics",
    "totals_of",
]

log = logging.getLogger("qbfd.agent")

# the st column of /proc/net/tcp (include/net/tcp_states.h), as hex text
_STATES = {f"{TCP_ESTABLISHED:02X}".encode(): TCP_ESTABLISHED, f"{TCP_CLOSE_WAIT:02X}".encode(): TCP_CLOSE_WAIT,
           f"{TCP_LISTEN:02X}".encode(): TCP_LISTEN}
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
    served: int = 0
    #: None where the rows carry no traffic times (read from /proc)
    unanswered: int | None = None


def socket_metrics(totals: SocketTotals) -> dict[str, float]:
    """The metrics of :class:`SocketTotals`."""
    metrics = {
        "socket_pending_bytes": float(totals.pending_bytes),
        "socket_connections": float(totals.connections),
        "listen_backlog": float(totals.listen_backlog),
        "listen_sockets": float(totals.listening),
        "connections_served": float(totals.served),
    }
    if totals.unanswered is not None:
        metrics["requests_unanswered"] = float(totals.unanswered)
    return metrics


def parse_socket_link(target: str) -> int | None:
    """The inode in a descriptor's link target ``socket:[INODE]``, None for anything but a socket."""
    if target.startswith("socket:[") and target.endswith("]"):
        try:
            return int(target[8:-1])
        except ValueError:
            return None
    return None


@dataclass(frozen=True, slots=True)
class SocketRows:
    """Every TCP socket of a namespace that belongs to a process, by inode, and its listening ports."""

    rows: Mapping[int, DiagRow]
    listen_ports: frozenset[int]
    #: the rows carry traffic times and counts (from sock_diag)
    timed: bool
    #: the inodes of the connections whose other end waits for them (:meth:`DiagRow.answer_due`)
    waiting: frozenset[int] = frozenset()

    @classmethod
    def of(cls, rows: Mapping[int, DiagRow], timed: bool, before: "SocketRows | None" = None) -> "SocketRows":
        """The listing ``rows``; ``before``, the namespace's previous listing, shows what came in since."""
        previous = before.rows if before is not None else {}
        waiting = frozenset(
            inode for inode, row in rows.items() if not row.listening and row.answer_due(previous.get(inode))
        ) if timed else frozenset()
        return cls(rows, frozenset(r.local_port for r in rows.values() if r.listening), timed, waiting)


def parse_tcp_rows(data: bytes, rows: dict[int, DiagRow] | None = None) -> dict[int, DiagRow]:
    """The ESTABLISHED, CLOSE_WAIT and LISTEN rows of a ``/proc/<pid>/net/tcp`` (or tcp6) table, by inode.

    Columns: sl, local, remote, st, tx_queue:rx_queue, tr:when, retrnsmt,
    uid, timeout, inode, ... (the first line is the header). Rows of inode
    0 (connections not accepted yet, sockets closing) belong to no process.
    """
    rows = {} if rows is None else rows
    for line in data.splitlines()[1:]:
        fields = line.split(None, 10)
        if len(fields) < 10:
            continue
        state = _STATES.get(fields[3])
        if state is None:
            continue
        inode = int(fields[9])
        if inode:
            port = int(fields[1].rpartition(b":")[2], 16)
            rows[inode] = DiagRow(inode, state, port, int(fields[4].partition(b":")[2], 16))
    return rows


def totals_of(table: SocketRows, inodes: Collection[int]) -> SocketTotals:
    """Totals over the rows of ``table`` of the sockets ``inodes``."""
    pending = connections = backlog = listening = served = unanswered = 0
    rows, listen_ports = table.rows, table.listen_ports
    for inode in inodes:
        row = rows.get(inode)
        if row is None:
            continue
        if row.listening:
            backlog += row.rx_queue
            listening += 1
            continue
        if row.state == TCP_ESTABLISHED:
            pending += row.rx_queue
            connections += 1
        if row.local_port in listen_ports:
            served += 1
            unanswered += inode in table.waiting
    return SocketTotals(pending, connections, backlog, listening, served, unanswered if table.timed else None)


def parse_tcp_table(data: bytes, inodes: Collection[int]) -> SocketTotals:
    """Totals over the rows of a table whose inode is in ``inodes``."""
    return totals_of(SocketRows.of(parse_tcp_rows(data), timed=False), inodes)


class TcpTables:
    """The TCP rows of each network namespace, listed at most once per :data:`TABLE_MAX_AGE` s.

    Shared by the watches of one agent: a namespace's listing holds every
    socket in it, whichever process's ``/proc/<pid>/net`` it was read from.
    The agent's own namespace is listed through ``sock_diag`` (one netlink
    socket for the agent), which adds the traffic times; if the kernel
    refuses, it falls back to the ``/proc`` tables for good, and says so once.
    """

    def __init__(self, max_age: float = TABLE_MAX_AGE, use_diag: bool = True) -> None:
        self.max_age = max_age
        self._rows: dict[object, tuple[float, SocketRows]] = {}
        self._diag_before: SocketRows | None = None
        try:
            self.own_namespace: object | None = os.stat("/proc/self/ns/net").st_ino
        except OSError:
            self.own_namespace = None
        self._diag: TcpDiag | None = None
        self._diag_failed = not use_diag

    def fresh(self, namespace: object, now: float) -> SocketRows | None:
        entry = self._rows.get(namespace)
        if entry is None or not 0 <= now - entry[0] <= self.max_age:
            return None
        return entry[1]

    def store(self, namespace: object, now: float, rows: SocketRows) -> None:
        self._rows[namespace] = (now, rows)

    def times_measured(self, namespace: object) -> bool:
        """Are the traffic times (and so ``requests_unanswered``) measured in ``namespace``?"""
        return not self._diag_failed and namespace is not None and namespace == self.own_namespace

    def diag_rows(self, namespace: object) -> SocketRows | None:
        """The namespace listed by sock_diag, or None where that does not work (another namespace, refused)."""
        if not self.times_measured(namespace):
            return None
        try:
            if self._diag is None:
                self._diag = TcpDiag()
            rows = SocketRows.of(self._diag.dump(), timed=True, before=self._diag_before)
            self._diag_before = rows
            return rows
        except DiagUnavailable as exc:
            self._diag_failed = True
            log.warning("TCP sockets read from /proc instead of netlink sock_diag (%s): "
                        "requests_unanswered is not measured", exc)
            self.close()
            return None

    def close(self) -> None:
        if self._diag is not None:
            self._diag.close()
            self._diag = None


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

    def _rows(self, now: float) -> SocketRows:
        rows = self._shared.fresh(self._namespace, now)
        if rows is None:
            rows = self._shared.diag_rows(self._namespace)
            if rows is None:
                if self._denied:
                    raise PermissionError(errno.EACCES, "the TCP tables could not be opened")
                table: dict[int, DiagRow] = {}
                for fd in self._tables:
                    parse_tcp_rows(self._read_table(fd), table)
                rows = SocketRows.of(table, timed=False)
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
        if not self._inodes:  # no socket at all: nothing can be waiting
            return SocketTotals(0, 0, 0, unanswered=0 if self._shared.times_measured(self._namespace) else None)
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
