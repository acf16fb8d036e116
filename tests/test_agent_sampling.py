"""Tests of the agent's process sampling: /proc parsing, selectors, ProcessWatch on real processes."""

from __future__ import annotations

import errno
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil
import pytest

from qbfd.agent.config import load_config
from qbfd.agent.procfs import CLOCK_TICKS, PAGE_SIZE, ProcessFiles, ProcessGone, Procfs, parse_io, parse_stat, parse_statm, parse_statm_pages
from qbfd.agent.sampler import ProcessWatch, Unreadable
from qbfd.agent.selector import Selector, own_lineage, resolve
from qbfd.agent.service import Agent
from qbfd.common.schema import Observation, decode_observation
from tests.live import wait_for

# /proc/<pid>/stat and /proc/<pid>/io of a python3 process, recorded on this
# machine (Linux 6.18); the second stat has a hostile command name.
RECORDED_STAT = (
    b"12948 (python3) R 12945 12945 10779 0 -1 4194304 2855 6536 0 0 2 1 4 0 20 0 1 0 182938 "
    b"16961536 3355 18446744073709551615 94729515102208 94729515102549 140727650625280 0 0 0 0 "
    b"16781312 2 0 0 0 17 0 0 0 0 0 0 94729515113904 94729515114520 94729949921280 "
    b"140727650633652 140727650633954 140727650633954 140727650635727 0\n"
)
HOSTILE_STAT = RECORDED_STAT.replace(b"(python3)", b"(evil) S 1 (x y)")
RECORDED_IO = (
    b"rchar: 1686155\nwchar: 2019\nsyscr: 669\nsyscw: 35\nread_bytes: 4096\n"
    b"write_bytes: 0\ncancelled_write_bytes: 0\n"
)


# ------------------------------------------------------------------ parsing
def test_parse_recorded_stat():
    """Every field the agent uses is read from its place in a recorded stat line."""
    stat = parse_stat(RECORDED_STAT)
    assert (stat.pid, stat.comm, stat.state, stat.ppid) == (12948, "python3", "R", 12945)
    assert (stat.minflt, stat.majflt) == (2855, 0)
    assert stat.cpu_ticks == 2 + 1  # utime + stime, not the children's cutime/cstime
    assert (stat.threads, stat.start_ticks, stat.rss_pages) == (1, 182938, 3355)
    assert not stat.dead


def test_parse_stat_with_parentheses_and_spaces_in_the_name():
    """A command name holding ') S 1 (' cannot shift the fields after it."""
    stat = parse_stat(HOSTILE_STAT)
    assert stat.comm == "evil) S 1 (x y"
    assert (stat.state, stat.ppid, stat.rss_pages) == ("R", 12945, 3355)


def test_parse_recorded_io_statm_and_garbage():
    """io counters come from rchar/wchar, resident pages from statm; malformed files raise ValueError."""
    assert parse_statm(b"58846 2774 1524 1 0 7851 0\n") == 2774
    assert parse_statm_pages(b"58846 2774 1524 1 0 7851 0\n") == (2774, 1250)  # resident, resident - shared
    io = parse_io(RECORDED_IO)
    assert (io.read_chars, io.write_chars) == (1686155, 2019)
    with pytest.raises(ValueError):
        parse_io(b"read_bytes: 1\n")
    with pytest.raises(ValueError):
        parse_stat(b"12 no parentheses here")
    with pytest.raises(ValueError):
        parse_stat(b"12 (short) R 1 2")


