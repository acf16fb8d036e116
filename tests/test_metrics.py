"""The metrics endpoints (--metrics), the shipped Prometheus rules and the Grafana dashboard.

The collectors are read as Prometheus reads them (the text format, parsed
by prometheus_client's own parser) and compared with what the service
publishes on zenoh for the same state. The rules and the dashboard are
checked with the real promtool; tests/test_metrics_live.py runs them
against the real Prometheus server and a live stack.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
import yaml
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from qbfd.common import keys
from qbfd.common.client import query
from qbfd.common.metrics import MetricsServer, listen_address
from qbfd.common.schema import Observation, decode_estimate, decode_fleet_state, decode_robot_state, encode
from qbfd.common.transport import free_tcp_port
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.metrics import LEVELS, DiagnoserCollector, LoopLagProbe, register
from qbfd.diagnoser.recombination import LEVEL_RANK
from qbfd.diagnoser.service import DiagnoserService
from tests.live import ROOT, client, qbfd_process, router, wait_for
from tests.prometheus import (
    DASHBOARD,
    DEPLOY,
    check_expressions,
    dashboard_expressions,
    grafana_substituted,
    metric_names,
    run_promtool,
)
from tests.test_diagnoser_live import DEADLOCK, NORMAL, FakeAgent, pump

GRAFANA = DEPLOY / "grafana"


def scrape(registry) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """The registry as Prometheus would read it: {(sample name, sorted labels): value}."""
    text = generate_latest(registry).decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def series(samples, name, **labels):
    """The samples named ``name`` whose labels include ``labels``, by their remaining labels."""
    out = {}
    for (n, lbls), value in samples.items():
        d = dict(lbls)
        if n == name and all(d.get(k) == v for k, v in labels.items()):
            out[tuple((k, v) for k, v in lbls if k not in labels)] = value
    return out


# ------------------------------------------------------------------ the flag


@pytest.mark.parametrize(
    "text, expected",
    [("127.0.0.1:9464", ("127.0.0.1", 9464)), ("0.0.0.0:1", ("0.0.0.0", 1)), ("[::1]:65535", ("::1", 65535)),
     ("localhost:9464", ("localhost", 9464))],
)
def test_listen_address_takes_host_and_port(text, expected):
    """HOST:PORT, IPv6 in brackets, and names are taken as given."""
    assert tuple(listen_address(text)) == expected


@pytest.mark.parametrize("text", ["9464", ":9464", "127.0.0.1", "127.0.0.1:", "127.0.0.1:0", "127.0.0.1:65536",
                                  "127.0.0.1:http", "::1:9464", "[nope]:9464", ""])
def test_listen_address_refuses_what_would_not_bind_exactly(text):
    """No host, no port, port out of range, bare IPv6: refused with the value in the message."""
    with pytest.raises(argparse.ArgumentTypeError) as info:
        listen_address(text)
    assert repr(text) in str(info.value)


@pytest.mark.parametrize("command", [["diagnoser"], ["agent", "--robot", "r1", "--watch", "c=pid:1"]])
def test_bad_or_taken_metrics_address_is_a_message_not_a_traceback(command):
    """A bad value or a port in use: exit 2, a message naming --metrics and the value, no traceback, nothing else started."""
    bad = subprocess.run([sys.executable, "-m", "qbfd", *command, "--metrics", "127.0.0.1:99999"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "--metrics" in bad.stderr and "'127.0.0.1:99999'" in bad.stderr and "Traceback" not in bad.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        address = f"127.0.0.1:{taken.getsockname()[1]}"
        # connect to a port nothing listens on: the error must come from --metrics, before zenoh
        proc = subprocess.run(
            [sys.executable, "-m", "qbfd", *command, "--metrics", address, "--connect", "tcp/127.0.0.1:9"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 2, proc.stderr
    assert f"--metrics {address}" in proc.stderr and "already in use" in proc.stderr
    assert "Traceback" not in proc.stderr and "zenoh" not in proc.stderr


def test_server_binds_exactly_the_address_given_and_releases_it():
    """Bound on 127.0.0.1 only: the port is free on another loopback address; closed, it can be bound again."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = MetricsServer.start(listen_address(f"127.0.0.1:{port}"))
    try:
        with socket.socket() as other:
            other.bind(("127.0.0.2", port))  # not taken there: the server holds 127.0.0.1 only
        with urllib.request.urlopen(server.url, timeout=5) as response:
            assert b"process_resident_memory_bytes" in response.read()
    finally:
        server.close()
    MetricsServer.start(listen_address(f"127.0.0.1:{port}")).close()


