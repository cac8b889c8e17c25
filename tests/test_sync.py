"""Tests of step 2, synchronisation (pipeline/sync.py, seed §5.2.2)."""

import logging
import tracemalloc

import numpy as np
import pytest
from numba.core import caching
from scipy import signal

from pipeline import _dtw_kernels, sync

# --------------------------------------------------------------------------
# Helpers: smooth random signals and an independent O(n m) DTW reference
# --------------------------------------------------------------------------


def smooth_noise(n: int, rng: np.random.Generator, cutoff: float = 0.05) -> np.ndarray:
    """Low-passed white noise (cutoff as a fraction of the sampling rate)."""
    sos = signal.butter(4, cutoff * 2, output="sos")
    return signal.sosfiltfilt(sos, rng.standard_normal(n + 200))[100:-100]


def reference_derivative(x: np.ndarray) -> np.ndarray:
    # Keogh & Pazzani 2001, Eq. 2, written out independently of the module.
    d = np.zeros_like(x)
    for i in range(1, x.size - 1):
        d[i] = ((x[i] - x[i - 1]) + (x[i + 1] - x[i - 1]) / 2) / 2
    d[0], d[-1] = d[1], d[-2]
    return d


def naive_dtw(x, y, method, w):
    """Full-matrix DTW: (cost, path, cost matrix) with the band |j - i (m-1)/(n-1)| <= w."""
    n, m = x.size, y.size
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    band = np.ones((n, m), bool) if w is None else np.abs(j - i * (m - 1) / (n - 1)) <= w + 1e-9
    e = np.abs(x[:, None] - y[None, :])
    d = (reference_derivative(x)[:, None] - reference_derivative(y)[None, :]) ** 2
    e, d = e / e[band].mean(), d / d[band].mean()
    c = {"dtw": e, "ddtw": d, "adtw": e + d, "mdtw": e * d}[method]
    acc = np.full((n, m), np.inf)
    for a in range(n):
        for b in range(m):
            if not band[a, b]:
                continue
            if a == 0 and b == 0:
                acc[a, b] = c[a, b]
                continue
            best = min(
                acc[a - 1, b - 1] if a and b else np.inf,
                acc[a - 1, b] if a else np.inf,
                acc[a, b - 1] if b else np.inf,
            )
            acc[a, b] = c[a, b] + best
    # Backtrack with the same tie order (diagonal, then vertical, then left).
    path = [(n - 1, m - 1)]
    a, b = n - 1, m - 1
    while (a, b) != (0, 0):
        options = [
            (acc[a - 1, b - 1] if a and b else np.inf, (a - 1, b - 1)),
            (acc[a - 1, b] if a else np.inf, (a - 1, b)),
            (acc[a, b - 1] if b else np.inf, (a, b - 1)),
        ]
        a, b = min(options, key=lambda o: o[0])[1]
        path.append((a, b))
    return acc[-1, -1], np.array(path[::-1]), c


# --------------------------------------------------------------------------
# DTW
# --------------------------------------------------------------------------


@pytest.mark.parametrize("method", sync.DTW_METHODS)
def test_dtw_of_identical_signals_is_the_diagonal(method):
    x = smooth_noise(300, np.random.default_rng(1))
    path = sync.dtw(x, x, method=method, window_samples=20)
    np.testing.assert_array_equal(path.i, np.arange(300))
    np.testing.assert_array_equal(path.j, np.arange(300))
    assert path.warping_amount == 0.5
    assert sync.warping_amount(path) == 0.5
    assert path.cost == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("method", sync.DTW_METHODS)
@pytest.mark.parametrize(("n", "m", "w"), [(23, 23, None), (23, 23, 3), (19, 31, 7), (33, 20, 5)])
def test_vectorised_recurrence_matches_naive_reference(method, n, m, w):
    rng = np.random.default_rng(n * 100 + m)
    x, y = rng.standard_normal(n), rng.standard_normal(m)
    cost, ref_path, c = naive_dtw(x, y, method, w)
    path = sync.dtw(x, y, method=method, window_samples=w)
    assert path.cost == pytest.approx(cost, rel=1e-10)
    assert c[path.i, path.j].sum() == pytest.approx(cost, rel=1e-10)
    steps = np.diff(np.column_stack([path.i, path.j]), axis=0)
    assert set(map(tuple, steps)) <= {(1, 1), (1, 0), (0, 1)}
    if method != "ddtw":
        # DDTW has exact ties (the end derivatives copy their neighbours), where
        # either optimal path is right; elsewhere the optimum is unique.
        np.testing.assert_array_equal(np.column_stack([path.i, path.j]), ref_path)


