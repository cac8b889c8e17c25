"""Sliding detection (pipeline.slip, pipeline.kcof) against closed forms and the SSDFM simulator.

Truth comes from clients.sim: a stochastic ground motion shakes a phone lying on it
(clients.sim.friction.simulate_ssdfm, seed §2.1.2), and a Galaxy S7 model
(clients.sim.sensor.record_phone: anti-alias, bias, scale, 10.3 mg noise, quantisation) records
the phone at 200 Hz on an exact grid. The labels are the contract's (CONTRACT §6): relative speed
above 0.01 m/s at each recorded instant.

Most tests inject a plain zero-phase low-pass as the denoiser, so they do not hang on
pipeline.denoise; one test runs the default MODWPT path.

Numbers behind the assertions (40 seeds per surface, bare phone mu_k 0.164 at PGA 0.5 g and
shell mu_k 0.273 at PGA 0.8 g, low-pass denoiser): KCOF error -0.9 %..+6.3 % (bare, median
+3.0 %) and -1.9 %..+3.6 % (shell, median +1.6 %); correct-detection rate over the whole record
0.961-0.984, over the 20 s of shaking 0.932-0.973; recall 0.81-0.95; precision 0.71-0.91. The
seed reports 3.5 % / 2.6 % KCOF errors (means of ten shake-table runs) and 93.9 % / 95.3 %
correct detection on measured data.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy import signal

from clients.sim import friction, sensor
from clients.sim.groundmotion import pad_quiet, stochastic_ground_motion
from pipeline import kcof, slip
from pipeline.units import STANDARD_GRAVITY_M_S2

FS_SIM_HZ = 1000.0
FS_HZ = 200.0
PRE_S, SHAKE_S, POST_S = 10.0, 20.0, 5.0
PRE_EVENT = slice(0, round(PRE_S * FS_HZ))
SHAKING = slice(round(PRE_S * FS_HZ), round((PRE_S + SHAKE_S) * FS_HZ))

BARE = friction.Contact(mu_s=0.216, mu_k=0.164)  # seed §3.5, Galaxy S7 without shell
SHELL = friction.Contact(mu_s=0.362, mu_k=0.273)  # seed §3.5, with its protective shell
SLIDING_PGA_G = {"bare": 0.5, "shell": 0.8}  # about 2.3 mu_s: clearly sliding-dominant
STICKING_PGA_G = {"bare": 0.19, "shell": 0.30}  # 0.88 and 0.83 mu_s: never slides
CONTACTS = {"bare": BARE, "shell": SHELL}

KCOF_TOLERANCE = 0.08
"""Per-phone relative KCOF error allowed (measured at most 6.3 % over 40 seeds)."""


def lowpass(x: np.ndarray, fs: float) -> np.ndarray:
    """Injected test denoiser: zero-phase 4th-order Butterworth at 20 Hz."""
    sos = signal.butter(4, 20.0, fs=fs, output="sos")
    return signal.sosfiltfilt(sos, x)


@functools.lru_cache(maxsize=32)
def simulate(surface: str, pga_g: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(acc (n, 3) m/s^2 at 200 Hz, sliding labels (n,)) of a phone on a shaken surface."""
    motion = stochastic_ground_motion(
        duration_s=SHAKE_S, fs=FS_SIM_HZ, pga_m_s2=pga_g * STANDARD_GRAVITY_M_S2, seed=seed
    )
    base = pad_quiet(motion, before_s=PRE_S, after_s=POST_S).values
    phone = friction.simulate_ssdfm(base, FS_SIM_HZ, CONTACTS[surface])
    t_s = np.arange(base.size) / FS_SIM_HZ
    specific_force = np.column_stack([phone.acc_m_s2, np.full(t_s.size, STANDARD_GRAVITY_M_S2)])
    recording = sensor.record_phone(
        t_s,
        specific_force,
        FS_SIM_HZ,
        sensor.phone_model("galaxy-s7"),
        seed,
        start_epoch_s=1.8e9,
        timing=sensor.TimingModel.ideal(),
    )
    labels = np.interp(recording.true_time_s, t_s, phone.rel_speed_m_s) > friction.SLIDING_SPEED_M_S
    acc = recording.acc_m_s2
    acc.setflags(write=False)
    labels.setflags(write=False)
    return acc, labels