# ----------------------------------------------------------- the diagnoser


def _observation(robot, component, seq, metrics, t=None):
    return Observation(robot=robot, component=component, seq=seq, t=time.time() if t is None else t, interval=1.0,
                       alive=True, metrics=metrics)


def test_a_scrape_of_some_names_collects_only_the_parts_that_serve_them(monkeypatch):
    """?name[]=qbfd_components reads the health part alone: no component series are built for it."""
    clock = [1000.0]
    with router() as endpoint, client(endpoint) as session:
        service = DiagnoserService(session, load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1}),
                                   clock=lambda: clock[0])
        registry = CollectorRegistry()
        register(service, registry)
        for i in range(50):
            obs = _observation("r1", f"c{i}", 0, NORMAL)
            service._handle("obs", keys.obs_key("r1", f"c{i}"), encode(obs), clock[0])
        built = []
        real = DiagnoserCollector._components
        monkeypatch.setattr(DiagnoserCollector, "_components", lambda self: built.append(1) or real(self))
        some = generate_latest(registry.restricted_registry(["qbfd_components", "qbfd_queue_depth"])).decode()
        assert "qbfd_components 50.0" in some and "qbfd_component_p_failure" not in some and not built
        everything = generate_latest(registry).decode()
        assert everything.count("qbfd_component_p_failure{") == 50 and built


