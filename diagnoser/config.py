"""Diagnoser configuration: which model and plug-in watch which component, and the structure of robots.

A TOML file, validated at load (unknown keys are errors that name the file
and the field); every setting has a default, so no file is needed on one
machine::

    [diagnoser]
    slice = 1.0           # seconds per time slice: predict-only steps at least this often
    warmup = 30.0         # seconds of normal operation a baseline is learned from
    stale_after = 15.0    # no fresh evidence for this long: STALE (default: 3 x the agent's longest interval)
    forget_after = 600.0  # STALE and no evidence for this long: forgotten unless in a structure (0: never)
    max_clock_ahead = 60.0  # observations stamped further ahead of this clock are refused
    max_seq_jump = 1000   # a sequence number further ahead of the last one is refused
    publish_change = 0.05 # a step is published at once if p_failure moved more (or the level...), else once a slice
    republish_every = 10.0  # an estimate nothing changed is published again this often

    [[components]]        # first match wins; glob over "robot/component" or "component"
    match = "*/planner*"
    model = "models/planner.toml"   # a model file, a compiled .json, or a built-in name
    plugin = "qbfd"
    settings = {}

    [robots.r1]           # structure of one robot (default: any over every component seen)
    structure = { gate = "any", children = ["sensor", { gate = "all", children = ["planner_a", "planner_b"] }] }

    [fleet]               # default: any over every robot seen
    structure = { gate = "k_of_n", k = 2, children = ["r1", "r2", "r3"] }
"""

from __future__ import annotations

import fnmatch
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from qbfd.common.errors import ConfigError, InvalidNameError, ModelError
from qbfd.common.keys import validate_name
from qbfd.common.model import LoadedModel, load_any
from qbfd.diagnoser.plugins import plugin_class
from qbfd.diagnoser.recombination import Gate


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServiceSettings(_Strict):
    slice: float = Field(default=1.0, gt=0, le=60)
    warmup: float = Field(default=30.0, ge=0)
    #: At least this many samples of normal operation before the baseline is used.
    warmup_min_samples: int = Field(default=5, ge=1)
    #: No fresh evidence for this long: STALE. None: three times the longest
    #: sampling interval the component's agent used lately, at least 15 s.
    stale_after: float | None = Field(default=None, gt=0)
    #: A component without evidence for this long (and STALE) is forgotten:
    #: its estimate, its share of the robot's state and its metrics series go.
    #: Never one named in a robot's structure. 0 keeps every component for ever.
    forget_after: float = Field(default=600.0, ge=0)
    #: An observation whose source time is further ahead of the diagnoser's
    #: wall clock than this is refused (counted): one forged far-future
    #: stamp must not make the real samples after it look out of order.
    max_clock_ahead: float = Field(default=60.0, gt=0)
    #: An observation whose sequence number is further ahead of the last
    #: one used than this is refused (counted), for the same reason; a
    #: stream that keeps coming from there is taken up again (a resync).
    max_seq_jump: int = Field(default=1000, ge=1)
    #: Components tracked at most; observations for more are counted and dropped.
    max_components: int = Field(default=100_000, ge=1)
    #: P(failure) from which an estimate is WARN (below the MAP alarm at 0.5).
    warn_p_failure: float = Field(default=0.2, gt=0, lt=0.5)
    #: While P(failure) is above this, the agent is asked for faster sampling.
    hint_p_failure: float = Field(default=0.05, gt=0, lt=1)
    hint_interval: float = Field(default=1.0, gt=0)
    hint_ttl: float = Field(default=5.0, gt=0)
    #: Bounded hand-over from zenoh's threads to the event loop; beyond it samples are dropped and counted.
    queue_size: int = Field(default=200_000, ge=100)
    #: Estimates kept per component for ``?history=N`` queries.
    history: int = Field(default=120, ge=1)
    #: An estimate is published at once when its level, detection, diagnosis
    #: or staleness changes, or its p_failure moved by more than this since
    #: the one last published; otherwise at most once per slice (``zenoh
    #: get`` and the metrics always see the latest step). 0: every step is published.
    publish_change: float = Field(default=0.05, ge=0, le=1)
    #: An estimate that nothing changed is published again after this long:
    #: a heartbeat for subscribers; evidence_t says how old its evidence is.
    republish_every: float = Field(default=10.0, gt=0)
    #: After the warm-up the baseline keeps adapting, slowly: samples taken
    #: while the component is OK with P(failure) below ``adapt_p_failure``
    #: join a window of the last ``adapt_window`` samples (the warm-up's
    #: first), and the model is recompiled from it every ``adapt_every``
    #: seconds, the belief carried over. Never from an uncertain or failing
    #: component, so a failure is not learned as normal. 0 turns it off.
    adapt_every: float = Field(default=60.0, ge=0)
    adapt_p_failure: float = Field(default=0.02, gt=0, lt=0.5)
    adapt_window: int = Field(default=1800, ge=10)


