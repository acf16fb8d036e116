"""The distribution as a user gets it: one ``qbfd`` import package, clean floors, a wheel that runs on its own."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import urllib.request
import zipfile
from pathlib import Path

import pytest

from qbfd.common.transport import free_tcp_port
from tests.live import ROOT, stop_group, wait_for

#: repository folder -> import package it installs as
FLOORS = {"qbfd": "qbfd", "common": "qbfd.common", "agent": "qbfd.agent", "diagnoser": "qbfd.diagnoser",
          "sim": "qbfd.sim", "bench": "qbfd.bench", "web": "qbfd.web"}
OLD_TOP_LEVEL = {"common", "agent", "diagnoser", "sim", "bench", "web"}
#: what qbfd.common may not import: every floor above it
ABOVE_COMMON = ("qbfd.agent", "qbfd.diagnoser", "qbfd.sim", "qbfd.bench", "qbfd.web", "qbfd.cli")


def _python_files() -> list[Path]:
    files = [p for folder in [*FLOORS, "tests"] for p in (ROOT / folder).rglob("*.py")]
    assert len(files) > 50, files  # the walk found the tree
    return files


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import statement in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_no_module_imports_the_old_top_level_names():
    """Every import goes through ``qbfd.``: a bare ``common``/``agent``/... would work only from a source checkout."""
    bad = [f"{p.relative_to(ROOT)}:{line}: {name}" for p in _python_files() for line, name in _imports(p)
           if name.split(".")[0] in OLD_TOP_LEVEL]
    assert bad == []


def test_common_imports_nothing_from_the_floors_above():
    """``qbfd.common`` is the ground floor: neither its source nor its import at run time reaches above it."""
    bad = [f"{p.relative_to(ROOT)}:{line}: {name}" for p in (ROOT / "common").rglob("*.py")
           for line, name in _imports(p) if name.startswith(ABOVE_COMMON)]
    assert bad == []
    modules = sorted(f"qbfd.common.{p.stem}" for p in (ROOT / "common").glob("*.py") if p.stem != "__init__")
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                       cwd=ROOT).stdout)
    assert "qbfd.common.model" in loaded
    assert [m for m in loaded if m.startswith(ABOVE_COMMON)] == []


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> Path:
    """sdist and wheel made by ``python -m build``, as a release would make them."""
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
                   check=True, capture_output=True, timeout=300)
    return out


def test_wheel_holds_one_package_with_every_module_and_data_file(dist: Path):
    """The wheel's only top-level package is ``qbfd``; every source module, built-in model and fixture is inside."""
    (wheel,) = dist.glob("qbfd-*.whl")
    assert len(list(dist.glob("qbfd-*.tar.gz"))) == 1
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {n.split("/")[0] for n in names} == {"qbfd", wheel.name.split("-py3")[0] + ".dist-info"}
    # what the repository holds, not what a run left beside it (bench/results.json is an output)
    tracked = {ROOT / line for line in subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                                       check=True).stdout.splitlines()}
    expected = {f"{FLOORS[folder].replace('.', '/')}/{p.relative_to(ROOT / folder)}"
                for folder in FLOORS for p in (ROOT / folder).rglob("*")
                if p in tracked and p.suffix in {".py", ".toml", ".json"} and "__pycache__" not in p.parts}
    expected |= {"qbfd/agent/README.md"}
    expected |= {f"qbfd/web/static/{p.name}" for p in (ROOT / "web" / "static").iterdir()}  # the page, no build step
    assert {"qbfd/web/static/index.html", "qbfd/web/static/app.js", "qbfd/web/static/style.css"} <= expected
    assert "qbfd/common/models/generic.toml" in expected and "qbfd/sim/fixtures/process_states.json" in expected
    assert sorted(expected - names) == []


def test_wheel_in_a_fresh_virtualenv_runs_the_service(dist: Path, tmp_path: Path):
    """Installed into a new virtualenv outside the repository: --version, model check, and router + diagnoser + agent."""
    (wheel,) = dist.glob("qbfd-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    subprocess.run([str(venv / "bin" / "pip"), "install", "--quiet", str(wheel)], check=True, timeout=600,
                   capture_output=True)
    qbfd = str(venv / "bin" / "qbfd")
    work = tmp_path / "work"  # outside the repository, so nothing is imported from the checkout
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "VIRTUAL_ENV"}}

    def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run([qbfd, *args], cwd=work, env=env, capture_output=True, text=True, timeout=timeout)

    version = run("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"qbfd {wheel.name.split('-')[1]}"
    check = run("model", "check", "generic")
    assert check.returncode == 0, check.stderr
    assert "site-packages/qbfd/common/models/generic.toml: ok: model 'generic'" in check.stdout
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import qbfd.agent; print(qbfd.agent.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(venv))

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs = []

    def start(*args: str) -> None:
        procs.append(subprocess.Popen([qbfd, *args], cwd=work, env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))

    try:
        start("router", "--listen", endpoint)
        start("diagnoser", "--connect", endpoint, "--warmup", "2", "--log-level", "WARNING")
        start("agent", "--robot", "r1", "--connect", endpoint, "--min-interval", "0.5", "--max-interval", "1",
              "--exec", "worker=sleep 600")

        def estimate():
            got = run("get", "qbfd/r1/worker/estimate", "--json", "--connect", endpoint, "--timeout", "2")
            rows = [json.loads(line) for line in got.stdout.splitlines() if line.strip()]
            return [r for r in rows if r.get("component") == "worker"]

        rows = wait_for(estimate, timeout=60, what="an estimate of r1/worker from the installed wheel",
                        interval=0.5)
        assert rows[0]["robot"] == "r1"
        # the web page's files come from the wheel's package data
        web_port = free_tcp_port()
        start("web", "--listen", f"127.0.0.1:{web_port}", "--connect", endpoint)

        def page(path: str) -> bytes | None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web_port}{path}", timeout=2) as r:
                    return r.read()
            except OSError:
                return None

        assert b"/app.js" in wait_for(lambda: page("/"), timeout=30, what="the page from the installed wheel")
        assert b"EventSource" in page("/app.js")
        assert all(p.poll() is None for p in procs), [p.returncode for p in procs]
    finally:
        for p in reversed(procs):
            stop_group(p)
