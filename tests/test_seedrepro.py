"""Tests of the seed's reproductions (pipeline/seedrepro/): DTW family, align_xcorr, MDTW sync."""

import logging
import tracemalloc

import numpy as np
import pytest
from numba.core import caching
from scipy import signal

from pipeline.seedrepro import dtw as warping
from pipeline.seedrepro import dtw_kernels, xcorr
from pipeline.seedrepro.mdtw_offsets import mdtw_clock_offsets
from pipeline.timebase import clock_offsets, correlation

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


@pytest.mark.parametrize("method", warping.DTW_METHODS)
def test_dtw_of_identical_signals_is_the_diagonal(method):
    x = smooth_noise(300, np.random.default_rng(1))
    path = warping.dtw(x, x, method=method, window_samples=20)
    np.testing.assert_array_equal(path.i, np.arange(300))
    np.testing.assert_array_equal(path.j, np.arange(300))
    assert path.warping_amount == 0.5
    assert warping.warping_amount(path) == 0.5
    assert path.cost == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("method", warping.DTW_METHODS)
@pytest.mark.parametrize(("n", "m", "w"), [(23, 23, None), (23, 23, 3), (19, 31, 7), (33, 20, 5)])
def test_vectorised_recurrence_matches_naive_reference(method, n, m, w):
    rng = np.random.default_rng(n * 100 + m)
    x, y = rng.standard_normal(n), rng.standard_normal(m)
    cost, ref_path, c = naive_dtw(x, y, method, w)
    path = warping.dtw(x, y, method=method, window_samples=w)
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
    path = warping.dtw(x, y, method=lambda i, j: (x[i] - y[j]) ** 2, window_samples=None)
    # Same programme with the squared difference written as a full matrix.
    c = (x[:, None] - y[None, :]) ** 2
    acc = np.full((16, 19), np.inf)
    acc[0, 0] = 0.0
    for a in range(15):
        for b in range(18):
            acc[a + 1, b + 1] = c[a, b] + min(acc[a, b], acc[a, b + 1], acc[a + 1, b])
    assert path.cost == pytest.approx(acc[-1, -1], rel=1e-12)


def test_band_limits_the_path_and_matches_sakoe_chiba_for_equal_lengths():
    lo, hi = warping.sakoe_chiba_band(50, 50, 4)
    i = np.arange(50)
    np.testing.assert_array_equal(lo, np.maximum(0, i - 4))
    np.testing.assert_array_equal(hi, np.minimum(49, i + 4))
    rng = np.random.default_rng(7)
    x = smooth_noise(400, rng)
    y = np.roll(x, 30)  # a shift far larger than the band
    for n_y, w in ((400, 6), (430, 9)):
        yy = np.interp(np.linspace(0, 399, n_y), np.arange(400), y)
        path = warping.dtw(x, yy, method="dtw", window_samples=w)
        slope = (n_y - 1) / 399
        assert np.max(np.abs(path.j - path.i * slope)) <= w + 1e-9
        free = warping.dtw(x, yy, method="dtw", window_samples=None)
        assert np.max(np.abs(free.j - free.i * slope)) > w  # the band did bind


def test_band_too_narrow_for_the_lengths_is_a_value_error():
    with pytest.raises(ValueError, match="window_samples"):
        warping.sakoe_chiba_band(100, 400, 1)
    with pytest.raises(ValueError, match="method"):
        warping.dtw(np.arange(10.0), np.arange(10.0), method="fastdtw")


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
    path = warping.dtw(truth, record, method=method, window_samples=100)
    expected_i = tau[path.j] * fs
    inner = (path.j > 20) & (path.j < tau.size - 20)
    assert np.max(np.abs(path.i[inner] - expected_i[inner])) <= 2.0
    back = warping.warp_to(truth, record, path)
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
        path = warping.dtw(x, y, method="mdtw", window_samples=w)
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
    path = warping.WarpingPath(np.arange(10), np.arange(10), 0.0, 10, 10)
    out = warping.warp_to(x, y, path)
    assert np.isnan(out[2]) and np.allclose(np.delete(out, 2), np.delete(x, 2))
    many = warping.WarpingPath(np.array([0, 1, 1, 1, 2]), np.array([0, 1, 2, 3, 4]), 0.0, 3, 5)
    np.testing.assert_allclose(warping.warp_to(x[:3], y[:5], many), [0.0, 2.0, 4.0])


def test_kernels_compile_uncached_with_one_warning_when_no_cache_dir_is_writable(
    monkeypatch, caplog
):
    # numba raises RuntimeError when neither the package's __pycache__ nor the
    # user's cache directory is writable (a read-only image): no locator is left.
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    monkeypatch.setattr(dtw_kernels, "UNCACHED", [])

    def twice(v):
        return 2.0 * v

    def thrice(v):
        return 3.0 * v

    with caplog.at_level(logging.WARNING, logger="pipeline.seedrepro.dtw_kernels"):
        f, g = dtw_kernels.compiled(twice), dtw_kernels.compiled(thrice)
    assert (f(1.5), g(1.5)) == (3.0, 4.5)
    assert dtw_kernels.UNCACHED == ["twice", "thrice"]
    assert len(caplog.records) == 1 and "not cached" in caplog.text


