"""Tests of step 2, the building's time base (pipeline/timebase/: correlation, clock offsets)."""

import numpy as np
import pytest
from scipy import signal

from pipeline.timebase import clock_offsets, correlation
from pipeline.timebase.observations import (
    LinearObservation,
    screen_against_clocks,
    solve_with_clock_prior,
)

# --------------------------------------------------------------------------
# Cross-correlation
# --------------------------------------------------------------------------


def smooth_noise(n: int, rng: np.random.Generator, cutoff: float = 0.05) -> np.ndarray:
    """Low-passed white noise (cutoff as a fraction of the sampling rate)."""
    sos = signal.butter(4, cutoff * 2, output="sos")
    return signal.sosfiltfilt(sos, rng.standard_normal(n + 200))[100:-100]


def test_xcorr_recovers_integer_and_fractional_shifts_with_gaps():
    fs = 100.0
    rng = np.random.default_rng(4)
    base = smooth_noise(4000, rng, cutoff=0.05)
    record = np.roll(base, 37)
    # The masked overlap makes the peak a hair asymmetric: 1e-4 s is 0.01 sample.
    assert correlation.xcorr_lag(base, record, fs=fs, max_lag_s=1.0).lag_s == pytest.approx(
        0.37, abs=1e-4
    )
    # Fractional: 12.3 samples late, with a gap and a masked stretch of junk.
    t = np.arange(4000)
    late = np.interp(t - 12.3, t, base)
    late[1000:1100] = np.nan
    weight = np.ones(4000)
    late[2000:2300] = rng.standard_normal(300) * 10
    weight[2000:2300] = 0.0
    est = correlation.xcorr_lag(
        base, late, fs=fs, max_lag_s=1.0, record_weight=weight, n_segments=8
    )
    assert est.lag_s == pytest.approx(0.123, abs=0.002)
    assert est.correlation > 0.99
    assert 0 < est.sd_s < 0.002
    back = correlation.shift(late, est.lag_s, fs=fs)
    ok = ~np.isnan(back) & (correlation.shift(weight, est.lag_s, fs=fs) == 1.0)
    ok[:50] = ok[-50:] = False
    assert 500 <= np.count_nonzero(~ok) < 520  # the gap, the junk and the ends
    assert np.sqrt(np.mean((back[ok] - base[ok]) ** 2)) < 0.03 * np.std(base)


def test_masked_xcorr_is_one_at_the_true_lag_despite_nan():
    rng = np.random.default_rng(8)
    x = smooth_noise(1000, rng)
    y = np.roll(x, -5)
    y[:20] = np.nan
    lags, ncc = correlation.masked_xcorr(x, y, fs=1.0, max_lag_s=10)
    assert lags[np.argmax(ncc)] == -5
    assert np.max(ncc) == pytest.approx(1.0, abs=1e-6)


# --------------------------------------------------------------------------
# Clock offsets across floors
# --------------------------------------------------------------------------


def test_clock_offsets_within_a_floor_with_an_outlier_and_a_sliding_phone():
    # One floor motion seen by four phones; phone 2 is 0.8 s off, phone 3
    # slides for 10 s (its record is junk there, flagged by a weight).
    fs = 100.0
    rng = np.random.default_rng(21)
    n = 6000
    t_ext = (np.arange(n + 400) - 200) / fs
    motion = smooth_noise(n + 400, rng, cutoff=0.08) * np.exp(-(((t_ext - 30.0) / 12.0) ** 2))
    motion /= np.std(motion)
    offsets = np.array([0.012, -0.025, 0.8, 0.004])
    records, weights = [], []
    for p, off in enumerate(offsets):
        # sample k at phone time k / fs = true time k / fs - off
        rec = np.interp(np.arange(n) - off * fs, np.arange(n + 400) - 200, motion)
        rec = rec + 0.1 * rng.standard_normal(n)
        w = np.ones(n)
        if p == 3:
            rec[2000:3000] = 3 * rng.standard_normal(1000)
            w[2000:3000] = 0.0
        records.append(rec)
        weights.append(w)
    est = clock_offsets.estimate_clock_offsets(records, [1, 1, 1, 1], fs, weights=weights)
    rel = est.offset_s - offsets
    rel -= np.median(rel)
    assert np.max(np.abs(rel)) < 1e-3
    assert list(est.clock_trusted) == [True, True, False, True]
    # The time base is the consensus of the NTP-synced clocks.
    assert np.mean(est.offset_s - offsets) == pytest.approx(0.0, abs=0.03)
    assert est.offset_s[2] == pytest.approx(0.8, abs=0.03)


def _uniform(recording, fs, n):
    """A recording's x axis on a uniform grid of its phone's clock; NaN in gaps."""
    stamps = recording.time_s - recording.start_epoch_s
    order = np.argsort(stamps, kind="stable")
    stamps, acc = stamps[order], recording.acc_m_s2[order, 0]
    keep = np.concatenate(([True], np.diff(stamps) > 0))
    stamps, acc = stamps[keep], acc[keep]
    grid = np.arange(n) / fs
    out = np.interp(grid, stamps, acc, left=np.nan, right=np.nan)
    k = np.clip(np.searchsorted(stamps, grid), 1, stamps.size - 1)
    out[stamps[k] - stamps[k - 1] > 2.5 / fs] = np.nan
    return out


