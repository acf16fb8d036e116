"""Tests of common.schema: the wire models and their untrusted-input codec."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from qbfd.common.errors import DecodeError
from qbfd.common.schema import (
    MAX_INTERVAL,
    MAX_MESSAGE_BYTES,
    MAX_METRIC,
    MAX_METRICS,
    Estimate,
    FleetState,
    Observation,
    RobotState,
    decode,
    decode_estimate,
    decode_fleet_state,
    decode_observation,
    decode_observation_fast,
    decode_robot_state,
    encode,
    estimate_of,
)

MODELS = {"obs": Observation, "estimate": Estimate, "state": RobotState, "fleet": FleetState}

# Deterministic, no example database (the tree is shared), no flaky deadlines.
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=300)
ROUND_TRIP = settings(derandomize=True, database=None, deadline=None, max_examples=150)


def observation_dict(**changes):
    """A valid observation as a plain dict, with ``changes`` applied."""
    base = {
        "v": 1,
        "robot": "r1",
        "component": "nav",
        "seq": 7,
        "t": 1_700_000_000.25,
        "interval": 0.1,
        "alive": True,
        "metrics": {"cpu": 12.5, "rss": 1_000_000},
    }
    return {**base, **changes}


def estimate_dict(**changes):
    """A valid estimate as a plain dict, with ``changes`` applied."""
    base = {
        "v": 1,
        "robot": "r1",
        "component": "nav",
        "t": 10.0,
        "plugin": "qbd",
        "posterior": {"ok": 0.75, "crashed": 0.25},
        "p_failure": 0.25,
        "detection": "ok",
        "diagnosis": "ok",
        "level": "WARN",
        "stale": False,
        "obs_seq": 7,
        "message": "",
    }
    return {**base, **changes}


def robot_state_dict(**changes):
    """A valid robot state as a plain dict, with ``changes`` applied."""
    base = {
        "v": 1,
        "robot": "r1",
        "t": 10.0,
        "p_failure": 0.5,
        "level": "ERROR",
        "detection": "failure",
        "components": {"nav": "ERROR", "cam": "STALE", "arm": "OK"},
        "failed": ["nav"],
        "stale": ["cam"],
    }
    return {**base, **changes}


def fleet_state_dict(**changes):
    """A valid fleet state as a plain dict, with ``changes`` applied."""
    base = {
        "v": 1,
        "t": 10.0,
        "p_failure": 0.5,
        "expected_failed": 0.7,
        "level": "ERROR",
        "robots": {"r1": "ERROR", "r2": "OK"},
    }
    return {**base, **changes}


def refusal(data, kind="obs"):
    """The DecodeError message for ``data`` (a dict is msgpack-encoded first)."""
    if not isinstance(data, (bytes, bytearray)):
        data = msgpack.packb(data)
    with pytest.raises(DecodeError) as info:
        decode(data, kind)
    return str(info.value)


def check_decodes_or_refuses(data, kind):
    """Decoding ``data`` gives a valid model of ``kind`` or a DecodeError, nothing else."""
    try:
        message = decode(data, kind)
    except DecodeError as exc:
        assert str(exc)
        return
    model = MODELS[kind]
    assert type(message) is model
    assert model.model_validate(message.model_dump()) == message
    if isinstance(message, Observation):
        for value in message.metrics.values():
            assert type(value) is float and math.isfinite(value) and value >= 0


# --- hypothesis strategies ---------------------------------------------------

names = st.from_regex(r"[A-Za-z0-9_.-]{1,16}", fullmatch=True).filter(lambda n: n not in (".", ".."))
seqs = st.integers(0, 2**64 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(2**63), 2**63)
non_negative = st.floats(min_value=0, allow_nan=False, allow_infinity=False) | st.integers(
    0, 2**64 - 1
)
probabilities = st.floats(0, 1)
levels = st.sampled_from(["OK", "WARN", "ERROR", "STALE"])
detections = st.sampled_from(["ok", "failure"])
texts = st.text(max_size=20)
labels = st.text(min_size=1, max_size=16)

observations = st.builds(
    Observation,
    robot=names,
    component=names,
    seq=seqs,
    t=finite,
    interval=st.floats(0, MAX_INTERVAL) | st.integers(0, int(MAX_INTERVAL)),
    alive=st.booleans(),
    metrics=st.dictionaries(names, st.floats(0, MAX_METRIC) | st.integers(0, 2**64 - 1), max_size=MAX_METRICS),
)


def _normalised(weights):
    total = math.fsum(weights.values())
    return {state: w / total for state, w in weights.items()}


posteriors = st.dictionaries(labels, st.floats(0.001, 1), max_size=8).map(
    lambda weights: _normalised(weights) if weights else {}
)

estimates = st.builds(
    Estimate,
    robot=names,
    component=names,
    t=finite,
    plugin=labels,
    posterior=posteriors,
    p_failure=probabilities,
    detection=detections,
    diagnosis=labels,
    level=levels,
    stale=st.booleans(),
    obs_seq=st.none() | seqs,
    message=texts,
)


@st.composite
def robot_states(draw):
    """A valid RobotState whose failed and stale lists are among its components."""
    components = draw(st.dictionaries(names, levels, max_size=10))
    listed = sorted(components)
    return RobotState(
        robot=draw(names),
        t=draw(finite),
        p_failure=draw(probabilities),
        level=draw(levels),
        detection=draw(detections),
        components=components,
        failed=draw(st.lists(st.sampled_from(listed), max_size=5)) if listed else [],
        stale=draw(st.lists(st.sampled_from(listed), max_size=5)) if listed else [],
        message=draw(texts),
    )


fleet_states = st.builds(
    FleetState,
    t=finite,
    p_failure=probabilities,
    expected_failed=non_negative,
    level=levels,
    robots=st.dictionaries(names, levels, max_size=10),
    message=texts,
)

# Anything msgpack can carry: every scalar type, extension types, and nested
# containers whose map keys are of any packable type (not only str).
scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.sampled_from([math.nan, math.inf, -math.inf, -0.0])
    | st.text(max_size=10)
    | st.binary(max_size=10)
    | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8))
    | st.builds(msgpack.Timestamp, st.integers(0, 2**32 - 1), st.integers(0, 999_999_999))
)
map_keys = (
    st.text(max_size=8) | st.binary(max_size=8) | st.integers(-(2**63), 2**64 - 1) | st.none()
)
objects = st.recursive(
    scalars,
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(map_keys, children, max_size=4),
    max_leaves=20,
)
# Replacement values for mutations: plain numbers (often negative or
# non-finite) are the likeliest to slip through a lax decoder.
replacements = (
    st.sampled_from([math.nan, math.inf, -math.inf, -1, -0.0, 1.0, True, "1", b"1"])
    | st.floats()
    | st.integers(-(2**63), 2**64 - 1)
    | objects
)
FIELDS = sorted(
    set().union(*(model.model_fields for model in MODELS.values())) | {"unknown"}
)
# Maps using the real field names, so that fuzzing gets past the first checks.
message_like = st.dictionaries(st.sampled_from(FIELDS), objects, max_size=12).map(
    lambda fields: {**fields, "v": 1}
)


# --- round trips -------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "valid", "decoder"),
    [
        ("obs", observation_dict(), decode_observation),
        ("estimate", estimate_dict(), decode_estimate),
        ("state", robot_state_dict(), decode_robot_state),
        ("fleet", fleet_state_dict(), decode_fleet_state),
    ],
)
def test_each_model_round_trips(kind, valid, decoder):
    """Encoding then decoding a message gives an equal message of the same type."""
    message = MODELS[kind].model_validate(valid)
    data = encode(message)
    assert decoder(data) == message
    assert decode(data, kind) == message
    assert type(decode(data, kind)) is MODELS[kind]


def test_encoding_is_plain_msgpack_of_the_dump():
    """The wire form is the msgpack of the model's dump, including the version, without later fields at their default."""
    message = Observation.model_validate(observation_dict())
    assert msgpack.unpackb(encode(message)) == {k: v for k, v in message.model_dump().items() if k != "incarnation"}
    assert message.model_dump()["v"] == 1


