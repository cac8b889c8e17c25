"""Leveling and headings (pipeline/orientation.py, pipeline/headings.py): closed-form checks
on rotated copies of one record, robustness to sliding samples, the sd against the spread
over noise draws, compass priors and the reasons given where the data are too weak."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from pipeline.filters import butter_sos
from pipeline.headings import HeadingInput, HeadingSettings, building_headings
from pipeline.orientation import (
    compass_heading_rad,
    level,
    level_from_still,
    minimal_rotation,
    phone_to_building,
    relative_heading,
    rotate_horizontal,
    wrap_angle,
)
from pipeline.units import STANDARD_GRAVITY_M_S2

FS = 100.0
N = 6000  # 60 s
G = STANDARD_GRAVITY_M_S2


def band(x: np.ndarray, band_hz: tuple[float, float]) -> np.ndarray:
    return signal.sosfiltfilt(butter_sos(4, band_hz, btype="bandpass", fs=FS), x, axis=0)


def shaking(seed: int, n: int = N) -> np.ndarray:
    """A ground-like horizontal acceleration (n, 2), m/s^2: broadband plus a strong
    low-frequency part (so the quasi-static band below a 2 Hz mode holds shaking)."""
    rng = np.random.default_rng(seed)
    return band(rng.standard_normal((n, 2)), (0.1, 8.0)) + 2.0 * band(
        rng.standard_normal((n, 2)), (0.1, 1.0)
    )


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_about(axis_angle: float, tilt: float) -> np.ndarray:
    """The rotation by ``tilt`` about the horizontal axis at ``axis_angle`` (Rodrigues)."""
    k = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(tilt) * kx + (1.0 - math.cos(tilt)) * (kx @ kx)


def phone_reading(world_h: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """What a phone of ``orientation`` (phone axes in world coordinates, columns) reads of
    the horizontal motion ``world_h`` with gravity: ``Q^T (a + g z)``."""
    world = np.column_stack([world_h, np.full(world_h.shape[0], G)])
    return world @ orientation  # rows: (Q^T a)^T = a^T Q


# --------------------------------------------------------------------------- leveling


@settings(max_examples=60, deadline=None)
@given(
    st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)).filter(
        lambda v: math.hypot(*v) > 1e-3
    )
)
def test_minimal_rotation_takes_any_direction_onto_z(vector):
    x, y, z = vector
    rotation = minimal_rotation(np.array([x, y, z]))
    u = np.array([x, y, z]) / math.sqrt(x * x + y * y + z * z)
    np.testing.assert_allclose(rotation @ u, [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    # minimal: the axis is horizontal, so the angle is the tilt itself
    angle = math.acos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))
    assert angle == pytest.approx(math.acos(np.clip(u[2], -1.0, 1.0)), abs=1e-7)


def test_face_down_turns_about_the_phones_x_axis():
    np.testing.assert_array_equal(minimal_rotation(np.array([0.0, 0.0, -G])), np.diag([1, -1, -1]))
    near = minimal_rotation(np.array([1e-9, 0.0, -G]))
    np.testing.assert_allclose(near @ np.array([1e-9, 0.0, -G]) / G, [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match="non-zero"):
        minimal_rotation(np.zeros(3))


@pytest.mark.parametrize(
    ("axis_deg", "tilt_deg"),
    [(0.0, 0.0), (30.0, 3.0), (200.0, 25.0), (0.0, 90.0), (90.0, 90.0), (45.0, 135.0), (0, 180)],
)
def test_leveling_recovers_tilt_and_heading_of_a_rotated_copy(axis_deg, tilt_deg):
    """The closed-form check: a phone turned by Q = rotz(psi) T (T a tilt about a horizontal
    axis) levels to T's tilt exactly, and its leveled record is the world's turned by -psi,
    so the heading between the world's record and the phone's is psi. Includes a phone
    upright in a holder (90 deg) and one face down (180 deg)."""
    psi = math.radians(-123.0)
    world = shaking(1)
    orientation = rot_z(psi) @ tilt_about(math.radians(axis_deg), math.radians(tilt_deg))
    reading = phone_reading(world, orientation)
    still = phone_reading(np.zeros((1000, 2)), orientation)
    leveling = level_from_still(still)
    assert math.degrees(leveling.tilt_rad) == pytest.approx(tilt_deg, abs=1e-6)
    assert leveling.gravity_m_s2 == pytest.approx(G)
    leveled = level(reading, leveling)
    np.testing.assert_allclose(leveled.vertical_m_s2, 0.0, atol=1e-9)
    rel = relative_heading(world, leveled.horizontal_m_s2, FS)
    assert math.degrees(wrap_angle(rel.angle_rad - psi)) == pytest.approx(0.0, abs=1e-6)
    assert rel.usable and rel.coherence == pytest.approx(1.0)
    building = phone_to_building(leveling, rel.angle_rad)
    np.testing.assert_allclose(building, orientation, atol=1e-9)  # back to the world frame


def test_tilt_sd_matches_the_spread_over_noise_draws():
    orientation = tilt_about(0.7, math.radians(20.0))
    still = phone_reading(np.zeros((500, 2)), orientation)
    rng = np.random.default_rng(4)
    draws = [level_from_still(still + 0.02 * rng.standard_normal(still.shape)) for _ in range(300)]
    spread = np.std([d.tilt_rad for d in draws])
    assert np.median([d.tilt_sd_rad for d in draws]) == pytest.approx(spread, rel=0.15)
    assert abs(np.mean([d.tilt_rad for d in draws]) - math.radians(20.0)) < 3 * spread


def test_bad_still_samples_are_refused():
    with pytest.raises(ValueError, match="n >= 2"):
        level_from_still(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="NaN"):
        level_from_still(np.array([[0.0, 0.0, G], [np.nan, 0.0, G]]))
    with pytest.raises(ValueError, match="zero"):
        level_from_still(np.zeros((5, 3)))


# --------------------------------------------------------------------------- two records


@settings(max_examples=25, deadline=None)
@given(st.floats(-math.pi + 1e-6, math.pi - 1e-6))
def test_relative_heading_of_a_turned_copy_is_exact(angle):
    reference = shaking(2, 2000)
    rel = relative_heading(reference, rotate_horizontal(reference, -angle), FS)
    assert float(wrap_angle(rel.angle_rad - angle)) == pytest.approx(0.0, abs=1e-9)


def test_relative_heading_sd_matches_the_spread_over_noise_draws():
    reference = shaking(3)
    angle = math.radians(37.0)
    other = rotate_horizontal(reference, -angle)
    noise = 0.3 * float(np.std(reference))
    rng = np.random.default_rng(5)
    estimates, sds = [], []
    for _ in range(150):
        rel = relative_heading(
            reference + noise * rng.standard_normal(reference.shape),
            other + noise * rng.standard_normal(reference.shape),
            FS,
        )
        estimates.append(rel.angle_rad)
        sds.append(rel.sd_rad)
    spread = float(np.std(estimates))
    assert float(np.median(sds)) == pytest.approx(spread, rel=0.2)
    assert abs(float(np.mean(estimates)) - angle) < 4 * spread / math.sqrt(150) + 1e-4


def sliding(record: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``record`` with 20 % of its samples, in ten episodes, replaced by what a sliding
    phone reads instead (friction-capped, jerky: nothing like the floor); and the mask."""
    rng = np.random.default_rng(seed)
    out = record.copy()
    mask = np.zeros(record.shape[0], bool)
    for start in np.linspace(0, record.shape[0], 10, endpoint=False).astype(int):
        mask[start + 100 : start + 220] = True
    level_m_s2 = 0.3 * np.max(np.abs(record))
    garbage = np.clip(2.0 * record[mask] @ np.array([[0.0, 1.0], [-1.0, 0.0]]), -level_m_s2, None)
    out[mask] = garbage + 0.5 * level_m_s2 * rng.standard_normal((int(mask.sum()), 2))
    return out, mask


