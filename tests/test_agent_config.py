"""Tests of agent.config: the TOML file and flags, validated at load with precise errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from qbfd.cli import build_parser
from qbfd.agent.config import AgentConfig, load_config
from qbfd.common.errors import ConfigError

GOOD = """
robot = "r1"
min_interval = 0.5
max_interval = 4

[floors]
cpu = 3.0

[components.nav]
watch = "cmd:nav_node"
topics = ["rt/nav/**"]
log = "/var/log/nav.log"

[components.planner]
exec = ["planner", "--fast"]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "agent.toml"
    path.write_text(text)
    return path


def test_good_file_loads_with_defaults(tmp_path: Path):
    """A valid file gives its values, the defaults for the rest, and a matching rate policy."""
    config = load_config(write(tmp_path, GOOD))
    assert config.robot == "r1"
    assert (config.min_interval, config.max_interval, config.threshold, config.grace_period) == (0.5, 4.0, 0.25, 5.0)
    nav, planner = config.components["nav"], config.components["planner"]
    assert str(nav.selector) == "cmd:nav_node" and nav.topics == ["rt/nav/**"]
    assert planner.argv == ["planner", "--fast"] and planner.selector is None
    policy = config.rate_policy()
    assert policy.floors == {"cpu": 3.0} and policy.min_interval == 0.5


def test_flags_alone_and_flags_over_the_file(tmp_path: Path):
    """Flags build a configuration on their own, and add to or replace what the file says."""
    args = build_parser("agent").parse_args(
        ["agent", "--robot", "r2", "--watch", "a=pid:1", "--exec", "b=sleep 'ten seconds'", "--topic", "a=x/y", "--topic", "a=x/z"]
    )
    config = load_config(robot=args.robot, watch=args.watch, exec_=args.exec, topics=args.topic)
    assert config.components["a"].topics == ["x/y", "x/z"]
    assert config.components["b"].argv == ["sleep", "ten seconds"]
    merged = load_config(
        write(tmp_path, GOOD), robot="r9", exec_=[("nav", "nav --sim")], topics=[("nav", "rt/odom")], max_interval=9.0
    )
    nav = merged.components["nav"]
    assert merged.robot == "r9" and merged.max_interval == 9.0
    assert nav.watch is None and nav.argv == ["nav", "--sim"]  # --exec replaced the file's watch
    assert nav.topics == ["rt/nav/**", "rt/odom"]


def test_inputs_from_the_file_and_the_flag_add_up(tmp_path: Path):
    """--input adds to the file's inputs of that component, beside its topics and apart from them."""
    args = build_parser("agent").parse_args(["agent", "--input", "nav=rt/odom"])
    config = load_config(write(tmp_path, GOOD.replace('topics = ["rt/nav/**"]', 'topics = ["rt/nav/**"]\ninputs = ["rt/scan"]')), inputs=args.input)
    nav = config.components["nav"]
    assert nav.inputs == ["rt/scan", "rt/odom"] and nav.topics == ["rt/nav/**"]
    assert config.components["planner"].inputs == []


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('robot = "r1"\n[components.a]\nwatch = "proc:x"\n', "components.a.watch: invalid selector 'proc:x'"),
        ('robot = "r1"\n[components.a]\nwatch = "pid:1"\nexec = "x"\n', "components.a: needs exactly one of watch"),
        ('robot = "r1"\n[components.a]\n', "components.a: needs exactly one of watch"),
        ('robot = "r/1"\n[components.a]\nwatch = "pid:1"\n', "robot: robot name 'r/1' contains '/'"),
        ('robot = "r1"\n[components."a b"]\nwatch = "pid:1"\n', "components.a b: component name 'a b' contains ' '"),
        ('robot = "r1"\nmin_interval = 0\n[components.a]\nwatch = "pid:1"\n', "min_interval: input should be greater than 0, got 0"),
        ('robot = "r1"\nmin_interval = true\n[components.a]\nwatch = "pid:1"\n', "min_interval: input should be a valid number, got True"),
        ('robot = "r1"\nmin_interval = 9\n[components.a]\nwatch = "pid:1"\n', "min_interval 9.0 is above max_interval 2.0"),
        ('robot = "r1"\nspeed = 2\n[components.a]\nwatch = "pid:1"\n', "speed: unknown field (value 2)"),
        ('robot = "r1"\n[components.a]\nwatch = "pid:1"\ntopics = ["a//b"]\n', "components.a.topics.0: 'a//b' is not a zenoh key expression"),
        ('robot = "r1"\n[components.a]\nwatch = "pid:1"\ninputs = ["x", "a//b"]\n', "components.a.inputs.1: 'a//b' is not a zenoh key expression"),
        ('robot = "r1"\n[components.a]\nwatch = "pid:1"\ninputs = "rt/scan"\n', "components.a.inputs: input should be a valid list, got 'rt/scan'"),
        ('robot = "r1"\n[components.a]\nexec = ""\n', "components.a.exec: empty command"),
        ('robot = "r1"\n[floors]\ncpu = -1\n[components.a]\nwatch = "pid:1"\n', "floors.cpu: input should be greater than or equal to 0"),
        ('robot = "r1"\n[components]\n', "no components"),
        ('[components.a]\nwatch = "pid:1"\n', "robot: missing"),
        ("robot = \n", "invalid TOML"),
    ],
)
def test_file_errors_name_file_field_and_value(tmp_path: Path, text: str, expected: str):
    """Each invalid file is refused with a message naming the file, the field and the value."""
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    message = str(caught.value)
    assert message.startswith(str(path))
    assert expected in message


