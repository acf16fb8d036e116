"""Debian's Prometheus and promtool for tests: installed by the set-up when missing, run on loopback.

:class:`PrometheusServer` runs the real server with a generated
configuration (free port, its own storage folder, scrape and rule
evaluation every second) and reads it through its HTTP API. The functions
below parse PromQL with promtool and read the metric names a live exporter
serves, for the checks of the shipped rules and dashboard.
"""

from __future__ import annotations

import json
import re
import subprocess
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Iterable

from prometheus_client.parser import text_string_to_metric_families

from qbfd.common.transport import free_tcp_port
from tests.live import ROOT, debian_tool, stop_group, wait_for

DEPLOY = ROOT / "deploy"
RULES = DEPLOY / "prometheus" / "rules.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "qbfd.json"
PACKAGE = "prometheus"  # ships both the server and promtool


def promtool() -> str:
    return debian_tool("promtool", PACKAGE)


def prometheus_binary() -> str:
    return debian_tool("prometheus", PACKAGE)


def run_promtool(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([promtool(), *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=120)


def check_expressions(expressions: Iterable[str], workdir: Path) -> subprocess.CompletedProcess:
    """``promtool check rules`` over a rules file with one recording rule per expression: it parses each."""
    rules = [{"record": f"qbfd_check:expr_{i}", "expr": expr} for i, expr in enumerate(expressions)]
    path = workdir / "expressions.rules.json"  # YAML is a superset of JSON: promtool reads it as is
    path.write_text(json.dumps({"groups": [{"name": "expressions", "rules": rules}]}, indent=1))
    return run_promtool("check", "rules", path)


#: Metric names as PromQL writes them: a selector's name is followed by
#: `{`, `[`, `)`, an operator or the end; our own all start with these.
_METRIC = re.compile(r"\b((?:qbfd|process)_[a-zA-Z0-9_]+|up)\b(?!\s*\()")


def metric_names(expr: str) -> set[str]:
    """The metric names ``expr`` selects (ours, the process collector's and ``up``)."""
    return set(_METRIC.findall(expr))


def served_names(url: str) -> set[str]:
    """Every sample name the exporter at ``url`` serves now (with _total, _bucket, ... as exposed)."""
    with urllib.request.urlopen(url, timeout=10) as response:
        text = response.read().decode()
    return {sample.name for family in text_string_to_metric_families(text) for sample in family.samples}


def dashboard_expressions(dashboard: dict[str, Any]) -> list[str]:
    """Every PromQL expression of a Grafana dashboard: panel targets (rows' panels too) and variable queries."""
    found = []

    def walk(panels: list[dict[str, Any]]) -> None:
        for panel in panels:
            found.extend(t["expr"] for t in panel.get("targets", ()) if "expr" in t)
            walk(panel.get("panels", []))

    walk(dashboard.get("panels", []))
    for variable in dashboard.get("templating", {}).get("list", []):
        query = variable.get("query")
        if variable.get("type") == "query":
            found.append(query["query"] if isinstance(query, dict) else query)
    return found


#: What Grafana puts in for its variables when every value is chosen.
GRAFANA_VALUES = {"$__rate_interval": "15s", "$__interval": "5s", "$robot": ".*", "$component": ".*"}


def grafana_substituted(expr: str) -> str:
    """``expr`` as Grafana sends it with every robot and component chosen; ``label_values(S, l)`` gives S."""
    for name, value in sorted(GRAFANA_VALUES.items(), key=lambda kv: -len(kv[0])):
        expr = expr.replace(name, value)
    match = re.fullmatch(r"label_values\((.*),\s*[a-zA-Z_]\w*\)", expr.strip())
    return match.group(1) if match else expr


class PrometheusServer:
    """The real Prometheus on a free loopback port, scraping ``jobs`` every second (a context manager).

    ``jobs`` maps a job name to its ``host:port`` targets; ``rule_files``
    are loaded as they are, evaluated every second.
    """

    def __init__(self, workdir: Path, jobs: dict[str, list[str]], rule_files: Iterable[Path] = ()) -> None:
        self.workdir = workdir
        self.jobs = jobs
        self.rule_files = [str(Path(p).resolve()) for p in rule_files]
        self.port = free_tcp_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def config(self) -> dict[str, Any]:
        return {
            "global": {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"},
            "rule_files": self.rule_files,
            "scrape_configs": [
                {"job_name": job, "static_configs": [{"targets": targets}]} for job, targets in self.jobs.items()
            ],
        }

    def __enter__(self) -> "PrometheusServer":
        self.workdir.mkdir(parents=True, exist_ok=True)
        config = self.workdir / "prometheus.yml"
        config.write_text(json.dumps(self.config(), indent=1))
        checked = run_promtool("check", "config", config)
        assert checked.returncode == 0, checked.stdout + checked.stderr
        self.log = open(self.workdir / "prometheus.log", "w")
        self.proc = subprocess.Popen(
            [prometheus_binary(), f"--config.file={config}", f"--storage.tsdb.path={self.workdir / 'data'}",
             f"--web.listen-address=127.0.0.1:{self.port}", "--log.level=warn"],
            cwd=self.workdir, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        try:
            wait_for(self._ready, 60, "Prometheus ready", interval=0.2)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None:
            stop_group(self.proc)
            self.proc = None
        self.log.close()

    def _ready(self) -> bool:
        assert self.proc is not None
        assert self.proc.poll() is None, f"Prometheus exited: {(self.workdir / 'prometheus.log').read_text()}"
        try:
            with urllib.request.urlopen(f"{self.url}/-/ready", timeout=2) as response:
                return response.status == 200
        except OSError:
            return False

    def api(self, path: str, **params: Any) -> Any:
        """GET ``/api/v1/<path>``; the ``data`` of a successful answer (an error answer fails the test)."""
        query = urllib.parse.urlencode(params)
        try:
            with urllib.request.urlopen(f"{self.url}/api/v1/{path}?{query}", timeout=10) as response:
                body = json.load(response)
        except urllib.error.HTTPError as exc:
            body = json.load(exc)
        assert body.get("status") == "success", f"{path} {params}: {body}"
        return body["data"]

    def query(self, expr: str) -> list[dict[str, Any]]:
        """The instant vector of ``expr`` now: a list of {metric: labels, value: [t, "v"]}."""
        data = self.api("query", query=expr)
        assert data["resultType"] == "vector", data
        return data["result"]

    def value(self, expr: str) -> float | None:
        """The single value of ``expr`` now, None while it has none."""
        result = self.query(expr)
        assert len(result) <= 1, f"{expr}: more than one series: {result}"
        return float(result[0]["value"][1]) if result else None

    def alerts(self, name: str) -> list[dict[str, Any]]:
        return [a for a in self.api("alerts")["alerts"] if a["labels"].get("alertname") == name]
