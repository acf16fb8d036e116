"""Configuration of the host agent: a TOML file and/or flags, validated at load.

A file looks like this (every field but ``robot`` and the components has
the default shown)::

    robot = "r1"            # the robot this host belongs to
    min_interval = 1.0      # fastest sampling, seconds (after a change, or when hinted)
    max_interval = 2.0      # slowest sampling, seconds (while all is steady)
    threshold = 0.25        # relative change of a metric that counts as a change
    growth = 1.5            # factor the interval grows by per steady sample
    fast_check = 0.25       # seconds between quick readings between samples (0: off)
    grace_period = 5.0      # seconds between SIGTERM and SIGKILL of supervised children

    [floors]                # absolute changes below which a metric is steady
    cpu = 5.0               # (defaults in agent.rate.DEFAULT_FLOORS)

    [components.nav]        # one table per component
    watch = "cmd:nav_node"  # pid:N, name:PROCNAME, cmd:REGEX or pidfile:PATH
    topics = ["rt/nav/**"]  # zenoh keys the component publishes on (msg_rate)
    inputs = ["rt/scan"]    # zenoh keys the component subscribes to (input_rate)
    log = "/var/log/nav.log"  # a log file it writes (console_rate)

    [components.planner]
    exec = "planner --config planner.yaml"   # or a list of arguments
    topics = ["rt/plan"]

Each component has exactly one of ``watch`` and ``exec``. Flags add to the
file: ``--watch``/``--exec``/``--log NAME=...`` set that field of component
NAME, ``--topic NAME=KEY`` adds a topic and ``--input NAME=KEY`` an input, ``--robot``, ``--min-interval``,
``--max-interval`` and ``--fast-check`` replace the file's value. An error names where the bad
value came from (the file or the flag), the field and the value.
"""

from __future__ import annotations

import reprlib
import shlex
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from qbfd.agent.fastcheck import FastPolicy
from qbfd.agent.rate import RatePolicy
from qbfd.agent.selector import Selector
from qbfd.common.errors import ConfigError, InvalidNameError
from qbfd.common.keys import NAME_PATTERN, validate_name

__all__ = ["AgentConfig", "ComponentConfig", "load_config"]

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 80
_show = _REPR.repr


def _name(what: str):
    def check(value: str) -> str:
        try:
            return validate_name(value, what)
        except InvalidNameError as exc:
            raise PydanticCustomError("invalid_name", "{reason}", {"reason": str(exc)}) from None

    return AfterValidator(check)


def _key_expression(topic: str) -> str:
    import zenoh  # only here: validating a key expression needs zenoh's own parser

    from qbfd.common.transport import zenoh_reason

    try:
        zenoh.KeyExpr(topic)
    except Exception as exc:  # zenoh raises its ZError
        reason = zenoh_reason(exc)
        raise PydanticCustomError(
            "key_expr", "{topic} is not a zenoh key expression: {reason}", {"topic": repr(topic), "reason": reason}
        ) from None
    return topic


KeyExpression = Annotated[str, AfterValidator(_key_expression)]
PositiveSeconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]
MetricName = Annotated[str, Field(pattern=f"^{NAME_PATTERN}$")]


