"""Six-position calibration (seed §3.3.1, Eq. 3-3..3-12).

Synthetic positions are generated from a KNOWN E = [S | B] (the seed's Galaxy S5 result, Eq.
3-11, cross-axis terms included) as (I + S) f + B + noise, f = +/- g on one axis. Tolerances come
from the least-squares closed form: with white noise sigma per axis and n samples per position,
sd(S_ij) = sigma / (g sqrt(2 n)) and sd(B_i) = sigma / sqrt(6 n).
"""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.sim import sensor
from pipeline.calibration import (
    POSITIONS,
    WEIGHTINGS,
    Calibration,
    expected_readings_m_s2,
    six_position_calibration,
)
from pipeline.io import read_six_positions
from pipeline.units import STANDARD_GRAVITY_M_S2

G = STANDARD_GRAVITY_M_S2
EPOCH = 1_767_225_600.0

# Seed Eq. 3-11, Samsung Galaxy S5: rows x, y, z; columns S_.x, S_.y, S_.z, B (m/s^2).
E_S5 = np.array(
    [
        [0.015, -0.004, 0.000, -0.102],
        [-0.05, 0.017, 0.007, 0.166],
        [-0.011, 0.005, 0.011, 0.145],
    ]
)
# The specific force on the phone at rest, written out independently of the module: an axis
# pointing up reads +g (a phone lying face up reads +g on z, CONTRACT §1).
FORCE_AT_REST_M_S2 = {
    "x_up": [G, 0.0, 0.0],
    "x_down": [-G, 0.0, 0.0],
    "y_up": [0.0, G, 0.0],
    "y_down": [0.0, -G, 0.0],
    "z_up": [0.0, 0.0, G],
    "z_down": [0.0, 0.0, -G],
}
S5_NOISE_M_S2 = sensor.phone_model("galaxy-s5").noise_rms_m_s2  # seed Table 4-1, ~0.20 m/s^2


def raw_reading(E, f_m_s2):
    """What a phone with errors E reads for specific force rows f: (I + S) f + B."""
    f = np.atleast_2d(f_m_s2)
    return f @ (np.eye(3) + E[:, :3]).T + E[:, 3]


def six_positions(E, n, sigma, rng):
    """Stationary recordings for every position: (n, 3) readings with white noise sigma."""
    sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (3,))
    out = {}
    for key, f in FORCE_AT_REST_M_S2.items():
        clean = np.repeat(raw_reading(E, f), n, axis=0)
        out[key] = clean + sigma * rng.standard_normal((n, 3))
    return out


def closed_form_sd(sigma, n):
    """(3, 4) sd of E's entries for equal white noise on every axis and position."""
    sd = np.full((3, 4), sigma / (G * math.sqrt(2 * n)))
    sd[:, 3] = sigma / math.sqrt(6 * n)
    return sd


# --------------------------------------------------------------------------
# Recovery of a known E
# --------------------------------------------------------------------------


