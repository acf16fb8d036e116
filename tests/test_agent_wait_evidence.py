"""Tests of the evidence that tells idle from stuck: context switches, what threads wait for, socket demand."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from qbfd.agent.procfs import Procfs
from qbfd.agent.sampler import ProcessWatch
from qbfd.agent.selector import Selector, resolve
from qbfd.agent.tcpdiag import TCP_CLOSE_WAIT, TCP_ESTABLISHED, DiagRow, TcpDiag
from qbfd.agent.sockets import SocketFiles, SocketTotals, TcpTables, parse_socket_link, parse_tcp_table
from qbfd.agent.threads import (
    SYSCALL_TABLES,
    ThreadFiles,
    ThreadSample,
    classify,
    parse_syscall,
    parse_task_status,
    parse_wchan,
    switch_rates,
    syscall_categories,
    thread_shares,
    wchan_category,
)
from tests.live import wait_for
from tests.test_agent_sampling import deny_opens

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "procfs"
FIXTURE_PID = 7402  # see fixtures/procfs/README.md
X86 = syscall_categories("x86_64")


# ------------------------------------------------------------------ parsing
def test_parse_recorded_task_files():
    """State and both switch counts come from a recorded task status; wchan "0" and syscall -1 tell nothing."""
    status = parse_task_status((FIXTURE / "7402/task/7402/status").read_bytes())
    assert (status.state, status.voluntary, status.involuntary) == ("S", 4, 0)
    assert parse_wchan(b"poll_schedule_timeout.constprop.0\n") == "poll_schedule_timeout.constprop.0"
    assert parse_wchan(b"0") is None
    assert parse_syscall((FIXTURE / "7402/task/7403/syscall").read_bytes()) == 202
    assert parse_syscall(b"running\n") == "running"
    assert parse_syscall(b"-1 0x7ffc 0x4011\n") is None
    with pytest.raises(ValueError):
        parse_task_status(b"Name:\tx\nState:\tS (sleeping)\n")
    with pytest.raises(ValueError):
        parse_syscall(b"")


def _kernel_numbers(header: Path) -> dict[str, int]:
    text = header.read_text()
    return {name: int(number) for name, number in re.findall(r"#define __NR_(\w+)\s+(\d+)\b", text)}


@pytest.mark.parametrize(
    ("machine", "header"),
    [("x86_64", "/usr/include/x86_64-linux-gnu/asm/unistd_64.h"), ("aarch64", "/usr/include/asm-generic/unistd.h")],
)
def test_syscall_tables_agree_with_the_kernel_headers(machine: str, header: str):
    """Every system call number in a table is the one in the kernel's uapi header of that architecture."""
    path = Path(header)
    # the headers come with gcc (linux-libc-dev) on every machine of this kind: missing is a failure, not a skip
    assert path.exists(), f"{header} is not installed (Debian linux-libc-dev)"
    numbers = _kernel_numbers(path)
    assert {name: numbers.get(name) for name in SYSCALL_TABLES[machine]} == SYSCALL_TABLES[machine]


def test_classification_order_state_then_wchan_then_syscall():
    """A settling state letter wins, then a known wchan, then the system call; what nothing tells stays unclassified."""
    assert classify("R", "do_epoll_wait", 232, X86) == "running"
    assert classify("D", "folio_wait_bit_common", 0, X86) == "disk_wait"
    assert classify("t", None, None, X86) == "stopped"
    assert classify("S", "poll_schedule_timeout.constprop.0", 270, X86) == "event_wait"
    assert classify("S", "futex_wait_queue_me", None, X86) == "lock_wait"
    assert classify("S", "hrtimer_nanosleep", 202, X86) == "timer_sleep"  # wchan first
    assert classify("S", "some_driver_wait", 202, X86) == "lock_wait"  # unknown wchan: the syscall
    assert classify("S", None, 232, X86) == "event_wait"
    assert classify("S", None, "running", X86) == "running"
    assert classify("S", None, 1, X86) is None  # blocked writing: not waiting for work
    assert classify("S", None, None, X86) is None
    assert classify("S", None, 98, syscall_categories("aarch64")) == "lock_wait"  # futex on arm64
    assert syscall_categories("riscv64") == {}
    assert wchan_category("__x64_sys_pause") == "timer_sleep"
    assert wchan_category("pipe_wait_writable") is None  # a writer waiting for its reader