# TOML's \u0000 escape puts a NUL byte in a string
NUL_FIELDS = [
    ('[components.a]\nwatch = "pid:1"\nlog = "/var/log/a\\u0000b"\n', "components.a.log: path contains a NUL byte"),
    ('[components.a]\nexec = "sleep 1\\u0000"\n', "components.a.exec: command contains a NUL byte"),
    ('[components.a]\nexec = ["sleep", "1\\u0000"]\n', "components.a.exec: command contains a NUL byte"),
    ('[components.a]\nwatch = "pidfile:/run/a\\u0000b"\n', "components.a.watch: invalid selector 'pidfile:/run/a\\x00b'"),
]


@pytest.mark.parametrize(("text", "expected"), NUL_FIELDS)
def test_nul_byte_in_a_path_or_command_is_refused_naming_the_field(tmp_path: Path, text: str, expected: str):
    """A NUL byte in log, exec or a pidfile: path is a configuration error naming the field, not a ValueError later."""
    path = write(tmp_path, 'robot = "r1"\n' + text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(caught.value).startswith(f"{path}: {expected}")
    assert "NUL byte" in str(caught.value)


def test_nul_byte_given_through_the_loader_flags_is_refused():
    """The loader's flag arguments are validated alike: a NUL byte in --log or --exec is reported against that flag."""
    with pytest.raises(ConfigError, match="components.a.log: path contains a NUL byte"):
        load_config(robot="r1", watch=[("a", "pid:1")], logs=[("a", "x\0y")])
    with pytest.raises(ConfigError, match="^--exec b=.*: components.b.exec: command contains a NUL byte"):
        load_config(robot="r1", exec_=[("b", "sleep 1\0")])


@pytest.mark.parametrize(("text", "expected"), NUL_FIELDS)
def test_cli_exits_2_naming_the_field_of_a_nul_byte(tmp_path: Path, text: str, expected: str):
    """``python -m qbfd.agent`` given a NUL byte in log, exec or pidfile: exits 2 with a message naming the field, no traceback."""
    path = write(tmp_path, 'robot = "r1"\n' + text)
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [sys.executable, "-m", "qbfd.agent", "--config", str(path), "--connect", "tcp/127.0.0.1:9"],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert expected in result.stderr
    assert "Traceback" not in result.stderr


def test_flag_errors_name_the_flag():
    """A bad value given by a flag is reported against that flag."""
    with pytest.raises(ConfigError, match=r"--watch nav=cmd:\(: components.nav.watch: invalid selector"):
        load_config(robot="r1", watch=[("nav", "cmd:(")])
    with pytest.raises(ConfigError, match=r"--robot r#1: robot: robot name"):
        load_config(robot="r#1", watch=[("nav", "pid:1")])
    with pytest.raises(ConfigError, match=r"--topic a=a//b: components.a.topics.1: 'a//b' is not a zenoh key"):
        load_config(robot="r1", watch=[("a", "pid:1")], topics=[("a", "x/y"), ("a", "a//b")])
    with pytest.raises(ConfigError, match=r"--input a=a//b: components.a.inputs.0: 'a//b' is not a zenoh key"):
        load_config(robot="r1", watch=[("a", "pid:1")], inputs=[("a", "a//b")])
    with pytest.raises(ConfigError, match="configuration file not found"):
        load_config("/nonexistent/agent.toml")


def test_argparse_refuses_malformed_assignments(capsys: pytest.CaptureFixture[str]):
    """--watch without NAME= and a non-positive interval are usage errors."""
    parser = build_parser("agent")
    for argv, expected in (
        (["agent", "--watch", "pid:1"], "expected NAME=SELECTOR, got 'pid:1'"),
        (["agent", "--min-interval", "0"], "must be a finite number of seconds > 0"),
        (["agent", "--max-interval", "nan"], "must be a finite number of seconds > 0"),
        (["agent", "--fast-check", "-1"], "must be a finite number of seconds >= 0"),
    ):
        with pytest.raises(SystemExit) as caught:
            parser.parse_args(argv)
        assert caught.value.code == 2
        assert expected in capsys.readouterr().err


def test_example_configuration_is_valid():
    """The example file shipped with the agent loads, and shows the defaults it claims to show."""
    example = Path(__file__).resolve().parents[1] / "agent" / "agent.example.toml"
    config = load_config(example)
    defaults = AgentConfig.model_fields
    for name in ("min_interval", "max_interval", "growth", "threshold", "fast_check", "grace_period"):
        assert getattr(config, name) == defaults[name].default, name
    assert set(config.components) == {"navigation", "planner"}


def test_fast_check_is_on_by_default_and_0_turns_it_off(tmp_path: Path):
    """fast_check defaults to 0.25 s; the flag replaces the file's value, 0 gives no fast policy, a negative one is refused."""
    config = load_config(write(tmp_path, GOOD))
    assert config.fast_check == 0.25 and config.fast_policy().period == 0.25
    args = build_parser("agent").parse_args(["agent", "--fast-check", "0"])
    assert load_config(write(tmp_path, GOOD), fast_check=args.fast_check).fast_policy() is None
    with pytest.raises(ConfigError, match=r"agent.toml: fast_check: input should be greater than or equal to 0, got -1.0"):
        load_config(write(tmp_path, "fast_check = -1.0\n" + GOOD))