def test_sliding_samples_do_not_turn_the_heading():
    reference = shaking(6)
    angle = math.radians(-150.0)
    other, mask = sliding(rotate_horizontal(reference, -angle), 7)
    assert mask.mean() == pytest.approx(0.2)
    rel = relative_heading(reference, other, FS)
    assert abs(math.degrees(wrap_angle(rel.angle_rad - angle))) < 1.0
    plain = math.atan2(  # least squares without reweighting is turned by the garbage
        np.sum(other[:, 0] * reference[:, 1] - other[:, 1] * reference[:, 0]),
        np.sum(other * reference),
    )
    assert abs(math.degrees(wrap_angle(plain - angle))) > 2.0
    masked = relative_heading(reference, other, FS, weights=(~mask).astype(float))
    assert abs(math.degrees(wrap_angle(masked.angle_rad - angle))) < 1.0


def test_records_with_no_common_motion_get_a_reason():
    rel = relative_heading(shaking(8), shaking(9), FS)
    assert not rel.usable
    assert "do not agree" in rel.reason or "no common motion" in rel.reason
    short = relative_heading(shaking(8, 150), shaking(8, 150), FS)
    assert "fewer than two blocks" in short.reason


# --------------------------------------------------------------------------- compass


def test_compass_heading_wraps_and_ignores_a_vertical_x_axis():
    flat = level_from_still(np.tile([0.0, 0.0, G], (10, 1)))
    # x axis at azimuth 359 deg, building x at 1 deg: the phone is turned 2 deg ccw
    assert math.degrees(compass_heading_rad(359.0, flat, 1.0)) == pytest.approx(2.0)
    assert math.degrees(compass_heading_rad(1.0, flat, 359.0)) == pytest.approx(-2.0)
    assert math.degrees(compass_heading_rad(90.0, flat)) == pytest.approx(-90.0)
    upright = level_from_still(np.tile([0.0, G, 0.0], (10, 1)))  # x stays horizontal
    assert math.degrees(compass_heading_rad(30.0, upright)) == pytest.approx(-30.0)
    on_its_side = level_from_still(np.tile([G, 0.0, 0.0], (10, 1)))  # x points up
    assert compass_heading_rad(30.0, on_its_side) is None


