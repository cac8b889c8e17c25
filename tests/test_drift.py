"""Step 6: drift ratios and the not-a-knot spline over height (seed §5.2.4)."""

import numpy as np
import pytest

from pipeline.drift import (
    fill_missing_floors,
    floor_elevations_m,
    peak_abs,
    peak_length,
    story_drift_ratios,
    story_sources,
)

HEIGHTS = [4.0, 3.5, 3.5, 3.5, 3.5]


def test_spline_reproduces_a_cubic_over_height_exactly():
    """A not-a-knot cubic through >= 4 points is exact for any cubic profile."""
    z = floor_elevations_m(HEIGHTS)
    t = np.linspace(0, 1, 7)[:, None]
    profile = 1e-3 * (0.5 * z + 0.2 * z**2 - 0.01 * z**3)
    disp = np.sin(2 * np.pi * t) * profile
    measured = np.array([True, True, False, True, True, True])
    out = fill_missing_floors(np.where(measured, disp, 99.0), measured, HEIGHTS)
    np.testing.assert_allclose(out.disp_m, disp, atol=1e-12)
    assert out.floor_source == ("measured",) * 2 + ("interpolated",) + ("measured",) * 3


def test_floors_outside_the_measured_range_stay_unknown():
    measured = np.array([True, True, True, True, False, False])
    disp = np.ones((3, 6))
    out = fill_missing_floors(disp, measured, HEIGHTS)
    assert np.all(np.isnan(out.disp_m[:, 4:]))
    assert out.floor_source[4:] == ("unknown", "unknown")
    assert story_sources(out.floor_source) == ("measured",) * 3 + ("unknown",) * 2


def test_three_points_give_the_parabola():
    heights = [3.0, 3.0, 3.0]
    z = floor_elevations_m(heights)
    disp = (0.01 * z + 0.002 * z**2)[None, :]
    measured = np.array([True, False, True, True])
    out = fill_missing_floors(disp, measured, heights)
    assert out.disp_m[0, 1] == pytest.approx(disp[0, 1], rel=1e-12)
    assert story_sources(out.floor_source) == ("interpolated", "interpolated", "measured")


def test_drift_ratio_definition():
    disp = np.array([[0.0, 0.04, 0.06, 0.05, 0.05, 0.06]])
    idr = story_drift_ratios(disp, HEIGHTS)
    np.testing.assert_allclose(idr[0], [0.01, 0.02 / 3.5, -0.01 / 3.5, 0.0, 0.01 / 3.5])
    np.testing.assert_allclose(peak_abs(np.array([[0.1, np.nan], [-0.3, np.nan]])), [0.3, np.nan])
    with pytest.raises(ValueError, match="need 6 floors"):
        story_drift_ratios(np.zeros((2, 4)), HEIGHTS)


def test_the_peak_length_of_a_drift_vector():
    t = np.linspace(0.0, 2.0 * np.pi, 2001)[:, None]
    # a story whirling on a 3:4 ellipse: its length peaks at 4, neither component's peak
    # nor their sum
    x, y = 3.0 * np.cos(t), 4.0 * np.sin(t)
    assert peak_length([x, y])[0] == pytest.approx(4.0, abs=1e-6)
    # along one axis it is the absolute peak, exactly
    np.testing.assert_array_equal(peak_length([x]), peak_abs(x))
    # the length of two in-phase components is their hypot
    assert peak_length([x, x])[0] == pytest.approx(3.0 * np.sqrt(2.0))
    # a story unknown on both axes stays unknown
    unknown = np.full((5, 1), np.nan)
    assert np.isnan(peak_length([unknown, unknown])[0])
