"""The diagnoser's one-pass observation decoder against the schema of record: same decisions, reasons and messages.

decode_observation (msgpack, then the pydantic Observation) is the oracle;
decode_observation_fast (msgspec) must give an equal Observation for every
payload it accepts and the same DecodeError, reason and message, for every
payload it refuses, over valid payloads and their mutations.
"""

from __future__ import annotations

import math
import struct

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from qbfd.common.errors import DecodeError
from qbfd.common.keys import MAX_NAME_LENGTH
from qbfd.common.schema import (
    MAX_INTERVAL,
    MAX_MESSAGE_BYTES,
    MAX_METRIC,
    MAX_METRICS,
    Observation,
    _names_valid,
    _WIRE_OBSERVATION,
    _WireObservation,
    decode_observation,
    decode_observation_fast,
    encode,
)

# Deterministic, no example database (the tree is shared), no flaky deadlines.
DIFFERENTIAL = settings(derandomize=True, database=None, deadline=None, max_examples=600)
VALID = settings(derandomize=True, database=None, deadline=None, max_examples=300)

FIELDS = ("v", "robot", "component", "seq", "t", "interval", "alive", "metrics", "incarnation")


def outcome(decode, data):
    """What ``decode`` makes of ``data``: the Observation, or ("refused", reason, message)."""
    try:
        return decode(data)
    except DecodeError as exc:
        return ("refused", exc.reason, str(exc))


def assert_same(data):
    """The fast decoder gives what decode_observation gives: an identical Observation or the same refusal."""
    theirs = outcome(decode_observation, data)
    ours = outcome(decode_observation_fast, data)
    if isinstance(theirs, Observation):
        assert type(ours) is Observation, ours
        assert ours == theirs
        assert ours.model_fields_set == theirs.model_fields_set
        assert ours.model_dump() == theirs.model_dump()
        assert [type(v) for v in ours.metrics.values()] == [type(v) for v in theirs.metrics.values()]
        assert (type(ours.t), type(ours.interval)) == (type(theirs.t), type(theirs.interval))
    else:
        assert ours == theirs
    return theirs


def packed_map(items):
    """A msgpack map of ``items`` (key, value) as given, duplicate keys included."""
    n = len(items)
    header = bytes([0x80 | n]) if n < 16 else b"\xde" + struct.pack(">H", n)
    return header + b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in items)


# --- strategies -----------------------------------------------------------------

names = st.from_regex(rf"[A-Za-z0-9_.-]{{1,{MAX_NAME_LENGTH}}}", fullmatch=True).filter(
    lambda n: n not in (".", "..")
)
metric_names = st.from_regex(r"[A-Za-z0-9_.-]{1,24}", fullmatch=True)  # "." and ".." are valid metric names
seqs = st.integers(0, 2**64 - 1)
times = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(2**63), 2**64 - 1)
metric_values = st.floats(0, MAX_METRIC) | st.integers(0, 2**64 - 1) | st.just(-0.0)
intervals = st.floats(0, MAX_INTERVAL) | st.integers(0, int(MAX_INTERVAL))


@st.composite
def valid_fields(draw):
    """The fields of a valid observation as they may come off the wire (ints for floats, incarnation optional)."""
    fields = {
        "v": 1,
        "robot": draw(names),
        "component": draw(names),
        "seq": draw(seqs),
        "t": draw(times),
        "interval": draw(intervals),
        "alive": draw(st.booleans()),
        "metrics": draw(st.dictionaries(metric_names, metric_values, max_size=MAX_METRICS)),
    }
    incarnation = draw(st.sampled_from(["absent", "nil", "int"]))
    if incarnation != "absent":
        fields["incarnation"] = None if incarnation == "nil" else draw(seqs)
    order = draw(st.permutations(sorted(fields)))
    return {k: fields[k] for k in order}


