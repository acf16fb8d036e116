"""The wire schema of qbfd: what travels on each key, and its msgpack codec.

Every message is a msgpack map holding one of the models below, with a schema
version ``v`` so that a receiver can tell a newer message from a broken one.
The payloads come from other processes and other robots, so decoding treats
them as untrusted: :func:`decode` and friends either return a valid model or
raise :class:`~common.errors.DecodeError` naming the field and the bad value,
and never any other exception.

Validation is strict (pydantic strict mode): a ``seq`` must be an int, not
``1.0`` or ``"1"``, and a bool is never a number, so ``True`` is refused as a
metric value or a time instead of silently becoming ``1.0``.  Ints are accepted
wherever a float is expected.  Non-finite floats are refused everywhere.

On the wire ``v`` is required, even though it defaults to 1 when a model is
built in Python: a message without a version is refused, not guessed.

Fields added since version 1 are optional and left off the wire while they
hold their default (:data:`_OPTIONAL`), so a receiver that predates them
still takes every message that does not use them.
"""

from __future__ import annotations

import math
import re
import reprlib
import sys
from collections.abc import Callable
from typing import Annotated, Any, Literal, TypeVar

import msgpack
import msgspec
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

from qbfd.common.errors import DecodeError, InvalidNameError
from qbfd.common.keys import MAX_NAME_LENGTH, NAME_PATTERN, validate_name

__all__ = [
    "MAX_MESSAGE_BYTES",
    "MAX_METRICS",
    "SCHEMA_VERSION",
    "Detection",
    "Estimate",
    "FleetState",
    "Hint",
    "Kind",
    "Level",
    "Message",
    "Observation",
    "RobotState",
    "decode",
    "decode_estimate",
    "decode_fleet_state",
    "decode_hint",
    "decode_observation",
    "decode_observation_fast",
    "decode_robot_state",
    "encode",
    "estimate_of",
]

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024
MAX_METRICS = 64
_MAX_UINT64 = 2**64 - 1  # the largest int msgpack can carry
_POSTERIOR_TOLERANCE = 1e-6


def _name_check(what: str) -> Callable[[str], str]:
    """Adapt :func:`validate_name` into a pydantic validator for ``what`` names."""

    def check(value: str) -> str:
        try:
            return validate_name(value, what)
        except InvalidNameError as exc:
            raise PydanticCustomError(
                "invalid_name", "{reason}", {"reason": str(exc)}
            ) from exc

    return check


RobotName = Annotated[str, AfterValidator(_name_check("robot"))]
ComponentName = Annotated[str, AfterValidator(_name_check("component"))]
MetricName = Annotated[str, Field(pattern=f"^{NAME_PATTERN}$")]
Text = Annotated[str, Field(min_length=1)]

# The numeric constraints are pydantic's own (checked in Rust, cheap on the
# hot path); _describe_one() turns their errors into messages saying NaN/inf.
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(allow_inf_nan=False, ge=0)]
#: No count, rate or byte amount a 64-bit host measures comes near 2^64: a
#: larger value is a forgery or a bug, never evidence.
MAX_METRIC = float(2**64)
MetricValue = Annotated[float, Field(allow_inf_nan=False, ge=0, le=MAX_METRIC)]
#: No agent samples less than once an hour; a longer interval would put off staleness for ever.
MAX_INTERVAL = 3600.0
Interval = Annotated[float, Field(allow_inf_nan=False, ge=0, le=MAX_INTERVAL)]
Probability = Annotated[float, Field(allow_inf_nan=False, ge=0, le=1)]
Seq = Annotated[int, Field(ge=0, le=_MAX_UINT64)]

Level = Literal["OK", "WARN", "ERROR", "STALE"]
Detection = Literal["ok", "failure"]