class ComponentRule(_Strict):
    match: str = Field(min_length=1)
    model: str = "generic"
    plugin: str = "qbfd"
    settings: dict[str, Any] = Field(default_factory=dict)


class RobotConfig(_Strict):
    structure: Gate


class FleetConfig(_Strict):
    structure: Gate | None = None


class DiagnoserConfig(_Strict):
    diagnoser: ServiceSettings = Field(default_factory=ServiceSettings)
    components: list[ComponentRule] = Field(default_factory=list)
    robots: dict[str, RobotConfig] = Field(default_factory=dict)
    fleet: FleetConfig = Field(default_factory=FleetConfig)

    @model_validator(mode="after")
    def _names(self) -> "DiagnoserConfig":
        """Robots and the leaves of structures are names of keys: the same rules as on the wire."""
        try:
            for robot, rc in self.robots.items():
                validate_name(robot, "robot")
                for leaf in rc.structure.leaves():
                    validate_name(leaf, "component")
            if self.fleet.structure is not None:
                for leaf in self.fleet.structure.leaves():
                    validate_name(leaf, "robot")
        except InvalidNameError as exc:
            raise ValueError(str(exc)) from None
        return self


@dataclass(frozen=True)
class ResolvedRule:
    """A rule with its model loaded and its plug-in found: ready to instantiate."""

    match: str
    model: LoadedModel
    plugin: str
    settings: dict[str, Any]

    def matches(self, robot: str, component: str) -> bool:
        return fnmatch.fnmatchcase(f"{robot}/{component}", self.match) or fnmatch.fnmatchcase(component, self.match)


@dataclass(frozen=True)
class LoadedConfig:
    """The validated configuration with every model file loaded (bad models stop start-up)."""

    config: DiagnoserConfig
    rules: tuple[ResolvedRule, ...]
    default: ResolvedRule
    source: str = "<defaults>"

    @property
    def settings(self) -> ServiceSettings:
        return self.config.diagnoser

    def rule_for(self, robot: str, component: str) -> ResolvedRule:
        for rule in self.rules:
            if rule.matches(robot, component):
                return rule
        return self.default


def _resolve(rule: ComponentRule, where: str, base: Path) -> ResolvedRule:
    model_ref = rule.model
    candidate = (base / model_ref) if not Path(model_ref).is_absolute() else Path(model_ref)
    if candidate.exists():
        model_ref = str(candidate)
    try:
        model = load_any(model_ref)
    except ModelError as exc:
        raise ConfigError(f"{where}.model: {exc}") from None
    cls = plugin_class(rule.plugin)
    try:
        cls.Settings.model_validate(rule.settings)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"{where}.settings: invalid for plug-in {rule.plugin!r}: {problems}") from None
    return ResolvedRule(rule.match, model, rule.plugin, dict(rule.settings))


def load_config(
    path: str | Path | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    default_model: str = "generic",
    default_plugin: str = "qbfd",
) -> LoadedConfig:
    """Read, validate and resolve a configuration; flags in ``overrides`` win over the file."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    base = Path.cwd()
    if path is not None:
        p = Path(path)
        source = str(p)
        base = p.parent
        try:
            data = tomllib.loads(p.read_text())
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    if overrides:
        section = dict(data.get("diagnoser", {}))
        section.update({k: v for k, v in overrides.items() if v is not None})
        data["diagnoser"] = section
    try:
        config = DiagnoserConfig.model_validate(data)
    except ValidationError as exc:
        problems = "\n".join(
            f"  - {'.'.join(map(str, e['loc'])) or 'top level'}: {e['msg']} (value: {e.get('input')!r})"[:300]
            for e in exc.errors()
        )
        raise ConfigError(f"{source}: invalid diagnoser configuration\n{problems}") from None
    rules = tuple(_resolve(r, f"{source}: components[{i}]", base) for i, r in enumerate(config.components))
    default = _resolve(ComponentRule(match="*", model=default_model, plugin=default_plugin), "default", base)
    return LoadedConfig(config, rules, default, source)