def test_callable_local_cost_is_used():
    rng = np.random.default_rng(3)
    x, y = rng.standard_normal(15), rng.standard_normal(18)
    path = sync.dtw(x, y, method=lambda i, j: (x[i] - y[j]) ** 2, window_samples=None)
    # Same programme with the squared difference written as a full matrix.
    c = (x[:, None] - y[None, :]) ** 2
    acc = np.full((16, 19), np.inf)
    acc[0, 0] = 0.0
    for a in range(15):
        for b in range(18):
            acc[a + 1, b + 1] = c[a, b] + min(acc[a, b], acc[a, b + 1], acc[a + 1, b])
    assert path.cost == pytest.approx(acc[-1, -1], rel=1e-12)


def test_band_limits_the_path_and_matches_sakoe_chiba_for_equal_lengths():
    lo, hi = sync.sakoe_chiba_band(50, 50, 4)
    i = np.arange(50)
    np.testing.assert_array_equal(lo, np.maximum(0, i - 4))
    np.testing.assert_array_equal(hi, np.minimum(49, i + 4))
    rng = np.random.default_rng(7)
    x = smooth_noise(400, rng)
    y = np.roll(x, 30)  # a shift far larger than the band
    for n_y, w in ((400, 6), (430, 9)):
        yy = np.interp(np.linspace(0, 399, n_y), np.arange(400), y)
        path = sync.dtw(x, yy, method="dtw", window_samples=w)
        slope = (n_y - 1) / 399
        assert np.max(np.abs(path.j - path.i * slope)) <= w + 1e-9
        free = sync.dtw(x, yy, method="dtw", window_samples=None)
        assert np.max(np.abs(free.j - free.i * slope)) > w  # the band did bind


def test_band_too_narrow_for_the_lengths_is_a_value_error():
    with pytest.raises(ValueError, match="window_samples"):
        sync.sakoe_chiba_band(100, 400, 1)
    with pytest.raises(ValueError, match="method"):
        sync.dtw(np.arange(10.0), np.arange(10.0), method="fastdtw")


@pytest.mark.parametrize("method", ["dtw", "mdtw"])
def test_dtw_recovers_a_known_time_warp(method):
    fs = 100.0
    rng = np.random.default_rng(11)
    t = np.arange(3000) / fs
    truth = smooth_noise(3000, rng, cutoff=0.04)
    # Record time runs 6 % slow between 8 and 18 s (a resampled segment), then
    # catches up: record(t) = truth(tau(t)).
    rate = np.where((t > 8) & (t < 18), 0.94, 1.0)
    tau = np.concatenate(([0.0], np.cumsum(rate[:-1]) / fs))
    record = np.interp(tau, t, truth)
    path = sync.dtw(truth, record, method=method, window_samples=100)
    expected_i = tau[path.j] * fs
    inner = (path.j > 20) & (path.j < tau.size - 20)
    assert np.max(np.abs(path.i[inner] - expected_i[inner])) <= 2.0
    back = sync.warp_to(truth, record, path)
    valid = t < tau[-1] - 0.2
    assert np.sqrt(np.nanmean((back[valid] - truth[valid]) ** 2)) < 0.1 * np.std(truth)


def test_dtw_memory_stays_in_the_band():
    n = 12_000
    w = 200
    rng = np.random.default_rng(5)
    x = smooth_noise(n, rng)
    y = x + 0.05 * rng.standard_normal(n)
    tracemalloc.start()
    try:
        path = sync.dtw(x, y, method="mdtw", window_samples=w)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # int8 back-pointers for the band plus a working set of a few blocks of
    # 256 rows x (2w + 2) float64 cells and the path: about 5 MB + 10 MB here.
    # Any n x m array would be >= n * m bytes = 144 MB (int8), 1.15 GB (float).
    bound = n * (2 * w + 2) + 20 * 256 * (2 * w + 2) * 8 + 2 * (2 * n) * 8 * 4
    assert peak < bound < n * n
    assert (path.i[0], path.j[0], path.i[-1], path.j[-1]) == (0, 0, n - 1, n - 1)