# --------------------------------------------------------------------------- building


def building_phones(seed: int, floors=(0, 1, 2), per_floor: int = 3, compass_sd_deg=None):
    """Phones at random headings on floors that move with the ground below 1.5 Hz and
    amplify differently along x and y above it (first mode 2 Hz); the true headings."""
    rng = np.random.default_rng(seed)
    ground = shaking(seed + 100, 9000)
    phones, truth = [], {}
    for floor in floors:
        modal = band(ground, (1.5, 3.0)) * np.array([1.0 + floor, 0.5 + 0.8 * floor])
        motion = ground + floor * modal
        for k in range(per_floor):
            device = f"f{floor}-p{k}"
            psi = float(rng.uniform(-math.pi, math.pi))
            truth[device] = psi
            record = rotate_horizontal(motion, -psi) + 0.01 * rng.standard_normal(motion.shape)
            heading_deg = None
            if compass_sd_deg is not None:  # the building's x axis at azimuth 0 (north)
                heading_deg = (-math.degrees(psi) + rng.normal(0, compass_sd_deg)) % 360.0
            flat = level_from_still(np.tile([0.0, 0.0, G], (10, 1)))
            phones.append(HeadingInput(device, floor, record, None, heading_deg, flat))
    return phones, truth


def test_headings_in_the_reference_phones_frame():
    phones, truth = building_phones(11)
    result = building_headings(phones, FS, first_mode_hz=2.0)
    assert result.frame == "reference-phone" and result.base_floor == 0
    offset = truth[result.reference_device]
    for phone in result.phones:
        assert phone.usable and phone.source == "data"
        error = math.degrees(wrap_angle(phone.heading_rad - (truth[phone.device_id] - offset)))
        # floors 1 and 2 are tied through each other in a band reaching their modal part,
        # which amplifies x and y a little differently between them (1.5 vs 1.6 here)
        assert abs(error) < 0.25
    assert result.of(result.reference_device).heading_rad == 0.0


