"""Tests of common.keys: building, validating and parsing qbfd key expressions."""

from __future__ import annotations

import dataclasses
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qbfd.common import keys
from qbfd.common.errors import InvalidNameError
from qbfd.common.keys import (
    ALL_ESTIMATES,
    ALL_HINTS,
    ALL_OBS,
    ALL_STATES,
    FLEET_KEY,
    MAX_NAME_LENGTH,
    ParsedKey,
    estimate_key,
    fleet_key,
    hint_key,
    obs_key,
    obs_pattern,
    parse_key,
    state_key,
    validate_name,
)

NAMES = st.from_regex(r"[A-Za-z0-9_.-]{1,32}", fullmatch=True).filter(lambda n: n not in (".", ".."))
COMPONENT_BUILDERS = {"obs": obs_key, "estimate": estimate_key, "hint": hint_key}
FORBIDDEN = ["*", "**", "$*", "$", "/", "?", "#", " ", "\t", "\n", ":", "é", "\x00"]


@pytest.mark.parametrize("kind", sorted(COMPONENT_BUILDERS))
def test_component_keys_have_the_documented_shape(kind):
    """Component keys are qbfd/<robot>/<component>/<kind>."""
    assert COMPONENT_BUILDERS[kind]("r1", "nav") == f"qbfd/r1/nav/{kind}"


def test_robot_fleet_keys_and_patterns_have_the_documented_shape():
    """State and fleet keys and all subscription patterns are spelled as documented."""
    assert keys.PREFIX == "qbfd"
    assert state_key("r1") == "qbfd/r1/state"
    assert FLEET_KEY == fleet_key() == "qbfd/fleet"
    assert ALL_OBS == "qbfd/*/*/obs"
    assert ALL_ESTIMATES == "qbfd/*/*/estimate"
    assert ALL_HINTS == "qbfd/*/*/hint"
    assert ALL_STATES == "qbfd/*/state"
    assert obs_pattern("r1") == "qbfd/r1/*/obs"


@settings(derandomize=True, database=None, max_examples=200)
@given(robot=NAMES, component=NAMES, kind=st.sampled_from(sorted(COMPONENT_BUILDERS)))
def test_component_keys_round_trip(robot, component, kind):
    """Parsing a built component key gives back its kind and both names."""
    key = COMPONENT_BUILDERS[kind](robot, component)
    assert parse_key(key) == ParsedKey(kind, robot, component)


@settings(derandomize=True, database=None, max_examples=100)
@given(robot=NAMES)
def test_state_and_fleet_keys_round_trip(robot):
    """Parsing a built state or fleet key gives back its kind and robot."""
    assert parse_key(state_key(robot)) == ParsedKey("state", robot, None)
    assert parse_key(fleet_key()) == ParsedKey("fleet", None, None)


def test_names_that_look_like_kinds_are_still_names():
    """A robot called "fleet" or a component called "state" does not confuse parsing."""
    assert parse_key("qbfd/fleet/state") == ParsedKey("state", "fleet")
    assert parse_key("qbfd/state/state/obs") == ParsedKey("obs", "state", "state")
    assert parse_key("qbfd/fleet/obs/hint") == ParsedKey("hint", "fleet", "obs")


def test_parsed_key_is_frozen():
    """A ParsedKey cannot be modified after parsing."""
    parsed = parse_key("qbfd/r1/state")
    with pytest.raises(dataclasses.FrozenInstanceError):
        parsed.robot = "r2"


@pytest.mark.parametrize("char", FORBIDDEN)
@pytest.mark.parametrize("position", ["alone", "inside", "end"])
def test_every_forbidden_character_is_refused(char, position):
    """A name containing any character outside [A-Za-z0-9_.-] is refused, naming it."""
    name = {"alone": char, "inside": f"a{char}b", "end": f"ab{char}"}[position]
    with pytest.raises(InvalidNameError) as info:
        validate_name(name, "component")
    message = str(info.value)
    assert "component" in message
    assert repr(name) in message


@pytest.mark.parametrize("char", FORBIDDEN)
def test_builders_refuse_forbidden_characters_in_either_name(char):
    """Every builder validates the robot and the component name it is given."""
    bad = f"x{char}"
    for build in COMPONENT_BUILDERS.values():
        with pytest.raises(InvalidNameError, match="robot name"):
            build(bad, "ok")
        with pytest.raises(InvalidNameError, match="component name"):
            build("ok", bad)
    with pytest.raises(InvalidNameError, match="robot name"):
        state_key(bad)
    with pytest.raises(InvalidNameError, match="robot name"):
        obs_pattern(bad)


def test_leading_at_is_refused_with_the_zenoh_reason():
    """A leading '@' is refused because zenoh reserves it for verbatim chunks."""
    with pytest.raises(InvalidNameError, match=r"robot name '@admin'.*zenoh reserves"):
        validate_name("@admin")


@pytest.mark.parametrize("value", [None, 3, 1.5, b"r1", ["r1"], True])
def test_non_str_names_are_refused_with_their_type(value):
    """A name that is not a str is refused, naming its type."""
    with pytest.raises(InvalidNameError, match=type(value).__name__):
        validate_name(value)