class FakeProc:
    """A procfs tree in a folder, for deterministic tests of selectors and rates."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.set_uptime(1000.0)

    def set_uptime(self, seconds: float) -> None:
        (self.root / "uptime").write_text(f"{seconds:.2f} 0.00\n")

    def write(
        self,
        pid: int,
        comm: str = "worker",
        cmdline: tuple[str, ...] = ("worker",),
        *,
        state: str = "S",
        ppid: int = 1,
        cpu_ticks: int = 0,
        threads: int = 1,
        start_ticks: int = 100,
        rss_pages: int = 1000,
        shared_pages: int = 10,
        faults: int = 0,
        io: tuple[int, int] = (0, 0),
        fds: int = 3,
    ) -> None:
        folder = self.root / str(pid)
        (folder / "fd").mkdir(parents=True, exist_ok=True)
        fields = [state, ppid, pid, pid, 0, -1, 4194304, faults, 0, 0, 0, cpu_ticks, 0, 0, 0, 20, 0,
                  threads, 0, start_ticks, 1 << 24, rss_pages] + [0] * 20
        # rewritten in place (same inode), as procfs content changes under a kept-open file
        with open(folder / "stat", "r+b" if (folder / "stat").exists() else "wb") as handle:
            handle.truncate(0)
            handle.write(f"{pid} ({comm}) {' '.join(map(str, fields))}\n".encode())
        (folder / "comm").write_text(comm + "\n")
        (folder / "cmdline").write_bytes(b"".join(a.encode() + b"\0" for a in cmdline))
        (folder / "io").write_text(f"rchar: {io[0]}\nwchar: {io[1]}\nsyscr: 0\n")
        with open(folder / "statm", "r+b" if (folder / "statm").exists() else "wb") as handle:
            handle.truncate(0)
            handle.write(f"{rss_pages * 20} {rss_pages} {shared_pages} 1 0 {rss_pages} 0\n".encode())
        for entry in (folder / "fd").iterdir():
            entry.unlink()
        for fd in range(fds):
            (folder / "fd" / str(fd)).touch()

    def exit(self, pid: int) -> None:
        """The process is reaped: its kept-open stat reads empty, its folder disappears."""
        folder = self.root / str(pid)
        with open(folder / "stat", "r+b") as handle:
            handle.truncate(0)
        with open(folder / "statm", "r+b") as handle:
            handle.truncate(0)
        for name in ("comm", "cmdline", "io"):
            (folder / name).unlink()


@pytest.fixture
def fake(tmp_path: Path) -> FakeProc:
    return FakeProc(tmp_path)


def test_selectors_resolve_oldest_first_on_a_fixture(fake: FakeProc):
    """name: and cmd: match every candidate, oldest start time first, zombies and excluded pids left out."""
    fake.write(10, "nav", ("/opt/nav", "--fast"), start_ticks=500)
    fake.write(11, "nav", ("/opt/nav", "--slow"), start_ticks=200)
    fake.write(12, "nav", ("/opt/nav",), state="Z", start_ticks=100)
    fake.write(13, "planner", ("python3", "planner.py"), start_ticks=50)
    procfs = Procfs(str(fake.root))
    assert [s.pid for s in resolve(Selector.parse("name:nav"), procfs).matches] == [11, 10]
    assert [s.pid for s in resolve(Selector.parse("cmd:--fast$"), procfs).matches] == [10]
    assert [s.pid for s in resolve(Selector.parse("cmd:planner"), procfs, exclude={13}).matches] == []
    assert [s.pid for s in resolve(Selector.parse("pid:13"), procfs, exclude={13}).matches] == [13]
    assert resolve(Selector.parse("pid:99"), procfs).matches == ()


def test_watch_rates_on_a_fixture(fake: FakeProc):
    """cpu, faults and byte rates are counter deltas over the interval; levels are read as they are."""
    fake.write(20, cpu_ticks=100, faults=10, io=(1000, 0), threads=3, rss_pages=50, fds=4)
    procfs = Procfs(str(fake.root))
    watch = ProcessWatch("c", lambda: resolve(Selector.parse("pid:20"), procfs), procfs)
    assert watch.sample(now=10.0) == (
        True, {"memory": 50.0 * PAGE_SIZE, "memory_private": 40.0 * PAGE_SIZE, "threads": 3.0, "fds": 4.0}
    )
    fake.write(20, cpu_ticks=100 + CLOCK_TICKS // 2, faults=30, io=(5000, 800), threads=3, rss_pages=60, fds=5)
    alive, metrics = watch.sample(now=12.0)
    assert alive
    assert metrics == pytest.approx(
        {
            "cpu": 25.0,  # half a second of cpu over two seconds
            "memory": 60.0 * PAGE_SIZE,
            "memory_private": 50.0 * PAGE_SIZE,  # resident minus the 10 shared pages
            "threads": 3.0,
            "fds": 5.0,
            "page_fault_rate": 10.0,
            "read_bytes_rate": 2000.0,
            "write_bytes_rate": 400.0,
        }
    )


def test_watch_restart_on_a_fixture(fake: FakeProc):
    """After an exit the component is dead with no metrics; a process started since has exact rates from zero."""
    fake.write(30, start_ticks=100)
    procfs = Procfs(str(fake.root))
    watch = ProcessWatch("c", lambda: resolve(Selector.parse("name:worker"), procfs), procfs)
    fake.set_uptime(1000.0)
    assert watch.sample(now=500.0)[0]
    fake.exit(30)
    assert watch.sample(now=501.0) == (False, {})
    # restarted 0.5 s before the next sample (uptime 1002 at now=502)
    fake.write(31, start_ticks=int(1001.5 * CLOCK_TICKS), cpu_ticks=CLOCK_TICKS // 4)
    fake.set_uptime(1002.0)
    alive, metrics = watch.sample(now=502.0)
    assert alive and watch.pid == 31
    assert metrics["cpu"] == pytest.approx(25.0)  # 0.25 s of cpu over the 1 s interval
    # a process that was already running when found has no rates for that sample
    fake.exit(31)
    fake.write(32, start_ticks=100)
    alive, metrics = watch.sample(now=503.0)
    assert alive and watch.pid == 32 and "cpu" not in metrics and "memory" in metrics


def test_zombie_is_not_alive(fake: FakeProc):
    """A process that exited but is not reaped yet (state Z) is dead."""
    fake.write(40)
    procfs = Procfs(str(fake.root))
    watch = ProcessWatch("c", lambda: resolve(Selector.parse("pid:40"), procfs), procfs)
    assert watch.sample(now=1.0)[0]
    fake.write(40, state="Z")
    assert watch.sample(now=2.0) == (False, {})


def deny_opens(monkeypatch: pytest.MonkeyPatch, suffix: str) -> None:
    """Make ``os.open`` of every path ending in ``suffix`` fail with EACCES, as a hardened procfs does for another user."""
    real_open = os.open

    def deny(path, *args, **kwargs):
        if str(path).endswith(suffix):
            raise PermissionError(errno.EACCES, "Permission denied", path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", deny)


def test_denied_io_leaves_the_byte_rates_out(fake: FakeProc, monkeypatch: pytest.MonkeyPatch):
    """Another user's process: io and fd are unreadable, the rest is still sampled."""
    fake.write(50)
    procfs = Procfs(str(fake.root))
    deny_opens(monkeypatch, "/io")
    monkeypatch.setattr(os, "listdir", lambda path: (_ for _ in ()).throw(PermissionError(13, "denied")))
    watch = ProcessWatch("c", lambda: resolve(Selector.parse("pid:50"), procfs), procfs)
    watch.sample(now=1.0)
    alive, metrics = watch.sample(now=2.0)
    assert alive
    assert set(metrics) == {"cpu", "memory", "memory_private", "threads", "page_fault_rate"}


