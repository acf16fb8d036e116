"""Prometheus and Grafana against the live stack: the real Prometheus server scrapes a live diagnoser and agent.

Router, diagnoser and agent (each with ``--metrics``), a simulated robot
with real processes, and Debian's Prometheus loading the shipped alert
rules (deploy/prometheus/rules.yml) unchanged. A real deadlock is injected;
what Prometheus stored and which rule fires are read through its HTTP API.
The shipped Grafana dashboard's expressions run against the same server.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from qbfd.common.transport import free_tcp_port
from tests.live import ROOT, client, router, stop_group, wait_for
from tests.prometheus import (
    DASHBOARD,
    RULES,
    PrometheusServer,
    dashboard_expressions,
    grafana_substituted,
    metric_names,
    prometheus_binary,
    served_names,
)
from tests.test_e2e import COMPONENTS, agent_args, estimate, inject

pytestmark = pytest.mark.slow

PLANNER = 'qbfd_component_p_failure{robot="r1",component="planner"}'


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    prometheus_binary()  # installed by the set-up when missing, before anything starts
    run_dir = tmp_path_factory.mktemp("metrics-live")
    diag_metrics = f"127.0.0.1:{free_tcp_port()}"
    agent_metrics = f"127.0.0.1:{free_tcp_port()}"
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", "qbfd", *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        procs.append(proc)
        return proc

    with router() as endpoint:
        try:
            start("diagnoser", "--connect", endpoint, "--warmup", "6", "--stale-after", "4", "--log-level", "WARNING",
                  "--metrics", diag_metrics)
            start("sim", "robot", "--robot", "r1", "--connect", endpoint, "--run-dir", str(run_dir))
            start(*agent_args("r1", endpoint, run_dir, extra=("--metrics", agent_metrics)))
            jobs = {"qbfd-diagnoser": [diag_metrics], "qbfd-agent": [agent_metrics]}
            with client(endpoint) as session, PrometheusServer(run_dir / "prometheus", jobs, [RULES]) as prom:
                wait_for(
                    lambda: all((e := estimate(session, "r1", c)) is not None and e.posterior and e.diagnosis == "ok"
                                for c in COMPONENTS),
                    40, "every component warmed up and ok", interval=0.5,
                )
                wait_for(lambda: len(prom.query("up == 1")) == 2, 30, "both targets scraped and up", interval=0.5)
                yield {"endpoint": endpoint, "session": session, "prom": prom,
                       "urls": [f"http://{diag_metrics}/metrics", f"http://{agent_metrics}/metrics"]}
        finally:
            for proc in reversed(procs):
                stop_group(proc)


def test_prometheus_sees_a_deadlock_rise_and_the_failure_rule_fire(stack):
    """Injected deadlock: P(failure) stored by Prometheus rises past 0.5, QbfdComponentFailed fires naming deadlock; recovery resolves it."""
    prom, endpoint = stack["prom"], stack["endpoint"]
    wait_for(lambda: (v := prom.value(PLANNER)) is not None and v < 0.2, 20, "planner healthy in Prometheus",
             interval=0.5)
    assert prom.alerts("QbfdComponentFailed") == []
    injected = time.time()
    inject(endpoint, "r1", "planner", "deadlock")
    wait_for(lambda: (v := prom.value(PLANNER)) is not None and v > 0.5, 20, "planner P(failure) > 0.5 in Prometheus",
             interval=0.5)
    # the stored series rose: low before the injection, high after
    series = prom.api("query_range", query=PLANNER, start=injected - 20, end=time.time() + 1, step="1s")["result"]
    assert len(series) == 1
    values = [(float(t), float(v)) for t, v in series[0]["values"]]
    assert max(v for t, v in values if t < injected) < 0.2
    assert max(v for t, v in values if t >= injected) > 0.5
    firing = wait_for(
        lambda: [a for a in prom.alerts("QbfdComponentFailed") if a["state"] == "firing"], 40,
        "QbfdComponentFailed firing", interval=0.5,
    )
    assert [(a["labels"]["robot"], a["labels"]["component"]) for a in firing] == [("r1", "planner")]
    assert firing[0]["labels"]["severity"] == "critical"
    assert "most probable cause: deadlock" in firing[0]["annotations"]["description"]
    rules = {r["name"]: r for g in prom.api("rules")["groups"] for r in g["rules"]}
    assert rules["QbfdComponentFailed"]["state"] == "firing"
    assert rules["QbfdDiagnoserDown"]["state"] == "inactive" and rules["QbfdAgentDown"]["state"] == "inactive"
    inject(endpoint, "r1", "planner", "recover")
    wait_for(lambda: (v := prom.value(PLANNER)) is not None and v < 0.5, 30, "planner back below 0.5", interval=0.5)
    wait_for(lambda: not prom.alerts("QbfdComponentFailed"), 30, "QbfdComponentFailed resolved", interval=0.5)


def test_agent_series_reach_prometheus(stack):
    """Every watched component has its samples and its current interval, within the agent's bounds, in Prometheus."""
    prom = stack["prom"]
    intervals = {r["metric"]["component"]: float(r["value"][1])
                 for r in prom.query('qbfd_agent_interval_seconds{robot="r1"}')}
    assert sorted(intervals) == sorted(COMPONENTS)
    assert all(0.5 <= v <= 1.0 for v in intervals.values()), intervals
    rates = wait_for(lambda: (r := prom.query('rate(qbfd_agent_samples_total{robot="r1"}[10s]) > 0'))
                     and len(r) == len(COMPONENTS) and r, 20, "samples counted for every component", interval=0.5)
    # one sample per 0.5 to 1 s, give or take one over the window
    assert all(0.8 <= float(r["value"][1]) <= 2.4 for r in rates), rates
    assert prom.value('sum(qbfd_agent_publish_failures_total{robot="r1"})') == 0.0


def test_dashboard_names_only_metrics_the_live_exporters_serve(stack):
    """Every metric a dashboard query or alert rule names is served now by the live diagnoser or agent (or is Prometheus' up)."""
    served = {"up"}
    for url in stack["urls"]:
        served |= served_names(url)
    rules_text = RULES.read_text()
    named = set()
    for expr in dashboard_expressions(json.loads(DASHBOARD.read_text())):
        named |= metric_names(expr)
    named |= metric_names(rules_text)
    assert named, "no metric names found"
    assert named - served == set()


def test_every_dashboard_query_returns_data_from_the_live_stack(stack):
    """Each dashboard expression, variables set to all, is accepted by the real Prometheus and returns series."""
    prom = stack["prom"]
    empty = []
    for expr in dashboard_expressions(json.loads(DASHBOARD.read_text())):
        if not prom.query(grafana_substituted(expr)):
            empty.append(expr)
    assert empty == []
