"""`qbfd router`: a real router process that clients on loopback can use."""

from __future__ import annotations

from qbfd.common.transport import free_tcp_port
from tests.live import client, qbfd_process, wait_for


def test_router_command_serves_clients_and_stops_cleanly():
    """Two clients of `qbfd router --listen` exchange a sample; SIGTERM ends the router with status 0."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with qbfd_process("router", "--listen", endpoint, capture=True) as router:
        wait_for(lambda: "listening" in (router.stdout.readline() or ""), 15, "the router's start line")
        with client(endpoint) as a, client(endpoint) as b:
            got = []
            sub = b.declare_subscriber("qbfd/test/**", lambda s: got.append(s.payload.to_bytes()))
            wait_for(lambda: (a.put("qbfd/test/x", b"hello"), got)[1], 10, "a sample through the router")
            assert got[0] == b"hello"
            sub.undeclare()
        router.terminate()
        assert router.wait(10) == 0


def test_router_refuses_a_bad_config_file(tmp_path):
    """A missing zenoh config file is a clear error naming it, exit status 2."""
    with qbfd_process("router", "--config", str(tmp_path / "nope.json5"), capture=True) as router:
        assert router.wait(15) == 2
        out = router.stdout.read()
    assert "nope.json5" in out and "not found" in out