def rates(mask: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    hits = np.count_nonzero(mask & labels)
    return {
        "cdr": float(np.mean(mask == labels)),
        "cdr_shaking": float(np.mean(mask[SHAKING] == labels[SHAKING])),
        "recall": hits / max(np.count_nonzero(labels), 1),
        "precision": hits / max(np.count_nonzero(mask), 1),
    }


# --------------------------------------------------------------------------------------------
# Step 1: horizontal acceleration


def test_horizontal_acceleration_removes_pre_event_means_and_keeps_nan():
    rng = np.random.default_rng(1)
    n = 3000
    motion = np.zeros((n, 2))
    motion[2000:] = rng.normal(0.0, 1.0, (n - 2000, 2))
    offsets = np.array([0.12, -0.3, STANDARD_GRAVITY_M_S2])  # bias + tilt leakage, gravity on z
    acc = np.column_stack([motion, np.zeros(n)]) + offsets
    acc[2500, 0] = np.nan
    before = acc.copy()

    out = slip.horizontal_acceleration(acc, FS_HZ)  # default: the first 10 s (2000 rows)
    np.testing.assert_allclose(out[:2500], motion[:2500], atol=1e-12)
    assert np.isnan(out[2500, 0]) and out.shape == (n, 2)
    np.testing.assert_array_equal(acc, before)  # input not mutated

    by_means = slip.horizontal_acceleration(acc, FS_HZ, pre_event=(0.12, -0.3, 9.0))
    np.testing.assert_allclose(by_means[2600:], motion[2600:], atol=1e-12)


@pytest.mark.parametrize(
    ("acc", "pre_event"),
    [
        (np.zeros((100, 4)), None),
        (np.full((100, 3), np.nan), slice(0, 50)),
        (np.zeros((100, 3)), (1.0,)),
        (np.zeros((100, 3)), (np.nan, 0.0)),
    ],
)
def test_horizontal_acceleration_rejects_bad_input(acc, pre_event):
    with pytest.raises(ValueError):
        slip.horizontal_acceleration(acc, FS_HZ, pre_event=pre_event)


# --------------------------------------------------------------------------------------------
# Steps 5 and 6


def test_outlier_step_drops_the_lowest_forty_percent_by_rank():
    mag = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 2.0, 9.0, 8.0, 7.0, 6.0])
    index = np.arange(10)
    kept = kcof.drop_low_outliers(index, mag, 0.4)  # floor(0.4 * 10) = 4 go: 1, 2, 2, 3
    np.testing.assert_array_equal(kept, [0, 2, 6, 7, 8, 9])
    # 7 points: floor(2.8) = 2 go; the tie at 2.0 goes earlier-first
    kept7 = kcof.drop_low_outliers(np.array([0, 1, 3, 5, 6, 7, 8]), mag, 0.4)
    np.testing.assert_array_equal(kept7, [0, 5, 6, 7, 8])
    with pytest.raises(ValueError):
        kcof.drop_low_outliers(index, mag, 1.0)


def test_step_six_removes_isolated_points():
    index = np.array([10, 12, 13, 30, 50, 54, 60, 100])
    kept = kcof.drop_isolated(index, 4)  # Th_d = 0.02 s at 200 Hz
    np.testing.assert_array_equal(kept, [10, 12, 13, 50, 54])
    assert kcof.drop_isolated(np.array([7]), 4).size == 0
    with pytest.raises(ValueError):
        kcof.drop_isolated(np.array([5, 5, 6]), 4)