def test_fields_added_later_are_sent_only_when_used_and_read_either_way():
    """incarnation and omitted are left off at their default (what a version-1 reader knows), kept otherwise."""
    plain = Observation.model_validate(observation_dict())
    assert set(msgpack.unpackb(encode(plain))) == set(observation_dict())
    assert decode_observation(msgpack.packb(observation_dict())).incarnation is None
    tagged = Observation.model_validate(observation_dict(incarnation=2**63 + 5))
    assert msgpack.unpackb(encode(tagged))["incarnation"] == 2**63 + 5
    assert decode_observation(encode(tagged)) == tagged
    state = RobotState(robot="r1", t=1.0, p_failure=0.0, level="OK", detection="ok", components={"a": "OK"},
                       failed=[], stale=[])
    assert "omitted" not in msgpack.unpackb(encode(state))
    more = state.model_copy(update={"omitted": 7})
    assert decode_robot_state(encode(more)).omitted == 7


def test_fast_observation_decoder_agrees():
    """The hot-loop decoder accepts and refuses exactly like the generic one."""
    message = Observation.model_validate(observation_dict())
    assert decode_observation_fast(encode(message)) == message
    with pytest.raises(DecodeError, match="value is NaN"):
        decode_observation_fast(msgpack.packb(observation_dict(t=math.nan)))