# What a wrong value looks like: the wrong type, bools for numbers, NaN and inf,
# huge and negative numbers, ext types, containers.
wrong_values = (
    st.sampled_from([
        math.nan, math.inf, -math.inf, -1, -1.5, -(2**63), 2**64 - 1, 1e300, -1e300, 3600.0000001,
        float(2**64) * (1 + 2**-52), True, False, None, "1", "", b"1", 1.0, 0, [], {}, [1.0, 2.0],
        {"cpu": 1.0}, msgpack.ExtType(5, b"x"), msgpack.Timestamp(1, 0),
    ])
    | st.floats()
    | st.integers(-(2**63), 2**64 - 1)
    | st.text(max_size=8)
    | st.binary(max_size=8)
)
bad_names = st.sampled_from([
    "", ".", "..", "...", "@nav", "a b", "a/b", "a*", "$*", "cpu\n", "\ncpu", "é", "a\x00", "x" * MAX_NAME_LENGTH,
    "x" * (MAX_NAME_LENGTH + 1), "x" * 1000, b"nav",
]) | st.text(max_size=MAX_NAME_LENGTH + 2)
versions = st.sampled_from([0, 2, -1, True, False, 1.0, "1", None, b"\x01", [1], 2**64 - 1])


def retyped(value):
    """What a lax decoder would convert back to ``value``: a bool, float, int, string or bytes of it."""
    out = [str(value), str(value).encode(), [value]]
    if isinstance(value, bool):
        out += [int(value), float(value), str(value).lower()]
    elif isinstance(value, (int, float)):
        out += [bool(value), float(value)]
        if isinstance(value, float) and value.is_integer():
            out.append(int(value))
    return out


MUTATIONS = ["replace", "retype", "delete", "extra", "metric value", "metric name", "name", "version", "too many metrics",
             "oversize", "flip", "truncate", "trailing", "duplicate"]


@st.composite
def mutated_payloads(draw):
    """A valid observation with one thing wrong, or one thing odd but still valid, as bytes."""
    fields = draw(valid_fields())
    mutation = draw(st.sampled_from(MUTATIONS))
    if mutation == "replace":
        fields[draw(st.sampled_from(FIELDS))] = draw(wrong_values)
    elif mutation == "retype":
        name = draw(st.sampled_from(["seq", "t", "interval", "alive", "incarnation", "metrics"]))
        if name == "metrics":
            if fields["metrics"]:
                metric = draw(st.sampled_from(sorted(fields["metrics"])))
                fields["metrics"] = {**fields["metrics"], metric: draw(st.sampled_from(retyped(fields["metrics"][metric])))}
        elif fields.get(name) is not None:
            fields[name] = draw(st.sampled_from(retyped(fields[name])))
    elif mutation == "delete":
        fields.pop(draw(st.sampled_from(FIELDS)), None)
    elif mutation == "extra":
        fields[draw(st.sampled_from(["colour", "message", "V", "incarnation_", ""]))] = draw(wrong_values)
    elif mutation == "metric value":
        fields["metrics"] = {**fields["metrics"], draw(metric_names): draw(wrong_values)}
    elif mutation == "metric name":
        fields["metrics"] = {**fields["metrics"], draw(bad_names): draw(metric_values)}
    elif mutation == "name":
        fields[draw(st.sampled_from(["robot", "component"]))] = draw(bad_names)
    elif mutation == "version":
        if draw(st.booleans()):
            fields["v"] = draw(versions)
        else:
            del fields["v"]
    elif mutation == "too many metrics":
        n = draw(st.integers(MAX_METRICS - 1, MAX_METRICS + 2))
        fields["metrics"] = {f"m{i}": 1.0 for i in range(n)}
    elif mutation == "oversize":
        # valid but for its size: metric names have no length limit of their own
        size = draw(st.integers(MAX_MESSAGE_BYTES - 40, MAX_MESSAGE_BYTES + 40))
        fields["metrics"] = {"x" * max(1, size - len(msgpack.packb(fields))): 1.0}
    if mutation == "duplicate":
        items = list(fields.items())
        key = draw(st.sampled_from(FIELDS))
        items.insert(draw(st.integers(0, len(items))), (key, draw(wrong_values | st.just(fields.get(key)))))
        return packed_map(items)
    payload = bytearray(msgpack.packb(fields))
    if mutation == "flip":
        for index in draw(st.lists(st.integers(0, len(payload) - 1), min_size=1, max_size=4)):
            payload[index] ^= draw(st.integers(1, 255))
    elif mutation == "truncate":
        payload = payload[: draw(st.integers(0, len(payload) - 1))]
    elif mutation == "trailing":
        payload += draw(st.binary(min_size=1, max_size=4))
    return bytes(payload)


