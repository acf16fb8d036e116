"""The TCP sockets of the agent's network namespace through netlink ``sock_diag``, with their last traffic times.

``/proc/<pid>/net/tcp`` says how many bytes wait unread in a socket, but
not whether a request that *was* read has been answered: a server blocked
on a lock after reading a request shows an empty queue, exactly like an
idle one. The kernel keeps, per TCP socket, how long ago data last came in
and went out (``tcp_info``: ``tcpi_last_data_recv``, ``tcpi_last_data_sent``,
in ms). On a connection the process accepted, data that came in after the
last data it sent is a request still waiting for its reply. An
``INET_DIAG`` dump of the namespace gives that for every socket in one
round trip, together with what ``/proc/net/tcp`` gives (state, local port,
receive queue, inode), so it replaces the table wherever it works: for the
agent's own namespace (a netlink socket sees only that one) on a Linux
kernel with ``inet_diag`` (every distribution kernel since 2.6).

A dump costs the kernel a walk of its whole established-socket hash
(262,144 buckets on a 24 GiB host: about 1.3 ms of system time, however
few sockets there are), and IPv4 and IPv6 share that hash. The request of
``sock_diag``'s own version names one family, so both cost two walks; the
older ``TCPDIAG_GETSOCK`` request dumps both families in one (the kernel
reads it as ``AF_UNSPEC``), the same rows for half the time. It is asked
first; a kernel that refuses it gets the two requests from then on.

Parsing is pure (:func:`parse_dump`); :class:`TcpDiag` talks to the kernel.
"""

from __future__ import annotations

import os
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["DiagRow", "DiagUnavailable", "TcpDiag", "both_families_request", "dump_request", "parse_dump"]

NETLINK_SOCK_DIAG = 4
TCPDIAG_GETSOCK = 18  # the older request (struct inet_diag_req): both families in one dump
SOCK_DIAG_BY_FAMILY = 20
NLMSG_ERROR = 2
NLMSG_DONE = 3
NLM_F_REQUEST = 0x1
NLM_F_DUMP = 0x300
INET_DIAG_INFO = 2
# include/net/tcp_states.h
TCP_ESTABLISHED = 1
TCP_CLOSE_WAIT = 8
TCP_LISTEN = 10
#: the states asked for: connections (open, or closed by the peer only) and listeners
STATES = (1 << TCP_ESTABLISHED) | (1 << TCP_CLOSE_WAIT) | (1 << TCP_LISTEN)

_NLMSGHDR = struct.Struct("=IHHII")  # len, type, flags, seq, pid
_REQ = struct.Struct("=BBBBI")  # family, protocol, ext, pad, states; then a zeroed inet_diag_sockid (48 bytes)
#: struct inet_diag_req: family, src_len, dst_len, ext; then the sockid (48 bytes), states and dbs (u32 each)
_COMPAT_REQ = struct.Struct("=BBBB48xII")
_MSG_HEAD = struct.Struct("=BBBB")  # family, state, timer, retrans
_PORTS = struct.Struct(">HH")  # sport, dport (network order)
_MSG_TAIL = struct.Struct("=IIIII")  # expires, rqueue, wqueue, uid, inode
_RTA = struct.Struct("=HH")  # len, type
_LAST_TIMES = struct.Struct("=IIII")  # last_data_sent, last_ack_sent, last_data_recv, last_ack_recv
_DATA_SEGS = struct.Struct("=II")  # data_segs_in, data_segs_out
# offsets in struct tcp_info (include/uapi/linux/tcp.h): 8 one-byte fields,
# then rto ... fackets (9 x u32), then the times; data_segs_in/out since Linux 4.6
_LAST_TIMES_OFFSET = 8 + 9 * 4
_DATA_SEGS_OFFSET = 152
_INET_DIAG_MSG_SIZE = 72
#: seconds a dump's answer may take (one takes about a millisecond)
ANSWER_TIMEOUT = 2.0