@pytest.mark.parametrize("wrap", [bytes, bytearray, memoryview])
def test_any_bytes_like_payload_is_accepted(wrap):
    """Payloads may arrive as bytes, bytearray or memoryview."""
    message = Observation.model_validate(observation_dict())
    assert decode_observation(wrap(encode(message))) == message


def test_ints_are_accepted_for_floats():
    """An int where a float is expected is accepted as that float."""
    message = decode_observation(msgpack.packb(observation_dict(t=5, metrics={"n": 3})))
    assert message.t == 5.0 and type(message.t) is float
    assert message.metrics == {"n": 3.0}


def test_absent_metric_stays_absent():
    """A metric the agent did not send is absent, not zero."""
    message = decode_observation(msgpack.packb(observation_dict(metrics={"cpu": 1})))
    assert "rss" not in message.metrics


def test_empty_posterior_is_allowed():
    """An estimate without belief (e.g. warming up) has an empty posterior."""
    raw = estimate_dict(posterior={}, message="warming up", obs_seq=None)
    assert decode_estimate(msgpack.packb(raw)).posterior == {}


@ROUND_TRIP
@given(message=observations)
def test_any_valid_observation_round_trips(message):
    """Every observation hypothesis can build decodes back to an equal one."""
    assert decode_observation(encode(message)) == message


@ROUND_TRIP
@given(message=estimates)
def test_any_valid_estimate_round_trips(message):
    """Every estimate hypothesis can build decodes back to an equal one."""
    assert decode_estimate(encode(message)) == message


@ROUND_TRIP
@given(message=estimates)
def test_an_estimate_built_without_validation_is_the_validated_one_byte_for_byte(message):
    """estimate_of (the engine's estimates) of any valid estimate's fields, given in any order: equal to the
    validated model, the same fields set, the same bytes on the wire."""
    fields = {k: v for k, v in message.model_dump().items() if k != "v"}
    built = estimate_of(**dict(reversed(list(fields.items()))))
    validated = Estimate(**fields)
    assert built == validated and built.model_fields_set == validated.model_fields_set
    assert encode(built) == encode(validated)
    assert decode_estimate(encode(built)) == validated


def test_an_estimate_built_without_a_field_or_with_an_unknown_one_is_refused_by_name():
    """Not a message with a default filled in quietly: every field is the builder's to give."""
    fields = {k: v for k, v in estimate_dict().items() if k != "v"}  # evidence_t left to its default
    with pytest.raises(TypeError, match=r"missing \['evidence_t'\], unknown \['colour'\]"):
        estimate_of(**fields, colour="red")


