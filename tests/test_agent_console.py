"""Tests of agent.console: log-file line counting across rotation, and pipe relaying."""

from __future__ import annotations

import errno
import fcntl
import io
import os
import threading
import time
from pathlib import Path

import pytest

from qbfd.agent import console
from qbfd.agent.console import ConsoleOutput, LogFollower, PipeRelay
from qbfd.agent.counters import EventCounter, RateReader
from tests.live import wait_for


def append(path: Path, text: str) -> None:
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(text)


def test_history_is_not_counted_and_appended_lines_are(tmp_path: Path):
    """Lines present at start are history; appended complete lines count, a partial one when finished."""
    path = tmp_path / "c.log"
    path.write_text("old 1\nold 2\n")
    follower = LogFollower(str(path), "c")
    assert follower.present
    assert follower.poll() == 0
    append(path, "new 1\nnew 2\npartial")
    assert follower.poll() == 2
    append(path, " line\n")
    assert follower.poll() == 1
    assert follower.lines == 3


def test_rotation_by_rename_counts_both_files(tmp_path: Path):
    """Lines written to the old file before rotation and to the new one after are all counted."""
    path = tmp_path / "c.log"
    path.write_text("")
    follower = LogFollower(str(path), "c")
    append(path, "a\nb\n")
    path.rename(tmp_path / "c.log.1")
    append(tmp_path / "c.log.1", "late write to the old file\n")
    assert follower.poll() == 3  # still reading the renamed file, no new one yet
    path.write_text("first\nsecond\n")
    append(tmp_path / "c.log.1", "last old\n")
    assert follower.poll() == 3  # the old file's last line and the new file from its start
    append(path, "third\n")
    assert follower.poll() == 1


def test_truncation_restarts_from_the_beginning(tmp_path: Path):
    """copytruncate: a file shorter than what was read is read again from its start."""
    path = tmp_path / "c.log"
    path.write_text("x" * 100 + "\n")
    follower = LogFollower(str(path), "c")
    with open(path, "w") as handle:
        handle.write("one\n")
    assert follower.poll() == 1