def test_switch_rates_follow_threads_across_exits_and_starts():
    """Threads seen twice add their increase; an exited one drops out; a new one counts from zero only if it started in the interval."""
    before = ThreadSample(3, {}, 0, 0, {1: (100, 50, 5), 2: (100, 20, 0), 3: (100, 9, 9)})
    after = ThreadSample(
        3, {}, 0, 0,
        # 2 exited; 3 is a new thread under a reused id; 4 started during the interval; 5 was there unseen
        {1: (100, 70, 6), 3: (900, 4, 1), 4: (950, 6, 2), 5: (100, 1000, 1000)},
    )
    assert switch_rates(before, after, 2.0, interval_start_ticks=800.0) == {
        "ctx_voluntary_rate": (20 + 4 + 6) / 2.0,
        "ctx_involuntary_rate": (1 + 1 + 2) / 2.0,
    }
    # without the interval's start, new threads are left out rather than guessed
    assert switch_rates(before, after, 2.0, None) == {"ctx_voluntary_rate": 10.0, "ctx_involuntary_rate": 0.5}
    shrunk = ThreadSample(1, {}, 0, 0, {1: (100, 10, 1)})  # a counter going back is never negative
    assert switch_rates(before, shrunk, 1.0, None) == {"ctx_voluntary_rate": 0.0, "ctx_involuntary_rate": 0.0}


def test_shares_leave_out_what_the_kernel_hid():
    """Shares are fractions of the examined threads; with every sleeping thread hidden the wait shares are absent, not zero."""
    seen = ThreadSample(4, {"running": 1, "lock_wait": 2}, 3, 3, {})
    shares = thread_shares(seen)
    assert shares["threads_running"] == 0.25 and shares["threads_lock_wait"] == 0.5
    assert shares["threads_event_wait"] == 0.0 and shares["threads_unclassified"] == 0.25
    hidden = thread_shares(ThreadSample(4, {"running": 1}, 3, 0, {}))
    assert hidden == {
        "threads_running": 0.25, "threads_disk_wait": 0.0, "threads_stopped": 0.0, "threads_unclassified": 0.75
    }


def test_tcp_table_counts_only_the_processes_own_sockets():
    """Of a recorded namespace-wide table only the rows of the process's inodes count: 1000 unread bytes, one connection, one to accept."""
    table = (FIXTURE / "7402/net/tcp").read_bytes()
    assert parse_tcp_table(table, {16696, 16697, 16698, 16699}) == SocketTotals(1000, 1, 1, 1, served=1)
    assert parse_tcp_table(table, {15756}) == SocketTotals(0, 1, 0)  # the client's end, another process
    assert parse_tcp_table(table, set()) == SocketTotals(0, 0, 0)
    assert parse_socket_link("socket:[16697]") == 16697
    assert parse_socket_link("pipe:[15754]") is None and parse_socket_link("socket:[x]") is None


