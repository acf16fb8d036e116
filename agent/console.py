"""Console evidence: lines a component writes, to its pipes or to a log file.

Two sources count lines for ``console_rate``:

* :class:`PipeRelay` reads a supervised child's stdout or stderr and writes
  it on to the agent's own stream, whole lines at a time, so that the lines
  of several children (and of the agent's log) never interleave mid-line.
  The agent's stream is a :class:`ConsoleOutput`: writing to it never
  blocks the agent's loop, because if nobody drains the agent's stdout the
  loop would stop sampling and the child, its own pipe full, would look
  deadlocked. What a stalled stream cannot take is dropped (and said once);
  the lines are counted all the same;
* :class:`LogFollower` counts the lines appended to a log file, like
  ``tail -F``: it survives rotation by rename (a new inode at the path) and
  by truncation (copytruncate), and reports nothing while the file is
  missing.

Both only count; a line's content is never parsed.
"""

from __future__ import annotations

import collections
import errno
import logging
import os
import select
import stat
import threading
import time
from typing import BinaryIO, TextIO

__all__ = [
    "ConsoleOutput",
    "LogFollower",
    "LogStream",
    "PipeRelay",
    "agent_output",
    "flush_agent_outputs",
    "start_agent_outputs",
]

log = logging.getLogger("qbfd.agent")

_CHUNK = 65536
# A partial line longer than this is written on without waiting for its end,
# so a child that never writes a newline cannot make the agent buffer forever.
_MAX_PARTIAL = 65536
# At most this many bytes of a log file are read per poll: a file that grows
# faster is counted over several polls instead of stalling the scheduler.
_MAX_LOG_READ = 16 * 1024 * 1024
# Output waiting for a slow reader of the agent's own stream, at most: beyond
# it, passed-through output is dropped rather than held or waited for.
_MAX_QUEUED = 1024 * 1024