def test_missing_log_is_absent_until_it_appears(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    """A missing file makes the console rate unknown (said once), and counts from its start once it exists."""
    path = tmp_path / "later.log"
    follower = LogFollower(str(path), "c")
    assert not follower.present
    assert follower.poll() == 0 and follower.poll() == 0
    assert sum("does not exist" in r.getMessage() for r in caplog.records) == 1
    path.write_text("1\n2\n")
    assert follower.poll() == 2
    assert follower.present
    follower.close()


def test_fifo_log_is_refused_without_blocking(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    """A FIFO at the log path is not opened (that would wait for a writer): it is absent, said once, and polls return at once."""
    path = tmp_path / "c.log"
    os.mkfifo(path)
    result: list[LogFollower] = []
    opener = threading.Thread(target=lambda: result.append(LogFollower(str(path), "c")), daemon=True)
    opener.start()
    opener.join(timeout=5)
    if opener.is_alive():
        # unblock the open the old code is stuck in, then fail
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        opener.join(timeout=5)
        pytest.fail("LogFollower blocked opening a FIFO")
    follower = result[0]
    assert not follower.present
    deadline = time.monotonic() + 5
    assert follower.poll() == 0 and follower.poll() == 0
    assert time.monotonic() < deadline
    assert not follower.present
    assert sum("is a FIFO" in r.getMessage() for r in caplog.records) == 1
    follower.close()


def test_read_error_resumes_the_same_file_where_it_stopped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """After a read error the file is opened again and counting resumes at its offset: its history is not counted again."""
    path = tmp_path / "c.log"
    path.write_text("old\n" * 50)
    follower = LogFollower(str(path), "c")
    append(path, "a\nb\n")
    assert follower.poll() == 2
    real_pread = os.pread

    def failing_pread(fd: int, size: int, offset: int) -> bytes:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(console.os, "pread", failing_pread)
    append(path, "c\n")
    assert follower.poll() == 0
    assert not follower.present  # dropped, to be opened again
    monkeypatch.setattr(console.os, "pread", real_pread)
    append(path, "d\n")
    assert follower.poll() == 2  # c and d, not the 53 lines before them again
    assert follower.present and follower.lines == 4
    # a different file at the path is new: counted from its start
    path.unlink()
    path.write_text("1\n2\n3\n")
    assert follower.poll() == 3
    follower.close()


def pipe_relay(out: ConsoleOutput | io.BytesIO | None) -> tuple[PipeRelay, int]:
    read_end, write_end = os.pipe()
    return PipeRelay(read_end, out, "c stdout"), write_end


def test_pipe_relay_passes_whole_lines_and_counts_them():
    """Complete lines are written on at once; a trailing partial line waits, and counts at end of file."""
    out = io.BytesIO()
    relay, writer = pipe_relay(out)
    os.write(writer, b"one\ntwo\nthr")
    assert relay.read_available() == 2
    assert out.getvalue() == b"one\ntwo\n"
    os.write(writer, b"ee\nfour")
    assert relay.read_available() == 1
    os.close(writer)
    assert relay.read_available() == 1
    assert relay.closed and relay.lines == 4
    assert out.getvalue() == b"one\ntwo\nthree\nfour\n"
    os.close(relay.fd)


def test_pipe_relay_keeps_counting_when_output_fails():
    """A broken output stops the pass-through, never the counting (the child must not block)."""

    class Broken(io.BytesIO):
        def write(self, data):
            raise BrokenPipeError(32, "Broken pipe")

    relay, writer = pipe_relay(Broken())
    os.write(writer, b"a\nb\n")
    assert relay.read_available() == 2
    os.write(writer, b"c\n")
    assert relay.read_available() == 1
    os.close(writer)
    relay.read_available()
    os.close(relay.fd)


def test_relay_to_an_undrained_pipe_never_blocks_and_counts_every_line():
    """A relay whose destination is a pipe nobody reads takes 2 MB without blocking, drops what does not fit and counts every line."""
    dest_read, dest_write = os.pipe()
    output = ConsoleOutput(dest_write, "test stdout")
    relay, writer = pipe_relay(output)
    block = (b"x" * 63 + b"\n") * 512  # 32 KiB: fits in the relay's own pipe
    blocks = 64

    def feed() -> None:
        for _ in range(blocks):
            os.write(writer, block)
            relay.read_available()

    feeder = threading.Thread(target=feed, daemon=True)
    try:
        feeder.start()
        feeder.join(timeout=10)
        assert not feeder.is_alive(), "the relay blocked on its destination"
        assert relay.lines == blocks * 512
        # what the destination pipe and the queue could not take is dropped, and counted
        pipe_size = fcntl.fcntl(dest_write, fcntl.F_GETPIPE_SZ)
        assert output.dropped_bytes >= blocks * len(block) - output.limit - pipe_size
        assert not output.flush(timeout=0.1)  # nobody reads: the queue stays full
    finally:
        os.close(dest_read)  # the writer thread's blocked write fails (EPIPE) and it stops
        feeder.join(timeout=10)
    wait_for(lambda: output.broken, 5, "the output to see its reader gone")
    assert output.dropped_bytes >= blocks * len(block) - pipe_size  # all but what the pipe took
    assert not output.write(b"late\n")
    for fd in (writer, relay.fd, dest_write):
        os.close(fd)


def test_console_output_passes_everything_to_a_drained_pipe_in_order():
    """While the destination is read, every chunk arrives whole and in order, and nothing is dropped."""
    dest_read, dest_write = os.pipe()
    output = ConsoleOutput(dest_write, "test stdout")
    received = bytearray()

    def drain() -> None:
        while chunk := os.read(dest_read, 65536):
            received.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    expected = b"".join(f"line {n}\n".encode() for n in range(20000))
    for start in range(0, len(expected), 7000):
        assert output.write(expected[start : start + 7000])
    assert output.flush(timeout=10)
    os.close(dest_write)
    reader.join(timeout=10)
    os.close(dest_read)
    assert bytes(received) == expected and output.dropped_bytes == 0


def test_event_counter_and_rate_reader():
    """A cumulative count becomes events per second between reads."""
    counter = EventCounter()
    reader = RateReader(counter.count)
    for _ in range(30):
        counter(object())
    counter.add(10)
    assert reader.rate(counter.count, 2.0) == 20.0
    assert reader.rate(counter.count, 1.0) == 0.0
    assert reader.rate(counter.count, 0.0) == 0.0


def test_pipe_relay_names_every_line_once():
    """With a prefix, each line passed on starts with it once, also a line too long to hold that goes on in parts."""
    out = io.BytesIO()
    read_end, writer = os.pipe()
    relay = PipeRelay(read_end, out, "c stdout", b"[c] ")
    os.write(writer, b"one\ntwo\nthr")
    relay.read_available()
    assert out.getvalue() == b"[c] one\n[c] two\n"
    os.write(writer, b"ee\n")
    relay.read_available()
    assert out.getvalue() == b"[c] one\n[c] two\n[c] three\n"
    for _ in range(2):  # 80 KB without a newline: more than the relay holds back
        os.write(writer, b"x" * 40000)
        relay.read_available()
    os.write(writer, b"end\nlast")
    os.close(writer)
    while not relay.closed:  # the last line, without its newline, is passed on at end of file
        relay.read_available()
    assert out.getvalue() == b"[c] one\n[c] two\n[c] three\n[c] " + b"x" * 80000 + b"end\n[c] last\n"
    assert relay.lines == 5
    os.close(read_end)