# ------------------------------------------------------------------ fixture tree
@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of the recorded procfs tree, free to modify."""
    root = tmp_path / "proc"
    shutil.copytree(FIXTURE, root, symlinks=True)
    return root


def fixture_watch(root: Path) -> ProcessWatch:
    procfs = Procfs(str(root))
    return ProcessWatch("server", lambda: resolve(Selector.parse(f"pid:{FIXTURE_PID}"), procfs), procfs, machine="x86_64")


def set_switches(root: Path, tid: int, voluntary: int, involuntary: int) -> None:
    path = root / f"{FIXTURE_PID}/task/{tid}/status"
    text = path.read_text()
    text = re.sub(r"\nvoluntary_ctxt_switches:\t\d+", f"\nvoluntary_ctxt_switches:\t{voluntary}", text)
    text = re.sub(r"\nnonvoluntary_ctxt_switches:\t\d+", f"\nnonvoluntary_ctxt_switches:\t{involuntary}", text)
    with open(path, "r+") as handle:  # in place: the agent keeps it open
        handle.truncate(0)
        handle.write(text)


def test_recorded_server_reads_as_waiting_with_demand(tree: Path):
    """The recorded server: one thread each in select, a lock and a sleep; 1000 unread bytes, one connection, one to accept; switch rates over all threads."""
    watch = fixture_watch(tree)
    alive, metrics = watch.sample(now=10.0)
    assert alive
    assert {name: metrics[name] for name in metrics if name.startswith("threads_")} == pytest.approx(
        {
            "threads_running": 0.0, "threads_event_wait": 1 / 3, "threads_lock_wait": 1 / 3,
            "threads_timer_sleep": 1 / 3, "threads_disk_wait": 0.0, "threads_stopped": 0.0,
            "threads_unclassified": 0.0,
        }
    )
    assert (metrics["socket_pending_bytes"], metrics["socket_connections"], metrics["listen_backlog"]) == (1000, 1, 1)
    assert "ctx_voluntary_rate" not in metrics  # a rate needs the start of the interval
    set_switches(tree, 7402, 4 + 30, 0 + 2)  # main thread: 30 wake-ups, 2 preemptions
    set_switches(tree, 7404, 1 + 10, 0)
    alive, metrics = watch.sample(now=12.0)
    assert (metrics["ctx_voluntary_rate"], metrics["ctx_involuntary_rate"]) == (20.0, 1.0)


def test_hidden_wchan_and_denied_syscall_report_only_what_the_state_tells(tree: Path, monkeypatch: pytest.MonkeyPatch):
    """Under kernel restrictions (wchan "0", syscall EACCES) the wait shares are absent; states and switch rates remain."""
    for tid in (7402, 7403, 7404):
        (tree / f"{FIXTURE_PID}/task/{tid}/wchan").write_text("0")
    deny_opens(monkeypatch, "/syscall")
    watch = fixture_watch(tree)
    watch.sample(now=1.0)
    set_switches(tree, 7403, 5, 0)
    alive, metrics = watch.sample(now=2.0)
    assert alive
    assert {name for name in metrics if name.startswith("threads_")} == {
        "threads_running", "threads_disk_wait", "threads_stopped", "threads_unclassified"
    }
    assert metrics["threads_unclassified"] == 1.0
    assert metrics["ctx_voluntary_rate"] == 4.0


def test_beyond_the_cap_only_the_lowest_thread_ids_are_examined(tree: Path):
    """With a cap of two threads, the two lowest ids are examined and shares are fractions of those two."""
    sample = ThreadFiles(str(tree / f"{FIXTURE_PID}/task"), "x86_64", max_threads=2).sample(threads=3)
    assert sample is not None
    assert sample.examined == 2 and set(sample.switches) == {7402, 7403}
    assert thread_shares(sample)["threads_event_wait"] == 0.5


def test_switched_off_wait_evidence_adds_nothing(tree: Path):
    """A watch without wait evidence reports only the metrics that cost no extra read."""
    procfs = Procfs(str(tree))
    watch = ProcessWatch(
        "server", lambda: resolve(Selector.parse(f"pid:{FIXTURE_PID}"), procfs), procfs, wait_evidence=False
    )
    assert set(watch.sample(now=1.0)[1]) == {"memory", "memory_private", "threads", "fds"}


# ------------------------------------------------------------------ real processes
@pytest.fixture
def spawn() -> Iterator:
    """Start Python children running given code; killed and reaped at the end."""
    children: list[subprocess.Popen] = []

    def start(code: str, **kwargs) -> subprocess.Popen:
        child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], **kwargs)
        children.append(child)
        return child

    yield start
    for child in children:
        child.kill()
        child.wait()


def real_watch(pid: int) -> ProcessWatch:
    procfs = Procfs()
    return ProcessWatch(f"pid{pid}", lambda: resolve(Selector.parse(f"pid:{pid}"), procfs), procfs)


def settled_metrics(watch: ProcessWatch, condition, what: str, window: float = 1.0) -> dict[str, float]:
    """Metrics over an interval of at least ``window`` s at both ends of which ``condition`` held (polled to a deadline).

    Both ends: an interval that began before the process settled (its start-up, say) would say little about the state.
    """
    state = {"at": time.monotonic(), "held": False}
    watch.sample(state["at"])

    def ready():
        now = time.monotonic()
        if now - state["at"] < window:
            return None
        alive, metrics = watch.sample(now)
        held = alive and condition(metrics)
        settled = held and state["held"]
        state.update(at=now, held=held)
        return metrics if settled else None

    return wait_for(ready, timeout=20.0, what=what, interval=0.1)


def test_lock_order_deadlock_reads_as_all_threads_in_lock_wait(spawn):
    """Two threads taking two locks in opposite order (and main joining them): all threads wait for a lock and none switches."""
    child = spawn(
        """
        import threading
        first, second = threading.Lock(), threading.Lock()
        both_hold_one = threading.Barrier(2)
        def take(a, b):
            with a:
                both_hold_one.wait()
                with b:
                    pass
        workers = [threading.Thread(target=take, args=pair) for pair in ((first, second), (second, first))]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        """
    )
    metrics = settled_metrics(
        real_watch(child.pid), lambda m: m.get("threads") == 3 and m.get("threads_lock_wait") == 1.0, "the deadlock"
    )
    assert metrics["ctx_voluntary_rate"] <= 1.0 and metrics["ctx_involuntary_rate"] <= 1.0
    assert metrics["cpu"] < 5.0


def test_endless_loop_reads_as_running_and_preempted(spawn):
    """A busy loop sharing its cpu with another: its thread runs, and is switched out involuntarily."""
    loop = "import os\nos.sched_setaffinity(0, {0})\nwhile True:\n    pass\n"
    busy = spawn(loop)
    spawn(loop)  # the competitor on the same cpu: preemption without depending on the host's load
    metrics = settled_metrics(
        real_watch(busy.pid),
        lambda m: m.get("threads_running", 0) > 0 and m.get("ctx_involuntary_rate", 0) > 0,
        "the loop to run and be preempted",
    )
    assert metrics["cpu"] > 10.0


def test_idle_server_reads_as_event_wait(spawn):
    """A server waiting in select and another in epoll on idle loopback sockets: its thread waits for an event."""
    waits = (
        "select.select([listener], [], [])",
        "poller = selectors.EpollSelector(); poller.register(listener, selectors.EVENT_READ); poller.select()",
    )
    for wait in waits:
        child = spawn(
            f"""
            import select, selectors, socket
            listener = socket.socket()
            listener.bind(("127.0.0.1", 0))
            listener.listen()
            {wait}
            """
        )
        metrics = settled_metrics(
            real_watch(child.pid), lambda m: m.get("threads_event_wait", 0) > 0, f"the server to wait ({wait})", 0.2
        )
        assert metrics["threads_running"] == 0.0 and metrics["listen_backlog"] == 0.0


def test_server_that_stopped_reading_shows_pending_bytes_and_backlog(spawn):
    """A server that accepted one connection and then stops reading and accepting: unread bytes, one connection, connections waiting."""
    server = spawn(
        """
        import socket, sys, time
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen(16)
        print(listener.getsockname()[1], flush=True)
        connection, _ = listener.accept()
        time.sleep(600)  # stuck: reads and accepts nothing more
        """,
        stdout=subprocess.PIPE,
        text=True,
    )
    port = int(server.stdout.readline())
    clients = [socket.create_connection(("127.0.0.1", port), timeout=5)]
    try:
        wait_for(lambda: real_watch(server.pid).sample(time.monotonic())[1].get("socket_connections", 0) >= 1,
                 what="the connection to be accepted")
        clients[0].sendall(bytes(range(256)) * 64)  # 16 KiB, well within the socket buffers
        clients += [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(2)]
        watch = real_watch(server.pid)
        metrics = wait_for(
            lambda: (m := watch.sample(time.monotonic())[1]).get("socket_pending_bytes", 0) >= 16384
            and m.get("listen_backlog", 0) >= 2 and m,
            what="pending bytes and backlog",
        )
        assert metrics["socket_connections"] == 1.0  # the un-accepted ones are the listener's, not yet the server's
        assert metrics["threads_timer_sleep"] == 1.0
    finally:
        for client in clients:
            client.close()


def test_requests_waiting_for_a_reply_are_counted_on_served_connections(spawn):
    """A server that answers one connection, only reads the next and leaves a third the peer closed: one answered, two waiting.

    Its own outgoing connection (to the test's listener) is not served: the
    data coming in on it is no request to this process.
    """
    outside = socket.socket()
    outside.bind(("127.0.0.1", 0))
    outside.listen()
    server = spawn(
        f"""
        import socket, sys, time
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen(16)
        out = socket.create_connection(("127.0.0.1", {outside.getsockname()[1]}))
        print(listener.getsockname()[1], flush=True)
        answered, _ = listener.accept()
        answered.recv(100)
        answered.sendall(b"reply")
        unanswered, _ = listener.accept()
        unanswered.recv(100)  # read, never answered: stuck
        closed, _ = listener.accept()  # its peer closes; it never notices
        print("ready", flush=True)
        time.sleep(600)
        """,
        stdout=subprocess.PIPE,
        text=True,
    )
    port = int(server.stdout.readline())
    peer, _ = outside.accept()
    clients = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(3)]
    try:
        clients[0].sendall(b"request")
        assert clients[0].recv(100) == b"reply"
        clients[1].sendall(b"request")
        assert server.stdout.readline() == "ready\n"
        clients[2].close()
        peer.sendall(b"data in on the server's own outgoing connection")
        watch = real_watch(server.pid)
        metrics = wait_for(
            lambda: (m := watch.sample(time.monotonic())[1]).get("requests_unanswered") == 2.0 and m,
            what="two requests waiting",
        )
        assert metrics["connections_served"] == 3.0  # the closed one lingers in CLOSE_WAIT, still its
        assert metrics["socket_connections"] == 3.0  # ESTABLISHED only: the two served and its own outgoing one
        assert metrics["listen_sockets"] == 1.0
    finally:
        for client in clients:
            client.close()
        peer.close()
        outside.close()


def test_answer_due_from_traffic_times_and_segment_counts():
    """A request is waiting when data came in after data went out, when nothing ever went out, or when only data came in since the last listing."""
    def row(recv_ms, sent_ms, segs_in, segs_out, state=TCP_ESTABLISHED):
        return DiagRow(1, state, 80, 0, recv_ms, sent_ms, segs_in, segs_out)

    assert row(10, 50, 3, 2).answer_due()  # came in 10 ms ago, the last reply went out 50 ms ago
    assert not row(50, 10, 3, 3).answer_due()  # answered since
    assert row(8, 8, 1, 0).answer_due()  # the first request, in the tick the connection started: never answered
    assert not row(8, 8, 1, 1).answer_due()  # request and reply within one tick
    assert row(8, 8, 5, 4).answer_due(before=row(900, 900, 4, 4))  # a request since the last listing, no reply
    assert not row(8, 8, 5, 5).answer_due(before=row(900, 900, 4, 4))
    assert not row(8, 8, None, None).answer_due(before=row(900, 900, None, None))  # a kernel before 4.6: times only
    assert row(500, 500, 0, 0, state=TCP_CLOSE_WAIT).answer_due()  # the peer gave up waiting


@pytest.fixture
def own_sockets() -> Iterator[set[int]]:
    """The inodes of an IPv4 and (where the host has it) an IPv6 listener with a connection to each, in this
    process, a request sent on each connection; closed after the test."""
    opened = []
    for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::1")):
        try:
            listener = socket.socket(family)
            listener.bind((host, 0))
        except OSError:
            assert family == socket.AF_INET6  # IPv4 on loopback is always there
            continue
        listener.listen(4)
        client = socket.create_connection(listener.getsockname()[:2], timeout=5)
        served, _ = listener.accept()
        client.sendall(b"request")
        opened += [listener, client, served]
    yield {os.fstat(s.fileno()).st_ino for s in opened}
    for s in opened:
        s.close()


def test_one_dump_of_both_families_lists_what_a_dump_of_each_does(own_sockets):
    """The older request (one walk of the kernel's hash for IPv4 and IPv6) is answered here and gives this process's
    sockets as sock_diag's request per family does: the same states, ports, queues and traffic counts."""
    inodes = own_sockets
    connections = len(inodes) // 3
    with contextlib.closing(TcpDiag()) as diag:
        wait_for(lambda: sum(r.rx_queue == 7 for i, r in diag.dump_by_family().items() if i in inodes) == connections,
                 what="each request to wait unread on its served socket")
        both = {i: r for i, r in diag.dump().items() if i in inodes}
        by_family = {i: r for i, r in diag.dump_by_family().items() if i in inodes}
        assert diag.both_at_once  # this kernel answers the one-walk request
    assert set(both) == inodes
    # the times move on between the two dumps (ms since): the rest is the same
    same = lambda r: (r.state, r.local_port, r.rx_queue, r.segs_in, r.segs_out)  # noqa: E731
    assert {i: same(r) for i, r in both.items()} == {i: same(r) for i, r in by_family.items()}
    assert sum(r.listening for r in both.values()) == connections
    assert all(r.last_recv_ms is not None for r in both.values() if not r.listening)


def test_a_kernel_that_refuses_the_one_walk_request_is_asked_per_family_from_then_on(monkeypatch, own_sockets):
    """An error answer to the older request (here a real one: the kernel's to a request too short to read) makes
    the dump fall back to a request per family, for good, with the same sockets."""
    from qbfd.agent import tcpdiag

    def too_short(seq=1):
        header = tcpdiag._NLMSGHDR.pack(16 + 8, tcpdiag.TCPDIAG_GETSOCK, tcpdiag.NLM_F_REQUEST | tcpdiag.NLM_F_DUMP, seq, 0)
        return header + bytes(8)

    with contextlib.closing(TcpDiag()) as diag:
        good = tcpdiag.both_families_request
        monkeypatch.setattr(tcpdiag, "both_families_request", too_short)
        rows = diag.dump()
        assert not diag.both_at_once
        assert own_sockets <= set(rows)
        monkeypatch.setattr(tcpdiag, "both_families_request", good)
        diag.dump()
        assert not diag.both_at_once  # not asked again


def test_a_request_the_kernel_drops_unanswered_holds_the_dump_for_the_timeout_only(monkeypatch, own_sockets):
    """A request whose header claims more bytes than were sent is dropped without an answer: after ANSWER_TIMEOUT the
    dump asks per family on a new socket and lists the sockets."""
    from qbfd.agent import tcpdiag

    monkeypatch.setattr(tcpdiag, "ANSWER_TIMEOUT", 0.2)
    monkeypatch.setattr(tcpdiag, "both_families_request", lambda seq=1: tcpdiag.dump_request(socket.AF_INET, seq)[:24])
    with contextlib.closing(TcpDiag()) as diag:
        started = time.monotonic()
        rows = diag.dump()
        assert time.monotonic() - started >= 0.2 and not diag.both_at_once
    assert own_sockets <= set(rows)


def test_without_sock_diag_the_tables_give_everything_but_unanswered_requests(spawn):
    """Where netlink is not used (another namespace), the /proc tables give the served connections, not the waiting requests."""
    server = spawn(
        """
        import socket, sys, time
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen(16)
        print(listener.getsockname()[1], flush=True)
        connection, _ = listener.accept()
        connection.recv(100)
        time.sleep(600)
        """,
        stdout=subprocess.PIPE,
        text=True,
    )
    port = int(server.stdout.readline())
    client = socket.create_connection(("127.0.0.1", port), timeout=5)
    try:
        client.sendall(b"request")
        procfs = Procfs()
        watch = ProcessWatch("server", lambda: resolve(Selector.parse(f"pid:{server.pid}"), procfs), procfs,
                             tcp_tables=TcpTables(use_diag=False))
        metrics = wait_for(
            lambda: (m := watch.sample(time.monotonic())[1]).get("connections_served") == 1.0 and m,
            what="the connection to be accepted",
        )
        assert "requests_unanswered" not in metrics
        assert metrics["socket_connections"] == 1.0 and metrics["listen_sockets"] == 1.0
    finally:
        client.close()


def test_new_threads_count_their_switches_from_their_start(spawn):
    """A thread started between two samples adds the switches it made since its start, though the previous sample never saw it."""
    child = spawn(
        """
        import sys, threading, time
        def burst(done):
            for _ in range(100):
                time.sleep(0.001)  # one voluntary switch each
            print("done", flush=True)
            done.wait()
        sys.stdin.readline()
        threading.Thread(target=burst, args=(threading.Event(),)).start()
        time.sleep(600)
        """,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    watch = real_watch(child.pid)
    wait_for(lambda: watch.sample(time.monotonic())[1].get("threads_event_wait") == 1.0, what="the child to wait for its input")
    start = time.monotonic()
    watch.sample(start)
    child.stdin.write("go\n")
    child.stdin.flush()
    assert child.stdout.readline() == "done\n"
    end = time.monotonic()
    alive, metrics = watch.sample(end)
    assert metrics["threads"] == 2.0
    assert metrics["ctx_voluntary_rate"] * (end - start) >= 100


def test_one_reading_of_the_tcp_tables_serves_a_namespace_for_a_pass(tree: Path):
    """Watches sharing TcpTables read a namespace's tables once per TABLE_MAX_AGE; later samples read them again."""
    tables = TcpTables(max_age=0.1)
    first, second = (SocketFiles(str(tree / str(FIXTURE_PID)), tables) for _ in range(2))
    assert first.sample(fds=7, now=5.0) == SocketTotals(1000, 1, 1, 1, served=1)
    table = tree / f"{FIXTURE_PID}/net/tcp"
    header = table.read_bytes().splitlines(keepends=True)[0]
    with open(table, "r+b") as handle:  # in place: the files are kept open
        handle.truncate(0)
        handle.write(header)
    assert second.sample(fds=7, now=5.05) == SocketTotals(1000, 1, 1, 1, served=1)  # the same pass: the same reading
    assert second.sample(fds=7, now=5.5) == SocketTotals(0, 0, 0)