def open_descriptors(under: Path) -> int:
    """How many descriptors this process has open now on files under ``under``.

    Only those: the rest of the process (a zenoh session of an earlier test
    closing, a neighbour's subprocess pipes) opens and closes its own.
    """
    count = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # closed between the listing and the look
            continue
        count += target.startswith(f"{under}/")
    return count


def test_failed_opens_of_a_process_leak_no_descriptor(fake: FakeProc, monkeypatch: pytest.MonkeyPatch):
    """100 failed openings (statm missing, or statm denied) leave as many descriptors open as before, and a denied one is unreadable, not an error."""
    fake.write(70)
    (fake.root / "70" / "statm").unlink()  # exited between the opens of stat and statm
    procfs = Procfs(str(fake.root))
    before = open_descriptors(fake.root)
    for _ in range(100):
        with pytest.raises(ProcessGone):
            ProcessFiles(procfs, 70)
    assert open_descriptors(fake.root) == before

    fake.write(71)
    deny_opens(monkeypatch, "/71/statm")
    watch = ProcessWatch("c", lambda: resolve(Selector.parse("pid:71"), procfs), procfs)
    for n in range(100):
        with pytest.raises(Unreadable, match="pid 71 cannot be read"):
            watch.sample(now=float(n))
    assert open_descriptors(fake.root) == before


