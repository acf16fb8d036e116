"""Every Zenoh key expression of qbfd, built and parsed in one place.

The key space has one root, ``qbfd``, and five shapes::

    qbfd/<robot>/<component>/obs       observations an agent publishes
    qbfd/<robot>/<component>/estimate  the diagnoser's estimate of one component
    qbfd/<robot>/<component>/hint      the diagnoser asking an agent for more evidence
    qbfd/<robot>/state                 the aggregated state of one robot
    qbfd/fleet                         the aggregated state of the whole fleet

and one the diagnoser answers queries on, to act rather than to tell::

    qbfd/<robot>/<component>/baseline/reset   learn the component's baseline again

Robot and component names become single key chunks, so they are restricted to
``[A-Za-z0-9_.-]+``: anything else could be a zenoh wildcard (``*``, ``$*``),
a chunk separator (``/``), a forbidden character (``?``, ``#``) or a verbatim
chunk (leading ``@``), and would silently publish to, or subscribe on, a
different set of keys than intended. ``.`` and ``..`` are refused too: they
mean "here" and "up" to every path, file name and URL they end up in. At
most :data:`MAX_NAME_LENGTH` characters, so that every message naming
components stays far below the message limit and a name fits a log line.
"""

from __future__ import annotations

import re
import reprlib
from dataclasses import dataclass
from typing import Literal

from qbfd.common.errors import InvalidNameError

__all__ = [
    "ALL_AGENTS",
    "ALL_ESTIMATES",
    "ALL_HINTS",
    "ALL_OBS",
    "ALL_STATES",
    "DIAGNOSER_KEY",
    "FLEET_KEY",
    "NAME_PATTERN",
    "PREFIX",
    "MAX_NAME_LENGTH",
    "KeyKind",
    "ParsedKey",
    "agent_key",
    "baseline_reset_key",
    "estimate_key",
    "fleet_key",
    "hint_key",
    "obs_key",
    "obs_pattern",
    "parse_baseline_reset",
    "parse_key",
    "state_key",
    "validate_name",
]

PREFIX = "qbfd"

#: What a robot, component (and metric) name may look like, as a full match.
NAME_PATTERN = r"[A-Za-z0-9_.-]+"
_NAME_RE = re.compile(NAME_PATTERN)
_NAME_CHAR_RE = re.compile(r"[A-Za-z0-9_.-]")
#: The longest robot or component name, in characters (each is one byte).
MAX_NAME_LENGTH = 64

FLEET_KEY = f"{PREFIX}/fleet"
ALL_OBS = f"{PREFIX}/*/*/obs"
ALL_ESTIMATES = f"{PREFIX}/*/*/estimate"
ALL_HINTS = f"{PREFIX}/*/*/hint"
ALL_STATES = f"{PREFIX}/*/state"
#: Liveliness tokens of the agents, one per robot (a separate zenoh namespace).
ALL_AGENTS = f"{PREFIX}/*/agent"
#: Liveliness token of the diagnoser, present while it runs.
DIAGNOSER_KEY = f"{PREFIX}/diagnoser"

KeyKind = Literal["obs", "estimate", "hint", "state", "fleet", "agent"]
_COMPONENT_KINDS = ("obs", "estimate", "hint")
BASELINE_RESET = "baseline/reset"

# Bad names are shown in messages, abridged so that a hostile megabyte name
# still gives a readable message.
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 80
_show = _REPR.repr


@dataclass(frozen=True)
class ParsedKey:
    """The meaning of a qbfd key: its kind and the names it carries.

    ``robot`` is ``None`` only for the fleet key; ``component`` is ``None``
    for the fleet and robot-state keys.
    """

    kind: KeyKind
    robot: str | None = None
    component: str | None = None


