"""Bridging a floor's record through slip intervals (pipeline.bridge)."""

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import binary_dilation

from clients.sim import friction
from pipeline.arrays import runs
from pipeline.bridge import bridge_floor

FS_SIM, FS = 1000.0, 200.0


def zupt_disp(acc):
    vel = cumulative_trapezoid(acc, dx=1 / FS, initial=0.0)
    vel -= np.linspace(0.0, 1.0, vel.size) * vel[-1]
    return cumulative_trapezoid(vel, dx=1 / FS, initial=0.0)


@pytest.fixture(scope="module")
def sliding_phone():
    """A bare phone (mu_k 0.164) on a floor shaking at 1 Hz, up to 0.29 g: it slides often."""
    t = np.arange(0, 20, 1 / FS_SIM)
    floor = 2.8 * np.sin(np.pi * t / 20) ** 2 * np.sin(2 * np.pi * t)
    motion = friction.simulate_ssdfm(floor, FS_SIM, friction.Contact(mu_s=0.216, mu_k=0.164))
    sos = signal.butter(4, 80, fs=FS_SIM, output="sos")  # the phone's anti-alias filter
    step = round(FS_SIM / FS)
    phone = signal.sosfilt(sos, motion.acc_m_s2[:, 0])[::step]
    floor_rec = signal.sosfilt(sos, floor)[::step]
    usable = ~binary_dilation(motion.sliding[::step], iterations=3)
    return floor_rec, phone, usable


def test_bridge_meets_the_velocity_constraint_exactly():
    """Where the phone is the floor, the fill's integral equals the floor's velocity change."""
    t = np.arange(0, 4, 1 / FS)
    floor = np.sin(2 * np.pi * t)
    observed = np.ones(t.size, bool)
    observed[300:360] = False
    filled, report = bridge_floor(
        np.where(observed, floor, 0.0), observed, floor[:, None], observed[:, None], FS
    )
    assert report.bridged_runs == 1 and report.unbridged_runs == 0
    np.testing.assert_allclose(
        np.trapezoid(filled[299:361], dx=1 / FS),
        np.trapezoid(floor[299:361], dx=1 / FS),
        atol=1e-12,
    )
    np.testing.assert_allclose(filled[observed], floor[observed])


def test_bridged_displacement_beats_raw_and_naive_fills(sliding_phone):
    floor, phone, usable = sliding_phone
    assert 0.2 < 1 - usable.mean() < 0.6  # a hard case: the floor is unobserved a lot
    truth = zupt_disp(floor)
    bridged, report = bridge_floor(
        np.where(usable, phone, 0.0), usable, phone[:, None], usable[:, None], FS
    )
    assert report.unbridged_runs == 0
    naive = bridged.copy()
    for start, end in runs(~usable):
        naive[start:end] = np.interp(
            np.arange(start, end), [start - 1, end], [naive[start - 1], naive[end]]
        )
    err_bridged = np.max(np.abs(zupt_disp(bridged) - truth))
    err_raw = np.max(np.abs(zupt_disp(phone) - truth))
    err_naive = np.max(np.abs(zupt_disp(naive) - truth))
    peak = np.max(np.abs(truth))
    assert err_bridged < 0.25 * peak
    assert err_bridged < 0.5 * err_raw
    assert err_bridged < 0.2 * err_naive


def test_long_runs_are_not_bridged():
    t = np.arange(0, 10, 1 / FS)
    floor = np.sin(2 * np.pi * t)
    observed = np.ones(t.size, bool)
    observed[200:600] = False  # 2 s > MAX_BRIDGE_S
    _, report = bridge_floor(
        np.where(observed, floor, 0.0), observed, floor[:, None], observed[:, None], FS
    )
    assert report.unbridged_runs == 1 and report.unbridged_samples == 400


def test_a_slip_spanning_several_runs_ties_their_fills_together():
    """Two phones whose slips interleave: the floor's middle run lies under both phones'
    slips, each of which spans another run as well, so no phone bounds it alone."""
    t = np.arange(0, 4, 1 / FS)
    floor = np.sin(2 * np.pi * t) + 0.5 * np.sin(2 * np.pi * 2.7 * t)
    slips = {0: [(260, 280), (300, 420)], 1: [(250, 350), (360, 440)]}
    phones = np.column_stack([floor, floor])
    usable = np.ones((t.size, 2), bool)
    for p, intervals in slips.items():
        for a, b in intervals:
            # sliding: a plateau whose integral from stick to stick is the floor's
            dv = np.trapezoid(floor[a - 1 : b + 1], dx=1 / FS)
            phones[a:b, p] = (dv * FS - 0.5 * (floor[a - 1] + floor[b])) / (b - a)
            usable[a:b, p] = False
    observed = usable.any(axis=1)
    assert runs(~observed) == [(260, 280), (300, 350), (360, 420)]
    filled, report = bridge_floor(np.where(observed, floor, 0.0), observed, phones, usable, FS)
    assert report.bridged_runs == 3 and report.unbridged_runs == 0
    for p, intervals in slips.items():  # every phone's velocity change is honoured
        for a, b in intervals:
            np.testing.assert_allclose(
                np.trapezoid(filled[a - 1 : b + 1], dx=1 / FS),
                np.trapezoid(phones[a - 1 : b + 1, p], dx=1 / FS),
                atol=1e-12,
            )
    linear = np.where(observed, floor, np.interp(t, t[observed], floor[observed]))
    err_bridged = np.max(np.abs(zupt_disp(filled) - zupt_disp(floor)))
    err_linear = np.max(np.abs(zupt_disp(linear) - zupt_disp(floor)))
    assert err_bridged < 0.2 * err_linear
    # the middle run rests on two multi-run constraints; if they disagree (phone 1's
    # first slip off by 0.3 m/s) it is not corroborated and stays unbridged
    phones[250:350, 1] += 0.3 * FS / 100
    _, report = bridge_floor(np.where(observed, floor, 0.0), observed, phones, usable, FS)
    assert report.unbridged == [(300, 350)] and report.bridged_runs == 2
