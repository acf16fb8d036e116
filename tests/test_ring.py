"""FloatRing keeps what deque(maxlen=...) keeps (the oracle), to float32 precision, in 4 bytes a value."""

from __future__ import annotations

from collections import deque

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from qbfd.common.ring import FloatRing


@settings(derandomize=True, database=None, deadline=None, max_examples=300)
@given(values=st.lists(st.floats(-1e9, 1e9), max_size=200), maxlen=st.integers(1, 70), full=st.booleans())
def test_the_same_values_as_a_bounded_deque_oldest_first(values, maxlen, full):
    ring, oracle = FloatRing(maxlen=maxlen, full=full), deque(maxlen=maxlen)
    for v in values:
        ring.append(v)
        oracle.append(v)
        assert len(ring) == len(oracle)
    assert list(ring) == [float(np.float32(v)) for v in oracle]
    assert np.median(ring) == np.median(np.asarray(oracle, dtype=np.float32)) if oracle else not ring


def test_a_full_window_costs_four_bytes_a_value_and_a_young_one_little():
    ring = FloatRing(range(3), maxlen=1800)
    assert ring._data.nbytes <= 8 * 4
    ring.extend(range(5000))
    assert ring._data.nbytes == 1800 * 4 and len(ring) == 1800 and list(ring)[0] == 5000 - 1800


def test_a_full_ring_takes_its_bound_at_once():
    ring = FloatRing(range(3), maxlen=225, full=True)
    assert ring._data.nbytes == 225 * 4 and list(ring) == [0.0, 1.0, 2.0]
