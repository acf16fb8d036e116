"""deploy/systemd: the units pass systemd's own checks, start qbfd as it parses, and give the agent what it needs.

``systemd-analyze`` (Debian's systemd, installed by the set-up when
missing) verifies the units and rates their hardening offline; no service
manager is needed. The units start ``/opt/qbfd/bin/qbfd``; the copies
checked here start the qbfd of this environment instead, so that
``verify`` finds the program it would run.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from qbfd.cli import build_parser
from tests.live import ROOT, debian_tool, wait_for
from tests.test_agent_live import Router

UNITS = ROOT / "deploy" / "systemd"
INSTALLED = "/opt/qbfd/bin/qbfd"
#: unit -> (the file it is made from, its environment file, the highest exposure systemd-analyze may rate it)
SERVICES = {
    "qbfd-router.service": ("qbfd-router.service", "router.env", 2.0),
    "qbfd-diagnoser.service": ("qbfd-diagnoser.service", "diagnoser.env", 2.0),
    "qbfd-agent@r1.service": ("qbfd-agent@.service", "agent.env", 3.0),
}


def settings(path: Path, instance: str = "r1") -> dict[str, list[str]]:
    """key -> every value it is given, in order (a unit may set a key several times), %i expanded."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key.strip(), []).append(value.strip().replace("%i", instance))
    return out


@pytest.fixture(scope="module")
def analyze() -> str:
    return debian_tool("systemd-analyze", "systemd")


@pytest.fixture(scope="module")
def units(tmp_path_factory) -> Path:
    """The units, starting this environment's qbfd."""
    qbfd = Path(sys.executable).with_name("qbfd")
    assert qbfd.exists(), f"{qbfd}: the qbfd command of this environment is missing (pip install -e .)"
    folder = tmp_path_factory.mktemp("units")
    for source, _, _ in SERVICES.values():
        text = (UNITS / source).read_text()
        assert f"ExecStart={INSTALLED} " in text, source
        (folder / source).write_text(text.replace(INSTALLED, str(qbfd)))
    return folder


def test_units_pass_systemd_analyze_verify(analyze, units):
    """`systemd-analyze verify` loads every unit (the agent's as an instance) and has nothing to say."""
    proc = subprocess.run([analyze, "verify", *SERVICES], cwd=units, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr
    # the check is not blind: a misspelt key, or a program that is not there, is reported
    broken = units / "broken"
    broken.mkdir()
    text = (units / "qbfd-router.service").read_text()
    (broken / "qbfd-router.service").write_text(text.replace("Restart=", "Restrat="))
    (broken / "qbfd-diagnoser.service").write_text(
        (units / "qbfd-diagnoser.service").read_text().replace(str(Path(sys.executable).with_name("qbfd")), "/nonexistent/qbfd")
    )
    proc = subprocess.run([analyze, "verify", "qbfd-router.service", "qbfd-diagnoser.service"], cwd=broken,
                          capture_output=True, text=True, timeout=120)
    assert "Unknown key 'Restrat'" in proc.stderr and "/nonexistent/qbfd is not executable" in proc.stderr


@pytest.mark.parametrize("unit", SERVICES)
def test_hardening_as_systemd_analyze_security_rates_it(analyze, units, unit):
    """Offline `systemd-analyze security` rates each unit's exposure at most its bound (10 is unprotected)."""
    bound = SERVICES[unit][2]
    proc = subprocess.run([analyze, "security", "--offline=true", f"--threshold={bound * 10:.0f}", unit], cwd=units,
                          capture_output=True, text=True, timeout=120)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d)", proc.stdout)
    assert match, proc.stdout + proc.stderr
    assert proc.returncode == 0 and float(match[1]) <= bound, proc.stdout[-2000:]


@pytest.mark.parametrize("unit", SERVICES)
def test_restart_ordering_and_sandbox(unit):
    """Each unit restarts on failure, waits for the network, and is sandboxed; the agent can still see every process."""
    source = SERVICES[unit][0]
    s = settings(UNITS / source)
    assert s["Restart"] == ["on-failure"] and s["RestartSec"] == ["5s"]
    assert "network-online.target" in s["After"][0].split() and s["Wants"] == ["network-online.target"]
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("PrivateTmp", "yes"),
                       ("ProtectKernelTunables", "yes"), ("RestrictNamespaces", "yes")):
        assert s[key] == [value], key
    assert s["ProtectHome"][0] in ("yes", "read-only")
    assert s["SystemCallFilter"][0] == "@system-service"
    assert any(path.startswith("-/etc/qbfd/") for path in s["EnvironmentFile"])
    if source.startswith("qbfd-agent"):
        assert s["ProtectProc"] == ["default"] and "ProcSubset" not in s  # hidepid would hide what it observes
        assert s["User"] == ["qbfd"] and "DynamicUser" not in s
        assert set(s["AmbientCapabilities"][0].split()) == set(s["CapabilityBoundingSet"][0].split()) == {
            "CAP_SYS_PTRACE", "CAP_DAC_READ_SEARCH"}
        assert s["KillMode"] == ["mixed"]  # the agent stops the children it started itself
    else:
        assert s["DynamicUser"] == ["yes"] and s["ProtectProc"] == ["invisible"]
        assert s["CapabilityBoundingSet"] == [""]