def test_diagnoser_exposition_matches_what_it_publishes_and_forgets_with_the_engine():
    """Per component, robot and fleet the exposition equals the published estimates and states; refusals by reason,
    sequence gaps and applied observations are counted exactly; forgotten components lose their series, totals stay."""
    clock = [1000.0]
    config = load_config(overrides={"warmup": 0.0, "warmup_min_samples": 3, "stale_after": 5.0, "forget_after": 30.0})
    with router() as endpoint, client(endpoint) as session:
        service = DiagnoserService(session, config, clock=lambda: clock[0])
        registry = CollectorRegistry()
        register(service, registry)

        def feed(robot, component, seq, metrics=NORMAL, t=None):
            obs = _observation(robot, component, seq, metrics, t)
            service._handle("obs", keys.obs_key(robot, component), encode(obs), clock[0])

        empty = scrape(registry)
        assert series(empty, "qbfd_component_p_failure") == {} and series(empty, "qbfd_fleet_p_failure") == {}
        seq = {("r1", "a"): 0, ("r1", "b"): 0, ("r2", "c"): 0}
        for step in range(12):
            clock[0] += 1.0
            for (robot, comp), n in seq.items():
                feed(robot, comp, n, DEADLOCK if comp == "a" and step >= 6 else NORMAL)
                seq[(robot, comp)] = n + 1
        feed("r2", "c", seq[("r2", "c")] + 4)  # four observations of c lost on the way
        service._handle("obs", keys.obs_key("r1", "a"), b"\xc1", clock[0])  # not msgpack (a reserved byte)
        service._handle("obs", keys.obs_key("r1", "a"), encode(_observation("r1", "zzz", 99, NORMAL)), clock[0])
        service._handle("obs", "qbfd/r1/a/b/obs", b"", clock[0])  # not a key of ours
        feed("r1", "b", 0, t=1.0)  # older than what was seen (not a restart: its time is older too)
        service._emit_states(clock[0])
        samples = scrape(registry)

        for (robot, comp) in seq:
            est = decode_estimate(service.latest(keys.estimate_key(robot, comp)))  # what `zenoh get` answers
            ids = {"robot": robot, "component": comp}
            assert samples[("qbfd_component_p_failure", tuple(sorted(ids.items())))] == pytest.approx(est.p_failure)
            posterior = {dict(k)["state"]: v for k, v in series(samples, "qbfd_component_posterior", **ids).items()}
            assert posterior == pytest.approx(est.posterior) and sum(posterior.values()) == pytest.approx(1.0)
            level = {dict(k)["level"]: v for k, v in series(samples, "qbfd_component_level", **ids).items()}
            assert level == {lv: float(lv == est.level) for lv in LEVELS}
            assert series(samples, "qbfd_component_stale", **ids) == {(): float(est.stale)}
        assert decode_estimate(service._latest[keys.estimate_key("r1", "a")]).level == "ERROR"  # the deadlock is seen
        for robot in ("r1", "r2"):
            state = decode_robot_state(service._latest[keys.state_key(robot)])
            assert series(samples, "qbfd_robot_p_failure", robot=robot) == {(): pytest.approx(state.p_failure)}
            assert {dict(k)["level"]: v for k, v in series(samples, "qbfd_robot_level", robot=robot).items()} == {
                lv: float(lv == state.level) for lv in LEVELS}
        fleet = decode_fleet_state(service._latest[keys.FLEET_KEY])
        assert samples[("qbfd_fleet_p_failure", ())] == pytest.approx(fleet.p_failure)
        assert samples[("qbfd_fleet_expected_failed", ())] == pytest.approx(fleet.expected_failed)

        received = 12 * 3 + 1 + 4
        assert samples[("qbfd_observations_received_total", ())] == received
        refused = {dict(k)["reason"]: v for k, v in series(samples, "qbfd_observations_refused_total").items()}
        assert refused == {"not_msgpack": 1, "too_large": 0, "bad_version": 0, "bad_field": 0, "key_mismatch": 1,
                           "bad_key": 1, "out_of_order": 1, "too_many_components": 0, "future_time": 0, "seq_jump": 0}
        assert samples[("qbfd_observation_seq_gaps_total", ())] == 4
        # the first 2 of each component only go into its baseline; the 3rd completes it and, like every
        # later one, reaches a plug-in step
        assert samples[("qbfd_observations_applied_total", ())] == (12 - 2) * 3 + 1
        assert samples[("qbfd_components", ())] == 3
        assert samples[("qbfd_queue_depth", ())] == 0 and samples[("qbfd_queue_dropped_total", ())] == 0

        # r2/c goes on, r1's components fall silent: STALE after 5 s, forgotten after 30 s
        for _ in range(31):
            clock[0] += 1.0
            feed("r2", "c", seq[("r2", "c")] + 5)
            seq[("r2", "c")] += 1
            service._forget(clock[0])
            service.engine.tick(clock[0])
        service._emit_states(clock[0])
        after = scrape(registry)
        assert {dict(k)["robot"] for k in series(after, "qbfd_component_p_failure")} == {"r2"}
        assert series(after, "qbfd_component_level", robot="r1") == {}
        assert set(series(after, "qbfd_robot_p_failure")) == {(("robot", "r2"),)}
        assert after[("qbfd_components", ())] == 1
        assert keys.estimate_key("r1", "a") not in service._latest and keys.state_key("r1") not in service._latest
        # counters of forgotten components are kept: totals never go down
        assert after[("qbfd_observation_seq_gaps_total", ())] == 4
        assert after[("qbfd_observations_applied_total", ())] == (12 - 2) * 3 + 1 + 31
        assert after[("qbfd_observations_received_total", ())] == received + 31


