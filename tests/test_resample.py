"""Stamp cleaning and gap-aware uniform resampling (seed §5.2.2)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from clients.sim import sensor
from pipeline.resample import clean_stamps, grid_index, resample_uniform
from pipeline.units import STANDARD_GRAVITY_M_S2

EPOCH = 1_798_761_600.0
FS = 200.0
P = 1.0 / FS


# --------------------------------------------------------------------------
# resample_uniform
# --------------------------------------------------------------------------


def test_jittered_sinusoid_within_linear_interpolation_bound():
    """Linear interpolation of x = A sin(w t) errs by at most h^2/8 * A w^2 (h: input spacing)."""
    rng = np.random.default_rng(1)
    k = np.arange(2000)
    t = EPOCH + (k + rng.uniform(-0.3, 0.3, k.size)) * P
    amp, f_hz = 0.8, 5.0
    w = 2 * np.pi * f_hz
    rel = t - EPOCH  # the analytic signal is evaluated in relative time for precision
    acc = np.column_stack([amp * np.sin(w * rel), amp * np.cos(w * rel), np.full(k.size, 9.8)])
    u = resample_uniform(t, acc, FS, t0_s=EPOCH, t_end_s=t[-1])
    h_max = np.diff(t).max()
    bound = h_max**2 / 8 * amp * w**2  # 4.3e-3 m/s^2 here; a one-sample shift errs by ~0.13
    grid_rel = np.arange(u.n_samples) / FS
    inside = (grid_rel >= rel[0]) & (grid_rel <= rel[-1])
    assert np.array_equal(u.valid, inside)
    err_x = np.abs(u.acc_m_s2[u.valid, 0] - amp * np.sin(w * grid_rel[u.valid]))
    err_y = np.abs(u.acc_m_s2[u.valid, 1] - amp * np.cos(w * grid_rel[u.valid]))
    assert max(err_x.max(), err_y.max()) <= bound
    np.testing.assert_allclose(u.acc_m_s2[u.valid, 2], 9.8)
    assert np.isnan(u.acc_m_s2[~u.valid]).all()


def test_gap_of_three_periods_is_missing_and_of_one_and_a_half_is_interpolated():
    # Positions in periods; times k / FS so grid points and samples coincide exactly.
    pos = np.r_[0:6, 8:15, 15.5, 16:24]  # 5 -> 8: a 3-period gap; 14 -> 15.5: 1.5 periods
    t = pos / FS
    x = np.sin(pos)  # any values; the interpolated ones are checked against np.interp
    u = resample_uniform(t, x, FS)
    k = np.arange(u.n_samples)
    assert u.n_samples == 24
    np.testing.assert_array_equal(u.valid, ~np.isin(k, [6, 7]))
    assert np.isnan(u.acc_m_s2[[6, 7]]).all()
    # Grid sample 15 lies 1 period after sample 14, inside a 1.5-period step.
    assert u.acc_m_s2[15] == pytest.approx(np.interp(15, pos, x))
    assert u.acc_m_s2[15] == pytest.approx(x[12] + (x[13] - x[12]) / 1.5)
    # Every other grid point sits on a sample and takes its value.
    on_sample = np.isin(k, pos)
    np.testing.assert_array_equal(u.acc_m_s2[on_sample], x[np.isin(pos, k)])
    # A looser limit lets the 3-period gap through.
    assert resample_uniform(t, x, FS, max_gap_periods=3.0).valid.all()


def test_epoch_stamps_resample_like_relative_ones():
    """Epoch seconds (~1.8e9) hold ~0.2 us resolution; results match relative time to that."""
    rng = np.random.default_rng(3)
    rel = (np.arange(400) + rng.uniform(-0.3, 0.3, 400)) / FS
    x = np.sin(2 * np.pi * 3.0 * rel)
    a = resample_uniform(rel, x, FS, t0_s=0.0, t_end_s=rel[-1])
    b = resample_uniform(EPOCH + rel, x, FS, t0_s=EPOCH, t_end_s=EPOCH + rel[-1])
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.acc_m_s2[a.valid], b.acc_m_s2[b.valid], rtol=0, atol=1e-5)


def test_outside_the_input_span_is_invalid():
    t = np.arange(10) / FS
    u = resample_uniform(t, np.ones((10, 3)), FS, t0_s=-3 / FS, t_end_s=14 / FS)
    assert u.n_samples == 18
    np.testing.assert_array_equal(u.valid, np.r_[[False] * 3, [True] * 10, [False] * 5])
    assert np.isnan(u.acc_m_s2[~u.valid]).all()


def test_resample_refuses_unclean_stamps():
    t = np.array([0.0, P, P, 3 * P])
    with pytest.raises(ValueError, match="clean_stamps"):
        resample_uniform(t, np.zeros(4), FS)
    with pytest.raises(ValueError, match="shape"):
        resample_uniform(t[[0, 1, 3]], np.zeros((4, 3)), FS)


def test_grid_index_maps_samples_back_and_clips():
    t = EPOCH + np.arange(50) * P
    u = resample_uniform(t, np.zeros(50), FS)
    np.testing.assert_array_equal(grid_index(u, t + 0.4 * P), np.arange(50))
    np.testing.assert_array_equal(grid_index(u, t - 0.4 * P), np.arange(50))
    np.testing.assert_array_equal(grid_index(u, [EPOCH - 1.0, EPOCH + 10.0]), [0, 49])


# --------------------------------------------------------------------------
# clean_stamps
# --------------------------------------------------------------------------


def regular(n):
    """Relative stamps k / FS, exact in binary floating point to well below 1 ns."""
    return np.arange(n) / FS


def test_regular_stamps_pass_untouched():
    t = regular(100)
    c = clean_stamps(t, FS)
    np.testing.assert_array_equal(c.kept, np.arange(100))
    np.testing.assert_array_equal(c.time_s, t)
    assert c.notes == () and not c.retimed.any()
    assert c.period_s == pytest.approx(P)


def test_repeated_stamp_that_left_a_hole_is_retimed_into_it():
    t = regular(20)
    t[7] = t[6]  # the phone measured sample 7 but did not advance its stamp
    c = clean_stamps(t, FS)
    np.testing.assert_array_equal(c.kept, np.arange(20))
    np.testing.assert_allclose(c.time_s, regular(20), rtol=0, atol=1e-9)
    assert c.n_repeated == 1 and c.n_glitches_retimed == 1 and c.n_dropped == 0


def test_row_delivered_twice_keeps_the_first_copy():
    t = np.insert(regular(20), 8, regular(20)[7])  # row 8 repeats row 7's stamp, no hole
    c = clean_stamps(t, FS)
    np.testing.assert_array_equal(c.kept, np.delete(np.arange(21), 8))
    np.testing.assert_array_equal(c.time_s, regular(20))
    assert c.n_repeated == 1 and c.n_dropped == 1
    assert c.row_time_s[8] == c.row_time_s[7] == regular(20)[7]  # the copy maps to the original
    assert any("1 dropped" in note for note in c.notes)


def test_backwards_stamps_repaired_when_room_else_dropped():
    t = regular(30)
    t[10] = t[9] - 0.3 * P  # measured on time, stamped early: a one-sample hole is left
    late = np.insert(t, 21, t[20] - 2 * P)  # an extra row stamped in the past, no hole
    c = clean_stamps(late, FS)
    np.testing.assert_array_equal(c.kept, np.delete(np.arange(31), 21))
    np.testing.assert_allclose(c.time_s, regular(30), rtol=0, atol=1e-9)
    assert c.n_backwards == 2 and c.n_glitches_retimed == 1 and c.n_dropped == 1


def burst_stamps(n=200, freeze=(80, 120), delivered=20, spacing_s=0.0001):
    """Regular samples; those measured in ``freeze`` are held, the last ``delivered``
    of them are delivered at the freeze's end ``spacing_s`` apart, the rest lost."""
    true = regular(n)
    start, end = freeze
    kept = np.r_[0:start, end - delivered : n]
    stamps = true[kept].copy()
    burst = slice(start, start + delivered)
    stamps[burst] = true[end] + spacing_s * np.arange(delivered)
    # The queue pushes the first regular sample just past the burst.
    stamps[start + delivered] = max(stamps[start + delivered], stamps[burst][-1] + spacing_s)
    return stamps, true[kept]