class Published:
    """A stand-in for a zenoh publisher: keeps every observation put."""

    def __init__(self) -> None:
        self.items: list[Observation] = []

    def put(self, payload: bytes) -> None:
        self.items.append(decode_observation(payload))


@pytest.mark.parametrize("code", [errno.EACCES, errno.EIO])
def test_unreadable_process_is_skipped_not_published_dead(
    fake: FakeProc, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, code: int
):
    """A read error of a process that is still there publishes nothing (never alive=False); alive is false only once no process matches."""
    fake.write(80, cpu_ticks=0)
    procfs = Procfs(str(fake.root))
    clock = [100.0]
    agent = Agent(
        load_config(robot="r1", watch=[("c", "pid:80")]),
        None,  # type: ignore[arg-type]  (no zenoh: the publisher is a stand-in)
        procfs=procfs,
        monotonic=lambda: clock[0],
        wall=lambda: 1.7e9 + clock[0],
    )
    component = agent.components[0]
    published = Published()
    component.publisher = published  # type: ignore[assignment]
    real_pread = os.pread

    def failing_pread(fd: int, size: int, offset: int) -> bytes:
        raise OSError(code, os.strerror(code))

    def sample() -> None:
        clock[0] += 1.0
        agent.sample(component, clock[0])

    try:
        agent.prime()
        sample()
        assert [o.alive for o in published.items] == [True]
        monkeypatch.setattr(os, "pread", failing_pread)
        sample()
        sample()
        assert [o.alive for o in published.items] == [True]  # nothing for the unreadable samples
        assert component.skipped == 2 and component.seq == 1
        assert sum("sample skipped" in r.getMessage() for r in caplog.records) == 2
        monkeypatch.setattr(os, "pread", real_pread)
        fake.write(80, cpu_ticks=CLOCK_TICKS * 3 // 2)
        sample()
        after = published.items[-1]
        # the skipped samples are inside this observation's interval, and its rates span them
        assert after.alive and after.seq == 1 and after.interval == pytest.approx(3.0)
        assert after.metrics["cpu"] == pytest.approx(50.0)
        # an error once the process is gone is its exit: dead, no process metrics
        monkeypatch.setattr(os, "pread", failing_pread)
        fake.exit(80)
        sample()
        assert not published.items[-1].alive and published.items[-1].metrics == {}
    finally:
        monkeypatch.setattr(os, "pread", real_pread)
        agent.close()


def test_pidfile_that_is_a_fifo_or_holds_a_nul_resolves_to_nothing(tmp_path: Path):
    """A pidfile: path naming a FIFO, or holding a NUL byte, resolves to no process with a reason, without blocking or raising."""
    fifo = tmp_path / "nav.pid"
    os.mkfifo(fifo)
    procfs = Procfs()
    results: list = []
    resolver = threading.Thread(target=lambda: results.append(resolve(Selector.parse(f"pidfile:{fifo}"), procfs)))
    resolver.daemon = True
    resolver.start()
    resolver.join(timeout=5)
    if resolver.is_alive():  # blocked in open(): give it a writer, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail("resolving a FIFO pidfile blocked")
    resolution = results[0]
    assert resolution.matches == () and "not a regular file" in (resolution.problem or "")
    resolution = resolve(Selector("pidfile", f"{tmp_path}/a\0b"), procfs)
    assert resolution.matches == () and "cannot be read" in (resolution.problem or "")
    with pytest.raises(ValueError, match="NUL byte"):
        Selector.parse(f"pidfile:{tmp_path}/a\0b")


def test_selector_parse_errors():
    """Bad selectors are refused with a message quoting them."""
    for text, match in [
        ("nav", "expected pid:N"),
        ("proc:nav", "expected pid:N"),
        ("pid:abc", "positive integer"),
        ("pid:0", "positive integer"),
        ("cmd:(", "bad regular expression"),
        ("name:", "nothing after"),
    ]:
        with pytest.raises(ValueError, match=match):
            Selector.parse(text)


# ------------------------------------------------------- real processes
@pytest.fixture
def spawn():
    """Start real processes; every one is killed and reaped at the end of the test."""
    started: list[subprocess.Popen] = []

    def start(*argv: str, executable: str | None = None) -> subprocess.Popen:
        process = subprocess.Popen(list(argv), executable=executable)
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)