def validate_name(value: object, what: str = "robot") -> str:
    """Return ``value`` if it can be used as a robot or component key chunk.

    ``what`` names the role of the value ("robot", "component") in the
    message of the :class:`InvalidNameError` raised otherwise.
    """
    if not isinstance(value, str):
        raise InvalidNameError(
            f"{what} name must be a str, got {type(value).__name__} {_show(value)}"
        )
    if not value:
        raise InvalidNameError(f"{what} name is empty")
    if value.startswith("@"):
        # Already outside the pattern, but this mistake deserves its reason.
        raise InvalidNameError(
            f"{what} name {_show(value)} starts with '@', which zenoh reserves "
            f"for verbatim chunks that wildcard subscriptions never match"
        )
    if _NAME_RE.fullmatch(value) is None:
        bad = next(c for c in value if _NAME_CHAR_RE.fullmatch(c) is None)
        raise InvalidNameError(
            f"{what} name {_show(value)} contains {bad!r}; "
            f"names must match {NAME_PATTERN}"
        )
    if len(value) > MAX_NAME_LENGTH:
        raise InvalidNameError(
            f"{what} name {_show(value)} is {len(value)} characters long, "
            f"more than {MAX_NAME_LENGTH}"
        )
    if value in (".", ".."):
        raise InvalidNameError(
            f"{what} name {value!r} is refused: it means a directory in every path it ends up in"
        )
    return value


def _component_key(robot: str, component: str, kind: str) -> str:
    robot = validate_name(robot, "robot")
    component = validate_name(component, "component")
    return f"{PREFIX}/{robot}/{component}/{kind}"


def obs_key(robot: str, component: str) -> str:
    """Key an agent publishes the observations of one component on."""
    return _component_key(robot, component, "obs")


def estimate_key(robot: str, component: str) -> str:
    """Key the diagnoser publishes its estimate of one component on."""
    return _component_key(robot, component, "estimate")


def hint_key(robot: str, component: str) -> str:
    """Key the diagnoser asks the agent of one component for more evidence on."""
    return _component_key(robot, component, "hint")


def baseline_reset_key(robot: str, component: str) -> str:
    """Key a ``zenoh get`` makes the diagnoser learn the baseline of one component again on."""
    return _component_key(robot, component, BASELINE_RESET)


def parse_baseline_reset(key: str) -> tuple[str, str] | None:
    """(robot, component) of a baseline reset key, None for any other key.

    Raises :class:`InvalidNameError` for a reset key whose names are not
    valid, wildcards included: a reset names exactly one component.
    """
    prefix, *chunks = key.split("/")
    if prefix != PREFIX or len(chunks) != 4 or "/".join(chunks[2:]) != BASELINE_RESET:
        return None
    return validate_name(chunks[0], "robot"), validate_name(chunks[1], "component")


def state_key(robot: str) -> str:
    """Key the aggregated state of one robot is published on."""
    return f"{PREFIX}/{validate_name(robot, 'robot')}/state"


def agent_key(robot: str) -> str:
    """Liveliness token an agent declares while it runs: ``qbfd/<robot>/agent``."""
    return f"{PREFIX}/{validate_name(robot, 'robot')}/agent"


def fleet_key() -> str:
    """Key the aggregated state of the fleet is published on."""
    return FLEET_KEY


def obs_pattern(robot: str) -> str:
    """Subscription pattern for the observations of every component of one robot."""
    return f"{PREFIX}/{validate_name(robot, 'robot')}/*/obs"


def parse_key(key: object) -> ParsedKey:
    """Tell what a concrete qbfd key is about.

    Raises :class:`InvalidNameError`, naming the key, for anything that is not
    exactly one of the five shapes with valid names; in particular for
    subscription patterns such as :data:`ALL_OBS`, which are not keys.
    """
    if not isinstance(key, str):
        raise InvalidNameError(
            f"key must be a str, got {type(key).__name__} {_show(key)}"
        )
    prefix, *chunks = key.split("/")
    try:
        if prefix == PREFIX:
            match chunks:
                case ["fleet"]:
                    return ParsedKey("fleet")
                case [robot, "state"]:
                    return ParsedKey("state", validate_name(robot, "robot"))
                case [robot, "agent"]:
                    return ParsedKey("agent", validate_name(robot, "robot"))
                case [robot, component, kind] if kind in _COMPONENT_KINDS:
                    return ParsedKey(
                        kind,
                        validate_name(robot, "robot"),
                        validate_name(component, "component"),
                    )
    except InvalidNameError as exc:
        raise InvalidNameError(f"invalid qbfd key {_show(key)}: {exc}") from exc
    raise InvalidNameError(
        f"invalid qbfd key {_show(key)}: expected {FLEET_KEY}, "
        f"{PREFIX}/<robot>/state, {PREFIX}/<robot>/agent or {PREFIX}/<robot>/<component>/"
        f"{{{','.join(_COMPONENT_KINDS)}}}"
    )