def test_live_diagnoser_drops_the_series_of_a_robot_that_went_away(tmp_path):
    """A real diagnoser process: a robot whose agent leaves reads STALE, then its components' and its own series
    leave /metrics and `zenoh get`, while the robot that stays keeps its series."""
    config = tmp_path / "diagnoser.toml"
    config.write_text("[diagnoser]\nwarmup = 1.0\nwarmup_min_samples = 3\nstale_after = 1.5\nforget_after = 3.0\n")
    address = f"127.0.0.1:{free_tcp_port()}"
    url = f"http://{address}/metrics"

    def exposed():
        try:
            text = urllib.request.urlopen(url, timeout=2).read().decode()
        except OSError:
            return {}
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for family in text_string_to_metric_families(text) for s in family.samples}

    def robots(name):
        return {dict(k)["robot"] for (n, k) in exposed() if n == name}

    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--config", str(config), "--log-level", "WARNING", "--metrics", address,
    ) as proc, client(endpoint) as session:
        stays, leaves = FakeAgent(session, "r1", ["a"]), FakeAgent(session, "r2", ["b", "c"])
        pump([stays, leaves], lambda: robots("qbfd_component_p_failure") == {"r1", "r2"}
             and robots("qbfd_robot_p_failure") == {"r1", "r2"}, 20, "both robots exposed")
        leaves.token.undeclare()  # its agent is gone: no more observations either
        pump([stays], lambda: exposed().get(("qbfd_component_stale", (("component", "b"), ("robot", "r2")))) == 1.0,
             10, "r2/b exposed as stale")
        pump([stays], lambda: robots("qbfd_component_p_failure") == {"r1"}, 15, "r2's components forgotten")
        samples = wait_for(lambda: (e := exposed()) and robots("qbfd_robot_p_failure") == {"r1"} and e,
                           5, "r2's robot state gone")
        assert {dict(k)["robot"] for (n, k) in samples if n.startswith(("qbfd_component_", "qbfd_robot_"))} == {"r1"}
        assert samples[("qbfd_components", ())] == 1
        assert [k for k, _ in query(session, "qbfd/r2/**")] == []
        assert proc.poll() is None


async def test_loop_lag_probe_measures_a_blocked_loop():
    """A loop blocked for 0.3 s shows as one lag observation of at least 0.25 s; an idle loop's are small."""
    registry = CollectorRegistry()
    probe = LoopLagProbe(registry, period=0.02)
    task = asyncio.create_task(probe.run())
    count = lambda: registry.get_sample_value("qbfd_event_loop_lag_seconds_count") or 0.0  # noqa: E731
    fast = lambda: registry.get_sample_value("qbfd_event_loop_lag_seconds_bucket", {"le": "0.1"}) or 0.0  # noqa: E731
    try:
        deadline = time.monotonic() + 10
        while count() < 5 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert count() >= 5 and fast() == count()  # idle: every wake-up well under 0.1 s late
        time.sleep(0.3)  # the stimulus: the loop is blocked, not a wait for anything
        before = count()
        while count() <= before and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        slow = registry.get_sample_value("qbfd_event_loop_lag_seconds_bucket", {"le": "0.25"})
        assert count() - slow >= 1  # one observation above 0.25 s
    finally:
        task.cancel()


# ---------------------------------------------------------------- the agent


def test_agent_exposition_counts_samples_publish_failures_and_interval():
    """A real process, a real session: samples counted; once the session is closed a put fails and is counted; the interval is the policy's."""
    from qbfd.agent.config import load_config as load_agent_config
    from qbfd.agent.metrics import AgentCollector
    from qbfd.agent.service import Agent

    watched = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    clock = [100.0]
    try:
        with router() as endpoint, client(endpoint) as session:
            config = load_agent_config(robot="r1", watch=[("c", f"pid:{watched.pid}")], min_interval=0.5, max_interval=4.0)
            agent = Agent(config, session, monotonic=lambda: clock[0])
            registry = CollectorRegistry()
            registry.register(AgentCollector.of(agent))
            try:
                agent.start()
                agent.prime()
                for _ in range(3):
                    clock[0] += 0.5
                    agent.sample(agent.components[0], clock[0])
                samples = scrape(registry)
                ids = (("component", "c"), ("robot", "r1"))
                assert samples[("qbfd_agent_samples_total", ids)] == 3
                assert samples[("qbfd_agent_early_samples_total", ids)] == 0  # all three were due
                assert samples[("qbfd_agent_publish_failures_total", ids)] == 0
                rate = agent.components[0].rate
                assert samples[("qbfd_agent_interval_seconds", ids)] == rate.next_interval(clock[0])
                assert 0.5 <= rate.next_interval(clock[0]) <= 4.0
                assert samples[("qbfd_agent_components", (("robot", "r1"),))] == 1
                session.close()  # the put of the next observation raises: counted, seq moves on
                clock[0] += 0.5
                agent.sample(agent.components[0], clock[0])
                samples = scrape(registry)
                assert samples[("qbfd_agent_publish_failures_total", ids)] == 1
                assert samples[("qbfd_agent_samples_total", ids)] == 4
                assert samples[("qbfd_agent_sampling_errors_total", ids)] == 0
            finally:
                agent.close()
    finally:
        watched.kill()
        watched.wait()