@ROUND_TRIP
@given(message=robot_states())
def test_any_valid_robot_state_round_trips(message):
    """Every robot state hypothesis can build decodes back to an equal one."""
    assert decode_robot_state(encode(message)) == message


@ROUND_TRIP
@given(message=fleet_states)
def test_any_valid_fleet_state_round_trips(message):
    """Every fleet state hypothesis can build decodes back to an equal one."""
    assert decode_fleet_state(encode(message)) == message


# --- specific refusals -------------------------------------------------------


def test_nan_metric_is_refused_saying_nan():
    """A NaN metric is refused with the metric named and NaN said explicitly."""
    assert "metrics.cpu: value is NaN" in refusal(observation_dict(metrics={"cpu": math.nan}))


@pytest.mark.parametrize(("value", "shown"), [(math.inf, "inf"), (-math.inf, "-inf")])
def test_infinite_values_are_refused_saying_inf(value, shown):
    """Infinite times and metrics are refused with inf said explicitly."""
    assert f"t: value is {shown}" in refusal(observation_dict(t=value))
    assert f"metrics.cpu: value is {shown}" in refusal(
        observation_dict(metrics={"cpu": value})
    )
    assert f"p_failure: value is {shown}" in refusal(
        estimate_dict(p_failure=value), "estimate"
    )


def test_nan_is_refused_in_every_float_field():
    """No float field of any model accepts NaN."""
    cases = [
        ("obs", observation_dict, ["t", "interval"]),
        ("estimate", estimate_dict, ["t", "p_failure"]),
        ("state", robot_state_dict, ["t", "p_failure"]),
        ("fleet", fleet_state_dict, ["t", "p_failure", "expected_failed"]),
    ]
    for kind, build, fields in cases:
        for field in fields:
            assert f"{field}: value is NaN" in refusal(build(**{field: math.nan}), kind)


def test_negative_metric_is_refused_as_negative():
    """A negative rate is refused: every metric is a rate, count, percentage or bytes."""
    message = refusal(observation_dict(metrics={"cpu": -1.5}))
    assert "metrics.cpu: value -1.5 is negative" in message


def test_negative_interval_is_refused():
    """A negative sampling interval is refused."""
    assert "interval: input should be greater than or equal to 0, got float -0.1" in (
        refusal(observation_dict(interval=-0.1))
    )


def test_metric_beyond_two_to_the_64_is_refused():
    """No count, rate or byte amount comes near 2^64: 1e300 is a forgery, not evidence."""
    assert "metrics.cpu: input should be less than or equal to" in refusal(observation_dict(metrics={"cpu": 1e300}))
    decode_observation(msgpack.packb(observation_dict(metrics={"memory": 2**64 - 1})))


def test_interval_beyond_an_hour_is_refused():
    """An interval of more than an hour would put off staleness for ever."""
    assert "interval: input should be less than or equal to 3600" in refusal(observation_dict(interval=1e300))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1", "not_msgpack"),
        (b"\x81\xa1v", "not_msgpack"),  # truncated
        (b"\x01\x02", "not_msgpack"),  # trailing data
        (b"\xc4" + b"\x00" * (64 * 1024 + 10), "too_large"),
        ("obs-v2", "bad_version"),
        ("obs-no-v", "bad_version"),
        ("obs-nan", "bad_field"),
        ("obs-list", "bad_field"),
        (b"\x05", "bad_field"),  # an int, not a map
    ],
)
def test_each_refusal_says_its_reason(payload, reason):
    """DecodeError.reason is what the diagnoser counts refusals by: one word per kind of bad input."""
    if isinstance(payload, str):
        payload = msgpack.packb({
            "obs-v2": observation_dict(v=2),
            "obs-no-v": {k: v for k, v in observation_dict().items() if k != "v"},
            "obs-nan": observation_dict(metrics={"cpu": float("nan")}),
            "obs-list": observation_dict(metrics=[1, 2]),
        }[payload])
    with pytest.raises(DecodeError) as caught:
        decode_observation(payload)
    assert caught.value.reason == reason