class ConsoleOutput:
    """One of the agent's own streams (its stdout or stderr), written without blocking the caller.

    :meth:`write` only queues; a thread of its own writes the queue to
    ``fd`` with plain blocking writes. If the reader of the stream stalls,
    the thread waits and the queue fills; once it holds ``limit`` bytes,
    what comes next is dropped, counted in :attr:`dropped_bytes` and said
    once. The thread writes with ``os.write`` on the descriptor rather than
    through a Python stream, whose lock it would otherwise hold while
    blocked (and a daemon thread holding the lock of ``sys.stdout`` makes
    the interpreter abort at exit). The descriptor's file status flags are
    left alone: they are shared with whoever else holds the stream (the
    shell's terminal).

    A chunk is written whole before the next one, so chunks of whole lines
    from several writers never interleave mid-line. The thread starts on
    the first write, or only at :meth:`start` if ``started`` is False: the
    agent spawns its children first, while it has a single thread.
    """

    def __init__(self, fd: int, label: str, limit: int = _MAX_QUEUED, *, started: bool = True) -> None:
        self.fd = fd
        self.label = label
        self.limit = limit
        #: bytes dropped because the stream was stalled (or broken)
        self.dropped_bytes = 0
        #: the part of :attr:`dropped_bytes` already said in the log
        self.reported_dropped = 0
        self._chunks: collections.deque[bytes] = collections.deque()
        #: bytes queued, including the chunk being written
        self._queued = 0
        self._cond = threading.Condition()
        self._broken = False
        self._said_stalled = False
        self._thread: threading.Thread | None = None
        self._may_start = started

    @property
    def broken(self) -> bool:
        """True once a write to the stream failed (closed, broken pipe): everything after is dropped."""
        return self._broken

    def start(self) -> None:
        """Start writing the queue (a no-op once started)."""
        with self._cond:
            self._may_start = True
            if self._thread is not None or self._broken:
                return
            self._thread = threading.Thread(target=self._run, name=f"qbfd-agent-{self.label}", daemon=True)
            self._thread.start()

    def write(self, data: bytes) -> bool:
        """Queue ``data`` to be written; False if it was dropped (stream stalled or broken)."""
        if not data:
            return True
        say = False
        with self._cond:
            if self._broken:
                self.dropped_bytes += len(data)
                return False
            queued = self._queued + len(data) <= self.limit
            if queued:
                self._chunks.append(data)
                self._queued += len(data)
                self._cond.notify_all()
            else:
                self.dropped_bytes += len(data)
                say, self._said_stalled = not self._said_stalled, True
            start = self._thread is None and self._may_start
        if start:
            self.start()
        if say:
            # said outside the lock: the log may well be written through this very output
            log.warning(
                "the agent's %s is not being read: dropping output while it is full (lines are still counted)",
                self.label,
            )
        return queued

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._chunks:
                    self._cond.wait()
                chunk = self._chunks[0]  # still counted as queued while it is written
            view = memoryview(chunk)
            try:
                while view:
                    try:
                        view = view[os.write(self.fd, view):]
                    except BlockingIOError:
                        # someone else set O_NONBLOCK on the shared description: wait for room
                        select.select([], [self.fd], [], 1.0)
            except OSError as exc:
                with self._cond:
                    self._broken = True
                    self.dropped_bytes += len(view) + self._queued - len(chunk)
                    self._chunks.clear()
                    self._queued = 0
                    self._cond.notify_all()
                log.warning("cannot write to the agent's %s any more (%s); still counting lines", self.label, exc)
                return
            with self._cond:
                self._chunks.popleft()
                self._queued -= len(chunk)
                self._cond.notify_all()

    def flush(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the queue to be written; True if it was."""
        self.start()
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._queued and not self._broken:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return not self._broken


class LogStream:
    """A text stream for a :class:`logging.StreamHandler` that writes through a :class:`ConsoleOutput`.

    The agent's log shares stderr with the stderr of its children; through
    the same output, a record is one whole chunk among their lines, and a
    stalled stderr cannot block the loop on a log message either.
    """

    def __init__(self, output: ConsoleOutput) -> None:
        self.output = output

    def write(self, text: str) -> int:
        self.output.write(text.encode("utf-8", "replace"))
        return len(text)

    def flush(self) -> None:
        pass  # written by the output's thread; flush_agent_outputs waits at exit


_agent_outputs: dict[int, ConsoleOutput] = {}


def agent_output(stream: TextIO | BinaryIO, *, started: bool = True) -> ConsoleOutput | None:
    """The one :class:`ConsoleOutput` of the agent's own ``stream`` (``sys.stdout`` or ``sys.stderr``).

    One per descriptor, shared by every relay and the log, so that their
    chunks are written in order. ``started`` applies when it is created:
    False holds its thread back until :func:`start_agent_outputs` (what is
    written meanwhile waits in the queue). None if the stream has no
    descriptor.
    """
    try:
        fd = stream.fileno()
        stream.flush()  # what the stream holds goes first
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both
        return None
    output = _agent_outputs.get(fd)
    if output is None:
        label = {1: "stdout", 2: "stderr"}.get(fd, f"fd {fd}")
        output = _agent_outputs[fd] = ConsoleOutput(fd, label, started=started)
    return output


def start_agent_outputs() -> None:
    """Start writing the agent's own streams: call once the children are spawned."""
    for output in list(_agent_outputs.values()):
        output.start()


def flush_agent_outputs(timeout: float) -> None:
    """At exit: say what was dropped, then give the streams up to ``timeout`` s to take the rest."""
    outputs = list(_agent_outputs.values())
    for output in outputs:
        if output.dropped_bytes > output.reported_dropped:
            output.reported_dropped = output.dropped_bytes
            log.warning("dropped %d bytes of output the agent's %s could not take", output.dropped_bytes, output.label)
    deadline = time.monotonic() + timeout
    for output in outputs:
        output.flush(max(0.0, deadline - time.monotonic()))


class PipeRelay:
    """Relays one non-blocking pipe to ``out`` and counts its lines.

    ``out`` is the agent's stdout or stderr as a :class:`ConsoleOutput`,
    which never blocks (it drops what a stalled stream cannot take), or an
    in-memory binary stream. If it fails (closed, broken pipe), relaying
    stops but counting goes on: the child must never block on a full pipe
    because the agent cannot write. The relay does not own ``fd``; whoever
    opened it closes it.
    """

    def __init__(self, fd: int, out: ConsoleOutput | BinaryIO | None, label: str, prefix: bytes = b"") -> None:
        self.fd = fd
        self.label = label
        #: written before every line passed on (the component's name), so
        #: that interleaved children and the agent's own log can be told apart
        self.prefix = prefix
        self._line_start = True
        #: complete lines seen so far (cumulative)
        self.lines = 0
        #: true once the pipe has reached end of file
        self.closed = False
        self._out = out
        self._partial = b""
        os.set_blocking(fd, False)

    def _prefixed(self, data: bytes) -> bytes:
        """``data`` with :attr:`prefix` before each line it starts (a long line cut short continues unprefixed)."""
        out = bytearray()
        start = 0
        while start < len(data):
            end = data.find(b"\n", start)
            end = len(data) if end < 0 else end + 1
            if self._line_start:
                out += self.prefix
            out += data[start:end]
            self._line_start = data[end - 1] == 0x0A
            start = end
        return bytes(out)

    def _write(self, data: bytes) -> None:
        if self._out is None or not data:
            return
        if self.prefix:
            data = self._prefixed(data)
        if isinstance(self._out, ConsoleOutput):
            self._out.write(data)  # queued or dropped, never waited for
            return
        try:
            self._out.write(data)
            self._out.flush()
        except (OSError, ValueError) as exc:
            log.warning("%s: cannot pass output through any more (%s); still counting lines", self.label, exc)
            self._out = None

    def read_available(self) -> int:
        """Read what the pipe holds now; returns the number of new complete lines."""
        new_lines = 0
        while not self.closed:
            try:
                data = os.read(self.fd, _CHUNK)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as exc:
                if exc.errno == errno.EAGAIN:
                    break
                log.warning("%s: read failed (%s); closing", self.label, exc)
                data = b""
            if not data:
                self.closed = True
                if self._partial:
                    # a last line without its newline is still a line
                    self._write(self._partial + b"\n")
                    self._partial = b""
                    new_lines += 1
                break
            count = data.count(b"\n")
            new_lines += count
            if count:
                cut = data.rindex(b"\n") + 1
                self._write(self._partial + data[:cut])
                self._partial = data[cut:]
            else:
                self._partial += data
            if len(self._partial) > _MAX_PARTIAL:
                self._write(self._partial)
                self._partial = b""
            if len(data) < _CHUNK:
                break
        self.lines += new_lines
        return new_lines



class LogFollower:
    """Counts lines appended to the log file at ``path``, across rotations.

    Lines already in the file when the agent starts are history and are not
    counted; a file that appears later (or replaces a rotated one) is new,
    and all its lines count. :attr:`present` is False while no file could
    be opened: the component's console rate is then unknown, not zero.

    Only a regular file is followed: opening a FIFO waits for a writer (the
    agent would hang at start-up), and a device or a folder has no lines to
    count. After a read error the file is opened again at the next poll
    and, if it is still the same file (device and inode), counting resumes
    where it stopped rather than counting its history again.
    """

    def __init__(self, path: str, label: str) -> None:
        self.path = path
        self.label = label
        #: complete lines counted so far (cumulative)
        self.lines = 0
        self._handle: BinaryIO | None = None
        # the file followed last and how far it was read; kept while the
        # handle is dropped after an error, to resume in the same file
        self._identity: tuple[int, int] | None = None
        self._offset = 0
        self._problem: str | None = None
        self._open(at_end=True)

    @property
    def present(self) -> bool:
        return self._handle is not None

    def _say(self, problem: str | None) -> None:
        # one message per change of problem, not one per poll
        if problem != self._problem and problem is not None:
            log.warning("%s: %s", self.label, problem)
        self._problem = problem

    def _not_regular(self, mode: int) -> bool:
        if stat.S_ISREG(mode):
            return False
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a folder" if stat.S_ISDIR(mode) else "not a regular file"
        self._say(f"log file {self.path} is {kind}; not followed, console_rate unknown")
        return True

    def _open(self, at_end: bool) -> bool:
        try:
            # checked before opening, so that a FIFO is never opened at all
            # (a reader coming and going would break its writer's pipe)
            if self._not_regular(os.stat(self.path).st_mode):
                return False
            # non-blocking in case a FIFO took the path since: open returns at once
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except FileNotFoundError:
            self._say(f"log file {self.path} does not exist (yet); console_rate unknown until it does")
            return False
        except OSError as exc:
            self._say(f"cannot open log file {self.path}: {exc.strerror or exc}")
            return False
        except ValueError as exc:  # a NUL byte in the path
            self._say(f"cannot open log file {self.path!r}: {exc}")
            return False
        try:
            info = os.fstat(fd)
            if self._not_regular(info.st_mode):
                os.close(fd)
                return False
            handle = open(fd, "rb", buffering=0)  # noqa: SIM115 (kept open on purpose)
        except OSError as exc:
            os.close(fd)
            self._say(f"cannot open log file {self.path}: {exc.strerror or exc}")
            return False
        if self._handle is not None:
            self._handle.close()
        identity = (info.st_dev, info.st_ino)
        if at_end:
            self._offset = info.st_size
        elif identity != self._identity:
            self._offset = 0
        # else: the same file again, after an error: resume where counting stopped
        # (if it was truncated meanwhile, _read_new starts it over)
        self._handle = handle  # type: ignore[assignment]
        self._identity = identity
        self._say(None)
        return True

    def _read_new(self) -> int:
        assert self._handle is not None
        size = os.fstat(self._handle.fileno()).st_size
        if size < self._offset:
            # truncated in place (copytruncate): what is there now is new
            self._offset = 0
        count = 0
        budget = _MAX_LOG_READ
        while budget > 0:
            data = os.pread(self._handle.fileno(), min(_CHUNK, budget), self._offset)
            if not data:
                break
            # count only complete lines: stop after the last newline so that
            # a line being written is counted once, when it is finished
            last = data.rfind(b"\n")
            if last < 0:
                if len(data) < _CHUNK:
                    break
                last = len(data) - 1  # a huge line: move on regardless
            count += data.count(b"\n", 0, last + 1)
            self._offset += last + 1
            budget -= last + 1
        return count

    def poll(self) -> int:
        """Count the lines appended since the last poll; returns the new ones."""
        count = 0
        if self._handle is None:
            if not self._open(at_end=False):
                return 0
        try:
            count += self._read_new()
            try:
                info = os.stat(self.path)
            except FileNotFoundError:
                info = None  # renamed away, not yet replaced: keep reading the old file
            if info is not None and (info.st_dev, info.st_ino) != self._identity:
                # rotated by rename: finish the old file, then the new one from its start
                count += self._read_new()
                if self._open(at_end=False):
                    count += self._read_new()
        except OSError as exc:
            # dropped, to be opened again at the next poll; the identity and
            # offset are kept, so that the same file is not counted twice
            self._say(f"cannot read log file {self.path}: {exc.strerror or exc}")
            if self._handle is not None:
                self._handle.close()
            self._handle = None
        self.lines += count
        return count

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