def test_catch_up_burst_is_retimed_into_its_gap():
    stamps, truth = burst_stamps()
    c = clean_stamps(stamps, FS)
    assert c.n_bursts_retimed == 1 and c.n_burst_rows_retimed == 21  # 20 held + 1 queued
    np.testing.assert_array_equal(c.kept, np.arange(stamps.size))
    np.testing.assert_allclose(c.time_s, truth, rtol=0, atol=1e-9)
    assert any("catch-up burst" in note for note in c.notes)
    naive = clean_stamps(stamps, FS, retime_bursts=False)
    assert np.abs(naive.time_s - truth).max() > 19 * P  # what the phone's stamps claim


def test_burst_too_big_for_its_gap_is_kept_as_stamped():
    t = regular(100)
    t[50:] += 5 * P  # a 6-period gap before row 50 ...
    t[50:60] = t[50] + 0.0002 * np.arange(10)  # ... followed by 10 compressed rows
    t[60:] += 0.01
    c = clean_stamps(t, FS)
    assert c.n_bursts_retimed == 0 and c.n_bursts_kept == 1
    np.testing.assert_array_equal(c.time_s, t)
    assert any("kept as stamped" in note for note in c.notes)


def test_stamp_jumping_ahead_is_put_back():
    t = regular(60)
    jumped = t.copy()
    jumped[30] += 4.5 * P  # one stamp runs ahead of the next four
    c = clean_stamps(jumped, FS)
    np.testing.assert_array_equal(c.kept, np.arange(60))
    np.testing.assert_allclose(c.time_s, t, rtol=0, atol=1e-9)