class DiagUnavailable(Exception):
    """The kernel does not answer sock_diag dumps here (no netlink, no inet_diag, or denied)."""


@dataclass(frozen=True, slots=True)
class DiagRow:
    """One TCP socket of the namespace."""

    inode: int
    state: int
    local_port: int
    #: ESTABLISHED / CLOSE_WAIT: bytes received, not read yet; LISTEN: connections not accepted yet
    rx_queue: int
    #: ms since data last came in, and went out; None where the kernel gave no tcp_info
    last_recv_ms: int | None = None
    last_sent_ms: int | None = None
    #: data segments received and sent so far; None before Linux 4.6
    segs_in: int | None = None
    segs_out: int | None = None

    @property
    def listening(self) -> bool:
        return self.state == TCP_LISTEN

    def answer_due(self, before: "DiagRow | None" = None) -> bool:
        """Does the other end wait for this one: data came in and none went out since, or the peer closed?

        Data came in after data last went out; or data came in and none ever
        went out; or, against ``before`` (this socket at the previous
        listing), data came in since then and none went out. The times count
        in jiffies (4 ms at the usual HZ=250), so a request that came in
        within the tick of the previous reply, or of the connection's start,
        reads as answered by the times alone: the segment counts catch it.
        """
        if self.state == TCP_CLOSE_WAIT:
            return True
        if self.last_recv_ms is not None and self.last_sent_ms is not None and self.last_recv_ms < self.last_sent_ms:
            return True
        if self.segs_in is None or self.segs_out is None:
            return False
        if self.segs_out == 0 < self.segs_in:
            return True
        return (
            before is not None and before.segs_in is not None and before.segs_out is not None
            and self.segs_in > before.segs_in and self.segs_out == before.segs_out
        )


def dump_request(family: int, seq: int = 1) -> bytes:
    """The netlink message asking for every TCP socket of ``family`` in :data:`STATES`, with tcp_info."""
    body = _REQ.pack(family, socket.IPPROTO_TCP, 1 << (INET_DIAG_INFO - 1), 0, STATES) + bytes(48)
    return _NLMSGHDR.pack(_NLMSGHDR.size + len(body), SOCK_DIAG_BY_FAMILY, NLM_F_REQUEST | NLM_F_DUMP, seq, 0) + body


def both_families_request(seq: int = 1) -> bytes:
    """The older ``TCPDIAG_GETSOCK`` dump request: every TCP socket of both families in :data:`STATES`, one walk."""
    body = _COMPAT_REQ.pack(socket.AF_UNSPEC, 0, 0, 1 << (INET_DIAG_INFO - 1), STATES, 0)
    return _NLMSGHDR.pack(_NLMSGHDR.size + len(body), TCPDIAG_GETSOCK, NLM_F_REQUEST | NLM_F_DUMP, seq, 0) + body