# --- the differential tests -------------------------------------------------------


@VALID
@given(fields=valid_fields())
def test_every_valid_observation_decodes_to_the_same_observation_in_one_pass(fields):
    """A valid payload gives the Observation decode_observation gives, from msgspec alone (no second decode)."""
    data = msgpack.packb(fields)
    wire = _WIRE_OBSERVATION.decode(data)
    assert _names_valid(wire)
    assert isinstance(assert_same(data), Observation)


@VALID
@given(fields=valid_fields())
def test_the_fast_decoders_observation_encodes_to_the_same_bytes(fields):
    """Byte-compatible: what the fast decoder returns encodes exactly as decode_observation's result does."""
    data = msgpack.packb(fields)
    assert encode(decode_observation_fast(data)) == encode(decode_observation(data))


@DIFFERENTIAL
@given(data=mutated_payloads())
def test_fast_and_generic_decoders_agree_on_mutated_observations(data):
    """Wrong types, bools, NaN/inf, huge ints, missing and extra fields, bad names, versions, sizes, damage: the same outcome."""
    assert_same(data)


@DIFFERENTIAL
@given(data=st.binary(max_size=300))
def test_fast_and_generic_decoders_agree_on_random_bytes(data):
    """Arbitrary bytes: the same refusal (or, rarely, the same observation)."""
    assert_same(data)


# --- cases worth stating ------------------------------------------------------------


def base(**changes):
    fields = {"v": 1, "robot": "r1", "component": "nav", "seq": 7, "t": 1.7e9, "interval": 1.0, "alive": True,
              "metrics": {"cpu": 12.5, "memory": 3.0e7}}
    return {**fields, **changes}


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"metrics": {"up": True}}, "bad_field"),
        ({"t": False}, "bad_field"),
        ({"t": math.nan}, "bad_field"),
        ({"metrics": {"cpu": -math.inf}}, "bad_field"),
        ({"metrics": {"cpu": 1e300}}, "bad_field"),
        ({"interval": 3600.5}, "bad_field"),
        ({"seq": 1e30}, "bad_field"),
        ({"seq": 7.0}, "bad_field"),
        ({"seq": "7"}, "bad_field"),
        ({"seq": True}, "bad_field"),
        ({"alive": 1}, "bad_field"),
        ({"alive": "true"}, "bad_field"),
        ({"t": "1.5"}, "bad_field"),
        ({"metrics": {"cpu": "1"}}, "bad_field"),
        ({"incarnation": -1}, "bad_field"),
        ({"robot": ".."}, "bad_field"),
        ({"component": "."}, "bad_field"),
        ({"robot": "r" * (MAX_NAME_LENGTH + 1)}, "bad_field"),
        ({"metrics": {"cpu\n": 1.0}}, "bad_field"),  # a pattern's $ would match before a final newline
        ({"metrics": {"": 1.0}}, "bad_field"),
        ({"metrics": {f"m{i}": 1.0 for i in range(MAX_METRICS + 1)}}, "bad_field"),
        ({"colour": "red"}, "bad_field"),
        ({"v": True}, "bad_version"),
        ({"v": 1.0}, "bad_version"),
        ({"v": 2}, "bad_version"),
        ({"message": "x" * (65 * 1024)}, "too_large"),
    ],
)
def test_each_refusal_is_the_generic_decoders(changes, reason):
    """The poison of the flood test and its neighbours: the same reason and message from both decoders."""
    refused = assert_same(msgpack.packb(base(**changes)))
    assert refused[:2] == ("refused", reason)