def test_bool_metric_is_refused():
    """True is not a metric value: booleans are refused where numbers are expected."""
    message = refusal(observation_dict(metrics={"up": True}))
    assert "metrics.up: input should be a valid number, got bool True" in message
    assert "got bool False" in refusal(observation_dict(t=False))


@pytest.mark.parametrize(
    ("value", "shown"),
    [(1.0, "float 1.0"), ("7", "str '7'"), (True, "bool True"), (None, "NoneType None")],
)
def test_seq_must_be_an_int(value, shown):
    """seq is strictly an int: floats, strings, bools and None are refused."""
    assert f"seq: input should be a valid integer, got {shown}" in refusal(
        observation_dict(seq=value)
    )


def test_negative_seq_is_refused():
    """A negative seq is refused."""
    message = refusal(observation_dict(seq=-1))
    assert "seq: input should be greater than or equal to 0" in message


def test_alive_must_be_a_bool():
    """alive is strictly a bool: 1 is refused."""
    assert "alive: input should be a valid boolean, got int 1" in refusal(
        observation_dict(alive=1)
    )


def test_bytes_are_refused_where_str_is_expected():
    """A msgpack bin where a str is expected is refused, as value or as map key."""
    assert "robot: input should be a valid string, got bytes b'r1'" in refusal(
        observation_dict(robot=b"r1")
    )
    assert "metrics: key b'cpu'" in refusal(observation_dict(metrics={b"cpu": 1.0}))


def test_invalid_names_are_refused():
    """Robot, component and metric names are checked against the name pattern."""
    assert "robot: robot name 'r*'" in refusal(observation_dict(robot="r*"))
    assert "component: component name '@nav'" in refusal(observation_dict(component="@nav"))
    assert "metrics: key 'c p u'" in refusal(observation_dict(metrics={"c p u": 1}))
    assert "components: key 'a/b': component name 'a/b'" in refusal(
        robot_state_dict(components={"a/b": "OK"}, failed=[], stale=[]), "state"
    )
    assert "robots: key 'r 2': robot name 'r 2'" in refusal(
        fleet_state_dict(robots={"r 2": "OK"}), "fleet"
    )


def test_too_many_metrics_are_refused():
    """More than MAX_METRICS metrics are refused."""
    metrics = {f"m{i}": 1.0 for i in range(MAX_METRICS + 1)}
    assert f"metrics: too many entries, at most {MAX_METRICS}" in refusal(
        observation_dict(metrics=metrics)
    )


@pytest.mark.parametrize(
    ("version", "shown"),
    [(7, "7"), (0, "0"), (True, "True"), ("1", "'1'"), (1.0, "1.0")],
)
def test_unknown_schema_version_is_refused(version, shown):
    """Only schema version 1, as an int, is understood."""
    assert f"v: unknown schema version {shown}" in refusal(observation_dict(v=version))


def test_missing_schema_version_is_refused():
    """A message without a schema version is refused rather than guessed."""
    raw = observation_dict()
    del raw["v"]
    assert "v: missing schema version" in refusal(raw)


def test_oversize_message_is_refused():
    """A payload larger than MAX_MESSAGE_BYTES is refused before it is parsed."""
    assert f"message of 70000 bytes exceeds {MAX_MESSAGE_BYTES}" in refusal(b"\x00" * 70000)


def test_oversize_message_is_not_encoded():
    """encode refuses a message that every receiver would refuse."""
    # built without validation: a valid name can no longer be that long
    message = Observation.model_construct(**observation_dict(robot="r" * MAX_MESSAGE_BYTES))
    with pytest.raises(ValueError, match="more than MAX_MESSAGE_BYTES"):
        encode(message)


def test_extra_field_is_refused():
    """An unknown field is refused, naming it."""
    assert "colour: unknown field (value 'red')" in refusal(observation_dict(colour="red"))


@pytest.mark.parametrize(
    "field", ["robot", "component", "seq", "t", "interval", "alive", "metrics"]
)
def test_missing_field_is_refused(field):
    """Every observation field but the version default is required on the wire."""
    raw = observation_dict()
    del raw[field]
    assert f"{field}: missing field" in refusal(raw)


