"""A floor's time base against its phones' own clocks (``timebase.clocks.reanchor_floors``).

The reference is the clocks' prior itself: NTP-synced clocks within 20 ms, an outlier
anywhere in +/- 1 s, one in ten; the cases are chosen so that the likelier anchoring is
clear by hand (the numbers of the first one are b10-red-2's floor 1 in bench/assess.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import chain_config
from pipeline.timebase.clocks import reanchor_floors
from pipeline.timebase.grid import PhoneClock

CFG = chain_config()
NTP_SD = CFG.sync.ntp_sd_s


def phones(offsets_ms, floor=1):
    """(floors, clocks) of phones on one floor with these offsets from the sync."""
    return [floor] * len(offsets_ms), [PhoneClock(o / 1000, 0.005, True) for o in offsets_ms]


def reanchored(spec):
    floors, clocks = spec
    return reanchor_floors(floors, clocks, CFG)


def offsets_ms(on):
    return np.array([c.offset_s * 1000 for c in on])


def test_two_agreeing_clocks_outweigh_the_lone_one_the_sync_anchored_on():
    # true offsets -424.5, -196.8, +40.4, -20.5 ms; the sync made the second one 0
    on = reanchored(phones([-227.4, -0.5, 237.5, 176.0]))
    np.testing.assert_allclose(offsets_ms(on), [-434.1, -207.2, 30.8, -30.7], atol=1.0)
    assert [c.trusted for c in on] == [False, False, True, True]
    assert all(c.offset_sd_s >= NTP_SD / np.sqrt(2) for c in on)
    assert on[0].reanchored_s == pytest.approx(-0.2067, abs=0.001)


def test_a_floor_whose_clocks_all_agree_on_a_shift_moves_by_it():
    on = reanchored(
        phones([303.0, 297.0, 311.0, 289.0])
    )  # onto their mean (the likeliest shift), within the 2-ms grid
    np.testing.assert_allclose(offsets_ms(on), [3.0, -3.0, 11.0, -11.0], atol=1.0)


def test_two_agreeing_clocks_outweigh_one_even_when_both_are_outliers():
    # by the prior, two clocks off by the same 310 ms are likelier NTP-synced (and the lone
    # one off) than the other way round: 280 times, more than the 20 asked for
    on = reanchored(phones([0.0, 300.0, 320.0]))
    np.testing.assert_allclose(offsets_ms(on), [-310.0, -10.0, 10.0], atol=1.0)


@pytest.mark.parametrize(
    "offsets",
    [
        [5.0, -12.0, 30.0, -25.0],  # NTP-synced clocks: the sync's time base stands
        [0.0, 10.0, 300.0, 320.0],  # two and two: the clocks do not say which pair is right
        [0.0, 400.0],  # one clock each way: a tie
        [450.0],  # a lone phone has no floor mate to agree with
    ],
)
def test_the_sync_stands_where_the_clocks_do_not_clearly_contradict_it(offsets):
    on = reanchored(phones(offsets))
    np.testing.assert_array_equal(offsets_ms(on), offsets)
    assert all(c.reanchored_s is None for c in on)


def test_floors_are_judged_one_by_one():
    (f2, c2), (f3, c3) = phones([303.0, 297.0, 309.0], floor=2), phones([5.0, -12.0, 30.0], 3)
    on = reanchor_floors(f2 + f3, c2 + c3, CFG)
    np.testing.assert_allclose(offsets_ms(on), [0.0, -6.0, 6.0, 5.0, -12.0, 30.0], atol=1.0)