def test_step_six_runs_inside_estimate_kcof():
    # A flat plateau plus scattered single flat samples: only the plateau survives step 6.
    fs = FS_HZ
    mag = np.arange(2000) * (25.0 / fs)  # rising at 25 m/s^3: never a plateau point...
    level = 1.6
    mag[500:600] = level  # ...except this 0.5 s plateau
    for i in (900, 1200, 1500):  # and three isolated flat spots high above it
        mag[i - 1 : i + 2] = mag[i]
    est = kcof.estimate_kcof(mag, fs, max_level_cv=1.0)
    assert est.identified
    assert np.all((est.plateau_index > 500) & (est.plateau_index < 600))
    assert est.mu_k == pytest.approx(level / STANDARD_GRAVITY_M_S2, rel=1e-12)
    assert est.n_after_outliers > est.n_after_isolated  # the isolated spots were there at step 5


def test_clipped_sine_gives_its_plateau_exactly():
    # Closed form: a block sliding under a sine has |a| = min(|A sin|, mu_k g).
    fs = FS_HZ
    t = np.arange(round(20 * fs)) / fs
    mu_k = 0.2
    plateau = mu_k * STANDARD_GRAVITY_M_S2
    mag = np.minimum(np.abs(5.0 * np.sin(2 * np.pi * 1.3 * t)), plateau)
    est = kcof.estimate_kcof(mag, fs)
    assert est.identified
    assert est.mu_k == pytest.approx(mu_k, rel=1e-12)
    mask = kcof.threshold_mask(mag, est.mu_k, fs=fs, threshold_factor=1.0 - 1e-9)
    np.testing.assert_array_equal(mask, mag >= plateau * (1.0 - 1e-9))


# --------------------------------------------------------------------------------------------
# KCOF identification and mask on simulated phones


@pytest.mark.parametrize("surface", ["bare", "shell"])
def test_kcof_of_sliding_phones(surface):
    mu_k = CONTACTS[surface].mu_k
    errors = []
    for seed in range(4):
        acc, labels = simulate(surface, SLIDING_PGA_G[surface], seed)
        assert labels.mean() > 0.03  # premise: the simulated phone really slides
        h = slip.horizontal_acceleration(acc, FS_HZ, pre_event=PRE_EVENT)
        est = slip.identify_kcof(h, FS_HZ, denoise=lowpass)
        assert est.identified, est.reason
        errors.append(est.mu_k / mu_k - 1.0)
        assert est.plateau_index.size >= 40
        assert est.level_cv <= kcof.MAX_LEVEL_CV
    assert max(abs(e) for e in errors) <= KCOF_TOLERANCE, errors
    assert abs(np.mean(errors)) <= 0.05, errors


@pytest.mark.parametrize("surface", ["bare", "shell"])
def test_phone_that_never_slides_has_no_kcof(surface):
    for seed in range(3):
        acc, labels = simulate(surface, STICKING_PGA_G[surface], seed)
        assert not labels.any()  # premise: the base stayed below mu_s g
        result = slip.detect_slip(acc, FS_HZ, pre_event=PRE_EVENT, denoise=lowpass)
        assert result.mu_k_estimate is None
        assert not result.mask.any()
        # The seven steps alone did find points: it is the plateau check that says no.
        assert result.kcof is not None and result.kcof.n_detected > 0
        assert not result.kcof.identified


@pytest.mark.parametrize("surface", ["bare", "shell"])
def test_mask_agrees_with_simulator_labels(surface):
    measured = []
    for seed in range(4):
        acc, labels = simulate(surface, SLIDING_PGA_G[surface], seed)
        result = slip.detect_slip(acc, FS_HZ, pre_event=PRE_EVENT, denoise=lowpass)
        assert result.method == "kcof" and result.mask.shape == labels.shape
        measured.append(rates(result.mask, labels))
    for r in measured:
        assert r["cdr"] >= 0.95, measured
        assert r["cdr_shaking"] >= 0.92, measured
        assert r["recall"] >= 0.75, measured
        assert r["precision"] >= 0.65, measured