def test_agent_process_serves_its_metrics_with_a_supervised_child():
    """qbfd agent --exec ... --metrics: the child runs, and the endpoint counts its samples as they are taken."""
    address = f"127.0.0.1:{free_tcp_port()}"
    url = f"http://{address}/metrics"

    def samples():
        try:
            text = urllib.request.urlopen(url, timeout=2).read().decode()
        except OSError:
            return None
        for family in text_string_to_metric_families(text):
            for s in family.samples:
                if s.name == "qbfd_agent_samples_total" and s.labels == {"robot": "r1", "component": "sleeper"}:
                    return s.value
        return None

    with router() as endpoint, qbfd_process(
        "agent", "--robot", "r1", "--connect", endpoint, "--min-interval", "0.2", "--max-interval", "0.2",
        "--exec", "sleeper=sleep 60", "--metrics", address,
    ) as proc:
        first = wait_for(lambda: (n := samples()) is not None and n >= 1 and n, 20, "a first sample counted")
        wait_for(lambda: (n := samples()) is not None and n >= first + 3, 20, "three more samples counted")
        assert proc.poll() is None


# ------------------------------------------------------ Prometheus: promtool


def test_shipped_prometheus_config_and_rules_pass_promtool():
    """promtool check config (with its rule file), check rules, and the rules' unit tests all pass."""
    prom = DEPLOY / "prometheus"
    for args in (("check", "config", prom / "prometheus.yml"), ("check", "rules", prom / "rules.yml"),
                 ("test", "rules", prom / "rules_test.yml")):
        done = run_promtool(*args, cwd=prom)
        assert done.returncode == 0, f"promtool {' '.join(map(str, args))}:\n{done.stdout}{done.stderr}"
        assert "SUCCESS" in done.stdout + done.stderr


def test_the_four_alerts_exist_and_each_has_a_unit_test():
    """Component failed, component stale, diagnoser down and agent down are rules, and rules_test.yml tests each firing."""
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())
    names = {r["alert"] for g in rules["groups"] for r in g["rules"]}
    assert {"QbfdComponentFailed", "QbfdComponentStale", "QbfdDiagnoserDown", "QbfdAgentDown"} <= names
    tests = yaml.safe_load((DEPLOY / "prometheus" / "rules_test.yml").read_text())
    fired = {t["alertname"] for case in tests["tests"] for t in case["alert_rule_test"] if t["exp_alerts"]}
    quiet = {t["alertname"] for case in tests["tests"] for t in case["alert_rule_test"] if not t["exp_alerts"]}
    assert fired == names and quiet == names  # each fires when it should and stays quiet when it should


def test_promtool_refuses_a_broken_expression(tmp_path):
    """The parse check is real: a broken expression fails it, a good one passes."""
    assert check_expressions(["sum(qbfd_components"], tmp_path).returncode != 0
    assert check_expressions(["sum(qbfd_components)"], tmp_path).returncode == 0


# --------------------------------------------------------------- Grafana


def _dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def _panels(dashboard: dict) -> list[dict]:
    out = []
    for p in dashboard["panels"]:
        out.append(p)
        out.extend(p.get("panels", []))
    return out