class _Message(BaseModel):
    """Common configuration of every wire message."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    v: Literal[1] = SCHEMA_VERSION


class Observation(_Message):
    """One sample of the metrics of one component, published by its agent.

    ``t`` is unix seconds at the source and ``interval`` the seconds since the
    previous sample.  Every metric is a rate, count, percentage or byte
    amount, so it is finite and >= 0, and never a bool (an agent reporting a
    flag sends 0 or 1).  A metric absent from ``metrics`` is
    *missing evidence* (the agent could not measure it), not zero: the
    diagnoser must marginalise it out rather than read it as "no activity".
    """

    robot: RobotName
    component: ComponentName
    seq: Seq
    t: FiniteFloat
    interval: Interval
    alive: bool
    metrics: Annotated[
        dict[MetricName, MetricValue], Field(max_length=MAX_METRICS)
    ]
    #: Drawn at random when the agent starts: a different one means a new
    #: agent process, whose ``seq`` and ``t`` say nothing about the old one's.
    incarnation: Seq | None = None


class Estimate(_Message):
    """The diagnoser's belief about one component after an observation.

    ``posterior`` maps each state (root cause) to its probability and is
    empty while the plugin has no belief yet (``message`` says why, e.g.
    "warming up"); ``diagnosis`` is the most probable root cause, "ok" when
    none.  ``obs_seq`` is the seq of the last observation used, if any.
    """

    robot: RobotName
    component: ComponentName
    t: FiniteFloat
    plugin: Text
    posterior: dict[Text, Probability]
    p_failure: Probability
    detection: Detection
    diagnosis: Text
    level: Level
    stale: bool
    obs_seq: Seq | None
    message: str = ""
    #: When the last evidence about the component arrived (diagnoser clock, unix s).
    evidence_t: FiniteFloat | None = None

    @field_validator("posterior")
    @classmethod
    def _sums_to_one(cls, posterior: dict[str, float]) -> dict[str, float]:
        total = math.fsum(posterior.values())
        if posterior and abs(total - 1.0) > _POSTERIOR_TOLERANCE:
            raise PydanticCustomError(
                "posterior_sum",
                "probabilities sum to {total}, not 1 (tolerance {tolerance})",
                {"total": total, "tolerance": _POSTERIOR_TOLERANCE},
            )
        return posterior


class RobotState(_Message):
    """The aggregated state of one robot: the level of each of its components.

    ``failed`` and ``stale`` list the components detected as failed and the
    components whose evidence is stale; both are keys of ``components``.
    A robot with more components than one message holds lists the worst
    first and counts the ones left out in ``omitted``.
    """

    robot: RobotName
    t: FiniteFloat
    p_failure: Probability
    level: Level
    detection: Detection
    components: dict[ComponentName, Level]
    failed: list[ComponentName]
    stale: list[ComponentName]
    message: str = ""
    omitted: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _listed_components_exist(self) -> RobotState:
        for field in ("failed", "stale"):
            unknown = [c for c in getattr(self, field) if c not in self.components]
            if unknown:
                raise PydanticCustomError(
                    "unknown_component",
                    "{field}: {unknown} not in components",
                    {"field": field, "unknown": ", ".join(map(repr, unknown))},
                )
        return self


class Hint(_Message):
    """The diagnoser asks an agent for more evidence about one component.

    Published while a component is uncertain or failing: the agent samples it
    at most every ``interval`` seconds until ``ttl`` seconds after ``t`` (its
    own clock decides; a hint that is not renewed simply expires, so a dead
    diagnoser cannot pin an agent at its fastest rate).
    """

    robot: RobotName
    component: ComponentName
    t: FiniteFloat
    interval: Annotated[float, Field(allow_inf_nan=False, gt=0)]
    ttl: Annotated[float, Field(allow_inf_nan=False, gt=0)]
    reason: str = ""


class FleetState(_Message):
    """The aggregated state of the fleet.

    ``p_failure`` is P(at least one robot failed) and ``expected_failed`` the
    expected number of failed robots, over every robot; ``robots`` lists the
    worst first as far as one message holds them, ``omitted`` counts the rest.
    """

    t: FiniteFloat
    p_failure: Probability
    expected_failed: NonNegativeFloat
    level: Level
    robots: dict[RobotName, Level]
    message: str = ""
    omitted: Annotated[int, Field(ge=0)] = 0


Message = Observation | Estimate | RobotState | FleetState | Hint
Kind = Literal["obs", "estimate", "state", "fleet", "hint"]

#: Model carried by each kind of key (the ``kind`` of :class:`common.keys.ParsedKey`).
_MODELS: dict[str, type[_Message]] = {
    "obs": Observation,
    "estimate": Estimate,
    "state": RobotState,
    "fleet": FleetState,
    "hint": Hint,
}

_M = TypeVar("_M", bound=_Message)

#: Fields added after version 1, per model: not encoded while at their default.
_OPTIONAL: dict[type[_Message], dict[str, Any]] = {
    Observation: {"incarnation": None},
    RobotState: {"omitted": 0},
    FleetState: {"omitted": 0},
}

# Bad values are shown in messages, abridged: reprlib bounds the length and
# the depth, so a hostile value cannot make the message huge or blow the stack.
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 60
_show = _REPR.repr

_MAX_PROBLEMS = 5


def encode(model: Message) -> bytes:
    """Serialise a message for the wire.

    Raises ValueError if the result would exceed :data:`MAX_MESSAGE_BYTES`,
    since every receiver would refuse it: better to fail at the source.
    """
    fields = model.model_dump(mode="python")
    for name, default in _OPTIONAL.get(type(model), {}).items():
        if fields[name] == default:
            del fields[name]
    data = msgpack.packb(fields)
    if len(data) > MAX_MESSAGE_BYTES:
        raise ValueError(
            f"{type(model).__name__} encodes to {len(data)} bytes, "
            f"more than MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}"
        )
    return data


def _lower_first(text: str) -> str:
    return text[:1].lower() + text[1:]


def _refuse_ext(code: int, data: bytes) -> None:
    raise DecodeError(
        f"msgpack extension type {code} is not part of the qbfd schema", "not_msgpack"
    )


def _unpack(data: Any) -> Any:
    """Turn wire bytes into plain Python objects, or raise DecodeError."""
    try:
        size = memoryview(data).nbytes
    except TypeError:
        raise DecodeError(f"expected bytes, got {type(data).__name__}", "not_msgpack") from None
    if size > MAX_MESSAGE_BYTES:
        raise DecodeError(f"message of {size} bytes exceeds {MAX_MESSAGE_BYTES}", "too_large")
    try:
        # No container or string can be longer than the message itself; the
        # limits make the unpacker refuse lying length headers before it
        # allocates anything.
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            ext_hook=_refuse_ext,
            max_str_len=MAX_MESSAGE_BYTES,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_array_len=MAX_MESSAGE_BYTES,
            max_map_len=MAX_MESSAGE_BYTES,
            max_ext_len=MAX_MESSAGE_BYTES,
        )
    except DecodeError:
        raise
    except msgpack.ExtraData as exc:
        raise DecodeError(
            f"{len(exc.extra)} bytes of trailing data after the message", "not_msgpack"
        ) from exc
    except msgpack.StackError as exc:
        raise DecodeError("not valid msgpack: nested too deeply", "not_msgpack") from exc
    except msgpack.FormatError as exc:
        raise DecodeError("not valid msgpack: reserved format byte", "not_msgpack") from exc
    except UnicodeDecodeError as exc:
        raise DecodeError(f"string is not valid UTF-8: {exc.reason}", "not_msgpack") from exc
    except (ValueError, TypeError, OverflowError, RecursionError, MemoryError) as exc:
        # msgpack signals truncation, bad map keys and limits with plain
        # ValueError; the rest guard against backend differences.
        reason = str(exc) or type(exc).__name__
        raise DecodeError(f"not valid msgpack: {reason}", "not_msgpack") from exc


def _describe_one(error: Any) -> str:
    """One readable line for one pydantic error: field path, problem, value."""
    loc = [str(part) for part in error["loc"]]
    kind = error["type"]
    value = error.get("input")
    if loc and loc[-1] == "[key]":
        path = ".".join(loc[:-2])
        return f"{path}: key {_show(value)}: {_lower_first(error['msg'])}"
    path = ".".join(loc)
    prefix = f"{path}: " if path else ""
    if kind == "missing":
        return f"{prefix}missing field"
    if kind == "extra_forbidden":
        return f"{prefix}unknown field (value {_show(value)})"
    if kind == "finite_number":
        is_nan = isinstance(value, float) and math.isnan(value)
        return f"{prefix}value is {'NaN' if is_nan else _show(value)}"
    if kind == "greater_than_equal" and loc[:1] == ["metrics"]:
        return (
            f"{prefix}value {_show(value)} is negative (metrics are rates, "
            f"counts, percentages or bytes)"
        )
    if kind == "too_long":
        return f"{prefix}too many entries, at most {error['ctx']['max_length']}"
    if kind in ("invalid_name", "posterior_sum", "unknown_component"):
        return f"{prefix}{error['msg']}"
    got = f"{type(value).__name__} {_show(value)}"
    return f"{prefix}{_lower_first(error['msg'])}, got {got}"


def _describe(exc: ValidationError) -> str:
    problems = [_describe_one(e) for e in exc.errors(include_url=False)]
    if len(problems) > _MAX_PROBLEMS:
        more = len(problems) - _MAX_PROBLEMS
        problems = [*problems[:_MAX_PROBLEMS], f"and {more} more"]
    return "; ".join(problems)


def _decode(data: Any, model: type[_M]) -> _M:
    obj = _unpack(data)
    name = model.__name__
    if not isinstance(obj, dict):
        raise DecodeError(
            f"{name}: expected a map, got {type(obj).__name__} {_show(obj)}"
        )
    # The version decides how to read everything else, so check it first
    # and exactly: True == 1 and 1.0 == 1 in Python, not on the wire.
    if "v" not in obj:
        raise DecodeError(f"{name}: v: missing schema version", "bad_version")
    version = obj["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(f"{name}: v: unknown schema version {_show(version)}", "bad_version")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise DecodeError(f"{name}: {_describe(exc)}") from exc


def decode_observation(data: bytes) -> Observation:
    """Decode an :class:`Observation` from untrusted bytes (DecodeError if invalid)."""
    return _decode(data, Observation)


# --- the diagnoser's hot path --------------------------------------------------
#
# msgspec reads and checks an Observation in one pass, without the
# intermediate dict: bench/decode.py measures it against msgpack + pydantic on
# what agents publish.  It only ever accepts: every payload it refuses goes
# through decode_observation, so that accepting, refusing, the reason and the
# message stay those of the schema of record, Observation above.  The
# differential test (tests/test_decode_fast.py) holds the two to the same
# decisions.

# msgspec has no allow_inf_nan: NaN fails every comparison, and +-inf these bounds
_WireFinite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
_WireName = Annotated[str, msgspec.Meta(min_length=1, max_length=MAX_NAME_LENGTH)]
# no le: msgpack carries no int above 2^64 - 1, and msgspec takes no bound beyond int64
_WireSeq = Annotated[int, msgspec.Meta(ge=0)]


class _WireObservation(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    """:class:`Observation` as msgspec checks it (strict: no bool for a number, no float for an int).

    Names are only length-checked here: msgspec matches a ``pattern`` with
    one Python ``re`` call per string, 0.3 µs each, which for two dozen
    metric names costs more than the whole pydantic decode;
    :func:`_names_valid` checks every name of an observation at once.
    """

    v: Literal[1]
    robot: _WireName
    component: _WireName
    seq: _WireSeq
    t: _WireFinite
    interval: Annotated[float, msgspec.Meta(ge=0, le=MAX_INTERVAL)]
    alive: bool
    metrics: Annotated[
        dict[str, Annotated[float, msgspec.Meta(ge=0, le=MAX_METRIC)]], msgspec.Meta(max_length=MAX_METRICS)
    ]
    # UNSET tells an absent incarnation from a nil one, as model_fields_set does
    incarnation: _WireSeq | None | msgspec.UnsetType = msgspec.UNSET


_WIRE_OBSERVATION = msgspec.msgpack.Decoder(_WireObservation)
#: The ASCII bytes NAME_PATTERN allows: translate() deleting them leaves nothing of a valid name.
_NAME_BYTES = bytes(c for c in range(128) if re.fullmatch(NAME_PATTERN, chr(c)))
_DIRECTORY_NAMES = (".", "..")


def _names_valid(wire: _WireObservation) -> bool:
    """Whether robot, component and metric names are what Observation's validators accept.

    Robot and component names are validate_name's (their length is checked
    already), metric names only NAME_PATTERN's.
    """
    robot, component, metrics = wire.robot, wire.component, wire.metrics
    return (
        robot not in _DIRECTORY_NAMES
        and component not in _DIRECTORY_NAMES
        and "" not in metrics
        and not "".join((robot, component, *metrics)).encode().translate(None, _NAME_BYTES)
    )


_FIELDS_SET = frozenset(Observation.model_fields)
_FIELDS_SET_WITHOUT_INCARNATION = _FIELDS_SET - {"incarnation"}
_new = object.__new__
_set = object.__setattr__


def _observation_of(wire: _WireObservation) -> Observation:
    """The Observation of checked fields, built as ``model_construct`` does.

    model_construct resolves aliases and defaults field by field in Python,
    which costs more than msgspec's whole decode; here every field is there
    and checked, so the four slots of a pydantic model are set directly.
    """
    fields = msgspec.structs.asdict(wire)
    if fields["incarnation"] is msgspec.UNSET:
        fields["incarnation"] = None
        fields_set = set(_FIELDS_SET_WITHOUT_INCARNATION)
    else:
        fields_set = set(_FIELDS_SET)
    return _model_of(Observation, fields, fields_set)


def _model_of(cls: type[_M], fields: dict[str, Any], fields_set: set[str]) -> _M:
    """A ``cls`` holding ``fields`` (checked by the caller), its four pydantic slots set directly."""
    model = _new(cls)
    _set(model, "__dict__", fields)
    _set(model, "__pydantic_fields_set__", fields_set)
    _set(model, "__pydantic_extra__", None)
    _set(model, "__pydantic_private__", None)
    return model


_ESTIMATE_ORDER = tuple(Estimate.model_fields)  # the wire's order of keys: the model's
_ESTIMATE_FIELDS = frozenset(_ESTIMATE_ORDER) - {"v"}


def estimate_of(**fields: Any) -> Estimate:
    """An :class:`Estimate` of fields its builder checked, not validated again: the diagnoser's own.

    The engine builds every estimate from names validated when their
    component was created, its own clock and levels, and a plug-in's result
    it has checked itself (``check_plugin_estimate``). Validation cost 11
    to 17 µs an estimate here and ``model_construct`` more (defaults
    resolved field by field in Python); this sets the model's slots as
    :func:`_observation_of` does. Every field but ``v`` must be given: a
    missing or unknown one is a TypeError, never a message without it.
    """
    if fields.keys() != _ESTIMATE_FIELDS:
        missing, unknown = _ESTIMATE_FIELDS - fields.keys(), fields.keys() - _ESTIMATE_FIELDS
        raise TypeError(f"estimate_of: missing {sorted(missing)}, unknown {sorted(unknown)}")
    fields["v"] = SCHEMA_VERSION
    # keys in the model's order (the wire's); fields set as if validated, v not given
    return _model_of(Estimate, {name: fields[name] for name in _ESTIMATE_ORDER}, set(_ESTIMATE_FIELDS))


def decode_observation_fast(data: bytes) -> Observation:
    """:func:`decode_observation` for the diagnoser's hot loop: the same result, for 40 % of its CPU.

    Returns an equal :class:`Observation` for every payload decode_observation
    accepts, and raises the same DecodeError (reason and message) for every
    payload it refuses; a refusal costs a failed msgspec pass (about 1 µs)
    more than decode_observation alone.
    """
    try:
        size = len(data) if type(data) is bytes else memoryview(data).nbytes
        wire = _WIRE_OBSERVATION.decode(data) if size <= MAX_MESSAGE_BYTES else None
    except Exception:  # whatever msgspec refuses, and however, decode_observation decides and words it
        wire = None
    if wire is not None and _names_valid(wire):
        return _observation_of(wire)
    return decode_observation(data)


def decode_estimate(data: bytes) -> Estimate:
    """Decode an :class:`Estimate` from untrusted bytes (DecodeError if invalid)."""
    return _decode(data, Estimate)


def decode_robot_state(data: bytes) -> RobotState:
    """Decode a :class:`RobotState` from untrusted bytes (DecodeError if invalid)."""
    return _decode(data, RobotState)


def decode_fleet_state(data: bytes) -> FleetState:
    """Decode a :class:`FleetState` from untrusted bytes (DecodeError if invalid)."""
    return _decode(data, FleetState)


def decode_hint(data: bytes) -> Hint:
    """Decode a :class:`Hint` from untrusted bytes (DecodeError if invalid)."""
    return _decode(data, Hint)


def decode(data: bytes, kind: Kind) -> Message:
    """Decode the message of ``kind`` (the kind of the key it arrived on).

    An unknown ``kind`` is a programming error and raises ValueError.
    """
    try:
        model = _MODELS[kind]
    except KeyError:
        raise ValueError(
            f"unknown message kind {kind!r}; expected one of {sorted(_MODELS)}"
        ) from None
    return _decode(data, model)