def test_default_modwpt_denoiser_path():
    acc, labels = simulate("bare", SLIDING_PGA_G["bare"], 1)
    result = slip.detect_slip(acc, FS_HZ, pre_event=PRE_EVENT)
    assert result.mu_k_estimate == pytest.approx(BARE.mu_k, rel=KCOF_TOLERANCE)
    assert rates(result.mask, labels)["cdr"] >= 0.96  # measured 0.967-0.988 over 40 seeds


def test_threshold_method_with_known_mu_k():
    acc, labels = simulate("shell", SLIDING_PGA_G["shell"], 2)
    result = slip.detect_slip(
        acc, FS_HZ, method="threshold", mu_k=SHELL.mu_k, pre_event=PRE_EVENT, denoise=lowpass
    )
    assert result.mu_k_estimate == SHELL.mu_k
    assert rates(result.mask, labels)["cdr"] >= 0.95
    with pytest.raises(ValueError):  # mu_k is required
        slip.detect_slip(acc, FS_HZ, method="threshold", denoise=lowpass)
    with pytest.raises(ValueError):
        slip.detect_slip(acc, FS_HZ, method="threshold", mu_k=-0.1, denoise=lowpass)


def test_dilation_sign_widens_or_narrows_runs():
    mag = np.zeros(40)
    mag[10:20] = 3.0
    mu_k = 2.0 / STANDARD_GRAVITY_M_S2
    base = kcof.threshold_mask(mag, mu_k, fs=FS_HZ)
    wide = kcof.threshold_mask(mag, mu_k, fs=FS_HZ, dilation_s=2 / FS_HZ)
    narrow = kcof.threshold_mask(mag, mu_k, fs=FS_HZ, dilation_s=-2 / FS_HZ)
    assert np.flatnonzero(base).tolist() == list(range(10, 20))
    assert np.flatnonzero(wide).tolist() == list(range(8, 22))
    assert np.flatnonzero(narrow).tolist() == list(range(12, 18))


# --------------------------------------------------------------------------------------------
# Edge method


def test_edges_bound_the_plateaus_of_a_clean_stick_slip_record():
    # Computed stick-slip (seed Fig. 3-3e): |a| jumps onto the plateau mu_k g at breakaway and
    # off it when the phone sticks again; in between it follows a slow sticking ramp.
    fs = FS_HZ
    plateau = 0.2 * STANDARD_GRAVITY_M_S2
    stick = np.linspace(0.3, 0.6, 60) * plateau  # 0.3 s of sticking, below Th_a on average
    slide = np.full(40, plateau)  # 0.2 s sliding
    mag = np.tile(np.concatenate([stick, slide]), 12)
    truth = np.tile(np.concatenate([np.zeros(60, bool), np.ones(40, bool)]), 12)
    est = kcof.edge_kcof(mag, fs)
    assert est.mu_k == pytest.approx(0.2, rel=1e-9)
    segments = est.segment_mask(mag.size)
    assert np.all(mag[segments] == plateau)  # nothing but plateau is chosen...
    assert np.mean(segments[truth]) > 0.9  # ...and nearly all of it (the last one is open)


def test_edges_method_on_simulated_phones():
    acc, labels = simulate("bare", SLIDING_PGA_G["bare"], 0)
    result = slip.detect_slip(acc, FS_HZ, method="edges", pre_event=PRE_EVENT, denoise=lowpass)
    assert result.mu_k_estimate == pytest.approx(BARE.mu_k, rel=KCOF_TOLERANCE)
    assert rates(result.mask, labels)["cdr"] >= 0.93
    acc, _ = simulate("shell", STICKING_PGA_G["shell"], 0)
    still = slip.detect_slip(acc, FS_HZ, method="edges", pre_event=PRE_EVENT, denoise=lowpass)
    assert still.mu_k_estimate is None and not still.mask.any()


# --------------------------------------------------------------------------------------------
# Missing samples, registry, errors