def test_warp_to_ignores_absent_samples():
    x = np.arange(10.0)
    y = np.array([0.0, 1.0, np.nan, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
    path = sync.WarpingPath(np.arange(10), np.arange(10), 0.0, 10, 10)
    out = sync.warp_to(x, y, path)
    assert np.isnan(out[2]) and np.allclose(np.delete(out, 2), np.delete(x, 2))
    many = sync.WarpingPath(np.array([0, 1, 1, 1, 2]), np.array([0, 1, 2, 3, 4]), 0.0, 3, 5)
    np.testing.assert_allclose(sync.warp_to(x[:3], y[:5], many), [0.0, 2.0, 4.0])


def test_kernels_compile_uncached_with_one_warning_when_no_cache_dir_is_writable(
    monkeypatch, caplog
):
    # numba raises RuntimeError when neither the package's __pycache__ nor the
    # user's cache directory is writable (a read-only image): no locator is left.
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    monkeypatch.setattr(_dtw_kernels, "UNCACHED", [])

    def twice(v):
        return 2.0 * v

    def thrice(v):
        return 3.0 * v

    with caplog.at_level(logging.WARNING, logger="pipeline._dtw_kernels"):
        f, g = _dtw_kernels._compiled(twice), _dtw_kernels._compiled(thrice)
    assert (f(1.5), g(1.5)) == (3.0, 4.5)
    assert _dtw_kernels.UNCACHED == ["twice", "thrice"]
    assert len(caplog.records) == 1 and "not cached" in caplog.text


def test_dtw_tolerates_gaps_without_detouring():
    rng = np.random.default_rng(2)
    x = smooth_noise(1000, rng)
    y = x.copy()
    y[400:450] = np.nan  # a freeze
    path = sync.dtw(x, y, method="mdtw", window_samples=50)
    assert np.max(np.abs(path.i - path.j)) <= 2


def test_keogh_derivative_of_a_quadratic_is_exact_inside():
    x = np.arange(10.0) ** 2
    d = sync.keogh_derivative(x)
    # ((x_i - x_{i-1}) + (x_{i+1} - x_{i-1}) / 2) / 2 = 2 i - 1/2 for x = i^2.
    np.testing.assert_allclose(d[1:-1], 2 * np.arange(1, 9) - 0.5)
    assert d[0] == d[1] and d[-1] == d[-2]


# --------------------------------------------------------------------------
# Cross-correlation and duration scaling
# --------------------------------------------------------------------------


def test_xcorr_recovers_integer_and_fractional_shifts_with_gaps():
    fs = 100.0
    rng = np.random.default_rng(4)
    base = smooth_noise(4000, rng, cutoff=0.05)
    record = np.roll(base, 37)
    # The masked overlap makes the peak a hair asymmetric: 1e-4 s is 0.01 sample.
    assert sync.xcorr_lag(base, record, fs=fs, max_lag_s=1.0).lag_s == pytest.approx(0.37, abs=1e-4)
    # Fractional: 12.3 samples late, with a gap and a masked stretch of junk.
    t = np.arange(4000)
    late = np.interp(t - 12.3, t, base)
    late[1000:1100] = np.nan
    weight = np.ones(4000)
    late[2000:2300] = rng.standard_normal(300) * 10
    weight[2000:2300] = 0.0
    est = sync.xcorr_lag(base, late, fs=fs, max_lag_s=1.0, record_weight=weight, n_segments=8)
    assert est.lag_s == pytest.approx(0.123, abs=0.002)
    assert est.correlation > 0.99
    assert 0 < est.sd_s < 0.002
    back = sync.shift(late, est.lag_s, fs=fs)
    ok = ~np.isnan(back) & (sync.shift(weight, est.lag_s, fs=fs) == 1.0)
    ok[:50] = ok[-50:] = False
    assert 500 <= np.count_nonzero(~ok) < 520  # the gap, the junk and the ends
    assert np.sqrt(np.mean((back[ok] - base[ok]) ** 2)) < 0.03 * np.std(base)


def test_masked_xcorr_is_one_at_the_true_lag_despite_nan():
    rng = np.random.default_rng(8)
    x = smooth_noise(1000, rng)
    y = np.roll(x, -5)
    y[:20] = np.nan
    lags, ncc = sync.masked_xcorr(x, y, fs=1.0, max_lag_s=10)
    assert lags[np.argmax(ncc)] == -5
    assert np.max(ncc) == pytest.approx(1.0, abs=1e-6)


def test_align_xcorr_picks_the_benchmark_and_scales_duration():
    fs = 100.0
    rng = np.random.default_rng(9)
    t = np.arange(6000) / fs
    envelope = np.exp(-(((t - 25) / 6) ** 2))
    carrier = smooth_noise(6000, rng, cutoff=0.05)
    carrier /= np.std(carrier)
    truth = envelope * carrier
    clean = truth + 0.01 * rng.standard_normal(6000)

    def warped(scale, lag_s, noise):
        # record(t) = truth(5 + (t - 5 - lag) / scale): shaking lasts `scale` times longer.
        src = 5 + (t - 5 - lag_s) / scale
        return np.interp(src, t, truth) + noise * rng.standard_normal(6000)

    records = [warped(1.04, 0.3, 0.02), clean, warped(0.97, -0.2, 0.02), warped(1.0, 0.1, 0.5)]
    out = sync.align_xcorr(records, fs=fs, max_lag_s=3.0)
    assert out.benchmark == 1
    assert out.scale[0] == pytest.approx(1 / 1.04, rel=0.01)
    assert out.scale[2] == pytest.approx(1 / 0.97, rel=0.01)
    for k in (0, 2):
        ok = ~np.isnan(out.aligned[k])
        r = np.corrcoef(out.aligned[k][ok], clean[ok])[0, 1]
        assert r > 0.97
        # without the scaling the records stay poorly aligned far from the onset
    unscaled = sync.align_xcorr(records, fs=fs, max_lag_s=3.0, scale_duration=False)
    ok = ~np.isnan(unscaled.aligned[0])
    assert np.corrcoef(unscaled.aligned[0][ok], clean[ok])[0, 1] < 0.9


def test_shaking_duration_of_a_box_is_its_fractiles():
    x = np.zeros(1000)
    x[200:600] = 1.0
    start, end = sync.shaking_duration(x, fs=100.0)
    assert start == pytest.approx(2.0 + 0.05 * 4.0, abs=0.011)
    assert end == pytest.approx(2.0 + 0.95 * 4.0, abs=0.011)


def test_inputs_are_not_mutated_and_bad_input_raises():
    rng = np.random.default_rng(0)
    x = smooth_noise(500, rng)
    x[10] = np.nan
    keep = x.copy()
    sync.xcorr_lag(x, x, fs=50.0, band_hz=(0.5, 5.0), n_segments=4)
    sync.dtw(x, x, window_samples=10)
    sync.stretch(x, 1.1, fs=50.0)
    np.testing.assert_array_equal(x, keep)
    with pytest.raises(ValueError, match="fs"):
        sync.xcorr_lag(x, x, fs=0.0)
    with pytest.raises(ValueError, match="floors"):
        sync.estimate_clock_offsets([x, x], [0], 50.0)
    with pytest.raises(ValueError, match="infinite"):
        sync.dtw(np.array([1.0, np.inf, 2.0]), x)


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
    est = sync.estimate_clock_offsets(records, [1, 1, 1, 1], fs, weights=weights)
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
    est = sync.estimate_clock_offsets(records, floors, fs)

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
    within = [sync._Obs({0: 1.0, 1: -1.0}, 0.0, 0.001),
              sync._Obs({2: 1.0, 3: -1.0}, 0.0, 0.001),
              sync._Obs({4: 1.0, 5: -1.0}, 0.0, 0.001)]  # fmt: skip

    def floor_lag(f, g, value):  # mean offset of floor f minus that of floor g
        return sync._Obs({f[0]: 0.5, f[1]: 0.5, **{p: -1.0 / len(g) for p in g}}, value, 0.003)

    a, b, c, d = (0, 1), (2, 3), (4, 5), (6,)
    cross = [
        floor_lag(a, b, 0.0),
        floor_lag(b, c, 0.2),  # a model failure: contradicts four agreeing clocks
        floor_lag(a, c, 0.0),
        floor_lag(c, d, -0.7),  # true: the lone phone's clock is the one that is off
    ]
    notes: list[str] = []
    kept = sync._checked_against_clocks(7, within, cross, 0.02, 0.1, 1.0, notes,
                                        relative_to_mean=False)  # fmt: skip
    assert [o.value for o in kept] == [0.0, 0.0, -0.7]
    assert any("dropped" in n for n in notes)
    offset, _, trusted = sync._solve_with_clock_prior(7, within + kept, 0.02, 0.1, 1.0)
    np.testing.assert_allclose(offset[:6], 0.0, atol=0.003)
    assert abs(offset[6] - 0.7) < 0.005 and not trusted[6]


def test_floor_lags_scattering_beyond_their_sd_widen_the_screen():
    rng = np.random.default_rng(0)
    n_fl = 8
    phones = [(2 * f, 2 * f + 1) for f in range(n_fl)]
    within = [sync._Obs({p: 1.0, q: -1.0}, 0.0, 0.001) for p, q in phones]
    # Fine-step observations (each floor against the mean of all) claim 2 ms but scatter
    # 50 ms, well beyond what two 20 ms clocks per floor (14 ms) can tell apart.
    errors = rng.normal(0.0, 0.05, n_fl)
    cross = []
    for f, (p, q) in enumerate(phones):
        coef = {k: -0.5 / n_fl for pair in phones for k in pair}
        coef[p] += 0.5
        coef[q] += 0.5
        cross.append(sync._Obs(coef, float(errors[f] - errors.mean()), 0.002))
    kept = sync._checked_against_clocks(2 * n_fl, within, cross, 0.02, 0.1, 1.0, [],
                                        relative_to_mean=True)  # fmt: skip
    assert len(kept) >= n_fl - 1
    assert all(o.sd == 0.002 for o in kept)  # the spread widens the screen, not the sd
