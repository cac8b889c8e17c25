"""Step 5b (pipeline/shear.py) against OpenSees: the low band of yielded and elastic stories.

The reference is the simulator's OpenSees shear building (clients/sim/building.py):
its absolute floor accelerations go through step 5's high-pass integration and then
the restoration, and the story peaks are compared with OpenSees' own drifts.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from clients.sim.building import ShearBuilding, shear_building, simulate_building
from clients.sim.groundmotion import pad_quiet, read_ground_motion, resample
from pipeline import integrate, shear

FS = 200.0
HEIGHTS = [4.57, 3.96, 3.96, 3.96]
CORNER_HZ = 0.5  # the chain's usual corner on the bench's 4-story buildings
RECORD = "p695_far_field/RSN1787_HECTOR_HEC000.txt"


@pytest.fixture(scope="module")
def ground(ground_motions_dir):
    motion = read_ground_motion(ground_motions_dir / RECORD)
    return resample(pad_quiet(motion, before_s=5.0, after_s=10.0), FS).values


def _through_step5(b: ShearBuilding, ground_acc: np.ndarray):
    """OpenSees' truth, and the story drifts step 5 and step 5b make of its floors."""
    response = simulate_building(b, ground_acc, FS)
    acc = response.floor_acc_m_s2
    window = integrate.shaking_window(acc, FS, noise_sigma_m_s2=1e-3)
    step5 = integrate.integrate_zupt(acc, FS, window, highpass_hz=CORNER_HZ)
    restored = shear.restore_low_band(
        np.diff(step5.disp_m, axis=1),
        np.diff(step5.vel_m_s, axis=1),
        acc[window.start : window.end],
        FS,
        CORNER_HZ,
    )
    heights = np.asarray(HEIGHTS)
    hp_peak = np.abs(np.diff(step5.disp_m, axis=1)).max(axis=0) / heights
    restored_peak = np.abs(restored.drift_m).max(axis=0) / heights
    return response.peak_idr, hp_peak, restored_peak, restored


def test_story_force_sums_add_the_floors_above_each_story():
    acc = np.arange(12.0).reshape(3, 4)  # 3 instants, floors 0..3
    expected = np.column_stack([acc[:, 1:].sum(axis=1), acc[:, 2:].sum(axis=1), acc[:, 3]])
    np.testing.assert_array_equal(shear.story_force_sums(acc), expected)


def test_yielded_stories_get_back_the_peak_the_high_pass_took(ground):
    # stories 1 and 4 reach ductility 6-8 and the high-pass alone loses a third or more
    b = shear_building(HEIGHTS, first_period_s=0.8)
    true, hp, restored, info = _through_step5(b, 3.4 * ground)
    assert true.max() > 0.025  # a red building
    far = true > 4 * np.asarray(b.yield_drift_ratio)
    assert far[[0, 3]].all()
    assert np.all(hp[far] / true[far] - 1 < -0.3)
    np.testing.assert_allclose(restored[far], true[far], rtol=0.15)
    assert np.all(info.flow_intervals[far] > 0)
    assert np.all(info.apparent_ductility[far] >= shear.MIN_APPARENT_DUCTILITY)
    # the stories that yielded less (ductility 2-3) are taken as elastic: the force's
    # low band alone recovers little of their plastic drift, but never overshoots
    assert np.all((restored[~far] >= 0.98 * hp[~far]) & (restored[~far] <= true[~far]))
    assert np.all(info.applied)


def test_elastic_stories_keep_their_peak(ground):
    b = shear_building(HEIGHTS, first_period_s=0.8)
    elastic = dataclasses.replace(b, story_yield_force_n=tuple(1e15 for _ in HEIGHTS))
    true, _, restored, info = _through_step5(elastic, 0.5 * ground)
    np.testing.assert_allclose(restored, true, rtol=0.05)
    assert np.all(info.applied)
    assert np.all(info.r2 > 0.98)


def test_a_drift_the_force_does_not_explain_is_left_alone():
    rng = np.random.default_rng(1)
    n = 4000
    acc = rng.standard_normal((n, 3))
    drift = rng.standard_normal((n, 2)) * 1e-3  # unrelated to the floors' inertia
    vel = rng.standard_normal((n, 2)) * 1e-2
    out = shear.restore_low_band(drift, vel, acc, FS, CORNER_HZ)
    assert not out.applied.any()
    np.testing.assert_array_equal(out.drift_m, drift)


def test_a_story_under_an_unknown_floor_is_left_alone():
    rng = np.random.default_rng(2)
    acc = rng.standard_normal((1000, 3))
    acc[:, 2] = np.nan  # the top floor unknown: no story's force is known
    drift = rng.standard_normal((1000, 2))
    out = shear.restore_low_band(drift, drift, acc, FS, CORNER_HZ)
    assert not out.applied.any()
    assert np.isnan(out.r2).all()
    np.testing.assert_array_equal(out.drift_m, drift)


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError, match="do not match"):
        shear.restore_low_band(np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((10, 4)), FS, 0.5)