def test_nan_samples_are_never_sliding_and_do_not_break_the_estimate():
    acc, labels = simulate("bare", SLIDING_PGA_G["bare"], 3)
    clean = slip.detect_slip(acc, FS_HZ, pre_event=PRE_EVENT, denoise=lowpass)
    holed = acc.copy()
    rng = np.random.default_rng(7)
    holed[rng.choice(np.arange(2000, 6000), 40, replace=False), 0] = np.nan  # scattered
    holed[3000:3100, :] = np.nan  # a 0.5 s gap in the strong motion
    holed[4000:4020, 1] = np.nan  # one axis only
    missing = np.isnan(holed[:, :2]).any(axis=1)
    before = holed.copy()

    result = slip.detect_slip(holed, FS_HZ, pre_event=PRE_EVENT, denoise=lowpass)
    np.testing.assert_array_equal(holed, before)
    assert not result.mask[missing].any()
    assert labels[missing].any()  # some of the missing samples did slide: they are still False
    assert result.notes["n_missing"] == int(missing.sum())
    # no plateau point on or next to a missing sample
    near_gap = missing | np.roll(missing, 1) | np.roll(missing, -1)
    assert not near_gap[result.kcof.plateau_index].any()
    assert result.mu_k_estimate == pytest.approx(clean.mu_k_estimate, rel=0.02)
    agree = np.mean(result.mask[~missing] == clean.mask[~missing])
    assert agree >= 0.99


def test_all_missing_record_is_all_false():
    acc = np.full((500, 3), np.nan)
    result = slip.detect_slip(acc, FS_HZ, pre_event=(0.0, 0.0), denoise=lowpass)
    assert result.mu_k_estimate is None and not result.mask.any()


def test_method_registry_is_extensible():
    name = "test-everything-slides"

    @slip.register_slip_method(name)
    def everything(data: slip.SlipInput, *, answer: float = 0.5) -> slip.SlipResult:
        mask = np.ones(data.valid.size, dtype=bool)
        return slip.SlipResult(mask, answer, name, {"answer": answer})

    try:
        acc = np.zeros((400, 3))
        acc[100, 0] = np.nan
        result = slip.detect_slip(acc, FS_HZ, method=name, answer=0.3, denoise=lowpass)
        assert result.mu_k_estimate == 0.3 and result.notes["answer"] == 0.3
        assert not result.mask[100] and result.mask.sum() == 399  # missing stays False
        with pytest.raises(ValueError):
            slip.register_slip_method(name)(everything)
    finally:
        slip.SLIP_METHODS.pop(name)
    with pytest.raises(ValueError):
        slip.detect_slip(acc, FS_HZ, method="no-such-method")


@pytest.mark.parametrize("fs", [0.0, -200.0, float("nan"), True])
def test_bad_sampling_rate(fs):
    with pytest.raises(ValueError):
        slip.detect_slip(np.zeros((400, 3)), fs, pre_event=(0.0, 0.0), denoise=lowpass)


SAMPLE_PHONES = (("bare", 0.5, 1), ("shell", 0.8, 2), ("shell", 0.2, 3))
"""A sliding bare phone, a sliding shell and a shell that sticks."""


@pytest.mark.parametrize("method", ["kcof", "lstm"])
def test_batch_detection_equals_phone_by_phone(method):
    accs = [simulate(surface, pga, seed)[0] for surface, pga, seed in SAMPLE_PHONES]
    pre = slice(0, round(PRE_S * FS_HZ))
    inputs = [slip.slip_input(a, FS_HZ, pre_event=pre, denoise=lowpass) for a in accs]
    batch = slip.detect_slip_batch(inputs, method=method)
    for acc, together in zip(accs, batch, strict=True):
        alone = slip.detect_slip(acc, FS_HZ, method=method, pre_event=pre, denoise=lowpass)
        np.testing.assert_array_equal(together.mask, alone.mask)
        assert together.mu_k_estimate == alone.mu_k_estimate
    assert any(r.mask.any() for r in batch)  # the sample does slide


def test_unknown_method_names_the_learned_ones_too():
    with pytest.raises(ValueError, match="lstm"):
        slip.slip_method("no-such-method")