def test_empty_name_is_refused():
    """An empty name is refused, since zenoh forbids empty chunks."""
    with pytest.raises(InvalidNameError, match="robot name is empty"):
        validate_name("")


def test_huge_bad_name_gives_a_short_message():
    """The message for a megabyte-long bad name stays short."""
    with pytest.raises(InvalidNameError) as info:
        validate_name("*" * 1_000_000)
    assert len(str(info.value)) < 300


@pytest.mark.parametrize("name", ["r1", "a.b", "a-b_c", "...", ".a", "A9", "_", "x" * MAX_NAME_LENGTH])
def test_valid_names_are_returned_unchanged(name):
    """A name matching the pattern is returned as is."""
    assert validate_name(name, "component") == name


@pytest.mark.parametrize("name", [".", ".."])
def test_dot_and_dot_dot_are_refused(name):
    """'.' and '..' match the pattern but mean a directory wherever a name becomes a path."""
    with pytest.raises(InvalidNameError, match=f"component name {name!r} is refused"):
        validate_name(name, "component")


def test_names_longer_than_the_limit_are_refused_with_a_short_message():
    """One character over MAX_NAME_LENGTH is refused, naming the length; a 40,000-character name too, briefly."""
    with pytest.raises(InvalidNameError, match=f"{MAX_NAME_LENGTH + 1} characters long, more than {MAX_NAME_LENGTH}"):
        validate_name("a" * (MAX_NAME_LENGTH + 1), "robot")
    with pytest.raises(InvalidNameError) as info:
        parse_key(f"qbfd/r1/{'c' * 40_000}/obs")
    assert "component name" in str(info.value) and len(str(info.value)) < 400


@settings(derandomize=True, database=None, max_examples=300)
@given(name=st.text(max_size=20))
def test_validate_name_accepts_exactly_the_pattern(name):
    """Arbitrary text is accepted if and only if it fully matches [A-Za-z0-9_.-]+ and is not '.' or '..'."""
    if re.fullmatch(r"[A-Za-z0-9_.-]+", name, flags=re.ASCII) and name not in (".", ".."):
        assert validate_name(name) == name
    else:
        with pytest.raises(InvalidNameError, match="robot name"):
            validate_name(name)


BAD_KEYS = [
    "",
    "qbfd",
    "qbfd/",
    "/qbfd/fleet",
    "qbfd/fleet/",
    "QBFD/fleet",
    "other/r1/nav/obs",
    "qbfd/r1",
    "qbfd/r1/nav",
    "qbfd/r1/nav/unknown",
    "qbfd/r1/nav/obs/extra",
    "qbfd/r1/state/extra",
    "qbfd//nav/obs",
    "qbfd/r1//obs",
    "qbfd/r1/nav/OBS",
    "qbfd/r 1/state",
    "qbfd/@r1/state",
    "qbfd/r1/@nav/obs",
    "qbfd/r1/$*/obs",
    "qbfd/**",
    ALL_OBS,
    ALL_ESTIMATES,
    ALL_HINTS,
    ALL_STATES,
    "qbfd/r1/*/obs",
]


@pytest.mark.parametrize("key", BAD_KEYS)
def test_bad_keys_are_refused_naming_the_key(key):
    """Anything but the five exact shapes with valid names is refused, naming the key."""
    with pytest.raises(InvalidNameError) as info:
        parse_key(key)
    assert f"invalid qbfd key {key!r}" in str(info.value)


def test_bad_name_in_key_says_which_name():
    """A bad name inside a key is reported as the robot or the component name."""
    with pytest.raises(InvalidNameError, match=r"component name 'n\*v'"):
        parse_key("qbfd/r1/n*v/estimate")
    with pytest.raises(InvalidNameError, match=r"robot name 'r\?'"):
        parse_key("qbfd/r?/state")


@pytest.mark.parametrize("key", [None, 42, b"qbfd/fleet"])
def test_non_str_keys_are_refused(key):
    """A key that is not a str is refused, naming its type."""
    with pytest.raises(InvalidNameError, match=f"key must be a str, got {type(key).__name__}"):
        parse_key(key)


def test_keys_and_patterns_agree_with_zenoh():
    """zenoh accepts every built key and its patterns select exactly the intended keys."""
    zenoh = pytest.importorskip("zenoh")
    key_expr = zenoh.KeyExpr
    obs, est, hint = obs_key("r1", "nav"), estimate_key("r1", "nav"), hint_key("r1", "nav")
    state = state_key("r1")
    built = [obs, est, hint, state, fleet_key()]
    patterns = {
        ALL_OBS: {obs},
        ALL_ESTIMATES: {est},
        ALL_HINTS: {hint},
        ALL_STATES: {state},
        obs_pattern("r1"): {obs},
        obs_pattern("r2"): set(),
    }
    for pattern, selected in patterns.items():
        matched = {k for k in built if key_expr(pattern).intersects(key_expr(k))}
        assert matched == selected, pattern