def test_expected_readings_follow_the_up_reads_plus_g_convention():
    assert POSITIONS == tuple(FORCE_AT_REST_M_S2)
    np.testing.assert_array_equal(
        expected_readings_m_s2(), np.array(list(FORCE_AT_REST_M_S2.values()))
    )


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_noise_free_input_recovers_seed_e_exactly(weighting):
    recordings = six_positions(E_S5, 200, 0.0, np.random.default_rng(0))
    cal = six_position_calibration(recordings, weighting=weighting)
    np.testing.assert_allclose(cal.E, E_S5, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.scale, E_S5[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.bias_m_s2, E_S5[:, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.residual_m_s2, 0.0, atol=1e-12)
    assert cal.weighting == "equal"  # zero variances leave no weights to form
    assert cal.n_samples == (200,) * 6


@settings(max_examples=40, deadline=None)
@given(
    scale=st.lists(st.floats(-0.08, 0.08), min_size=9, max_size=9),
    bias=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
)
def test_noise_free_recovery_for_any_small_errors(scale, bias):
    E = np.column_stack([np.reshape(scale, (3, 3)), bias])
    recordings = six_positions(E, 100, 0.0, np.random.default_rng(1))
    # Errors this large put |mean| up to ~1.2 m/s^2 from g; the check is not under test here.
    cal = six_position_calibration(recordings, gravity_tolerance_m_s2=2.0)
    np.testing.assert_allclose(cal.E, E, rtol=0, atol=1e-12)


def test_noisy_galaxy_s5_recovers_e_within_derived_tolerance():
    n = 3000  # 30 s at the Galaxy S5's 100 Hz
    recordings = six_positions(E_S5, n, S5_NOISE_M_S2, np.random.default_rng(2))
    cal = six_position_calibration(recordings)
    sd = closed_form_sd(S5_NOISE_M_S2, n)  # ~2.7e-4 for S, ~1.5e-3 m/s^2 for B
    assert cal.weighting == "position"
    # Reported standard errors agree with the closed form (variances are estimated: ~2 %).
    np.testing.assert_allclose(cal.std_error, sd, rtol=0.08)
    # Fixed seed; 5 sd leaves a false failure probability of ~1e-5 over the 12 entries.
    assert np.all(np.abs(cal.E - E_S5) < 5 * sd), (cal.E - E_S5) / sd
    # The residuals are noise-sized: two redundant equations per row.
    assert np.all(np.abs(cal.residual_m_s2) < 5 * S5_NOISE_M_S2 / math.sqrt(n))


def test_standard_errors_match_monte_carlo_spread_and_fit_is_unbiased():
    """The spread of E over many repeated calibrations is what std_error says."""
    rng = np.random.default_rng(3)
    n, trials = 200, 300
    sigma = np.array([0.02, 0.05, 0.1])  # unequal axes: the weightings differ
    estimates = {w: [] for w in WEIGHTINGS}
    reported = {w: [] for w in WEIGHTINGS}
    for _ in range(trials):
        recordings = six_positions(E_S5, n, sigma, rng)
        for w in WEIGHTINGS:
            cal = six_position_calibration(recordings, weighting=w)
            estimates[w].append(cal.E)
            reported[w].append(cal.std_error)
    for w in WEIGHTINGS:
        est = np.array(estimates[w])
        spread = est.std(axis=0, ddof=1)
        predicted = np.mean(reported[w], axis=0)
        # The sample sd of 300 draws is good to ~4 %; 15 % is a 3.5-sd band.
        np.testing.assert_allclose(spread, predicted, rtol=0.15, err_msg=w)
        bias_of_fit = np.abs(est.mean(axis=0) - E_S5) / (predicted / math.sqrt(trials))
        assert np.all(bias_of_fit < 4.5), (w, bias_of_fit)


def test_equal_weighting_is_the_closed_form():
    """P = I gives S_ij = (w_i(j up) - w_i(j down)) / 2g and B_i = mean of row i of W."""
    recordings = six_positions(E_S5, 500, [0.03, 0.2, 0.08], np.random.default_rng(4))
    cal = six_position_calibration(recordings, weighting="equal")
    avg = {key: recordings[key].mean(axis=0) for key in POSITIONS}
    W = np.column_stack([avg[key] - FORCE_AT_REST_M_S2[key] for key in POSITIONS])
    for j, axis in enumerate("xyz"):
        expect = (avg[f"{axis}_up"] - avg[f"{axis}_down"]) / (2 * G)
        expect[j] -= 1.0  # the averages hold (1 + S_jj) g on the axis itself
        np.testing.assert_allclose(cal.scale[:, j], expect, rtol=0, atol=1e-14)
    np.testing.assert_allclose(cal.bias_m_s2, W.mean(axis=1), rtol=0, atol=1e-14)


def test_seed_sign_convention_gives_the_same_e():
    """Seed Eq. 3-7/3-9 literally, with its "Xu" column holding the position that reads -g."""
    recordings = six_positions(E_S5, 400, 0.05, np.random.default_rng(5))
    avg = {key: recordings[key].mean(axis=0) for key in POSITIONS}
    # Seed column order Xu, Xd, Yu, Yd, Zu, Zd; true value -g in the "u" columns.
    seed_order = ["x_down", "x_up", "y_down", "y_up", "z_down", "z_up"]
    C_seed = np.array(
        [
            [-G, G, 0, 0, 0, 0],
            [0, 0, -G, G, 0, 0],
            [0, 0, 0, 0, -G, G],
            [1, 1, 1, 1, 1, 1],
        ]
    )
    W_seed = np.column_stack([avg[key] for key in seed_order]) - C_seed[:3]  # Eq. 3-7: +g / -g
    E_seed = (W_seed @ C_seed.T) @ np.linalg.inv(C_seed @ C_seed.T)  # Eq. 3-10, P = I
    cal = six_position_calibration(recordings, weighting="equal")
    np.testing.assert_allclose(cal.E, E_seed, rtol=0, atol=1e-12)


def test_input_is_not_mutated():
    recordings = six_positions(E_S5, 200, 0.05, np.random.default_rng(6))
    copies = {k: v.copy() for k, v in recordings.items()}
    cal = six_position_calibration(recordings)
    cal.apply(recordings["z_up"])
    for key in POSITIONS:
        np.testing.assert_array_equal(recordings[key], copies[key])


# --------------------------------------------------------------------------
# Applying the calibration (seed Eq. 3-12)
# --------------------------------------------------------------------------


def test_calibrated_phone_lying_face_up_reads_gravity_on_z():
    rng = np.random.default_rng(7)
    n = 3000
    cal = six_position_calibration(six_positions(E_S5, n, S5_NOISE_M_S2, rng))
    face_up = raw_reading(E_S5, [0.0, 0.0, G]) + S5_NOISE_M_S2 * rng.standard_normal((n, 3))
    full = cal.apply(face_up, full_matrix=True).mean(axis=0)
    # Mean error: the recording's own noise plus the fitted E's (sd of B, and g times sd of S).
    tol = 5 * (S5_NOISE_M_S2 / math.sqrt(n) + S5_NOISE_M_S2 * math.sqrt(2 / (3 * n)))
    np.testing.assert_allclose(full, [0.0, 0.0, G], rtol=0, atol=tol)
    # Eq. 3-12 alone leaves the cross-axis leak S_iz g / (1 + S_ii) on x and y.
    diagonal = cal.apply(face_up).mean(axis=0)
    leak = E_S5[:2, 2] * G / (1 + np.diag(E_S5)[:2])  # 0 and 0.0675 m/s^2
    np.testing.assert_allclose(diagonal, [*leak, G], rtol=0, atol=tol)
    raw = face_up.mean(axis=0)
    assert abs(raw[2] - G) > 0.2  # raw z is off by S_zz g + B_z = 0.25 m/s^2


def test_apply_inverts_the_error_model_exactly():
    cal = Calibration(E=E_S5)
    f = np.random.default_rng(8).normal(0.0, 5.0, size=(50, 3))
    np.testing.assert_allclose(
        cal.apply(raw_reading(E_S5, f), full_matrix=True), f, rtol=0, atol=1e-12
    )
    diag_only = Calibration(E=np.column_stack([np.diag(np.diag(E_S5[:, :3])), E_S5[:, 3]]))
    np.testing.assert_allclose(diag_only.apply(raw_reading(diag_only.E, f)), f, atol=1e-12)
    # A single (3,) reading works too.
    np.testing.assert_allclose(cal.apply(raw_reading(E_S5, f[0])[0], full_matrix=True), f[0])


def test_calibrated_std_barely_below_raw_as_in_seed_table_3_1():
    """Seed Table 3-1: stationary sigma drops only by the scale factor (0.0218 -> 0.0215 ...)."""
    measured = np.array([0.0218, 0.0214, 0.0327])  # Table 3-1, raw sigma per axis, m/s^2
    calibrated = np.array([0.0215, 0.0210, 0.0323])  # Table 3-1, calibrated
    recordings = six_positions(E_S5, 3000, measured, np.random.default_rng(9))
    cal = six_position_calibration(recordings)
    raw_sd = np.mean([recordings[k].std(axis=0) for k in POSITIONS], axis=0)
    cal_sd = np.mean([cal.apply(recordings[k]).std(axis=0) for k in POSITIONS], axis=0)
    ratio = cal_sd / raw_sd
    assert np.all(ratio < 1.0) and np.all(ratio > 0.97)  # reduced, but insignificantly
    # The seed's two results agree through 1 / (1 + S_ii); table rounding allows ~0.3 %.
    np.testing.assert_allclose(ratio, calibrated / measured, rtol=0, atol=0.004)


# --------------------------------------------------------------------------
# Serialisation
# --------------------------------------------------------------------------


def test_json_round_trip_is_exact():
    cal = six_position_calibration(six_positions(E_S5, 300, 0.05, np.random.default_rng(10)))
    text = json.dumps(cal.to_dict())
    back = Calibration.from_dict(json.loads(text))
    np.testing.assert_array_equal(back.E, cal.E)
    np.testing.assert_array_equal(back.std_error, cal.std_error)
    np.testing.assert_array_equal(back.residual_m_s2, cal.residual_m_s2)
    assert back.n_samples == cal.n_samples
    assert back.weighting == cal.weighting
    doc = json.loads(text)
    assert doc["format"] == "quaketag-calibration" and doc["version"] == 1
    assert doc["bias_m_s2"] == cal.bias_m_s2.tolist()
    # A hand-made calibration (seed Eq. 3-11) round-trips with no provenance.
    plain = Calibration.from_dict(json.loads(json.dumps(Calibration(E=E_S5).to_dict())))
    np.testing.assert_array_equal(plain.E, E_S5)
    assert plain.std_error is None and plain.n_samples is None


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ([1, 2], "JSON object"),
        ({"format": "other", "version": 1}, "version-1"),
        ({"format": "quaketag-calibration", "version": 1, "scale": np.eye(3).tolist()}, "bias"),
        (
            {
                "format": "quaketag-calibration",
                "version": 1,
                "scale": [[0, 0], [0, 0]],
                "bias_m_s2": [0, 0, 0],
            },
            "scale",
        ),
        (
            {
                "format": "quaketag-calibration",
                "version": 1,
                "scale": np.zeros((3, 3)).tolist(),
                "bias_m_s2": [0, "a", 0],
            },
            "bias_m_s2",
        ),
    ],
)
def test_bad_calibration_documents_are_refused(doc, needle):
    with pytest.raises(ValueError, match=needle):
        Calibration.from_dict(doc)


