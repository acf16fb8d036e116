"""Splitting a fleet over diagnoser processes: which robots a role owns, and the fleet from published states (pure)."""

from __future__ import annotations

import fnmatch
import re
import subprocess
import sys
import zlib

import pytest

from qbfd.common import keys
from qbfd.common.errors import ConfigError
from qbfd.common.schema import RobotState
from qbfd.diagnoser.shards import PublishedStates, Role, parse_shard, shard_of
from tests.live import ROOT


def test_a_robots_shard_is_the_crc32_of_its_name_whatever_the_process():
    """The shard of a name is CRC-32 mod N, the same in a process with another hash seed (hash() is salted)."""
    names = [f"r{i}" for i in range(1, 9)] + ["warehouse-7.arm_2"]
    expected = [zlib.crc32(n.encode()) % 3 for n in names]
    assert [shard_of(n, 3) for n in names] == expected
    assert [shard_of(f"r{i}", 2) for i in range(1, 8)] == [1, 1, 1, 0, 0, 0, 0]  # as the live tests split their robots
    code = "import sys; from qbfd.diagnoser.shards import shard_of; print([shard_of(n, 3) for n in sys.argv[1:]])"
    for seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True, check=True,
                             env={"PYTHONHASHSEED": seed, "PATH": ""}, cwd=ROOT).stdout
        assert out.strip() == str(expected)


@pytest.mark.parametrize("text, message", [
    ("2/2", "--shard 2/2: the shard I must be between 0 and N - 1 = 1"),
    ("0/0", "--shard 0/0: the number of shards N must be at least 1"),
    ("1", "--shard: expected I/N"),
    ("a/2", "--shard: expected I/N"),
    ("-1/2", "--shard -1/2: the shard I must be between 0 and N - 1 = 1"),
])
def test_a_bad_shard_is_refused_naming_the_flag(text, message):
    """I/N needs two whole numbers with 0 <= I < N; the message names --shard and the value."""
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        parse_shard(text)


@pytest.mark.parametrize("flags, message", [
    (dict(robots="r/1"), "--robots 'r/1': '/' is neither in a robot name"),
    (dict(robots=""), "--robots: the glob is empty"),
    (dict(robots=".."), "--robots: robot name '..' is refused"),
    (dict(fleet=True), "--fleet recombines the fleet"),
    (dict(fleet_only=True, shard=(0, 2)), "--fleet-only diagnoses no robot"),
    (dict(fleet_only=True, fleet=True), "--fleet-only diagnoses no robot"),
])
def test_a_role_that_makes_no_sense_is_refused_naming_the_flag(flags, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        Role(**flags)


def test_what_a_role_owns_subscribes_to_and_keeps_its_state_in():
    """Shard, glob, both (the robots matching both), fleet only; a plain name narrows the subscriptions."""
    names = [f"r{i}" for i in range(1, 9)] + ["s1", "s22"]
    default = Role()
    assert default.everything and default.publishes_fleet and not default.recombines_published
    assert all(default.owns(n) for n in names) and default.observations == keys.ALL_OBS
    shard = Role(shard=(1, 2))
    assert [n for n in names if shard.owns(n)] == [n for n in names if zlib.crc32(n.encode()) % 2 == 1]
    assert not shard.publishes_fleet and shard.observations == keys.ALL_OBS
    glob = Role(robots="s*")
    assert [n for n in names if glob.owns(n)] == ["s1", "s22"]
    both = Role(robots="r[1-6]", shard=(0, 2), fleet=True)
    assert [n for n in names if both.owns(n)] == [
        n for n in names if fnmatch.fnmatchcase(n, "r[1-6]") and zlib.crc32(n.encode()) % 2 == 0]
    assert both.publishes_fleet and both.recombines_published
    one = Role(robots="r3")
    assert one.observations == "qbfd/r3/*/obs" and one.agents == "qbfd/r3/agent"
    assert one.owns_key("qbfd/r3/a/obs") and not one.owns_key("qbfd/r33/a/obs") and not one.owns_key("qbfd")
    fleet = Role(fleet_only=True)
    assert fleet.publishes_fleet and not any(fleet.owns(n) for n in names)
    assert default.state_file_name("diagnoser.state") == "diagnoser.state"
    assert shard.state_file_name("diagnoser.state") == "diagnoser-shard-1-of-2.state"
    assert both.state_file_name("diagnoser.state") == "diagnoser-robots-r%5B1-6%5D-shard-0-of-2.state"
    assert fleet.state_file_name("diagnoser.state") is None


def robot_state(robot: str, level: str = "OK", p_failure: float = 0.01, t: float = 0.0) -> RobotState:
    detection = "failure" if p_failure >= 0.5 else "ok"
    return RobotState(robot=robot, t=t, p_failure=p_failure, level=level, detection=detection,
                      components={"a": level}, failed=["a"] if detection == "failure" else [], stale=[])


def test_published_states_go_stale_then_are_forgotten_and_say_when_the_fleet_is_due():
    """A state not published again for stale_after s is STALE with its last p_failure; forgotten after forget_after;
    a new robot, another level or detection, and a robot back from stale make the fleet due at once."""
    states = PublishedStates(stale_after=5.0, forget_after=60.0)
    assert states.put(robot_state("r2"), 0.0) and states.put(robot_state("r1"), 0.0)
    assert not states.put(robot_state("r1", p_failure=0.02), 1.0), "a new p_failure alone waits for the slice"
    assert states.put(robot_state("r1", "ERROR", 0.9), 2.0)
    assert [s.robot for s in states.current(4.0)] == ["r1", "r2"] and all(s.level != "STALE" for s in states.current(4.0))
    later = {s.robot: s for s in states.current(6.0)}
    assert later["r2"].level == "STALE" and later["r2"].p_failure == 0.01 and "not published it for 6 s" in later["r2"].message
    assert later["r1"].level == "ERROR"
    assert states.put(robot_state("r2"), 6.5), "back from stale"
    assert [s.robot for s in states.current(62.5)] == ["r2"], "r1 forgotten 60 s after its last state"
    assert states.remove("r2") and not states.remove("r2") and len(states) == 0