def command_line(unit: str, env_file: Path | None) -> list[str]:
    """ExecStart= as systemd would run it: the unit's Environment=, then the file's, $VAR split on white space."""
    s = settings(UNITS / SERVICES[unit][0])
    env = dict(shlex.split(v)[0].split("=", 1) for v in s.get("Environment", []))
    if env_file is not None:
        for line in env_file.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                name, _, value = line.partition("=")
                env[name] = value
    words = []
    for word in s["ExecStart"][0].split():
        if word.startswith("$"):
            words += env.get(word[1:], "").split()
        else:
            words.append(word)
    return words


@pytest.mark.parametrize("with_file", [False, True], ids=["defaults", "example-file"])
@pytest.mark.parametrize("unit", SERVICES)
def test_exec_start_parses_as_qbfd_command_line(unit, with_file):
    """ExecStart=, with the unit's defaults or the example environment file, is a command line qbfd accepts."""
    words = command_line(unit, UNITS / SERVICES[unit][1] if with_file else None)
    assert words[0] == INSTALLED
    args = build_parser(words[1]).parse_args(words[1:])  # argparse exits (a failure here) on a bad flag
    assert args.command == words[1] and args.log_level == "INFO"
    if words[1] == "agent":
        assert args.robot == "r1" and args.config == "/etc/qbfd/agent-r1.toml"


def _agent_observation(router: Router, target: int, *privileges: str) -> set[str]:
    """The metrics a real agent run with ``privileges`` (setpriv options) publishes about process ``target``."""
    robot = f"priv{abs(hash(privileges))}"
    observations = router.observations(robot, "other")
    proc = subprocess.Popen(
        [debian_tool("setpriv", "util-linux"), "--reuid=nobody", "--regid=nogroup", "--clear-groups", "--no-new-privs",
         *privileges, sys.executable, "-m", "qbfd", "agent", "--robot", robot, "--watch", f"other=pid:{target}",
         "--connect", router.endpoint, "--min-interval", "0.5", "--max-interval", "0.5"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        # the third observation has the rates, which need a reading before them
        items = observations.wait(lambda items: items if len(items) >= 3 else None, "three observations", timeout=30)
        return set(items[2].metrics)
    finally:
        proc.terminate()
        assert proc.wait(15) == 0, proc.stderr.read()
        proc.stderr.close()
        observations.close()


def test_agent_unit_capabilities_let_it_read_another_users_processes():
    """Run as the unprivileged user nobody with exactly the unit's capabilities and NoNewPrivileges, the real agent
    reads a root process's io, descriptors, sockets and thread states; with one of them, or none, it cannot."""
    assert os.geteuid() == 0, "this test starts a process as root and the agent as the user nobody: run it as root"
    caps = settings(UNITS / "qbfd-agent@.service")["AmbientCapabilities"][0].split()
    setpriv_caps = ",".join("+" + c.removeprefix("CAP_").lower() for c in caps)
    # a root process with a listening socket and a thread waiting on a lock
    other = subprocess.Popen([sys.executable, "-c", (
        "import socket, threading, time\n"
        "s = socket.socket(); s.bind(('127.0.0.1', 0)); s.listen()\n"
        "lock = threading.Lock(); lock.acquire(); threading.Thread(target=lock.acquire, daemon=True).start()\n"
        "time.sleep(300)\n")])
    router = Router()
    try:
        wait_for(lambda: len(os.listdir(f"/proc/{other.pid}/task")) == 2, 10, "the target's second thread")
        def with_caps(caps: str) -> set[str]:
            return _agent_observation(router, other.pid, f"--inh-caps={caps}", f"--ambient-caps={caps}",
                                      f"--bounding-set=-all,{caps}")

        granted = with_caps(setpriv_caps)
        alone = [with_caps(cap) for cap in setpriv_caps.split(",")]
        refused = _agent_observation(router, other.pid, "--bounding-set=-all")
    finally:
        other.kill()
        other.wait()
        router.session.close()
    # io; the fd links (sockets); each thread's syscall (what it waits for)
    needs_access = {"read_bytes_rate", "write_bytes_rate", "listen_sockets", "socket_connections", "threads_lock_wait",
                    "threads_timer_sleep"}
    assert needs_access <= granted, sorted(granted)
    assert all(not needs_access <= metrics for metrics in alone)  # one of the two is not enough
    assert not needs_access & refused, sorted(refused)
    assert {"cpu", "memory", "threads"} <= refused  # the rest still comes: nothing fails without them