def test_rate_far_from_nominal_is_noted():
    c = clean_stamps(EPOCH + np.arange(100) / 100.0, 200.0)
    assert c.period_s == pytest.approx(0.01)
    assert any("differs from the nominal" in note for note in c.notes)


@pytest.mark.parametrize(
    "times", [[EPOCH], [EPOCH, np.nan], [EPOCH, EPOCH]], ids=["one", "nan", "frozen"]
)
def test_clean_stamps_refuses_unusable_input(times):
    with pytest.raises(ValueError):
        clean_stamps(np.array(times), FS)


def test_simulated_freezes_retimed_signal_matches_truth_better():
    """clients.sim.sensor freezes a phone and bursts its FIFO; re-timing recovers the truth.

    Quiet sensor (no noise, fine resolution) and a perfect clock, so what is
    left is timing: cleaned stamps are asserted within 0.5 periods (2.5 ms)
    of the true instants, worth at most A w 2.5 ms = 0.031 m/s^2 at 2 Hz,
    plus linear interpolation (h^2 w^2 A / 8 ~ 1e-3): tolerance 0.035
    (measured 0.012). Naive stamps put a burst's samples up to the FIFO's
    0.1 s late: errors up to A w 0.1 s = 1.3 (measured 1.07).
    """
    fs_truth = 1000.0
    t = np.arange(0.0, 40.0, 1.0 / fs_truth)
    w = 2 * np.pi * 2.0
    truth = np.zeros((t.size, 3))
    truth[:, 0] = np.sin(w * t)
    truth[:, 2] = STANDARD_GRAVITY_M_S2
    quiet = sensor.PhoneModel("quiet", FS, 0.0, 156.9, 1e-6)
    timing = dataclasses.replace(
        sensor.TimingModel(), freeze_rate_hz=0.3, freeze_min_s=0.2, freeze_max_s=0.6
    )
    rec = sensor.record_phone(
        t,
        truth,
        fs_truth,
        quiet,
        11,
        start_epoch_s=EPOCH,
        errors=sensor.SensorErrors.none(),
        timing=timing,
        clock=sensor.ClockErrors(),
    )
    assert rec.freezes_s.shape[0] >= 5
    # Reference: the phone's anti-aliased truth (what it sampled), on the true time axis.
    sos = sensor.anti_alias_sos(quiet, fs_truth)
    zi = signal.sosfilt_zi(sos)[:, :, np.newaxis] * truth[0]
    filtered_x = signal.sosfilt(sos, truth, axis=0, zi=zi)[0][:, 0]

    errors = {}
    for retime in (True, False):
        c = clean_stamps(rec.time_s, FS, retime_bursts=retime)
        u = resample_uniform(c.time_s, rec.acc_m_s2[c.kept], FS, t0_s=EPOCH + 1.0)
        reference = np.interp(u.time_s[u.valid] - EPOCH, t, filtered_x)
        errors[retime] = (np.abs(u.acc_m_s2[u.valid, 0] - reference).max(), u.valid_fraction)
        stamp_error = np.abs(c.time_s - (EPOCH + rec.true_time_s[c.kept]))
        if retime:
            assert stamp_error.max() < 0.5 * P
            assert c.n_bursts_retimed >= rec.freezes_s.shape[0] - 1
        else:
            assert stamp_error.max() > 15 * P
    (err_fixed, valid_fixed), (err_naive, valid_naive) = errors[True], errors[False]
    assert err_fixed < 0.035
    assert err_naive > 0.5
    assert valid_fixed > valid_naive  # the bursts' samples fill part of each freeze