def test_dashboard_json_is_complete_and_uses_the_provisioned_datasource():
    """Dashboard: uid, title, no overlapping panels on 24 columns, unique ids, every query on the provisioned datasource."""
    dashboard = _dashboard()
    datasources = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "qbfd.yml").read_text())
    assert datasources["apiVersion"] == 1
    [ds] = datasources["datasources"]
    assert ds["type"] == "prometheus" and ds["access"] == "proxy" and ds["url"].startswith("http")
    providers = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "qbfd.yml").read_text())
    assert providers["apiVersion"] == 1 and providers["providers"][0]["type"] == "file"
    assert dashboard["uid"] and dashboard["title"] and isinstance(dashboard["schemaVersion"], int)
    panels = _panels(dashboard)
    for key in ("id", "title"):
        values = [p[key] for p in panels]
        assert len(values) == len(set(values)), f"panels of the same {key}"
    cells = set()
    for p in panels:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["w"] > 0 and g["x"] + g["w"] <= 24 and g["h"] > 0, p["title"]
        mine = {(x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])}
        assert not mine & cells, f"panel {p['title']!r} overlaps another"
        cells |= mine
        if p["type"] == "row":
            continue
        assert p["targets"], p["title"]
        assert p["datasource"]["uid"] == ds["uid"]
        refs = [t["refId"] for t in p["targets"]]
        assert len(refs) == len(set(refs)), p["title"]
        assert all(t["datasource"]["uid"] == ds["uid"] and t["expr"].strip() for t in p["targets"]), p["title"]
    for variable in dashboard["templating"]["list"]:
        assert variable["datasource"]["uid"] == ds["uid"]


def test_dashboard_has_the_views_an_operator_needs():
    """Fleet overview, robots, a component table coloured by level, p_failure and posterior over time, diagnoser health."""
    dashboard = _dashboard()
    rows = [p["title"] for p in dashboard["panels"] if p["type"] == "row"]
    assert rows[:4] == ["Fleet", "Robots", "Components", "Diagnoser health"]
    by_title = {p["title"]: p for p in _panels(dashboard)}
    table = by_title["Component table"]
    assert table["type"] == "table"
    exprs = " ".join(t["expr"] for t in table["targets"])
    assert {"qbfd_component_level", "qbfd_component_p_failure", "qbfd_component_posterior"} <= metric_names(exprs)
    [level] = [o for o in table["fieldConfig"]["overrides"] if o["matcher"]["options"] == "Level"]
    props = {p["id"]: p["value"] for p in level["properties"]}
    assert props["custom.cellOptions"]["type"] == "color-background"
    mapping = props["mappings"][0]["options"]
    # the numbers the level queries produce are the levels' ranks (OK < WARN < STALE < ERROR)
    assert {v["text"]: int(k) for k, v in mapping.items()} == LEVEL_RANK
    assert all(v.get("color") for v in mapping.values())
    level_expr = table["targets"][0]["expr"]
    for name, rank in LEVEL_RANK.items():
        assert f'level="{name}"}} * {rank}' in level_expr
    timeseries = {t for t, p in by_title.items() if p["type"] == "timeseries"}
    assert {"P(failure) per component", "Posterior per root cause", "P(robot failed)", "Event loop lag"} <= timeseries
    health = " ".join(t["expr"] for t in _panels(dashboard) for t in t.get("targets", ()))
    for name in ("qbfd_observations_received_total", "qbfd_observations_applied_total", "qbfd_observations_refused_total",
                 "qbfd_observation_seq_gaps_total", "qbfd_queue_depth", "qbfd_queue_dropped_total",
                 "qbfd_event_loop_lag_seconds_bucket", "qbfd_components", "qbfd_fleet_p_failure",
                 "qbfd_fleet_expected_failed", "qbfd_robot_level", "qbfd_agent_interval_seconds"):
        assert name in health, name


def test_every_dashboard_expression_parses_with_promtool(tmp_path):
    """Every PromQL expression of the dashboard (variables set as Grafana sets them) parses."""
    exprs = [grafana_substituted(e) for e in dashboard_expressions(_dashboard())]
    assert len(exprs) > 20
    assert not [e for e in exprs if "$" in e], "a Grafana variable left unsubstituted"
    done = check_expressions(exprs, tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"SUCCESS: {len(exprs)} rules found" in done.stdout
