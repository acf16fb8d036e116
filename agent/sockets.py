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

Listing the descriptors costs a readlink each, so the inode set is taken
again only when the number of descriptors changes or every
:data:`_REFRESH_EVERY` samples. Parsing is pure; :class:`SocketFiles` reads.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Collection
from dataclasses import dataclass

__all__ = ["SocketFiles", "SocketTotals", "parse_socket_link", "parse_tcp_table", "socket_metrics"]

# the st column of /proc/net/tcp (include/net/tcp_states.h)
_ESTABLISHED = b"01"
_LISTEN = b"0A"
_REFRESH_EVERY = 10
_CHUNK = 65536


@dataclass(frozen=True, slots=True)
class SocketTotals:
    """The TCP sockets of one process at one time."""

    pending_bytes: int
    connections: int
    listen_backlog: int


def socket_metrics(totals: SocketTotals) -> dict[str, float]:
    """The metrics of :class:`SocketTotals`."""
    return {
        "socket_pending_bytes": float(totals.pending_bytes),
        "socket_connections": float(totals.connections),
        "listen_backlog": float(totals.listen_backlog),
    }


def parse_socket_link(target: str) -> int | None:
    """The inode in a descriptor's link target ``socket:[INODE]``, None for anything but a socket."""
    if target.startswith("socket:[") and target.endswith("]"):
        try:
            return int(target[8:-1])
        except ValueError:
            return None
    return None


def parse_tcp_table(data: bytes, inodes: Collection[int]) -> SocketTotals:
    """Totals over the rows of a ``/proc/<pid>/net/tcp`` (or tcp6) table whose inode is in ``inodes``.

    Columns: sl, local, remote, st, tx_queue:rx_queue, tr:when, retrnsmt,
    uid, timeout, inode, ... (the first line is the header).
    """
    pending = connections = backlog = 0
    for line in data.splitlines()[1:]:
        fields = line.split(None, 10)
        if len(fields) < 10:
            continue
        state = fields[3]
        if state != _ESTABLISHED and state != _LISTEN:
            continue
        if int(fields[9]) not in inodes:
            continue
        rx_queue = int(fields[4].partition(b":")[2], 16)
        if state == _ESTABLISHED:
            pending += rx_queue
            connections += 1
        else:
            backlog += rx_queue
    return SocketTotals(pending, connections, backlog)


def _add(a: SocketTotals, b: SocketTotals) -> SocketTotals:
    return SocketTotals(a.pending_bytes + b.pending_bytes, a.connections + b.connections, a.listen_backlog + b.listen_backlog)


class SocketFiles:
    """The socket inodes and TCP tables of one process, kept open and re-read.

    :meth:`sample` returns None when the descriptors or the tables cannot
    be read (another user, hidepid): then the metrics are absent.
    """

    def __init__(self, process_folder: str) -> None:
        self._fd_folder = f"{process_folder}/fd"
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
        # the table spans the whole namespace and may exceed one read
        chunks = []
        offset = 0
        while chunk := os.pread(fd, _CHUNK, offset):
            chunks.append(chunk)
            offset += len(chunk)
        return b"".join(chunks)

    def sample(self, fds: int | None) -> SocketTotals | None:
        """The totals now, given the process's number of descriptors (None if unknown)."""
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
        totals = SocketTotals(0, 0, 0)
        if not self._inodes:
            return totals  # no socket at all: nothing can be waiting
        try:
            for fd in self._tables:
                totals = _add(totals, parse_tcp_table(self._read_table(fd), self._inodes))
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM):
                return None
            raise
        return totals

    def close(self) -> None:
        for fd in self._tables:
            try:
                os.close(fd)
            except OSError:
                pass
        self._tables.clear()