SLEEPER = "import sys, time; time.sleep(60)"
BUSY = "import sys\nwhile True: pass"


def started(procfs: Procfs, pid: int, marker: str) -> bool:
    """True once ``pid`` runs the command holding ``marker`` (exec done)."""
    try:
        return marker in " ".join(procfs.cmdline(pid))
    except ProcessGone:
        return False


def watch_pid(pid: int) -> ProcessWatch:
    procfs = Procfs()
    return ProcessWatch("c", lambda: resolve(Selector.parse(f"pid:{pid}"), procfs), procfs)


def psutil_cpu_seconds(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def measure_cpu(pid: int, window: float = 1.0) -> tuple[dict[str, float], float]:
    """Our metrics over ``window`` s and psutil's cpu % over the same window."""
    watch = watch_pid(pid)
    reference = psutil.Process(pid)
    start_cpu, start = psutil_cpu_seconds(reference), time.monotonic()
    watch.sample(start)
    time.sleep(window)  # the measurement window itself, not a synchronisation
    end = time.monotonic()
    alive, metrics = watch.sample(end)
    end_cpu = psutil_cpu_seconds(reference)
    assert alive
    return metrics, (end_cpu - start_cpu) / (end - start) * 100.0


def test_busy_process_cpu_matches_its_real_use(spawn):
    """A spinning process reads near 100 % of a core, as psutil measures over the same window."""
    busy = spawn(sys.executable, "-c", BUSY)
    ours, reference = measure_cpu(busy.pid)
    assert reference > 20.0  # it spins, even on a shared, busy 2-core machine
    assert ours["cpu"] == pytest.approx(reference, abs=5.0)


def test_sleeping_process_cpu_is_near_zero_and_levels_match_psutil(spawn):
    """A sleeping process reads ~0 % cpu, and its rss, threads and fds are what psutil says."""
    marker = uuid.uuid4().hex
    code = "import threading, time\nfor _ in range(3): threading.Thread(target=time.sleep, args=(60,), daemon=True).start()\ntime.sleep(60)"
    sleeper = spawn(sys.executable, "-c", code, marker)
    reference = psutil.Process(sleeper.pid)
    wait_for(lambda: reference.num_threads() == 4, what="the sleeper's threads")
    ours, _ = measure_cpu(sleeper.pid, window=0.5)
    assert ours["cpu"] < 2.0
    watch = watch_pid(sleeper.pid)

    def levels_agree() -> bool:
        # a process that just started may still touch pages between two reads
        _alive, metrics = watch.sample(time.monotonic())
        with reference.oneshot():
            theirs = (reference.memory_info().rss, reference.num_threads(), reference.num_fds())
        return (metrics["memory"], metrics["threads"], metrics["fds"]) == theirs

    wait_for(levels_agree, what="rss, threads and fds to agree with psutil")
    assert ours["threads"] == 4


def test_cmd_name_and_pidfile_selectors_resolve(spawn, tmp_path: Path):
    """cmd:, name: (short and beyond 15 characters) and pidfile: find the real process."""
    procfs = Procfs()
    marker = uuid.uuid4().hex
    by_cmd = spawn(sys.executable, "-c", SLEEPER, marker)
    short = tmp_path / "qbfdnamed"
    long = tmp_path / "qbfd-long-process-name"
    for link in (short, long):
        link.symlink_to(sys.executable)
    by_short = spawn(str(short), "-c", SLEEPER, marker + "s")
    by_long = spawn(str(long), "-c", SLEEPER, marker + "l")
    for process, suffix in ((by_cmd, ""), (by_short, "s"), (by_long, "l")):
        wait_for(lambda: started(procfs, process.pid, marker + suffix), what="exec")
    lineage = own_lineage(procfs)
    assert os.getpid() in lineage and os.getppid() in lineage

    def pids(text: str) -> list[int]:
        return [s.pid for s in resolve(Selector.parse(text), procfs, lineage).matches]

    assert pids(f"cmd:-c .* {marker}$") == [by_cmd.pid]
    assert pids("name:qbfdnamed") == [by_short.pid]
    assert pids("name:qbfd-long-process-name") == [by_long.pid]
    assert pids("name:qbfd-long-proc") == []  # a prefix is not the name
    pidfile = tmp_path / "nav.pid"
    pidfile.write_text(f"{by_cmd.pid}\n")
    assert pids(f"pidfile:{pidfile}") == [by_cmd.pid]
    pidfile.write_text("garbage")
    resolution = resolve(Selector.parse(f"pidfile:{pidfile}"), procfs)
    assert resolution.matches == () and "not a pid" in resolution.problem
    missing = resolve(Selector.parse(f"pidfile:{tmp_path / 'none.pid'}"), procfs)
    assert missing.matches == () and "does not exist" in missing.problem


def test_own_command_line_is_never_a_match():
    """The agent's own process and ancestors are excluded, though their command lines match."""
    procfs = Procfs()
    own = " ".join(procfs.cmdline(os.getpid()))
    selector = Selector(kind="cmd", value="x", pattern=__import__("re").compile(__import__("re").escape(own)))
    assert os.getpid() in [s.pid for s in resolve(selector, procfs).matches]
    assert os.getpid() not in [s.pid for s in resolve(selector, procfs, own_lineage(procfs)).matches]


def test_several_matches_pick_the_oldest_and_say_so_once(spawn, caplog: pytest.LogCaptureFixture):
    """With two matching processes the older one is watched, and the log says so once."""
    procfs = Procfs()
    marker = uuid.uuid4().hex
    first = spawn(sys.executable, "-c", SLEEPER, marker)
    wait_for(lambda: started(procfs, first.pid, marker), what="exec")
    second = spawn(sys.executable, "-c", SLEEPER, marker)
    wait_for(lambda: started(procfs, second.pid, marker), what="exec")
    selector = Selector.parse(f"cmd:{marker}")
    watch = ProcessWatch("nav", lambda: resolve(selector, procfs), procfs)
    with caplog.at_level(logging.INFO, logger="qbfd.agent"):
        watch.sample(time.monotonic())
        assert watch.pid == first.pid
        first.kill()
        first.wait()
        watch.sample(time.monotonic())  # the oldest is gone: the other one now
        assert watch.pid == second.pid
    said = [r for r in caplog.records if "processes match" in r.getMessage()]
    assert len(said) == 1 and f"pid {first.pid}" in said[0].getMessage()


def test_killed_and_restarted_process_is_found_again(spawn):
    """alive is false once the process is killed, and true again with the new pid after a restart."""
    procfs = Procfs()
    marker = uuid.uuid4().hex
    selector = Selector.parse(f"cmd:{marker}")
    watch = ProcessWatch("nav", lambda: resolve(selector, procfs, own_lineage(procfs)), procfs)
    first = spawn(sys.executable, "-c", SLEEPER, marker)
    wait_for(lambda: started(procfs, first.pid, marker), what="exec")
    assert watch.sample(time.monotonic())[0] and watch.pid == first.pid
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert watch.sample(time.monotonic()) == (False, {})
    assert watch.sample(time.monotonic()) == (False, {})
    second = spawn(sys.executable, "-c", SLEEPER, marker)
    wait_for(lambda: watch.sample(time.monotonic())[0], what="the restarted process")
    assert watch.pid == second.pid != first.pid
    alive, metrics = watch.sample(time.monotonic())
    assert alive and {"cpu", "memory", "threads"} <= set(metrics)
    watch.close()


def test_kept_open_files_never_describe_a_reused_pid(spawn):
    """Once a process is reaped its kept-open stat raises ProcessGone, whatever reuses the pid."""
    sleeper = spawn(sys.executable, "-c", SLEEPER)
    files = ProcessFiles(Procfs(), sleeper.pid)
    assert files.stat().pid == sleeper.pid
    sleeper.kill()
    sleeper.wait()
    with pytest.raises(ProcessGone):
        files.stat()
    files.close()
