"""Tests of agent.console: log-file line counting across rotation, and pipe relaying."""

from __future__ import annotations

import io
import os
from pathlib import Path

import pytest

from agent.console import LogFollower, PipeRelay
from agent.counters import EventCounter, RateReader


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


def pipe_relay(out: io.BytesIO | None) -> tuple[PipeRelay, int]:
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