def parse_dump(data: bytes, rows: dict[int, DiagRow]) -> bool:
    """Add the sockets of one netlink datagram to ``rows`` (by inode); True when it ends the dump.

    Sockets of inode 0 (not accepted yet, or orphaned while closing) belong
    to no process and are skipped. Raises :class:`DiagUnavailable` on an
    error answer (``NLMSG_ERROR``).
    """
    offset = 0
    end = len(data)
    while offset + _NLMSGHDR.size <= end:
        length, kind, _flags, _seq, _pid = _NLMSGHDR.unpack_from(data, offset)
        if length < _NLMSGHDR.size or offset + length > end:
            raise DiagUnavailable(f"truncated netlink message ({length} bytes at offset {offset} of {end})")
        if kind == NLMSG_DONE:
            return True
        if kind == NLMSG_ERROR:
            (code,) = struct.unpack_from("=i", data, offset + _NLMSGHDR.size)
            raise DiagUnavailable(f"sock_diag answered {os.strerror(-code) if code < 0 else code}")
        body = offset + _NLMSGHDR.size
        # the answer to either request: the same inet_diag_msg, of the request's type
        if kind in (SOCK_DIAG_BY_FAMILY, TCPDIAG_GETSOCK) and length >= _NLMSGHDR.size + _INET_DIAG_MSG_SIZE:
            _family, state, _timer, _retrans = _MSG_HEAD.unpack_from(data, body)
            local_port, _remote_port = _PORTS.unpack_from(data, body + 4)
            _expires, rqueue, _wqueue, _uid, inode = _MSG_TAIL.unpack_from(data, body + 52)
            recv_ms = sent_ms = segs_in = segs_out = None
            attr = body + _INET_DIAG_MSG_SIZE
            while attr + _RTA.size <= offset + length:
                attr_len, attr_type = _RTA.unpack_from(data, attr)
                if attr_len < _RTA.size:
                    break
                if attr_type == INET_DIAG_INFO and attr_len >= _RTA.size + _LAST_TIMES_OFFSET + _LAST_TIMES.size:
                    info = attr + _RTA.size
                    sent_ms, _ack_sent, recv_ms, _ack_recv = _LAST_TIMES.unpack_from(data, info + _LAST_TIMES_OFFSET)
                    if attr_len >= _RTA.size + _DATA_SEGS_OFFSET + _DATA_SEGS.size:
                        segs_in, segs_out = _DATA_SEGS.unpack_from(data, info + _DATA_SEGS_OFFSET)
                attr += (attr_len + 3) & ~3
            if inode:
                rows[inode] = DiagRow(inode, state, local_port, rqueue, recv_ms, sent_ms, segs_in, segs_out)
        offset += (length + 3) & ~3
    return False


class TcpDiag:
    """A netlink sock_diag socket, kept open: :meth:`dump` lists the namespace's TCP sockets (IPv4 and IPv6)."""

    def __init__(self) -> None:
        self._sock = self._open()
        self._seq = 0
        #: whether the one-walk request is answered (until a kernel refuses it)
        self.both_at_once = True

    @staticmethod
    def _open() -> socket.socket:
        try:
            sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW | socket.SOCK_CLOEXEC, NETLINK_SOCK_DIAG)
        except (OSError, AttributeError) as exc:  # AttributeError: no AF_NETLINK (not Linux)
            raise DiagUnavailable(f"no netlink sock_diag socket: {exc}") from exc
        # a request the kernel drops unanswered must not hold the agent's loop for good
        sock.settimeout(ANSWER_TIMEOUT)
        return sock

    def _ask(self, request: Callable[[int], bytes], rows: dict[int, DiagRow]) -> None:
        """Send one dump request (built for the next seq) and add its whole answer to ``rows``."""
        self._seq += 1
        self._sock.sendto(request(self._seq), (0, 0))
        while not parse_dump(self._sock.recv(1 << 16), rows):
            pass

    def dump(self) -> dict[int, DiagRow]:
        if self.both_at_once:
            rows: dict[int, DiagRow] = {}
            try:
                self._ask(both_families_request, rows)
                return rows
            except (DiagUnavailable, OSError):
                # refused (or unanswered): this kernel gets a request per family from now on, on a new
                # socket, so that no late part of the old answer is read as part of a new one
                self.both_at_once = False
                self._sock.close()
                self._sock = self._open()
        return self.dump_by_family()

    def dump_by_family(self) -> dict[int, DiagRow]:
        """:meth:`dump` with ``sock_diag``'s own request, one per family (two walks of the hash)."""
        rows: dict[int, DiagRow] = {}
        for family in (socket.AF_INET, socket.AF_INET6):
            try:
                self._ask(lambda seq: dump_request(family, seq), rows)  # noqa: B023 (called at once)
            except DiagUnavailable:
                if family == socket.AF_INET6:
                    continue  # IPv6 off in this kernel: IPv4 alone
                raise
            except OSError as exc:
                raise DiagUnavailable(f"sock_diag dump failed: {exc}") from exc
        return rows

    def close(self) -> None:
        self._sock.close()