def test_clock_offsets_across_floors_of_a_simulated_building():
    from clients.sim.building import shear_building, simulate_building
    from clients.sim.groundmotion import stochastic_ground_motion
    from clients.sim.sensor import ClockErrors, phone_model, record_phone
    from pipeline.units import STANDARD_GRAVITY_M_S2

    fs_sim, fs = 1000.0, 100.0
    building = shear_building([4.0] * 4, first_period_s=1.0)
    motion = stochastic_ground_motion(duration_s=30.0, fs=fs_sim, seed=2, pga_m_s2=1.5)
    ground = np.concatenate([np.zeros(10_000), motion.values, np.zeros(15_000)])
    response = simulate_building(building, ground, fs_sim)
    t = response.t_s
    energy = np.cumsum(ground**2)
    t_mid = t[np.searchsorted(energy, 0.5 * energy[-1])]
    rng = np.random.default_rng(2)
    n = int((t[-1] - 1.0) * fs)
    records, floors, truth = [], [], []
    for floor in range(5):
        for k in range(3):
            offset = 0.8 if (floor, k) == (2, 0) else rng.normal(0.0, 0.02)
            clock = ClockErrors(offset, rng.normal(0.0, 20.0))
            force = np.column_stack(
                [
                    response.floor_acc_m_s2[:, floor],
                    np.zeros(t.size),
                    np.full(t.size, STANDARD_GRAVITY_M_S2),
                ]
            )
            rec = record_phone(t, force, fs_sim, phone_model("lg-g5"), rng, start_epoch_s=0.0,
                               clock=clock)  # fmt: skip
            records.append(_uniform(rec, fs, n))
            floors.append(floor)
            # Offset where the shaking is (the clock's rate error moves it by < 1 ms).
            truth.append(float(clock.phone_time_s(t_mid) - t_mid))
    truth = np.array(truth)
    est = clock_offsets.estimate_clock_offsets(records, floors, fs)

    err = est.offset_s - truth
    assert list(np.flatnonzero(~est.clock_trusted)) == [6]
    assert abs(err[6]) < 0.03
    # The time base is the NTP consensus: its own error is the mean of ~14 clocks.
    assert abs(np.median(err)) < 0.02
    assert np.all(np.abs(err) < 3 * est.sd_s)
    cov = est.covariance_s2
    for p in range(15):
        for q in range(p + 1, 15):
            diff = abs(err[p] - err[q])
            sd = np.sqrt(cov[p, p] + cov[q, q] - 2 * cov[p, q])
            if floors[p] == floors[q]:
                assert diff < 2e-3  # same floor: sub-sample precision
            elif abs(floors[p] - floors[q]) == 1:
                assert diff < 0.02  # adjacent floors: what a drift needs
            assert diff < 3.5 * sd


def test_floor_lags_that_contradict_agreeing_clocks_are_dropped():
    # Floors A, B, C hold two NTP-synced phones each (true offset 0); floor D one phone
    # whose clock is 0.7 s off. Within each floor the phones are tied at 1 ms.
    within = [LinearObservation({0: 1.0, 1: -1.0}, 0.0, 0.001),
              LinearObservation({2: 1.0, 3: -1.0}, 0.0, 0.001),
              LinearObservation({4: 1.0, 5: -1.0}, 0.0, 0.001)]  # fmt: skip

    def floor_lag(f, g, value):  # mean offset of floor f minus that of floor g
        return LinearObservation(
            {f[0]: 0.5, f[1]: 0.5, **{p: -1.0 / len(g) for p in g}}, value, 0.003
        )

    a, b, c, d = (0, 1), (2, 3), (4, 5), (6,)
    cross = [
        floor_lag(a, b, 0.0),
        floor_lag(b, c, 0.2),  # a model failure: contradicts four agreeing clocks
        floor_lag(a, c, 0.0),
        floor_lag(c, d, -0.7),  # true: the lone phone's clock is the one that is off
    ]
    notes: list[str] = []
    kept = screen_against_clocks(7, within, cross, 0.02, 0.1, 1.0, notes,
                                        relative_to_mean=False)  # fmt: skip
    assert [o.value for o in kept] == [0.0, 0.0, -0.7]
    assert any("dropped" in n for n in notes)
    offset, _, trusted = solve_with_clock_prior(7, within + kept, 0.02, 0.1, 1.0)
    np.testing.assert_allclose(offset[:6], 0.0, atol=0.003)
    assert abs(offset[6] - 0.7) < 0.005 and not trusted[6]


def test_floor_lags_scattering_beyond_their_sd_widen_the_screen():
    rng = np.random.default_rng(0)
    n_fl = 8
    phones = [(2 * f, 2 * f + 1) for f in range(n_fl)]
    within = [LinearObservation({p: 1.0, q: -1.0}, 0.0, 0.001) for p, q in phones]
    # Fine-step observations (each floor against the mean of all) claim 2 ms but scatter
    # 50 ms, well beyond what two 20 ms clocks per floor (14 ms) can tell apart.
    errors = rng.normal(0.0, 0.05, n_fl)
    cross = []
    for f, (p, q) in enumerate(phones):
        coef = {k: -0.5 / n_fl for pair in phones for k in pair}
        coef[p] += 0.5
        coef[q] += 0.5
        cross.append(LinearObservation(coef, float(errors[f] - errors.mean()), 0.002))
    kept = screen_against_clocks(2 * n_fl, within, cross, 0.02, 0.1, 1.0, [],
                                        relative_to_mean=True)  # fmt: skip
    assert len(kept) >= n_fl - 1
    assert all(o.sd == 0.002 for o in kept)  # the spread widens the screen, not the sd
