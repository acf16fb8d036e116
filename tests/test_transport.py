"""Zenoh session configuration: endpoints, files, and multicast scouting off unless a file turns it on."""

from __future__ import annotations

import json

import pytest

from qbfd.common.errors import ConfigError
from qbfd.common.transport import DEFAULT_ENDPOINT, make_config


def scouting(config) -> object:
    return json.loads(config.get_json("scouting/multicast/enabled"))


def test_defaults_connect_to_the_local_router_without_scouting():
    """With no flags, a client connects to tcp/127.0.0.1:7447 and multicast scouting is off."""
    config = make_config()
    assert json.loads(config.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
    assert scouting(config) is False


def test_a_file_that_does_not_mention_scouting_still_gets_it_off(tmp_path):
    """A zenoh config file silent about multicast leaves qbfd's default: off."""
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9999"] } }')
    config = make_config(config_file=path)
    assert scouting(config) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9999"]


def test_a_file_that_turns_scouting_on_is_obeyed(tmp_path):
    """Multicast stays on when the file says so explicitly."""
    path = tmp_path / "z.json5"
    path.write_text("{ scouting: { multicast: { enabled: true } } }")
    assert scouting(make_config(config_file=path)) is True


def test_bad_files_and_endpoints_are_config_errors(tmp_path):
    """A missing file, a file that is not JSON5 and a malformed endpoint name what is wrong."""
    with pytest.raises(ConfigError, match="not found"):
        make_config(config_file=tmp_path / "nope.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        make_config(config_file=bad)
    with pytest.raises(ConfigError, match="endpoint"):
        make_config(connect=["not an endpoint"])


def test_the_deployment_router_config_is_valid_and_scouting_free():
    """deploy/zenoh/router.json5 parses, is a router config, and keeps multicast scouting off."""
    from tests.live import ROOT

    config = make_config("router", connect=[], listen=["tcp/127.0.0.1:7447"], config_file=ROOT / "deploy/zenoh/router.json5")
    assert json.loads(config.get_json("mode")) == "router"
    assert scouting(config) is False
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
