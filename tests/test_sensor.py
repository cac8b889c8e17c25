"""Tests of the phone accelerometer and clock model (clients/sim/sensor.py)."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from clients.sim.sensor import (
    CATALOGUE,
    GALAXY_S5_EQ_3_11,
    ClockErrors,
    SensorErrors,
    TimingModel,
    draw_clock_errors,
    draw_sensor_errors,
    phone_model,
    record_phone,
    write_contract_csv,
)
from pipeline.contract import CSV_HEADER
from pipeline.units import MILLI_G_TO_M_S2, STANDARD_GRAVITY_M_S2

FS_TRUTH_HZ = 1000.0
EPOCH_S = 1_767_225_600.0


def flat_phone(duration_s: float, fs: float = FS_TRUTH_HZ) -> tuple[np.ndarray, np.ndarray]:
    """A phone lying flat and still: specific force (0, 0, +g)."""
    t = np.arange(round(duration_s * fs)) / fs
    acc = np.zeros((t.size, 3))
    acc[:, 2] = STANDARD_GRAVITY_M_S2
    return t, acc


def constant_truth(value_m_s2, duration_s: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(round(duration_s * FS_TRUTH_HZ)) / FS_TRUTH_HZ
    return t, np.tile(np.asarray(value_m_s2, dtype=float), (t.size, 1))


def noiseless(name: str):
    return dataclasses.replace(phone_model(name), noise_mean_square_mg2=0.0)


# ---------------------------------------------------------------- catalogue


def test_catalogue_matches_seed_table_4_1():
    expected = {  # rate Hz, MS noise, range m/s^2, resolution mm/s^2 (seed Table 4-1)
        "galaxy-s7": (200, 106.09, 19.6, 0.599),
        "galaxy-s5": (100, 416.16, 19.6, 0.599),
        "lg-g5": (100, 268.96, 156.9, 0.958),
        "nexus-6p": (100, 338.56, 156.9, 0.958),
        "nexus-5x": (100, 930.25, 39.2, 1.200),
    }
    assert set(CATALOGUE) == set(expected)
    for name, (rate, ms, rng_, res_mm) in expected.items():
        m = CATALOGUE[name]
        assert (m.name, m.rate_hz, m.noise_mean_square_mg2, m.range_m_s2) == (name, rate, ms, rng_)
        assert m.resolution_m_s2 == pytest.approx(res_mm * 1e-3, rel=1e-12)


def test_galaxy_s7_noise_rms_is_10_3_mg():
    rms = phone_model("galaxy-s7").noise_rms_m_s2
    assert rms / MILLI_G_TO_M_S2 == pytest.approx(10.3, rel=1e-12)
    assert rms == pytest.approx(0.1010085, rel=1e-6)


def test_unknown_model_names_itself_and_the_known_ones():
    with pytest.raises(ValueError, match=r"iphone-15.*galaxy-s5.*galaxy-s7.*nexus-5x"):
        phone_model("iphone-15")


# ------------------------------------------------------------ sensor errors


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_stationary_noise_rms_matches_catalogue(name):
    model = phone_model(name)
    t, acc = flat_phone(60.0)
    rec = record_phone(
        t, acc, FS_TRUTH_HZ, model, 11, start_epoch_s=EPOCH_S, errors=SensorErrors.none()
    )
    measured = rec.acc_m_s2 - rec.acc_m_s2.mean(axis=0)
    rms = np.sqrt(np.mean(measured**2, axis=0))
    # Table 4-1 gives a mean square in mg^2; the RMS is its root.
    expected_rms = math.sqrt(model.noise_mean_square_mg2) * MILLI_G_TO_M_S2
    np.testing.assert_allclose(rms, expected_rms, rtol=0.05)
    # Calibrated and still, the mean is the specific force itself.
    np.testing.assert_allclose(
        rec.acc_m_s2.mean(axis=0),
        [0, 0, STANDARD_GRAVITY_M_S2],
        atol=4 * model.noise_rms_m_s2 / math.sqrt(rec.time_s.size),
    )


def test_measured_galaxy_s7_noise_is_10_3_mg():
    t, acc = flat_phone(60.0)
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        phone_model("galaxy-s7"),
        5,
        start_epoch_s=EPOCH_S,
        errors=SensorErrors.none(),
    )
    rms_mg = rec.acc_m_s2[:, 0].std() / MILLI_G_TO_M_S2
    assert 9.8 < rms_mg < 10.8


def test_bias_and_scale_follow_eq_3_2():
    model = noiseless("galaxy-s5")
    truth = np.array([0.5, -1.0, STANDARD_GRAVITY_M_S2])
    t, acc = constant_truth(truth)
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        model,
        3,
        start_epoch_s=EPOCH_S,
        errors=GALAXY_S5_EQ_3_11,
        timing=TimingModel.ideal(),
    )
    scale = np.array([0.015, 0.017, 0.011])
    bias = np.array([-0.102, 0.166, 0.145])
    expected = (1 + scale) * truth + bias  # seed Eq. 3-2, by hand
    half_step = model.resolution_m_s2 / 2 + 1e-12
    assert np.all(np.abs(rec.acc_m_s2 - expected) <= half_step)
    # (1 + S)(a + B) differs by S*B, several quantisation steps: order matters.
    assert np.all(np.abs((1 + scale) * (truth + bias) - expected)[1:] > 4 * half_step)
    # seed Eq. 3-12 undoes it.
    recovered = GALAXY_S5_EQ_3_11.calibrate(rec.acc_m_s2)
    assert np.all(np.abs(recovered - truth) <= model.resolution_m_s2)


def test_drawn_errors_have_seed_eq_3_11_magnitudes():
    rng = np.random.default_rng(0)
    draws = [draw_sensor_errors(rng) for _ in range(400)]
    bias = np.abs(np.array([d.bias_m_s2 for d in draws]))
    scale = np.abs(np.array([d.scale for d in draws]))
    assert bias.min() >= 0.08 and bias.max() <= 0.18
    assert scale.min() >= 0.008 and scale.max() <= 0.022
    signs = np.sign(np.array([d.bias_m_s2 for d in draws]))
    assert 0.4 < np.mean(signs > 0) < 0.6


@pytest.mark.parametrize("name", ["galaxy-s7", "nexus-5x"])
def test_readings_are_multiples_of_the_resolution(name):
    model = phone_model(name)
    t, acc = flat_phone(20.0)
    acc[:, 0] += 0.7 * np.sin(2 * np.pi * 1.3 * t)
    rec = record_phone(t, acc, FS_TRUTH_HZ, model, 8, start_epoch_s=EPOCH_S)
    steps = rec.acc_m_s2 / model.resolution_m_s2
    assert np.max(np.abs(steps - np.round(steps))) < 1e-6
    assert len(np.unique(rec.acc_m_s2[:, 0])) > 100  # really varying, not one constant


def test_clipping_at_range():
    s7 = noiseless("galaxy-s7")
    t, acc = constant_truth([30.0, -30.0, STANDARD_GRAVITY_M_S2])
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        s7,
        1,
        start_epoch_s=EPOCH_S,
        errors=SensorErrors.none(),
        timing=TimingModel.ideal(),
    )
    assert np.all(np.abs(rec.acc_m_s2) <= s7.range_m_s2)
    assert np.all(rec.acc_m_s2[:, 0] > s7.range_m_s2 - s7.resolution_m_s2)
    assert np.all(rec.acc_m_s2[:, 1] < -s7.range_m_s2 + s7.resolution_m_s2)
    # A phone with a wider range is not clipped by the same motion.
    g5 = noiseless("lg-g5")
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        g5,
        1,
        start_epoch_s=EPOCH_S,
        errors=SensorErrors.none(),
        timing=TimingModel.ideal(),
    )
    assert np.all(np.abs(rec.acc_m_s2[:, :2] - [30.0, -30.0]) <= g5.resolution_m_s2)


def test_anti_alias_filter_removes_content_above_nyquist():
    model = noiseless("galaxy-s7")  # Nyquist 100 Hz, filter at 80 Hz
    fs = 4000.0
    t = np.arange(round(5.0 * fs)) / fs
    kwargs = dict(start_epoch_s=EPOCH_S, errors=SensorErrors.none(), timing=TimingModel.ideal())
    amplitudes = {}
    for f_hz in (5.0, 330.0):
        acc = np.zeros((t.size, 3))
        acc[:, 0] = np.sin(2 * np.pi * f_hz * t)
        rec = record_phone(t, acc, fs, model, 2, **kwargs)
        settled = rec.true_time_s > 0.5
        amplitudes[f_hz] = math.sqrt(2) * rec.acc_m_s2[settled, 0].std()
    assert amplitudes[5.0] == pytest.approx(1.0, abs=0.01)
    # Unfiltered, 330 Hz sampled at 200 Hz would alias to 70 Hz at full amplitude.
    assert amplitudes[330.0] < 0.01


# ------------------------------------------------------------------- timing


def test_ideal_timing_is_the_nominal_grid_on_a_true_clock():
    t, acc = flat_phone(10.0)
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        phone_model("galaxy-s7"),
        4,
        start_epoch_s=EPOCH_S,
        timing=TimingModel.ideal(),
    )
    np.testing.assert_allclose(np.diff(rec.true_time_s), 0.005, atol=1e-9)
    np.testing.assert_allclose(rec.time_s - EPOCH_S, rec.true_time_s, atol=1e-6)
    assert rec.n_lost == 0 and rec.freezes_s.shape == (0, 2)


def test_delivered_rate_is_near_nominal():
    t, acc = flat_phone(60.0)
    for name in ("galaxy-s7", "nexus-6p"):
        model = phone_model(name)
        for timing, tol in (
            (dataclasses.replace(TimingModel(), freeze_rate_hz=0.0), 0.01),
            (TimingModel(), 0.03),
        ):
            rec = record_phone(t, acc, FS_TRUTH_HZ, model, 21, start_epoch_s=EPOCH_S, timing=timing)
            rate = (rec.time_s.size - 1) / (rec.time_s[-1] - rec.time_s[0])
            assert rate == pytest.approx(model.rate_hz, rel=tol)
            assert np.all(np.diff(rec.true_time_s) > 0)


def test_freezes_lose_samples_then_burst():
    model = phone_model("galaxy-s7")
    period = 1 / model.rate_hz
    timing = dataclasses.replace(
        TimingModel(),
        freeze_rate_hz=0.3,
        freeze_min_s=0.2,
        freeze_max_s=0.6,
        duplicate_prob=0,
        backwards_prob=0,
    )
    t, acc = flat_phone(60.0)
    rec = record_phone(t, acc, FS_TRUTH_HZ, model, 9, start_epoch_s=EPOCH_S, timing=timing)
    assert rec.freezes_s.shape[0] >= 5
    assert rec.n_lost > 0
    # Every measured instant is either delivered or counted as lost.
    measured = (t[-1] - t[0]) / rec.sample_period_s
    assert abs(rec.time_s.size + rec.n_lost - measured) <= 1.5
    # Nothing measured in a freeze's older part (beyond the FIFO) was delivered ...
    for start, end in rec.freezes_s:
        old = (rec.true_time_s >= start) & (rec.true_time_s < end - timing.fifo_capacity_s)
        assert not np.any(old)
    # ... so true time has holes, and stamps show pauses then compressed bursts.
    assert np.sum(np.diff(rec.true_time_s) > 0.1) >= rec.freezes_s.shape[0] - 1
    d_stamp = np.diff(rec.time_s)
    assert np.sum(d_stamp > 0.15) >= rec.freezes_s.shape[0] - 1
    compressed = d_stamp < 0.3 * period
    assert np.sum(compressed) > 10 * rec.freezes_s.shape[0]
    assert np.all(d_stamp > 0)


def test_glitches_appear_only_when_enabled():
    model = phone_model("galaxy-s7")
    t, acc = flat_phone(60.0)
    on = dataclasses.replace(TimingModel(), duplicate_prob=0.005, backwards_prob=0.005)
    rec = record_phone(t, acc, FS_TRUTH_HZ, model, 13, start_epoch_s=EPOCH_S, timing=on)
    d = np.diff(rec.time_s)
    expected = 0.005 * rec.time_s.size  # about 60 each
    assert np.count_nonzero(d == 0) == rec.n_duplicate_stamps
    assert np.count_nonzero(d < 0) == rec.n_backwards_stamps
    assert 0.5 * expected < rec.n_duplicate_stamps < 1.5 * expected
    assert 0.5 * expected < rec.n_backwards_stamps < 1.5 * expected
    # True time is untouched by stamp glitches.
    assert np.all(np.diff(rec.true_time_s) > 0)

    off = dataclasses.replace(TimingModel(), duplicate_prob=0.0, backwards_prob=0.0)
    rec = record_phone(t, acc, FS_TRUTH_HZ, model, 13, start_epoch_s=EPOCH_S, timing=off)
    assert rec.n_duplicate_stamps == rec.n_backwards_stamps == 0
    # Strictly increasing even at the CSV's 1 us resolution.
    assert np.all(np.diff(np.round(rec.time_s - EPOCH_S, 6)) > 0)


def test_clock_offsets_follow_the_mixture():
    rng = np.random.default_rng(2024)
    draws = [draw_clock_errors(rng) for _ in range(20000)]
    offset = np.array([c.offset_s for c in draws])
    ppm = np.array([c.rate_ppm for c in draws])
    # 90 % N(0, 20 ms) and 10 % U(-1 s, 1 s):
    assert np.max(np.abs(offset)) <= 1.0
    assert np.mean(np.abs(offset) > 0.1) == pytest.approx(0.1 * 0.9, abs=0.008)
    assert np.mean(np.abs(offset) < 0.02) == pytest.approx(0.9 * 0.6827 + 0.1 * 0.02, abs=0.015)
    assert np.mean(np.abs(offset) > 0.5) == pytest.approx(0.1 * 0.5, abs=0.006)
    assert np.std(ppm) == pytest.approx(20.0, rel=0.03)


def test_stamps_follow_the_phone_clock():
    clock = ClockErrors(offset_s=-0.731, rate_ppm=80.0)
    timing = dataclasses.replace(TimingModel.ideal(), clock_rate_sd_ppm=5.0)
    t, acc = flat_phone(100.0)
    rec = record_phone(
        t,
        acc,
        FS_TRUTH_HZ,
        phone_model("nexus-5x"),
        6,
        start_epoch_s=EPOCH_S,
        timing=timing,
        clock=clock,
    )
    expected = EPOCH_S - 0.731 + (1 + 80e-6) * rec.true_time_s
    np.testing.assert_allclose(rec.time_s, expected, rtol=0, atol=1e-6)
    assert rec.clock_offset_s == -0.731
    assert rec.truth_dict()["clock_rate_ppm"] == 80.0


# ------------------------------------------------------- determinism, input


def test_same_seed_same_recording_other_seed_differs():
    t, acc = flat_phone(20.0)
    acc[:, 0] += np.sin(2 * np.pi * 2 * t)
    model = phone_model("galaxy-s7")
    a = record_phone(t, acc, FS_TRUTH_HZ, model, np.random.default_rng(77), start_epoch_s=EPOCH_S)
    b = record_phone(t, acc, FS_TRUTH_HZ, model, np.random.default_rng(77), start_epoch_s=EPOCH_S)
    c = record_phone(t, acc, FS_TRUTH_HZ, model, np.random.default_rng(78), start_epoch_s=EPOCH_S)
    for field in ("time_s", "acc_m_s2", "true_time_s", "freezes_s"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.truth_dict() == b.truth_dict()
    assert a.clock_offset_s != c.clock_offset_s
    assert a.acc_m_s2.shape != c.acc_m_s2.shape or not np.array_equal(a.acc_m_s2, c.acc_m_s2)


def test_inputs_are_not_mutated():
    t, acc = flat_phone(5.0)
    t0, acc0 = t.copy(), acc.copy()
    record_phone(t, acc, FS_TRUTH_HZ, phone_model("lg-g5"), 1, start_epoch_s=EPOCH_S)
    np.testing.assert_array_equal(t, t0)
    np.testing.assert_array_equal(acc, acc0)


def test_bad_configuration_raises_value_error():
    t, acc = flat_phone(5.0)
    s7 = phone_model("galaxy-s7")
    with pytest.raises(ValueError, match="shape"):
        record_phone(t, acc[:, :2], FS_TRUTH_HZ, s7, 1, start_epoch_s=EPOCH_S)
    with pytest.raises(ValueError, match="too low"):
        t_low, acc_low = flat_phone(5.0, fs=300.0)
        record_phone(t_low, acc_low, 300.0, s7, 1, start_epoch_s=EPOCH_S)
    with pytest.raises(ValueError, match="evenly spaced"):
        record_phone(t, acc, 500.0, s7, 1, start_epoch_s=EPOCH_S)
    with pytest.raises(ValueError, match="duplicate_prob"):
        TimingModel(duplicate_prob=1.5)
    with pytest.raises(ValueError, match="bias"):
        SensorErrors(scale=[0, 0, 0], bias_m_s2=[0.1, 0.2])


# ---------------------------------------------------------------------- CSV


def test_contract_csv_header_and_round_trip(tmp_path):
    model = phone_model("nexus-5x")
    t, acc = flat_phone(300.0)  # 30,000 rows at 100 Hz
    acc[:, 0] += 2.0 * np.sin(2 * np.pi * 1.1 * t)
    rec = record_phone(t, acc, FS_TRUTH_HZ, model, 31, start_epoch_s=EPOCH_S)
    path = tmp_path / "b17-f2-p03.csv"
    write_contract_csv(path, rec)

    lines = path.read_text(encoding="ascii").splitlines()
    assert lines[0] == CSV_HEADER == "time_s,ax_mps2,ay_mps2,az_mps2"
    assert len(lines) == rec.time_s.size + 1
    assert re.fullmatch(r"\d{10}\.\d{6}(,-?[0-9.e+-]+){3}", lines[1])

    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, 0], rec.time_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(data[:, 1:], rec.acc_m_s2, rtol=0, atol=1e-7)
    steps = data[:, 1:] / model.resolution_m_s2
    assert np.max(np.abs(steps - np.round(steps))) < 1e-4
