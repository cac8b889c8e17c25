"""Phone poses of the simulator (clients.sim.orientation): frames, gravity, compass."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim import orientation
from pipeline.units import STANDARD_GRAVITY_M_S2 as G


def still(n: int = 1) -> np.ndarray:
    return orientation.level_specific_force(np.zeros((n, 2)))


def test_an_aligned_phone_is_the_building_frame():
    pose = orientation.draw_pose(np.random.default_rng(0), 30.0, orientation="aligned")
    assert pose.heading_deg == 30.0 and pose.yaw_deg == 0.0 and pose.tilt_deg == 0.0
    np.testing.assert_array_equal(pose.phone_to_building, np.eye(3))


@pytest.mark.parametrize("seed", range(5))
def test_poses_are_rotations_and_a_still_phone_reads_gravity(seed):
    rng = np.random.default_rng(seed)
    for mount in orientation.MOUNTS:
        pose = orientation.draw_pose(rng, 10.0, orientation="random", mount=mount)
        r = pose.phone_to_building
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        in_plane, normal = pose.surface_forcing(still())
        reading = pose.phone_reading(in_plane, normal)[0]
        # The still phone reads R^T (0, 0, g), |g| in all.
        np.testing.assert_allclose(reading, r.T @ [0.0, 0.0, G], atol=1e-12)
        assert np.linalg.norm(reading) == pytest.approx(G)
        assert 0.0 <= pose.tilt_deg <= orientation.DEFAULT_MAX_TILT_DEG
        if mount == "flat":
            # The slope pulls with g sin(tilt) in the plane; the normal force is g cos(tilt).
            assert reading[2] == pytest.approx(G * math.cos(math.radians(pose.tilt_deg)))
            assert np.hypot(*in_plane[0]) == pytest.approx(
                G * math.sin(math.radians(pose.tilt_deg))
            )
        else:
            # Upright in a holder: the phone's top (y) carries most of gravity.
            assert reading[1] > 0.9 * G


def test_heading_is_the_azimuth_of_the_phone_x_axis():
    # Building x points north-east (45 deg); a phone facing east (90) is turned 45 deg
    # clockwise from it, so a building-x acceleration reads +cos 45 on the phone's x and
    # +sin 45 on its y (y is 90 deg counter-clockwise from x).
    pose = orientation.pose(90.0, 45.0)
    assert pose.yaw_deg == pytest.approx(315.0)
    a = orientation.level_specific_force(np.array([[1.0, 0.0]]))
    reading = pose.phone_reading(*pose.surface_forcing(a))[0]
    np.testing.assert_allclose(reading, [math.sqrt(0.5), math.sqrt(0.5), G], atol=1e-12)
    # The phone's x axis in the building frame points at azimuth 90 (east): from building x
    # (azimuth 45) that is 45 deg clockwise.
    x_axis = pose.phone_to_building[:, 0]
    assert math.degrees(math.atan2(x_axis[1], x_axis[0])) == pytest.approx(-45.0)


def test_random_headings_cover_the_circle_and_tilts_stay_small():
    rng = np.random.default_rng(1)
    poses = [orientation.draw_pose(rng, 0.0, orientation="random") for _ in range(400)]
    headings = np.array([p.heading_deg for p in poses])
    assert np.all((headings >= 0.0) & (headings < 360.0))
    counts = np.histogram(headings, bins=4, range=(0, 360))[0]
    assert np.all(counts > 70)
    assert max(p.tilt_deg for p in poses) <= orientation.DEFAULT_MAX_TILT_DEG


def test_compass_errors_are_tens_of_degrees_with_a_heavy_tail():
    rng = np.random.default_rng(2)
    readings = np.array(
        [orientation.compass_heading_deg(100.0, rng, "concrete") for _ in range(2000)]
    )
    steel = np.array(
        [orientation.compass_heading_deg(100.0, rng, "steel-moment-frame") for _ in range(2000)]
    )
    assert np.all((readings >= 0.0) & (readings < 360.0))
    err = np.abs((readings - 100.0 + 180.0) % 360.0 - 180.0)
    err_steel = np.abs((steel - 100.0 + 180.0) % 360.0 - 180.0)
    assert 5.0 < np.median(err) < 20.0
    assert np.median(err_steel) > 1.3 * np.median(err)
    assert np.mean(err_steel > 60.0) > 0.02  # a heavy tail, not a Gaussian's


def test_bad_choices_are_refused():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="orientation"):
        orientation.draw_pose(rng, 0.0, orientation="sideways")
    with pytest.raises(ValueError, match="mount"):
        orientation.pose(0.0, 0.0, mount="pocket")
    with pytest.raises(ValueError, match="max_tilt_deg"):
        orientation.draw_pose(rng, 0.0, orientation="random", max_tilt_deg=45.0)
