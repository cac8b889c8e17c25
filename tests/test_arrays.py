"""pipeline.arrays against independent references: np.interp and explicit loops."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.arrays import delay, delay_mask, fill_gaps, runs, sample_linear

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
maybe_nan = st.one_of(finite, st.just(math.nan))


def fill_reference(x, edges):
    """Loop: each gap sample on the line through its finite neighbours, or the edge rule."""
    x = np.asarray(x, dtype=float)
    ok = [k for k in range(x.size) if np.isfinite(x[k])]
    out = x.copy()
    for k in range(x.size):
        if np.isfinite(x[k]):
            continue
        left = [i for i in ok if i < k]
        right = [i for i in ok if i > k]
        if left and right:
            a, b = left[-1], right[0]
            out[k] = x[a] + (x[b] - x[a]) * (k - a) / (b - a)
        elif edges == "zero":
            out[k] = 0.0
        else:
            out[k] = x[left[-1]] if left else x[right[0]]
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(maybe_nan, min_size=1, max_size=60), st.sampled_from(["hold", "zero"]))
def test_fill_gaps_matches_a_loop(values, edges):
    x = np.array(values)
    if not np.isfinite(x).any():
        if edges == "hold":
            with pytest.raises(ValueError, match="no finite"):
                fill_gaps(x, edges=edges)
        else:
            np.testing.assert_array_equal(fill_gaps(x, edges=edges), np.zeros(x.size))
        return
    keep = x.copy()
    out = fill_gaps(x, edges=edges)
    np.testing.assert_array_equal(x, keep)  # not mutated
    assert out is not x
    assert np.isfinite(out).all()
    ok = np.isfinite(x)
    np.testing.assert_array_equal(out[ok], x[ok])  # held samples untouched, bit for bit
    np.testing.assert_allclose(out, fill_reference(x, edges), rtol=1e-12, atol=1e-6)


def test_fill_gaps_is_np_interp_inside_and_treats_inf_as_absent():
    x = np.array([np.nan, 1.0, np.nan, np.inf, 4.0, np.nan])
    idx = np.arange(6)
    ok = np.array([False, True, False, False, True, False])
    np.testing.assert_array_equal(fill_gaps(x), np.interp(idx, idx[ok], x[ok]))
    np.testing.assert_array_equal(fill_gaps(x, edges="zero"), [0.0, 1.0, 2.0, 3.0, 4.0, 0.0])
    with pytest.raises(ValueError, match="edges"):
        fill_gaps(x, edges="mirror")


def sample_reference(x, p):
    """Loop: linear interpolation at p, NaN outside or where an absent sample gets weight."""
    n = x.size
    if not 0 <= p <= n - 1:
        return math.nan
    i0 = min(math.floor(p), max(n - 2, 0))
    f = p - i0
    i1 = min(i0 + 1, n - 1)
    if (f < 1 and math.isnan(x[i0])) or (f > 0 and math.isnan(x[i1])):
        return math.nan
    a = 0.0 if math.isnan(x[i0]) else x[i0]
    b = 0.0 if math.isnan(x[i1]) else x[i1]
    return (1 - f) * a + f * b


@settings(max_examples=200, deadline=None)
@given(
    st.lists(maybe_nan, min_size=2, max_size=40),
    st.lists(st.floats(-5, 45, allow_nan=False), min_size=1, max_size=20),
)
def test_sample_linear_matches_a_loop(values, positions):
    x = np.array(values)
    out = sample_linear(x, np.array(positions))
    expected = [sample_reference(x, p) for p in positions]
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-6)


def test_sample_linear_on_finite_data_is_np_interp():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(50)
    pos = np.linspace(0, 49, 777)
    np.testing.assert_allclose(sample_linear(x, pos), np.interp(pos, np.arange(50), x), rtol=0,
                               atol=1e-12)  # fmt: skip


def delay_reference(x, s):
    """Loop: out[i] = x(i - s), linear, positions clipped to the record (ends held)."""
    n = x.size
    m = math.floor(-s)
    f = -s - m
    out = np.empty(n)
    for i in range(n):
        lo = min(max(i + m, 0), n - 1)
        hi = min(lo + 1, n - 1)
        out[i] = (1 - f) * x[lo] + f * x[hi]
    return out


@settings(max_examples=300, deadline=None)
@given(
    st.lists(maybe_nan, min_size=1, max_size=40),
    st.floats(-60, 60, allow_nan=False),
)
def test_delay_matches_a_loop_exactly(values, samples):
    x = np.array(values)
    np.testing.assert_array_equal(delay(x, samples), delay_reference(x, samples))


def test_delay_is_a_linear_interpolation_shift_inside():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(100)
    out = delay(x, 3.25)
    t = np.arange(100)
    np.testing.assert_allclose(out[5:], np.interp(t[5:] - 3.25, t, x), atol=1e-12)
    assert np.all(out[:5] == 0.25 * x[0] + 0.75 * x[1])  # constant before the record (f = 0.75)
    assert np.all(delay(x, -2.5)[-3:] == x[-1])  # and after it


@settings(max_examples=200, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=40), st.floats(-50, 50, allow_nan=False))
def test_delay_mask_is_the_nearest_held_sample(values, samples):
    m = np.array(values)
    n = m.size
    expected = [m[min(max(round(i - samples), 0), n - 1)] for i in range(n)]
    # np.rint and Python's round both round half to even
    np.testing.assert_array_equal(delay_mask(m, samples), expected)


def runs_reference(mask):
    out, start = [], None
    for k, v in enumerate(mask):
        if v and start is None:
            start = k
        if not v and start is not None:
            out.append((start, k))
            start = None
    if start is not None:
        out.append((start, len(mask)))
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.booleans(), max_size=60))
def test_runs_match_a_loop(values):
    got = runs(np.array(values, dtype=bool))
    assert got == runs_reference(values)
    assert all(isinstance(a, int) and isinstance(b, int) for a, b in got)


def test_runs_examples():
    assert runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]
    assert runs(np.zeros(3, bool)) == []
    assert runs(np.ones(3, bool)) == [(0, 3)]
