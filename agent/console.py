"""Console evidence: lines a component writes, to its pipes or to a log file.

Two sources count lines for ``console_rate``:

* :class:`PipeRelay` reads a supervised child's stdout or stderr and writes
  it on to the agent's own stream, whole lines at a time, so that the lines
  of several children (and of the agent's log) never interleave mid-line;
* :class:`LogFollower` counts the lines appended to a log file, like
  ``tail -F``: it survives rotation by rename (a new inode at the path) and
  by truncation (copytruncate), and reports nothing while the file is
  missing.

Both only count; a line's content is never parsed.
"""

from __future__ import annotations

import errno
import logging
import os
from typing import BinaryIO

__all__ = ["LogFollower", "PipeRelay"]

log = logging.getLogger("qbfd.agent")

_CHUNK = 65536
# A partial line longer than this is written on without waiting for its end,
# so a child that never writes a newline cannot make the agent buffer forever.
_MAX_PARTIAL = 65536
# At most this many bytes of a log file are read per poll: a file that grows
# faster is counted over several polls instead of stalling the scheduler.
_MAX_LOG_READ = 16 * 1024 * 1024


class PipeRelay:
    """Relays one non-blocking pipe to ``out`` and counts its lines.

    ``out`` is a binary stream (the agent's stdout or stderr buffer). If it
    fails (closed, broken pipe), relaying stops but counting goes on: the
    child must never block on a full pipe because the agent cannot write.
    The relay does not own ``fd``; whoever opened it closes it.
    """

    def __init__(self, fd: int, out: BinaryIO | None, label: str) -> None:
        self.fd = fd
        self.label = label
        #: complete lines seen so far (cumulative)
        self.lines = 0
        #: true once the pipe has reached end of file
        self.closed = False
        self._out = out
        self._partial = b""
        os.set_blocking(fd, False)

    def _write(self, data: bytes) -> None:
        if self._out is None or not data:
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
    """

    def __init__(self, path: str, label: str) -> None:
        self.path = path
        self.label = label
        #: complete lines counted so far (cumulative)
        self.lines = 0
        self._handle: BinaryIO | None = None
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

    def _open(self, at_end: bool) -> bool:
        try:
            handle = open(self.path, "rb", buffering=0)  # noqa: SIM115 (kept open on purpose)
        except FileNotFoundError:
            self._say(f"log file {self.path} does not exist (yet); console_rate unknown until it does")
            return False
        except OSError as exc:
            self._say(f"cannot open log file {self.path}: {exc.strerror}")
            return False
        info = os.fstat(handle.fileno())
        if self._handle is not None:
            self._handle.close()
        self._handle = handle  # type: ignore[assignment]
        self._identity = (info.st_dev, info.st_ino)
        self._offset = info.st_size if at_end else 0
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
            self._say(f"cannot read log file {self.path}: {exc.strerror}")
            if self._handle is not None:
                self._handle.close()
            self._handle = None
        self.lines += count
        return count

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