# --------------------------------------------------------------------------
# Invariants
# --------------------------------------------------------------------------

steps_strategy = st.lists(
    st.one_of(st.floats(0.3, 1.7), st.floats(2.5, 30.0)), min_size=1, max_size=60
)


@settings(max_examples=150, deadline=None)
@given(
    steps_p=steps_strategy,
    fs=st.floats(20.0, 500.0),
    max_gap=st.floats(1.0, 4.0),
    pad=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
)
def test_valid_samples_lie_in_the_span_and_never_inside_a_long_gap(steps_p, fs, max_gap, pad):
    t = EPOCH + np.concatenate(([0.0], np.cumsum(steps_p))) / fs
    t0, t_end = t[0] + pad[0] / fs, t[-1] + pad[1] / fs
    if t_end < t0:
        t0, t_end = t_end, t0
    x = np.arange(t.size, dtype=float)
    u = resample_uniform(t, x, fs, t0_s=t0, t_end_s=t_end, max_gap_periods=max_gap)
    grid = u.t0_s + np.arange(u.n_samples) / fs
    assert np.array_equal(np.isnan(u.acc_m_s2), ~u.valid)
    limit = max_gap / fs
    tol = 1e-6  # the resampler's TIME_TOLERANCE_S; epoch floats hold ~0.24 us
    for g, ok in zip(grid, u.valid, strict=True):
        if np.abs(t - g).min() <= tol:
            continue  # on a sample: valid by definition, and rounding decides "on"
        before, after = t[t < g], t[t > g]
        if ok:
            assert before.size and after.size  # inside the input's span
            assert after[0] - before[-1] <= limit + 2 * tol  # never inside a long gap
        elif before.size and after.size:
            # Invalid inside the span only where a long gap holds the point.
            assert after[0] - before[-1] >= limit - 2 * tol


@settings(max_examples=150, deadline=None)
@given(
    steps_p=st.lists(
        st.one_of(
            st.floats(0.6, 1.4),
            st.just(0.0),
            st.floats(-3.0, -0.01),
            st.floats(0.0, 0.1),
            st.floats(2.0, 40.0),
        ),
        min_size=2,
        max_size=120,
    )
)
def test_cleaned_stamps_are_increasing_and_inside_the_input(steps_p):
    t = EPOCH + np.concatenate(([0.0], np.cumsum(steps_p))) * P
    if not np.any(np.diff(t) > 0):
        return  # never advancing: refused, tested above
    c = clean_stamps(t, FS)
    assert np.all(np.diff(c.kept) > 0)
    assert np.all(np.diff(c.time_s) > 0)
    assert t.min() <= c.time_s.min() and c.time_s.max() <= t.max()
    assert c.row_time_s.size == t.size
    assert np.all(np.diff(c.row_time_s) >= 0)
    np.testing.assert_array_equal(c.row_time_s[c.kept], c.time_s)
    assert c.kept.size + c.n_dropped == t.size
