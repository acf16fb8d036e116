"""Access control with deploy/zenoh/secure/: a real router, the real services, and clients that try to forge.

``make-certs.sh`` makes a CA, certificates, passwords and client
configurations into a temporary directory; ``qbfd router`` loads the
secure router configuration (mutual TLS, user/password, the access control
list) on a free loopback port; a real diagnoser and a real agent of robot
r1 connect with theirs. Then clients try what the list forbids: connecting
with a wrong password, an unknown user, no credentials, no client
certificate, one of another CA, or over plain TCP (refused: the session
does not open); as robot r1, putting r2's observations, estimates, states
and the fleet, wildcard puts, answering queries on ``qbfd/**`` and
declaring r2's liveliness token; as a viewer, putting and answering. Each
refusal is read where it would show: at subscribers and in ``qbfd get``
of authorised clients, while the authorised flows (the agent's
observations, the diagnoser's estimates and answers) keep arriving there.
Secrets files readable by others stop each command before it connects.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest
import zenoh
from zenoh.ext import (
    CacheConfig,
    HistoryConfig,
    MissDetectionConfig,
    RecoveryConfig,
    declare_advanced_publisher,
    declare_advanced_subscriber,
)

from qbfd.common import keys
from qbfd.common.client import query
from qbfd.common.errors import ConfigError
from qbfd.common.schema import (
    Estimate,
    FleetState,
    Observation,
    RobotState,
    decode_fleet_state,
    decode_observation,
    encode,
)
from qbfd.common.transport import free_tcp_port, make_config, open_session
from tests.live import ROOT, debian_tool, stop_group, wait_for

pytestmark = pytest.mark.slow

SECURE = ROOT / "deploy" / "zenoh" / "secure"
CLIENTS = ("diagnoser", "agent-r1", "agent-r2", "viewer", "operator")
#: what every forged message carries, to be recognised wherever it arrives
FORGED = "forged by the test"


def make_certs(directory: Path, *clients: str) -> None:
    subprocess.run(
        ["sh", str(SECURE / "make-certs.sh"), "-n", "127.0.0.1", str(directory), *clients],
        check=True, capture_output=True, text=True, timeout=60,
    )


def passwords(directory: Path) -> dict[str, str]:
    lines = (directory / "passwords.txt").read_text().split()
    return dict(line.split(":", 1) for line in lines)


def forged_estimate(robot: str = "r1", component: str = "worker") -> Estimate:
    return Estimate(
        robot=robot, component=component, t=time.time(), plugin="qbfd", posterior={"ok": 0.01, "deadlock": 0.99},
        p_failure=0.99, detection="failure", diagnosis="deadlock", level="ERROR", stale=False, obs_seq=1,
        message=FORGED, evidence_t=time.time(),
    )


def observation(robot: str, component: str, seq: int = 0) -> Observation:
    return Observation(robot=robot, component=component, seq=seq, t=time.time(), interval=1.0, alive=True,
                       metrics={"cpu": 1.0})


class Output:
    """The output of a subprocess, read on a thread so that the pipe never fills."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()

    def text(self) -> str:
        return "".join(self.lines)


def start(*args: str) -> tuple[subprocess.Popen, Output]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "qbfd", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True,
    )
    return proc, Output(proc)