def test_dtw_tolerates_gaps_without_detouring():
    rng = np.random.default_rng(2)
    x = smooth_noise(1000, rng)
    y = x.copy()
    y[400:450] = np.nan  # a freeze
    path = warping.dtw(x, y, method="mdtw", window_samples=50)
    assert np.max(np.abs(path.i - path.j)) <= 2


def test_keogh_derivative_of_a_quadratic_is_exact_inside():
    x = np.arange(10.0) ** 2
    d = warping.keogh_derivative(x)
    # ((x_i - x_{i-1}) + (x_{i+1} - x_{i-1}) / 2) / 2 = 2 i - 1/2 for x = i^2.
    np.testing.assert_allclose(d[1:-1], 2 * np.arange(1, 9) - 0.5)
    assert d[0] == d[1] and d[-1] == d[-2]


# --------------------------------------------------------------------------
# Cross-correlation alignment with duration scaling
# --------------------------------------------------------------------------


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
    out = xcorr.align_xcorr(records, fs=fs, max_lag_s=3.0)
    assert out.benchmark == 1
    assert out.scale[0] == pytest.approx(1 / 1.04, rel=0.01)
    assert out.scale[2] == pytest.approx(1 / 0.97, rel=0.01)
    for k in (0, 2):
        ok = ~np.isnan(out.aligned[k])
        r = np.corrcoef(out.aligned[k][ok], clean[ok])[0, 1]
        assert r > 0.97
        # without the scaling the records stay poorly aligned far from the onset
    unscaled = xcorr.align_xcorr(records, fs=fs, max_lag_s=3.0, scale_duration=False)
    ok = ~np.isnan(unscaled.aligned[0])
    assert np.corrcoef(unscaled.aligned[0][ok], clean[ok])[0, 1] < 0.9


def test_shaking_duration_of_a_box_is_its_fractiles():
    x = np.zeros(1000)
    x[200:600] = 1.0
    start, end = xcorr.shaking_duration(x, fs=100.0)
    assert start == pytest.approx(2.0 + 0.05 * 4.0, abs=0.011)
    assert end == pytest.approx(2.0 + 0.95 * 4.0, abs=0.011)


def test_inputs_are_not_mutated_and_bad_input_raises():
    rng = np.random.default_rng(0)
    x = smooth_noise(500, rng)
    x[10] = np.nan
    keep = x.copy()
    correlation.xcorr_lag(x, x, fs=50.0, band_hz=(0.5, 5.0), n_segments=4)
    warping.dtw(x, x, window_samples=10)
    xcorr.stretch(x, 1.1, fs=50.0)
    np.testing.assert_array_equal(x, keep)
    with pytest.raises(ValueError, match="fs"):
        correlation.xcorr_lag(x, x, fs=0.0)
    with pytest.raises(ValueError, match="floors"):
        clock_offsets.estimate_clock_offsets([x, x], [0], 50.0)
    with pytest.raises(ValueError, match="infinite"):
        warping.dtw(np.array([1.0, np.inf, 2.0]), x)


# --------------------------------------------------------------------------
# MDTW as the building's clock-offset estimator (seed Ch. 5, step 2)
# --------------------------------------------------------------------------


def test_mdtw_clock_offsets_recover_known_offsets_of_shifted_records():
    # Two floors, four phones each, one motion per floor; phone 2 is 0.8 s off its
    # NTP time, phone 5 has a freeze and a stretch flagged as sliding.
    fs = 100.0
    rng = np.random.default_rng(31)
    n = 5000
    t_ext = (np.arange(n + 400) - 200) / fs
    envelope = np.exp(-(((t_ext - 25.0) / 10.0) ** 2))
    offsets = np.array([0.012, -0.025, 0.8, 0.004, -0.01, 0.018, 0.0, -0.03])
    floors = [0, 0, 0, 0, 1, 1, 1, 1]
    starts = rng.uniform(-0.2, 0.2, offsets.size)
    motions = [smooth_noise(n + 400, rng, cutoff=0.08) * envelope for _ in range(2)]
    records, weights = [], []
    for p, off in enumerate(offsets):
        # sample k at phone time starts[p] + k / fs = true time + off
        true_k = np.arange(n) + (starts[p] - off) * fs
        rec = np.interp(true_k, np.arange(n + 400) - 200, motions[floors[p]])
        rec = rec + 0.02 * np.std(rec) * rng.standard_normal(n)
        w = np.ones(n)
        if p == 5:
            rec[1500:1560] = np.nan
            rec[2600:2900] = 5 * rng.standard_normal(300)
            w[2600:2900] = 0.0
        records.append(rec)
        weights.append(w)
    est = mdtw_clock_offsets(records, floors, fs, weights=weights, start_s=starts)
    assert isinstance(est, clock_offsets.ClockOffsets)
    assert est.offset_s.shape == (8,) and est.covariance_s2.shape == (8, 8)
    for f in (0, 1):
        on = np.array(floors) == f
        rel = est.offset_s[on] - offsets[on]
        # within a floor the offsets are recovered to about a sample (the path is integer)
        assert np.max(np.abs(rel - np.median(rel))) < 0.011, rel
    assert list(np.flatnonzero(~est.clock_trusted)) == [2]
    assert est.offset_s[2] == pytest.approx(0.8, abs=0.03)
    assert np.all(est.linked) and est.floor_lag_s == {}
    assert np.all(np.abs(est.offset_s - offsets) < 4 * est.sd_s + 0.011)