@pytest.mark.parametrize("changes", [
    {"robot": "r" * MAX_NAME_LENGTH},
    {"robot": "..."},
    {"metrics": {".": 1.0, "..": 2.0}},
    {"metrics": {"memory": 2**64 - 1, "cpu": -0.0}},
    {"metrics": {f"m{i}": 1.0 for i in range(MAX_METRICS)}},
    {"interval": 3600, "t": -(2**63), "seq": 2**64 - 1},
    {"incarnation": None},
    {"incarnation": 2**64 - 1},
])
def test_valid_edges_are_accepted_by_both(changes):
    """Longest names, dots that are not . or .., the largest values, ints for floats: accepted by both, alike."""
    assert isinstance(assert_same(msgpack.packb(base(**changes))), Observation)


@pytest.mark.parametrize("extra", [-1, 0, 1])
def test_the_size_limit_is_the_same_to_the_byte(extra):
    """A valid observation of exactly MAX_MESSAGE_BYTES is accepted, one byte more is too_large."""
    size, name = MAX_MESSAGE_BYTES + extra, 1
    while len(data := msgpack.packb(base(metrics={"x" * name: 1.0}))) != size:
        name += size - len(data)  # a longer name may take a longer length header: try again
    result = assert_same(data)
    assert isinstance(result, Observation) if extra <= 0 else result[1] == "too_large"


def test_duplicate_keys_mean_the_last_one_as_for_msgpack():
    """A repeated field or metric counts with its last value; 65 entries of 64 distinct metrics are 64."""
    fields = list(base().items())
    assert assert_same(packed_map([*fields, ("seq", 9)])).seq == 9
    assert assert_same(packed_map([("v", 2), *fields])).v == 1
    assert assert_same(packed_map([*fields, ("v", 2)]))[1] == "bad_version"
    # the map of metrics written by hand: packed_map would pack it as a dict, without the repeat
    head = [(k, v) for k, v in fields if k != "metrics"]
    data = bytes([0x80 | (len(head) + 1)]) + b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in head)
    metrics = packed_map([*((f"m{i}", 1.0) for i in range(MAX_METRICS)), ("m0", 2.0)])
    observation = assert_same(data + msgpack.packb("metrics") + metrics)
    assert len(observation.metrics) == MAX_METRICS and observation.metrics["m0"] == 2.0


@pytest.mark.parametrize("wrap", [bytes, bytearray, memoryview])
def test_any_bytes_like_payload_is_decoded_alike(wrap):
    """Payloads may arrive as bytes, bytearray or memoryview."""
    good, bad = msgpack.packb(base()), msgpack.packb(base(t=math.nan))
    assert isinstance(assert_same(wrap(good)), Observation)
    assert assert_same(wrap(bad))[1] == "bad_field"


@pytest.mark.parametrize("data", ["text", None, 42, [1, 2]])
def test_a_payload_that_is_not_bytes_is_refused_alike(data):
    """Not bytes at all: the same not_msgpack refusal."""
    assert assert_same(data)[1] == "not_msgpack"


def test_the_observation_is_a_frozen_pydantic_model_like_any_other():
    """What the fast decoder builds is frozen, compares, hashes its fields and copies as a validated one does."""
    data = msgpack.packb(base(incarnation=5))
    ours, theirs = decode_observation_fast(data), decode_observation(data)
    with pytest.raises(ValidationError):
        ours.seq = 8
    assert repr(ours) == repr(theirs)
    assert ours.model_copy(update={"seq": 8}) == theirs.model_copy(update={"seq": 8})
    assert Observation.model_validate(ours.model_dump()) == theirs


def test_the_wire_struct_is_the_observation_model():
    """The msgspec struct has Observation's fields, in order, and Observation nothing model_construct would set up."""
    assert _WireObservation.__struct_fields__ == tuple(Observation.model_fields) == FIELDS
    assert not Observation.__private_attributes__
    assert Observation.__pydantic_post_init__ is None
    assert Observation.model_config.get("extra") == "forbid"