def qbfd(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qbfd", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


class Seen:
    """What a subscriber (or liveliness subscriber) received, as (key, payload, arrival) rows."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.rows.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def keys(self, since: float = 0.0) -> list[str]:
        with self._lock:
            return [k for k, _, t in self.rows if t >= since]

    def forged(self) -> list[str]:
        """Keys of what arrived forged: carrying the mark, or about robot r2 (whose agent never runs)."""
        with self._lock:
            return [k for k, p, _ in self.rows if FORGED.encode() in p or k.startswith("qbfd/r2/")]


# ------------------------------------------------------------------ the deployment
@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> tuple[Path, Path]:
    """The deployment's certificates and configurations, and a rogue CA's agent-r1 certificate."""
    debian_tool("openssl", "openssl")
    directory = tmp_path_factory.mktemp("secure")
    make_certs(directory)
    rogue = tmp_path_factory.mktemp("rogue")
    make_certs(rogue, "agent-r1")  # same common name, another authority
    return directory, rogue


@pytest.fixture(scope="module")
def deployment(pki) -> Iterator[dict[str, Any]]:
    """The secure router, the diagnoser and robot r1's agent, each a real process with its configuration."""
    directory, _ = pki
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    procs = []
    try:
        router, router_out = start("router", "--zenoh-config", str(directory / "router.json5"), "--listen", endpoint)
        procs.append(router)
        wait_for(lambda: "listening" in router_out.text() or router.poll() is not None, 20, "the router's start line")
        assert router.poll() is None, router_out.text()
        diagnoser, diagnoser_out = start(
            "diagnoser", "--zenoh-config", str(directory / "diagnoser.json5"), "--connect", endpoint,
            "--warmup", "2", "--log-level", "WARNING",
        )
        procs.append(diagnoser)
        agent, agent_out = start(
            "agent", "--robot", "r1", "--zenoh-config", str(directory / "agent-r1.json5"), "--connect", endpoint,
            "--exec", "worker=sleep 600", "--min-interval", "0.5", "--max-interval", "1", "--log-level", "WARNING",
        )
        procs.append(agent)
        viewer = open_session("client", connect=[endpoint], config_file=directory / "viewer.json5")
        estimates = Seen()
        subs = [viewer.declare_subscriber(k, estimates) for k in (keys.ALL_ESTIMATES, keys.ALL_STATES, keys.FLEET_KEY)]
        try:
            def running() -> bool:
                for p, out in ((router, router_out), (diagnoser, diagnoser_out), (agent, agent_out)):
                    assert p.poll() is None, f"{p.args[3]} exited: {out.text()}"
                return "qbfd/r1/worker/estimate" in estimates.keys()

            wait_for(running, 40, "the diagnoser's first estimate of r1/worker at the viewer", interval=0.2)
            yield {"endpoint": endpoint, "dir": directory, "viewer": viewer, "estimates": estimates,
                   "outputs": {"router": router_out, "diagnoser": diagnoser_out, "agent": agent_out}}
        finally:
            for s in subs:
                s.undeclare()
            viewer.close()
    finally:
        for p in reversed(procs):
            stop_group(p)


@pytest.fixture
def diagnoser_eyes(deployment) -> Iterator[Seen]:
    """A second session with the diagnoser's identity, subscribed to every observation."""
    session = open_session("client", connect=[deployment["endpoint"]], config_file=deployment["dir"] / "diagnoser.json5")
    seen = Seen()
    sub = session.declare_subscriber(keys.ALL_OBS, seen)
    try:
        yield seen
    finally:
        sub.undeclare()
        session.close()


def fresh_estimates(deployment, since: float, n: int = 2) -> None:
    """Wait for ``n`` of the diagnoser's estimates of r1/worker arriving at the viewer after ``since``.

    The forged messages went to the router before ``since``: by then, had
    the router let them through, they would have arrived as well.
    """
    wait_for(lambda: deployment["estimates"].keys(since).count("qbfd/r1/worker/estimate") >= n, 20,
             f"{n} fresh estimates of r1/worker from the diagnoser", interval=0.1)


def agents_alive(deployment) -> set[str]:
    """The agents' liveliness tokens a viewer's liveliness get finds, polled until robot r1's is among them.

    Polled, not asked once: r1's token must show (the positive control), and
    every answer on the way is kept, so that a forged token in any of them is seen.
    """
    found: set[str] = set()

    def ask() -> bool:
        replies = deployment["viewer"].liveliness().get(keys.ALL_AGENTS, timeout=2.0)
        answer = {str(r.ok.key_expr) for r in replies if r.ok}
        found.update(answer)
        return "qbfd/r1/agent" in answer

    try:
        wait_for(ask, 15, "robot r1's agent token in a liveliness get", interval=0.2)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; the agent said: {deployment['outputs']['agent'].text()[-2000:]}") from None
    return found


def get_rows(deployment, selector: str) -> list[dict]:
    """``qbfd get --json`` as a viewer would run it."""
    done = qbfd("get", selector, "--json", "--zenoh-config", str(deployment["dir"] / "viewer.json5"),
                "--connect", deployment["endpoint"])
    assert done.returncode == 0, done.stdout + done.stderr
    return [json.loads(line) for line in done.stdout.splitlines() if line.strip()]


# ------------------------------------------------------------------ authorised flows
def test_the_diagnosers_estimates_and_answers_reach_a_viewer(deployment, diagnoser_eyes):
    """Through the secure router the agent's observations reach the diagnoser, its estimates, states and answers the viewer."""
    wait_for(lambda: "qbfd/r1/worker/obs" in diagnoser_eyes.keys(), 15, "r1/worker's observations")
    seen = deployment["estimates"]
    wait_for(lambda: {"qbfd/r1/state", "qbfd/fleet"} <= set(seen.keys()), 20, "r1's state and the fleet's")
    rows = get_rows(deployment, "qbfd/r1/worker/estimate")
    assert len(rows) == 1 and rows[0]["key"] == "qbfd/r1/worker/estimate" and rows[0]["message"] != FORGED, rows
    assert {r["key"] for r in get_rows(deployment, "qbfd/fleet")} == {"qbfd/fleet"}
    assert agents_alive(deployment) == {"qbfd/r1/agent"}
    liveliness = deployment["viewer"].liveliness()
    wait_for(lambda: [r for r in liveliness.get(keys.DIAGNOSER_KEY, timeout=2.0) if r.ok], 15, "the diagnoser's token")
    watch = qbfd("watch", "--once", "--zenoh-config", str(deployment["dir"] / "viewer.json5"),
                 "--connect", deployment["endpoint"])
    assert watch.returncode == 0 and "worker" in watch.stdout, watch.stdout + watch.stderr


def test_only_an_operator_resets_a_baseline(deployment):
    """`qbfd baseline reset r1/worker` as the operator is answered by the diagnoser; as a viewer it never reaches it."""
    def reset(client: str) -> subprocess.CompletedProcess:
        return qbfd("baseline", "reset", "r1/worker", "--timeout", "3", "--connect", deployment["endpoint"],
                    "--zenoh-config", str(deployment["dir"] / f"{client}.json5"))

    viewer = reset("viewer")
    assert viewer.returncode == 1 and "no diagnoser answered" in viewer.stderr, viewer.stdout + viewer.stderr
    operator = reset("operator")
    assert operator.returncode == 0 and operator.stdout.strip(), operator.stdout + operator.stderr


# ------------------------------------------------------------------ refused connections
def _client_config(path: Path, *, ca: Path, cert: Path | None, key: Path | None,
                   user: str | None, password: str | None) -> Path:
    tls: dict[str, Any] = {"root_ca_certificate": str(ca), "verify_name_on_connect": True}
    if cert is not None:
        tls |= {"enable_mtls": True, "connect_certificate": str(cert), "connect_private_key": str(key)}
    transport: dict[str, Any] = {"link": {"tls": tls}}
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    path.write_text(json.dumps({"mode": "client", "transport": transport}))
    path.chmod(0o600)
    return path


REFUSED = {
    # name: (certificate from, user, password of, over plain tcp)
    "wrong password": ("viewer", "viewer", None, False),
    "unknown user": ("viewer", "mallory", "viewer", False),
    "no credentials": ("viewer", None, None, False),
    "no client certificate": (None, "viewer", "viewer", False),
    "certificate of another CA": ("rogue agent-r1", "agent-r1", "agent-r1", False),
    "plain tcp": ("viewer", "viewer", "viewer", True),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_client_without_its_credentials_is_refused(deployment, pki, tmp_path, case):
    """Wrong password, unknown user, no credentials, no or a rogue client certificate, plain TCP: no session opens."""
    directory, rogue = pki
    cert_of, user, password_of, plain = REFUSED[case]
    known = passwords(directory)
    if cert_of is None:
        cert = key = None
    elif cert_of.startswith("rogue "):
        name = cert_of.split()[1]
        cert, key = rogue / f"{name}.pem", rogue / f"{name}.key"
    else:
        cert, key = directory / f"{cert_of}.pem", directory / f"{cert_of}.key"
    password = known[password_of] if password_of else ("not-the-password" if user else None)
    config = _client_config(tmp_path / "client.json5", ca=directory / "ca.pem", cert=cert, key=key,
                            user=user, password=password)
    endpoint = deployment["endpoint"].replace("tls/", "tcp/") if plain else deployment["endpoint"]
    started = time.monotonic()
    with pytest.raises(ConfigError) as refused:
        open_session("client", connect=[endpoint], config_file=config).close()
    took = time.monotonic() - started
    assert took < 15, f"refused only after {took:.1f} s"
    assert endpoint in str(refused.value) and "credentials" in str(refused.value), str(refused.value)


# ------------------------------------------------------------------ forgery
def test_robot_r1_cannot_forge_what_others_publish_or_answer(deployment, diagnoser_eyes):
    """As agent-r1: r2's observations, estimates, states, the fleet, wildcard puts, a qbfd/** queryable and r2's token never arrive."""
    endpoint, directory = deployment["endpoint"], deployment["dir"]
    mallet = open_session("client", connect=[endpoint], config_file=directory / "agent-r1.json5")
    asked: list[str] = []

    def answer(q: Any) -> None:
        asked.append(str(q.key_expr))
        q.reply("qbfd/r1/worker/estimate", encode(forged_estimate()))

    tokens = Seen()
    viewer = deployment["viewer"]
    token_sub = viewer.liveliness().declare_subscriber(keys.ALL_AGENTS, tokens, history=True)
    declared = []
    try:
        forged = encode(forged_estimate())
        for key in ("qbfd/r1/worker/estimate", "qbfd/r1/*/estimate", "qbfd/r1/**", "qbfd/**", "qbfd/*/*/estimate"):
            mallet.put(key, forged)
        mallet.put("qbfd/r1/state", encode(RobotState(
            robot="r1", t=time.time(), p_failure=0.99, level="ERROR", detection="failure",
            components={"worker": "ERROR"}, failed=["worker"], stale=[], message=FORGED)))
        mallet.put("qbfd/fleet", encode(FleetState(t=time.time(), p_failure=0.99, expected_failed=1.0, level="ERROR",
                                                   robots={"r1": "ERROR"}, message=FORGED)))
        mallet.put("qbfd/r2/worker/obs", encode(observation("r2", "worker")))
        declared.append(mallet.declare_queryable("qbfd/**", answer))
        declared.append(mallet.declare_queryable("qbfd/r1/worker/estimate", answer))
        declared.append(mallet.liveliness().declare_token("qbfd/r2/agent"))
        # its own observations are allowed: this one shows its session is up and its puts reach the router
        mallet.put("qbfd/r1/probe/obs", encode(observation("r1", "probe")))
        wait_for(lambda: "qbfd/r1/probe/obs" in diagnoser_eyes.keys(), 15, "agent-r1's allowed observation")
        fresh_estimates(deployment, time.monotonic())

        rows = get_rows(deployment, "qbfd/r1/worker/estimate")
        assert len(rows) == 1 and rows[0]["message"] != FORGED, rows
        assert all(r["message"] != FORGED for r in get_rows(deployment, "qbfd/r1/*/estimate"))
        assert asked == [], f"queries reached agent-r1's queryables: {asked}"
        assert deployment["estimates"].forged() == []
        assert diagnoser_eyes.forged() == [], "r2's observation reached the diagnoser"
        assert agents_alive(deployment) == {"qbfd/r1/agent"}
        assert "qbfd/r1/agent" in tokens.keys() and "qbfd/r2/agent" not in tokens.keys(), tokens.keys()
    finally:
        token_sub.undeclare()
        for d in declared:
            d.undeclare()
        mallet.close()


def test_without_the_list_the_same_forgeries_arrive(pki, tmp_path):
    """The control: the same router with its access control list off lets agent-r1's forged estimate, answer and r2 token through."""
    directory, _ = pki
    text = (directory / "router.json5").read_text()
    config = tmp_path / "router.json5"
    config.write_text(text.replace("access_control: {\n    enabled: true,", "access_control: {\n    enabled: false,"))
    assert config.read_text() != text
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    router, out = start("router", "--zenoh-config", str(config), "--listen", endpoint)
    try:
        wait_for(lambda: "listening" in out.text() or router.poll() is not None, 20, "the router's start line")
        viewer = open_session("client", connect=[endpoint], config_file=directory / "viewer.json5")
        mallet = open_session("client", connect=[endpoint], config_file=directory / "agent-r1.json5")
        try:
            seen = Seen()
            sub = viewer.declare_subscriber(keys.ALL_ESTIMATES, seen)
            queryable = mallet.declare_queryable(
                "qbfd/**", lambda q: q.reply("qbfd/r1/worker/estimate", encode(forged_estimate())))
            token = mallet.liveliness().declare_token("qbfd/r2/agent")

            def forged_arrived() -> list[str]:
                mallet.put("qbfd/r1/worker/estimate", encode(forged_estimate()))
                return seen.forged()

            wait_for(forged_arrived, 10, "the forged estimate at the viewer", interval=0.2)
            rows = query(viewer, "qbfd/r1/worker/estimate")
            assert [m.message for _, m in rows] == [FORGED], rows
            replies = viewer.liveliness().get(keys.ALL_AGENTS, timeout=2.0)
            assert "qbfd/r2/agent" in {str(r.ok.key_expr) for r in replies if r.ok}
            for d in (sub, queryable, token):
                d.undeclare()
        finally:
            mallet.close()
            viewer.close()
    finally:
        stop_group(router)


def test_a_viewer_cannot_publish_or_answer(deployment, diagnoser_eyes):
    """As a viewer: a put of an estimate or an observation and a queryable never reach anyone; the diagnoser's rows do."""
    mallet = open_session("client", connect=[deployment["endpoint"]], config_file=deployment["dir"] / "viewer.json5")
    asked: list[str] = []

    def answer(q: Any) -> None:
        asked.append(str(q.key_expr))
        q.reply("qbfd/r1/worker/estimate", encode(forged_estimate()))

    try:
        queryable = mallet.declare_queryable("qbfd/r1/worker/estimate", answer)
        mallet.put("qbfd/r1/worker/estimate", encode(forged_estimate()))
        mallet.put("qbfd/r2/worker/obs", encode(observation("r2", "worker")))
        token = mallet.liveliness().declare_token("qbfd/r2/agent")
        fresh_estimates(deployment, time.monotonic())
        rows = get_rows(deployment, "qbfd/r1/worker/estimate")
        assert len(rows) == 1 and rows[0]["message"] != FORGED, rows
        assert asked == [] and deployment["estimates"].forged() == [] and diagnoser_eyes.forged() == []
        assert agents_alive(deployment) == {"qbfd/r1/agent"}
        token.undeclare()
        queryable.undeclare()
    finally:
        mallet.close()


def test_a_password_with_another_clients_certificate_is_allowed_nothing(deployment, pki, diagnoser_eyes, tmp_path):
    """agent-r1's password with agent-r2's certificate opens a session that the list lets do nothing: neither robot's puts arrive."""
    directory, _ = pki
    config = _client_config(tmp_path / "mixed.json5", ca=directory / "ca.pem", cert=directory / "agent-r2.pem",
                            key=directory / "agent-r2.key", user="agent-r1", password=passwords(directory)["agent-r1"])
    mallet = open_session("client", connect=[deployment["endpoint"]], config_file=config)
    try:
        for robot in ("r1", "r2"):
            mallet.put(f"qbfd/{robot}/mixed/obs", encode(observation(robot, "mixed")))
        mallet.put("qbfd/r1/worker/estimate", encode(forged_estimate()))
        fresh_estimates(deployment, time.monotonic())
        assert not [k for k in diagnoser_eyes.keys() if "/mixed/" in k]
        assert deployment["estimates"].forged() == []
    finally:
        mallet.close()


def test_the_diagnoser_fetches_an_agents_cached_observations_through_the_list(deployment):
    """Zenoh's advanced publisher and subscriber pass the list: a late subscriber gets r1's cached observations, never r2's."""
    endpoint, directory = deployment["endpoint"], deployment["dir"]
    agent = open_session("client", connect=[endpoint], config_file=directory / "agent-r1.json5")
    diagnoser = open_session("client", connect=[endpoint], config_file=directory / "diagnoser.json5")
    declared = []
    try:
        for robot in ("r1", "r2"):  # agent-r1 may publish only the first
            pub = declare_advanced_publisher(
                agent, f"qbfd/{robot}/cached/obs", cache=CacheConfig(10),
                sample_miss_detection=MissDetectionConfig(heartbeat=0.5), publisher_detection=True,
            )
            declared.append(pub)
            for seq in range(5):
                pub.put(encode(observation(robot, "cached", seq)))
        seen = Seen()
        declared.append(declare_advanced_subscriber(
            diagnoser, keys.ALL_OBS, seen, history=HistoryConfig(detect_late_publishers=True),
            recovery=RecoveryConfig(heartbeat=True),
        ))

        def cached() -> list[int]:
            return [decode_observation(p).seq for k, p, _ in list(seen.rows) if k == "qbfd/r1/cached/obs"]

        wait_for(lambda: cached() == [0, 1, 2, 3, 4], 15, "r1's five cached observations", interval=0.1)
        declared[0].put(encode(observation("r1", "cached", 5)))
        wait_for(lambda: cached() == [0, 1, 2, 3, 4, 5], 15, "r1's next observation, live")
        # the publishers' liveliness tokens and heartbeats, by which the subscriber tells what it missed
        heartbeats = Seen()
        declared.append(diagnoser.declare_subscriber("qbfd/*/*/obs/@adv/pub/**", heartbeats))
        wait_for(lambda: [k for k in heartbeats.keys() if k.startswith("qbfd/r1/cached/obs/@adv/pub/")], 10,
                 "a heartbeat of r1's publisher")
        publishers = {str(r.ok.key_expr).split("/@adv/")[0]
                      for r in diagnoser.liveliness().get("qbfd/*/*/obs/@adv/pub/**", timeout=2.0) if r.ok}
        assert "qbfd/r1/cached/obs" in publishers and "qbfd/r2/cached/obs" not in publishers, publishers
        fresh_estimates(deployment, time.monotonic())
        assert "qbfd/r2/cached/obs" not in seen.keys()
        assert not [k for k in heartbeats.keys() if k.startswith("qbfd/r2/")]
    finally:
        for d in reversed(declared):
            d.undeclare()
        diagnoser.close()
        agent.close()


def test_a_fleet_process_reads_the_states_diagnosers_put_and_delete_through_the_list(deployment):
    """A `qbfd diagnoser --fleet-only` with the diagnoser's identity recombines the running diagnoser's state of r1
    into the fleet it answers; a robot state another diagnoser session puts (a shard) joins it, and leaves it at
    once when that session deletes it (a shard that forgot the robot), long before it would go stale."""
    endpoint, directory = deployment["endpoint"], deployment["dir"]
    fleet_process, output = start("diagnoser", "--fleet-only", "--zenoh-config", str(directory / "diagnoser.json5"),
                                  "--connect", endpoint, "--no-state", "--log-level", "WARNING")
    shard = open_session("client", connect=[endpoint], config_file=directory / "diagnoser.json5")
    viewer = deployment["viewer"]

    def fleets() -> list[FleetState]:
        assert fleet_process.poll() is None, output.text()
        replies = viewer.get(keys.FLEET_KEY, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE)
        return [decode_fleet_state(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

    try:
        wait_for(lambda: len(f := fleets()) == 2 and all("r1" in x.robots for x in f), 30,
                 "the diagnoser's fleet and the fleet process's, both with r1", interval=0.2)
        state = RobotState(robot="r9", t=time.time(), p_failure=0.0, level="OK", detection="ok",
                           components={"a": "OK"}, failed=[], stale=[])
        shard.put(keys.state_key("r9"), encode(state))
        wait_for(lambda: any(f.robots.get("r9") == "OK" for f in fleets()), 15, "r9 in the fleet process's fleet")
        shard.delete(keys.state_key("r9"))
        wait_for(lambda: (f := fleets()) and not any("r9" in x.robots for x in f), 4,
                 "r9 out of the fleet (it would go stale after 5 s, and be forgotten after 600)", interval=0.2)
    finally:
        shard.close()
        stop_group(fleet_process)


# ------------------------------------------------------------------ secrets
@pytest.mark.parametrize("command, secret, mode", [
    ("router", "passwords.txt", 0o644),
    ("diagnoser", "diagnoser.key", 0o640),
    ("agent", "agent-r1.key", 0o604),
    ("get", "viewer.json5", 0o644),
])
def test_a_secret_others_can_read_stops_start_up(tmp_path, command, secret, mode):
    """A password dictionary, private key or configuration holding a password that others can read: exit 2 naming it and its mode."""
    make_certs(tmp_path, "diagnoser", "agent-r1", "viewer")
    (tmp_path / secret).chmod(mode)
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    argv = {
        "router": ["router", "--zenoh-config", str(tmp_path / "router.json5"), "--listen", endpoint],
        "diagnoser": ["diagnoser", "--zenoh-config", str(tmp_path / "diagnoser.json5"), "--connect", endpoint],
        "agent": ["agent", "--robot", "r1", "--zenoh-config", str(tmp_path / "agent-r1.json5"), "--connect", endpoint,
                  "--exec", "worker=sleep 30"],
        "get": ["get", "qbfd/fleet", "--zenoh-config", str(tmp_path / "viewer.json5"), "--connect", endpoint],
    }[command]
    done = qbfd(*argv, timeout=60)
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert f"{tmp_path / secret}: " in out and f"(mode {mode:04o})" in out and "chmod 600" in out, out
    assert "Traceback" not in out


def test_secret_files_named_anywhere_are_checked(tmp_path):
    """Key files named by an endpoint's options, a missing one, and a private one: refused, refused, accepted."""
    key = tmp_path / "client.key"
    key.write_text("not really a key\n")
    key.chmod(0o644)
    endpoint = f"tls/127.0.0.1:7447#connect_private_key_file={key}"
    with pytest.raises(ConfigError, match=r"client\.key: TLS private key \(connect_private_key_file .*mode 0644"):
        make_config("client", connect=[endpoint])
    with pytest.raises(ConfigError, match="not found"):
        make_config("client", connect=[f"tls/127.0.0.1:7447#connect_private_key_file={tmp_path / 'none.key'}"])
    key.chmod(0o600)
    make_config("client", connect=[endpoint])


def test_the_deployed_configurations_name_their_files_under_one_directory(tmp_path):
    """make-certs.sh renders every configuration with the paths of its directory, and every file they name exists."""
    make_certs(tmp_path)
    for name in ("router", *CLIENTS):
        text = (tmp_path / f"{name}.json5").read_text()
        assert "/etc/qbfd/secure" not in text, name
        assert not [p for p in ("@CLIENT@", "@PASSWORD@", "@ROUTER@") if p in text], name
        config = make_config("router" if name == "router" else "client", config_file=tmp_path / f"{name}.json5")
        for key in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                    "connect_certificate", "connect_private_key"):
            value = json.loads(config.get_json(f"transport/link/tls/{key}"))
            assert value is None or Path(value).is_file(), (name, key, value)
    assert set(passwords(tmp_path)) == set(CLIENTS)
    private = ["ca.key", "router.key", "passwords.txt", *(f"{c}.key" for c in CLIENTS), *(f"{c}.json5" for c in CLIENTS)]
    assert {f: os.stat(tmp_path / f).st_mode & 0o777 for f in private} == {f: 0o600 for f in private}