class ComponentConfig(BaseModel):
    """How to find one component and its evidence."""

    # strict: TOML values are typed already, so `min_interval = true` is a
    # mistake to report, not a 1.0 to guess
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    #: selector of an existing process
    watch: str | None = None
    #: a command the agent starts and supervises (a string is split like a shell would)
    exec: str | list[str] | None = None
    #: zenoh key expressions the component publishes on
    topics: list[KeyExpression] = Field(default_factory=list)
    #: zenoh key expressions the component subscribes to: its demand
    inputs: list[KeyExpression] = Field(default_factory=list)
    #: a log file the component writes
    log: str | None = None

    @field_validator("watch")
    @classmethod
    def _selector(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                Selector.parse(value)
            except ValueError as exc:
                raise PydanticCustomError("selector", "{reason}", {"reason": str(exc)}) from None
        return value

    @field_validator("exec")
    @classmethod
    def _command(cls, value: str | list[str] | None) -> str | list[str] | None:
        if value is None:
            return value
        if isinstance(value, str):
            try:
                argv = shlex.split(value)
            except ValueError as exc:
                raise PydanticCustomError("command", "cannot split command: {reason}", {"reason": str(exc)}) from None
        else:
            argv = value
        if not argv or not argv[0]:
            raise PydanticCustomError("command", "empty command", {})
        if any("\0" in arg for arg in argv):
            # no argument of a program can hold one (exec takes C strings)
            raise PydanticCustomError("command", "command contains a NUL byte: {value}", {"value": _show(value)})
        return value

    @field_validator("log")
    @classmethod
    def _log_path(cls, value: str | None) -> str | None:
        if value is not None and not value:
            raise PydanticCustomError("path", "empty path", {})
        if value is not None and "\0" in value:
            # no file name can hold one; caught here, not as a ValueError at every open
            raise PydanticCustomError("path", "path contains a NUL byte: {value}", {"value": _show(value)})
        return value

    @model_validator(mode="after")
    def _one_source(self) -> ComponentConfig:
        if (self.watch is None) == (self.exec is None):
            raise PydanticCustomError(
                "process", "needs exactly one of watch (an existing process) and exec (a command to start)", {}
            )
        return self

    @property
    def selector(self) -> Selector | None:
        return None if self.watch is None else Selector.parse(self.watch)

    @property
    def argv(self) -> list[str] | None:
        if self.exec is None:
            return None
        return shlex.split(self.exec) if isinstance(self.exec, str) else list(self.exec)


class AgentConfig(BaseModel):
    """Everything one host agent needs; see the module docstring for the file format."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    robot: Annotated[str, _name("robot")]
    min_interval: PositiveSeconds = 1.0
    max_interval: PositiveSeconds = 2.0
    threshold: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.25
    growth: Annotated[float, Field(gt=1, allow_inf_nan=False)] = 1.5
    #: seconds between two quick readings of a component between its samples; 0 turns them off
    fast_check: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.25
    grace_period: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 5.0
    floors: dict[MetricName, Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(default_factory=dict)
    components: Annotated[
        dict[Annotated[str, _name("component")], ComponentConfig], Field(min_length=1)
    ]

    @model_validator(mode="after")
    def _interval_bounds(self) -> AgentConfig:
        if self.min_interval > self.max_interval:
            raise PydanticCustomError(
                "interval_bounds",
                "min_interval {low} is above max_interval {high}",
                {"low": self.min_interval, "high": self.max_interval},
            )
        return self

    def rate_policy(self) -> RatePolicy:
        return RatePolicy(
            min_interval=self.min_interval,
            max_interval=self.max_interval,
            threshold=self.threshold,
            growth=self.growth,
            floors=dict(self.floors),
        )

    def fast_policy(self) -> FastPolicy | None:
        """The fast check's settings; None when ``fast_check`` is 0 (off)."""
        return FastPolicy(period=self.fast_check) if self.fast_check > 0 else None


# ------------------------------------------------------------------ loading
def _origin(loc: Sequence[Any], origins: Mapping[tuple[str, ...], str], default: str) -> str:
    """Where the value at ``loc`` came from: the longest known prefix wins."""
    path = tuple(str(part) for part in loc)
    for end in range(len(path), 0, -1):
        if path[:end] in origins:
            return origins[path[:end]]
    return default


def _describe(exc: ValidationError, origins: Mapping[tuple[str, ...], str], default: str) -> str:
    lines = []
    for error in exc.errors(include_url=False):
        loc = [part for part in error["loc"] if part != "[key]"]
        source = _origin(loc, origins, default)
        field = ".".join(str(part) for part in loc) or "(top level)"
        kind = error["type"]
        value = error.get("input")
        if kind == "missing":
            problem = "missing field"
        elif kind == "extra_forbidden":
            problem = f"unknown field (value {_show(value)})"
        elif kind in ("selector", "invalid_name", "key_expr", "command", "path", "process", "interval_bounds"):
            problem = error["msg"]
        else:
            problem = f"{error['msg'][:1].lower()}{error['msg'][1:]}, got {_show(value)}"
        lines.append(f"{source}: {field}: {problem}")
    return "\n".join(lines)


def _read_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read configuration file: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def load_config(
    path: str | Path | None = None,
    *,
    robot: str | None = None,
    watch: Sequence[tuple[str, str]] = (),
    exec_: Sequence[tuple[str, str]] = (),
    topics: Sequence[tuple[str, str]] = (),
    inputs: Sequence[tuple[str, str]] = (),
    logs: Sequence[tuple[str, str]] = (),
    min_interval: float | None = None,
    max_interval: float | None = None,
    fast_check: float | None = None,
) -> AgentConfig:
    """The agent's configuration: the file at ``path`` (if any), then the flags.

    Raises :class:`ConfigError` naming the file or flag, the field and the
    bad value of every problem found.
    """
    data: dict[str, Any] = {}
    origins: dict[tuple[str, ...], str] = {}
    default = "command line"
    if path is not None:
        path = Path(path)
        data = _read_file(path)
        default = str(path)
    components = data.setdefault("components", {})
    if not isinstance(components, dict):
        raise ConfigError(f"{default}: components: expected a table of components, got {_show(components)}")

    def component(name: str, flag: str, value: str) -> dict[str, Any]:
        entry = components.setdefault(name, {})
        if not isinstance(entry, dict):
            raise ConfigError(f"{default}: components.{name}: expected a table, got {_show(entry)}")
        origins.setdefault(("components", name), f"{flag} {name}={value}")
        return entry

    given: dict[tuple[str, str], str] = {}  # (component, what the flag sets) -> that flag
    for flag, field, pairs in (("--watch", "watch", watch), ("--exec", "exec", exec_), ("--log", "log", logs)):
        for name, value in pairs:
            sets = "process" if field in ("watch", "exec") else field
            earlier = given.get((name, sets))
            if earlier is not None:
                what = "--watch or --exec" if sets == "process" else flag
                raise ConfigError(
                    f"{earlier} and {flag} {name}={value}: duplicate component name {name!r}; "
                    f"give each component one {what}, and other components other names"
                )
            given[(name, sets)] = f"{flag} {name}={value}"
            entry = component(name, flag, value)
            entry[field] = value
            origins[("components", name, field)] = f"{flag} {name}={value}"
            if flag == "--watch":
                entry.pop("exec", None)  # the flag replaces how the file finds the process
            elif flag == "--exec":
                entry.pop("watch", None)
    for flag, field, pairs in (("--topic", "topics", topics), ("--input", "inputs", inputs)):
        for name, value in pairs:
            entry = component(name, flag, value)
            existing = entry.setdefault(field, [])
            if not isinstance(existing, list):
                raise ConfigError(f"{default}: components.{name}.{field}: expected a list, got {_show(existing)}")
            origins[("components", name, field, str(len(existing)))] = f"{flag} {name}={value}"
            existing.append(value)
    for field, flag, value in (
        ("robot", "--robot", robot),
        ("min_interval", "--min-interval", min_interval),
        ("max_interval", "--max-interval", max_interval),
        ("fast_check", "--fast-check", fast_check),
    ):
        if value is not None:
            data[field] = value
            origins[(field,)] = f"{flag} {value}"
    if not components:
        raise ConfigError(f"{default}: no components: give --watch NAME=SELECTOR or --exec NAME=COMMAND")
    if "robot" not in data:
        raise ConfigError(f"{default}: robot: missing (give --robot or robot = \"...\" in the file)")
    try:
        return AgentConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, origins, default)) from None
