"""The building-level coincidence of device triggers, worked by hand on small cases."""

from __future__ import annotations

import pytest

from service.workers.coincidence import Interval, coincidences, qualifies

S = 1_000_000_000
RULES = dict(window_ns=5 * S, min_devices=2, min_floors=2)


def spans(*intervals, **rules):
    return coincidences(intervals, **{**RULES, **rules})


def test_two_devices_on_one_floor_are_not_a_building_trigger():
    assert spans(Interval("a", 1, 10 * S, 20 * S), Interval("b", 1, 10 * S, 20 * S)) == []


def test_two_floors_within_the_window_coincide_from_the_second_trigger():
    (span,) = spans(Interval("a", 0, 10 * S, 20 * S), Interval("b", 1, 13 * S, 16 * S))
    # b counts from its on (13 s) to its off plus the 5 s extension (21 s)
    assert (span.start_ns, span.end_ns) == (13 * S, 21 * S)
    assert span.devices == {"a", "b"} and span.floors == {0, 1}
    assert span.first_on_ns == 10 * S  # the event starts at the earliest trigger


def test_triggers_further_apart_than_the_window_do_not_coincide():
    a, b = Interval("a", 0, 10 * S, 11 * S), Interval("b", 1, 17 * S, 18 * S)
    assert spans(a, b) == []  # a counts until 16 s, b starts at 17 s
    (span,) = spans(a, b, window_ns=7 * S)  # a counts until 18 s now
    assert (span.start_ns, span.end_ns) == (17 * S, 18 * S)


def test_min_devices_counts_devices_not_triggers():
    one_device_twice = (Interval("a", 0, 10 * S, 11 * S), Interval("a", 0, 12 * S, 13 * S))
    assert spans(*one_device_twice, min_floors=1) == []


def test_the_minimum_duration_is_counted_beyond_the_extension():
    # two 0.3 s blips on two floors (a door slam): coincident for 0.3 s plus the extension
    slam = spans(
        Interval("a", 0, 10 * S, 10 * S + 3 * S // 10),
        Interval("b", 1, 10 * S, 10 * S + 3 * S // 10),
    )
    (span,) = slam
    assert not qualifies(span, window_ns=5 * S, min_duration_ns=1 * S)
    quake = spans(Interval("a", 0, 10 * S, 30 * S), Interval("b", 1, 11 * S, 28 * S))
    (span,) = quake
    assert qualifies(span, window_ns=5 * S, min_duration_ns=1 * S)
    assert span.end_ns - 5 * S - span.start_ns == 17 * S  # b from 11 s to 28 s


def test_separate_episodes_are_separate_spans():
    first = (Interval("a", 0, 10 * S, 12 * S), Interval("b", 2, 10 * S, 12 * S))
    second = (Interval("a", 0, 60 * S, 62 * S), Interval("c", 3, 61 * S, 63 * S))
    out = spans(*first, *second)
    assert [(s.start_ns, s.end_ns) for s in out] == [(10 * S, 17 * S), (61 * S, 67 * S)]
    assert out[1].first_on_ns == 60 * S and out[1].devices == {"a", "c"}


def test_bad_rules_and_intervals_are_refused():
    with pytest.raises(ValueError, match="min_floors"):
        spans(min_floors=0)
    with pytest.raises(ValueError, match="ends"):
        spans(Interval("a", 0, 10 * S, 9 * S))