def test_estimate_consistency_is_checked():
    """Posterior values lie in [0, 1] and sum to 1; enums are exact."""
    assert "posterior: probabilities sum to 0.9" in refusal(
        estimate_dict(posterior={"ok": 0.5, "crashed": 0.4}), "estimate"
    )
    assert "posterior.ok: input should be less than or equal to 1" in refusal(
        estimate_dict(posterior={"ok": 1.5, "crashed": -0.5}), "estimate"
    )
    assert "p_failure: input should be less than or equal to 1" in refusal(
        estimate_dict(p_failure=1.01), "estimate"
    )
    assert "detection: input should be 'ok' or 'failure', got str 'FAILURE'" in refusal(
        estimate_dict(detection="FAILURE"), "estimate"
    )
    assert "level: input should be 'OK', 'WARN', 'ERROR' or 'STALE'" in refusal(
        estimate_dict(level="ok"), "estimate"
    )
    assert "obs_seq: input should be a valid integer" in refusal(
        estimate_dict(obs_seq=1.0), "estimate"
    )


def test_posterior_within_tolerance_is_accepted():
    """A posterior summing to 1 within 1e-6 is accepted."""
    raw = estimate_dict(posterior={"ok": 0.5, "crashed": 0.5 + 5e-7})
    assert decode_estimate(msgpack.packb(raw)).posterior["crashed"] == 0.5 + 5e-7


def test_robot_state_lists_only_known_components():
    """failed and stale name only components the robot state lists."""
    assert "failed: 'ghost' not in components" in refusal(
        robot_state_dict(failed=["ghost"]), "state"
    )
    assert "stale: 'ghost' not in components" in refusal(
        robot_state_dict(stale=["ghost"]), "state"
    )


def test_negative_expected_failed_is_refused():
    """The expected number of failed robots cannot be negative."""
    assert "expected_failed: input should be greater than or equal to 0" in refusal(
        fleet_state_dict(expected_failed=-1), "fleet"
    )


def test_wrong_kind_of_message_is_refused():
    """An estimate decoded as an observation is refused, naming the strange fields."""
    message = refusal(estimate_dict(), "obs")
    assert message.startswith("Observation: ")
    assert "unknown field" in message


def test_many_problems_give_a_bounded_message():
    """A message with many problems lists the first few and counts the rest."""
    metrics = {f"m{i}": math.nan for i in range(MAX_METRICS)}
    message = refusal(observation_dict(metrics=metrics))
    assert "metrics.m0: value is NaN" in message
    assert "and 59 more" in message
    assert len(message) < 400


def test_long_bad_value_is_abridged():
    """A long bad value is shown abridged in the message."""
    message = refusal(observation_dict(seq="x" * 10_000))
    assert "seq: input should be a valid integer, got str 'xxx" in message
    assert len(message) < 200


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"", "incomplete input"),
        (msgpack.packb(observation_dict())[:-3], "incomplete input"),
        (msgpack.packb(observation_dict()) + b"\x00\x01", "2 bytes of trailing data"),
        (b"\xc1", "reserved format byte"),
        (b"\x91" * 60_000 + b"\xc0", "nested too deeply"),
        (b"\xa2\xff\xfe", "not valid UTF-8"),
        (b"\xdd\xff\xff\xff\xff", "exceeds max_array_len"),
        (msgpack.packb({1: 2}), "int is not allowed for map key"),
        (msgpack.packb(msgpack.ExtType(5, b"abc")), "extension type 5"),
        (msgpack.packb([1, 2]), "expected a map, got list"),
        (msgpack.packb(None), "expected a map, got NoneType"),
    ],
)
def test_malformed_bytes_are_refused(data, expected):
    """Malformed msgpack is refused with a DecodeError saying what is wrong."""
    assert expected in refusal(data)