def test_impossible_calibration_is_refused():
    with pytest.raises(ValueError, match="shape"):
        Calibration(E=np.zeros((3, 3)))
    bad = E_S5.copy()
    bad[1, 1] = -1.2  # 1 + S_yy < 0: the axis would read backwards
    with pytest.raises(ValueError, match="1 \\+ S_ii"):
        Calibration(E=bad)
    with pytest.raises(ValueError, match="shape"):
        Calibration(E=E_S5).apply(np.zeros((4, 2)))


# --------------------------------------------------------------------------
# Bad recordings
# --------------------------------------------------------------------------


@pytest.fixture
def good():
    return six_positions(E_S5, 500, S5_NOISE_M_S2, np.random.default_rng(11))


def test_missing_and_unknown_positions_are_all_named(good):
    del good["y_down"], good["z_up"]
    good["x-up"] = good["x_up"]
    with pytest.raises(ValueError) as err:
        six_position_calibration(good)
    message = str(err.value)
    assert "y_down: missing" in message and "z_up: missing" in message
    assert "x-up" in message


def test_short_and_malformed_recordings_are_named(good):
    good["x_up"] = good["x_up"][:50]
    good["y_up"] = good["y_up"][:, :2]
    bad = good["z_down"].copy()
    bad[10, 1] = np.nan
    good["z_down"] = bad
    with pytest.raises(ValueError) as err:
        six_position_calibration(good)
    message = str(err.value)
    assert "x_up: 50 samples" in message
    assert "y_up: shape (500, 2)" in message
    assert "z_down: holds NaN" in message