def test_headings_in_the_building_axes_with_compass_priors():
    phones, truth = building_phones(12, compass_sd_deg=30.0)
    result = building_headings(phones, FS, first_mode_hz=2.0, axes_azimuth_deg=0.0)
    assert result.frame == "building-axes"
    assert math.degrees(result.offset_sd_rad) == pytest.approx(30.0 / 3.0, rel=0.05)
    errors = [wrap_angle(p.heading_rad - truth[p.device_id]) for p in result.phones]
    assert abs(math.degrees(np.mean(errors))) < 3 * math.degrees(result.offset_sd_rad)
    assert np.ptp(errors) < math.radians(0.1)  # one common offset: the data tie the rest
    assert all(p.source == "data+compass" and p.usable for p in result.phones)
    # the same building, 90 deg further: every heading moves by -90 deg
    turned = building_headings(phones, FS, first_mode_hz=2.0, axes_azimuth_deg=90.0)
    for a, b in zip(result.phones, turned.phones, strict=True):
        assert math.degrees(wrap_angle(b.heading_rad - a.heading_rad)) == pytest.approx(90.0)


def test_compasses_that_disagree_do_not_fix_the_building_axes():
    phones, _ = building_phones(16, compass_sd_deg=120.0)  # a steel frame bending them all
    result = building_headings(phones, FS, first_mode_hz=2.0, axes_azimuth_deg=0.0)
    assert result.frame == "reference-phone" and "compasses disagree" in result.frame_reason
    assert all(p.usable and p.source == "data" for p in result.phones)


def test_a_lone_phone_with_weak_shaking_gets_a_reason_never_a_silent_heading():
    phones, _ = building_phones(13, floors=(0, 1))
    rng = np.random.default_rng(14)
    lone = HeadingInput("f2-lone", 2, 0.01 * rng.standard_normal((9000, 2)))
    result = building_headings([*phones, lone], FS, first_mode_hz=2.0)
    heading = result.of("f2-lone")
    assert heading.heading_rad is None and not heading.usable
    assert "floor 2 against floor 0" in heading.reason and "no compass" in heading.reason
    # with a compass it is placed by the compass alone, and said to be too uncertain
    flat = level_from_still(np.tile([0.0, 0.0, G], (10, 1)))
    compassed = [
        HeadingInput(p.device_id, p.floor, p.horizontal_m_s2, None, 10.0, flat) for p in phones
    ]
    lone = HeadingInput("f2-lone", 2, lone.horizontal_m_s2, None, 200.0, flat)
    result = building_headings([*compassed, lone], FS, first_mode_hz=2.0)
    heading = result.of("f2-lone")
    assert heading.source == "compass" and heading.heading_rad is not None
    assert heading.sd_rad > math.radians(30.0)
    assert "too uncertain" in heading.reason


def test_a_building_with_no_usable_shaking_has_no_frame():
    phones = [HeadingInput(f"p{k}", 0, np.zeros((3000, 2)), np.zeros(3000)) for k in range(2)]
    result = building_headings(phones, FS, first_mode_hz=2.0)
    assert result.reference_device is None
    assert all(p.heading_rad is None and "no usable samples" in p.reason for p in result.phones)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="quasi_static_fraction"):
        HeadingSettings(quasi_static_fraction=1.5)
    with pytest.raises(ValueError, match="compass_sd_deg"):
        HeadingSettings(compass_sd_deg=0.0)
    with pytest.raises(ValueError, match="first_mode_hz"):
        building_headings([], FS, first_mode_hz=0.0)
