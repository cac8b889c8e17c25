"""Step 4b (pipeline/timebase/modal.py): floor delays from the modal model, against OpenSees.

The floor records come from an OpenSees time integration of a shear building
(clients/sim/building.py, Newmark), not from the frequency-domain model the fit uses;
known delays are put on the floors afterwards and recovered.
"""

import numpy as np
import pytest

from pipeline.timebase import modal

FS = 200.0


def _building_records(pga_m_s2: float, seed: int = 3):
    from clients.sim.building import modal_periods, shear_building, simulate_building
    from clients.sim.groundmotion import stochastic_ground_motion

    building = shear_building([3.5] * 6, first_period_s=1.2)
    motion = stochastic_ground_motion(duration_s=25.0, fs=FS, seed=seed, pga_m_s2=pga_m_s2)
    ground = np.concatenate([np.zeros(round(5 * FS)), motion.values, np.zeros(round(10 * FS))])
    response = simulate_building(building, ground, FS)
    return response.floor_acc_m_s2, modal_periods(building)


def _delayed(acc: np.ndarray, delays_s: np.ndarray) -> np.ndarray:
    """Each column delayed by its delay (an exact fractional delay in the Fourier domain)."""
    n = acc.shape[0]
    freq = np.fft.rfftfreq(n, 1.0 / FS)
    spectra = np.fft.rfft(acc, axis=0) * np.exp(-2j * np.pi * freq[:, None] * delays_s[None, :])
    return np.fft.irfft(spectra, n=n, axis=0)


def test_delays_of_a_linear_opensees_building_are_recovered():
    acc, periods = _building_records(pga_m_s2=1.0)
    rng = np.random.default_rng(7)
    delays = np.concatenate([[0.0], rng.uniform(-0.04, 0.04, acc.shape[1] - 1)])
    records = _delayed(acc, delays) + rng.normal(0.0, 0.005, acc.shape)  # a few phones' noise
    fit = modal.floor_delays(records, FS, list(range(7)), 1.0 / periods[0] * 0.95)

    assert fit is not None
    assert fit.floors == tuple(range(7))
    assert fit.explained > 0.97
    # the first modes are found where OpenSees' eigen puts them
    assert fit.modes_hz[0] == pytest.approx(1.0 / periods[0], rel=0.03)
    assert fit.modes_hz[1] == pytest.approx(1.0 / periods[1], rel=0.03)
    err_ms = 1e3 * (fit.delay_s - delays)
    assert np.all(np.abs(err_ms) < 1.5), err_ms
    assert fit.delay_s[0] == 0.0 and fit.sd_s[0] == 0.0
    assert np.all(fit.sd_s[1:] < 0.005)


def test_without_delays_none_are_found():
    acc, periods = _building_records(pga_m_s2=1.0, seed=4)
    fit = modal.floor_delays(acc, FS, list(range(7)), 1.0 / periods[0])
    assert fit is not None
    assert np.all(np.abs(fit.delay_s) < 1e-3)  # the Newmark integration is not the model


def test_a_yielding_building_is_not_explained_by_the_linear_model():
    # ten times the shaking: the stories yield (ductility several), the modes move
    acc, periods = _building_records(pga_m_s2=10.0)
    fit = modal.floor_delays(acc, FS, list(range(7)), 1.0 / periods[0])
    assert fit is None or fit.explained < 0.93  # the chain's sync.modal_min_explained


@pytest.mark.parametrize(
    ("acc", "floors", "f1", "match"),
    [
        (np.zeros((1000, 3)), [0, 1], 1.0, "must be"),
        (np.zeros((1000, 1)), [0], 1.0, "2 or more"),
        (np.full((1000, 2), np.nan), [0, 1], 1.0, "NaN"),
        (np.zeros((1000, 2)), [0, 1], 0.0, "f1_hz"),
        (np.zeros((1000, 2)), [0, 1], float("nan"), "f1_hz"),
    ],
)
def test_bad_input_is_named(acc, floors, f1, match):
    with pytest.raises(ValueError, match=match):
        modal.floor_delays(acc, FS, floors, f1)


def test_silent_records_give_none():
    rng = np.random.default_rng(1)
    moving = rng.normal(size=(4000, 3))
    assert modal.floor_delays(np.zeros((4000, 3)), FS, [0, 1, 2], 1.0) is None
    silent_ground = moving.copy()
    silent_ground[:, 0] = 0.0
    assert modal.floor_delays(silent_ground, FS, [0, 1, 2], 1.0) is None


def test_a_record_too_short_for_the_band_gives_none():
    rng = np.random.default_rng(0)
    assert modal.floor_delays(rng.normal(size=(100, 3)), FS, [0, 1, 2], 1.0) is None