def test_moved_phone_is_not_stationary(good):
    bumped = good["y_down"].copy()
    bumped[250:, 0] += 2.0  # turned or pushed halfway through
    good["y_down"] = bumped
    with pytest.raises(ValueError, match=r"y_down: not stationary \(x std"):
        six_position_calibration(good)


def test_readings_in_g_units_are_refused(good):
    good["z_up"] = good["z_up"] / G
    with pytest.raises(ValueError, match=r"z_up: mean \|a\| is 1"):
        six_position_calibration(good)


def test_swapped_up_and_down_labels_are_caught(good):
    good["x_up"], good["x_down"] = good["x_down"], good["x_up"]
    with pytest.raises(ValueError) as err:
        six_position_calibration(good)
    message = str(err.value)
    assert "x_up: mean reading" in message and "degrees from +g on x" in message
    assert "x_down: mean reading" in message


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"weighting": "bayes"}, "weighting"),
        ({"min_samples": 1}, "min_samples"),
        ({"max_noise_ratio": 0.0}, "max_noise_ratio"),
        ({"max_tilt_deg": math.nan}, "max_tilt_deg"),
    ],
)
def test_bad_options_are_refused(good, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        six_position_calibration(good, **kwargs)


# --------------------------------------------------------------------------
# Reading contract files
# --------------------------------------------------------------------------


def write_simulated_position(folder, key, errors, rng, device_id="s5-cal"):
    """Record one still position with the simulator's Galaxy S5 and write its contract pair."""
    model = sensor.phone_model("galaxy-s5")
    fs = 1000.0
    t = np.arange(0.0, 20.0, 1.0 / fs)
    truth = np.tile(FORCE_AT_REST_M_S2[key], (t.size, 1))
    rec = sensor.record_phone(t, truth, fs, model, rng, start_epoch_s=EPOCH, errors=errors)
    sensor.write_contract_csv(folder / f"{key}.csv", rec)
    meta = {
        "device_id": device_id,
        "building_id": "lab",
        "floor": 0,
        "model": model.name,
        "nominal_rate_hz": model.rate_hz,
    }
    (folder / f"{key}.json").write_text(json.dumps(meta))
    return rec.acc_m_s2.shape[0]


def test_simulated_galaxy_s5_files_calibrate_to_its_errors(tmp_path):
    rng = np.random.default_rng(12)
    errors = sensor.GALAXY_S5_EQ_3_11  # per-axis S and B, no cross-axis terms
    n = min(write_simulated_position(tmp_path, key, errors, rng) for key in POSITIONS)
    recordings = read_six_positions({key: tmp_path / f"{key}.csv" for key in POSITIONS})
    assert set(recordings) == set(POSITIONS)
    cal = six_position_calibration(recordings)
    truth = np.column_stack([np.diag(errors.scale), errors.bias_m_s2])
    sd = closed_form_sd(S5_NOISE_M_S2, n)
    assert np.all(np.abs(cal.E - truth) < 5 * sd), (cal.E - truth) / sd
    # Stems without the .csv suffix are accepted too.
    again = read_six_positions({key: tmp_path / key for key in POSITIONS})
    np.testing.assert_array_equal(again["z_up"], recordings["z_up"])


def test_reading_names_missing_files_and_mixed_devices(tmp_path):
    rng = np.random.default_rng(13)
    for key in POSITIONS[:5]:
        write_simulated_position(tmp_path, key, sensor.GALAXY_S5_EQ_3_11, rng)
    write_simulated_position(tmp_path, "z_down", sensor.GALAXY_S5_EQ_3_11, rng, "other-phone")
    paths = {key: tmp_path / f"{key}.csv" for key in POSITIONS}
    with pytest.raises(ValueError, match="different devices"):
        read_six_positions(paths)
    paths["y_up"] = tmp_path / "nowhere.csv"
    del paths["x_down"]
    with pytest.raises(ValueError) as err:
        read_six_positions(paths)
    message = str(err.value)
    assert "x_down: no file given" in message
    assert "y_up: nowhere.json: cannot be read" in message