def test_deep_nesting_inside_a_field_is_refused():
    """Deeply nested containers inside a field give a DecodeError, not a RecursionError."""
    nested = None
    for _ in range(1000):
        nested = [nested]
    assert "metrics.cpu: input should be a valid number, got list" in refusal(
        observation_dict(metrics={"cpu": nested})
    )


def test_timestamp_extension_is_refused_as_a_time():
    """A msgpack Timestamp is not a time in the qbfd schema: t is unix seconds."""
    raw = msgpack.packb(observation_dict(t=msgpack.Timestamp(1, 0)))
    assert "t: input should be a valid number, got Timestamp" in refusal(raw)


@pytest.mark.parametrize("data", ["text", None, 42, [1, 2]])
def test_non_bytes_payload_is_refused(data):
    """A payload that is not bytes-like is refused with a DecodeError."""
    with pytest.raises(DecodeError, match="expected bytes"):
        decode_observation(data)


def test_unknown_kind_is_a_programming_error():
    """Asking for a kind without a schema raises ValueError, not DecodeError."""
    with pytest.raises(ValueError, match="unknown message kind 'agent'") as info:
        decode(b"\x80", "agent")
    assert not isinstance(info.value, DecodeError)


def test_hint_round_trips_and_refuses_a_zero_interval():
    """A hint survives encode/decode; an interval or ttl of zero is refused with the field named."""
    from qbfd.common.schema import Hint, decode_hint

    hint = Hint(robot="r1", component="planner", t=10.0, interval=0.5, ttl=6.0, reason="uncertain")
    assert decode_hint(encode(hint)) == hint
    bad = hint.model_dump()
    bad["interval"] = 0.0
    with pytest.raises(DecodeError, match="interval"):
        decode_hint(msgpack.packb(bad))


def test_models_are_frozen_and_strict_in_python_too():
    """Models refuse mutation, extra fields and out-of-range ints when built in Python."""
    message = Observation.model_validate(observation_dict())
    with pytest.raises(ValidationError):
        message.seq = 8
    with pytest.raises(ValidationError):
        Observation.model_validate(observation_dict(extra=1))
    with pytest.raises(ValidationError):
        Observation.model_validate(observation_dict(t=10**400))
    with pytest.raises(ValidationError):
        Observation.model_validate(observation_dict(seq=2**64))


# --- fuzzing: decode either returns a valid model or raises DecodeError ------


@FUZZ
@given(data=st.binary(max_size=256), kind=st.sampled_from(sorted(MODELS)))
def test_random_bytes_decode_or_raise_decode_error(data, kind):
    """Arbitrary bytes never make a decoder raise anything but DecodeError."""
    check_decodes_or_refuses(data, kind)


@FUZZ
@given(obj=objects | message_like, kind=st.sampled_from(sorted(MODELS)))
def test_random_msgpack_objects_decode_or_raise_decode_error(obj, kind):
    """Arbitrary msgpack objects, nested or message-shaped, never escape as other errors."""
    check_decodes_or_refuses(msgpack.packb(obj), kind)


@FUZZ
@given(message=observations, data=st.data())
def test_mutated_observations_decode_or_raise_decode_error(message, data):
    """Deleting, retyping or corrupting parts of a valid observation never escapes."""
    raw = message.model_dump()
    mutation = data.draw(
        st.sampled_from(["delete", "replace", "metric", "flip", "truncate"])
    )
    if mutation == "delete":
        del raw[data.draw(st.sampled_from(sorted(raw)))]
    elif mutation == "replace":
        raw[data.draw(st.sampled_from(sorted(raw)))] = data.draw(replacements)
    elif mutation == "metric":
        raw["metrics"][data.draw(names | st.text(max_size=4))] = data.draw(replacements)
    payload = bytearray(msgpack.packb(raw))
    if mutation == "flip":
        for index in data.draw(st.lists(st.integers(0, len(payload) - 1), min_size=1)):
            payload[index] ^= data.draw(st.integers(1, 255))
    elif mutation == "truncate":
        payload = payload[: data.draw(st.integers(0, len(payload) - 1))]
    check_decodes_or_refuses(bytes(payload), "obs")
