"""The chain's orientation step (pipeline/orient.py): lags between phones whatever their
headings, headings of leveled, turned and shifted copies of one building's records
recovered in closed form, and a reason, never a guess, for a phone the data cannot place."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from pipeline import io, orient
from pipeline.config import chain_config
from pipeline.filters import butter_sos
from pipeline.orientation import minimal_rotation, rotate_horizontal, wrap_angle
from pipeline.preprocess import denoise_phone, own_grid
from pipeline.units import STANDARD_GRAVITY_M_S2 as G

FS = 200.0
STILL_S, SHAKE_S, AFTER_S = 12.0, 20.0, 12.0
CFG = chain_config()


def ground(seed: int) -> np.ndarray:
    """A horizontal ground acceleration (n, 2), m/s^2, broadband 0.1-8 Hz under a taper,
    stillness either side."""
    rng = np.random.default_rng(seed)
    n_shake = int(SHAKE_S * FS)
    sos = butter_sos(4, (0.1, 8.0), btype="bandpass", fs=FS)
    shake = signal.sosfiltfilt(sos, rng.standard_normal((n_shake, 2)), axis=0)
    shake *= signal.windows.tukey(n_shake, 0.3)[:, None]
    shake *= 1.5 / np.max(np.abs(shake))
    pad = np.zeros((int(STILL_S * FS), 2)), np.zeros((int(AFTER_S * FS), 2))
    return np.vstack([pad[0], shake, pad[1]])


def floor_motion(base: np.ndarray, mode_hz: float) -> np.ndarray:
    """The absolute acceleration of a floor over a 5 %-damped mode at ``mode_hz`` (both
    axes alike), from the base's."""
    w = 2 * math.pi * mode_hz
    sys = signal.lti([2 * 0.05 * w, w**2], [1, 2 * 0.05 * w, w**2])
    t = np.arange(base.shape[0]) / FS
    return np.column_stack([signal.lsim(sys, base[:, c], t)[1] for c in (0, 1)])


def phone(
    device: str,
    floor: int,
    motion: np.ndarray,
    heading_deg: float,
    *,
    tilt_axis=(0.3, -0.2, 1.0),
    lag_s: float = 0.0,
    seed: int = 0,
    compass_deg: float | None = None,
) -> io.PhoneRecording:
    """A phone turned by ``heading_deg`` (its x axis from building x, counterclockwise),
    tilted so that gravity falls along ``tilt_axis`` of its frame, with a clock late by
    ``lag_s``, reading ``motion`` (building frame) plus white noise."""
    rng = np.random.default_rng(seed)
    n = motion.shape[0]
    leveled = np.column_stack(
        [rotate_horizontal(motion, -math.radians(heading_deg)), np.full(n, G)]
    )
    to_phone = minimal_rotation(np.asarray(tilt_axis, dtype=float)).T  # leveled -> phone
    acc = leveled @ to_phone.T + 0.02 * rng.standard_normal((n, 3))
    time_s = 1.8e9 + lag_s + np.arange(n) / FS
    meta = io.PhoneMetadata(
        device_id=device,
        building_id="b",
        floor=floor,
        model="galaxy-s7",
        nominal_rate_hz=FS,
        heading_deg=compass_deg,
    )
    return io.PhoneRecording(meta, time_s, acc, "contract")


def prepared(recordings: list[io.PhoneRecording]):
    """The recordings through stamps, leveling and step 1, as the chain has them before
    the orientation step."""
    epoch = math.floor(min(float(r.time_s[0]) for r in recordings))
    out = []
    for r in recordings:
        leveled = orient.level_grid(own_grid(r, fs_hz=FS, epoch_s=epoch, cfg=CFG))
        out.append((denoise_phone(leveled.grid, CFG), leveled.leveling))
    return out


def run(recordings, axes_azimuth_deg=None):
    phones = prepared(recordings)
    return orient.orient_phones(
        [p for p, _ in phones],
        [lev for _, lev in phones],
        [r.device_id for r in recordings],
        [r.metadata.floor for r in recordings],
        [np.zeros(p.own.n_samples, dtype=bool) for p, _ in phones],
        [r.metadata.heading_deg for r in recordings],
        axes_azimuth_deg,
        FS,
        CFG,
    )


@pytest.mark.parametrize("turn_deg", [0.0, 90.0, 155.0, -120.0])
def test_the_lag_between_two_phones_does_not_depend_on_their_headings(turn_deg):
    z = ground(1)
    a = z[:, 0] + 1j * z[:, 1]
    late = 37.4  # samples
    b = np.interp(np.arange(a.size) - late, np.arange(a.size), a.real) + 1j * np.interp(
        np.arange(a.size) - late, np.arange(a.size), a.imag
    )
    b *= np.exp(-1j * math.radians(turn_deg))
    assert orient._lag(b, a, round(2.0 * FS), FS, 0.02)[0] == pytest.approx(late, abs=0.3)


def test_a_floor_swaying_at_one_mode_is_placed_where_the_clocks_agree():
    # Narrow-band motion along one line: the complex correlation's magnitude is nearly as
    # high half a period away (the line's sign is lost with the angle); the peak the
    # phones' NTP clocks agree with is taken, not the one half a period off.
    t = np.arange(int(40 * FS)) / FS
    rng = np.random.default_rng(3)
    line = np.sin(2 * math.pi * 1.4 * t) * np.exp(-(((t - 20) / 6) ** 2))
    line += 0.05 * signal.sosfiltfilt(
        butter_sos(4, (0.5, 8.0), btype="bandpass", fs=FS), rng.standard_normal(t.size)
    )
    a = line * np.exp(1j * 0.4)
    for late in (6.0, -9.0):  # 30 and -45 ms; half a period is 71 samples
        b = np.interp(t * FS - late, t * FS, line) * np.exp(1j * 2.0)
        assert orient._lag(b, a, round(2.0 * FS), FS, 0.02)[0] == pytest.approx(late, abs=1.0)


def test_headings_of_turned_tilted_and_late_phones_are_recovered():
    base = ground(7)
    upper = floor_motion(base, 1.6)
    # each floor has one phone whose clock is far off (most are NTP-synced to 20 ms)
    truth = {"g0": 0.0, "g1": 131.0, "g2": 250.0, "u0": -62.0, "u1": 17.0, "u2": 95.0}
    recordings = [
        phone("g0", 0, base, truth["g0"], seed=1),
        phone("g1", 0, base, truth["g1"], tilt_axis=(0.0, 1.0, 0.05), lag_s=0.43, seed=2),
        phone("g2", 0, base, truth["g2"], lag_s=0.01, seed=5),
        phone("u0", 1, upper, truth["u0"], lag_s=-0.61, seed=3),
        phone("u1", 1, upper, truth["u1"], tilt_axis=(-0.1, 0.05, 1.0), lag_s=0.02, seed=4),
        phone("u2", 1, upper, truth["u2"], lag_s=-0.015, seed=6),
    ]
    found, alignment = run(recordings)
    assert alignment.frame == "reference-phone"
    ref = alignment.reference_device
    by_id = dict(zip(truth, found, strict=True))
    assert all(o.reason is None for o in found)
    for device, o in by_id.items():
        expected = math.radians(truth[device] - truth[ref])
        assert abs(wrap_angle(o.heading_rad - expected)) < math.radians(1.0), device
        assert o.heading_sd_rad < math.radians(2.0)
    # the phone upright in a holder is leveled like the others
    assert by_id["g1"].leveling.tilt_rad == pytest.approx(math.radians(87.1), abs=0.01)
    assert alignment.lags_s["g1"] - alignment.lags_s["g0"] == pytest.approx(0.43, abs=0.01)


def test_a_lone_phone_without_shaking_to_compare_gets_a_reason():
    base = ground(11)
    still = np.zeros_like(base)  # its floor seems not to move: nothing ties it to the base
    recordings = [
        phone("g0", 0, base, 0.0, seed=1, compass_deg=90.0),
        phone("g1", 0, base, 40.0, seed=2, compass_deg=50.0),
        phone("lone", 1, still, 75.0, seed=3),
        phone("lone-compass", 2, still, 10.0, seed=4, compass_deg=200.0),
    ]
    found, _ = run(recordings)
    by_id = {r.device_id: o for r, o in zip(recordings, found, strict=True)}
    assert by_id["g0"].reason is None and by_id["g1"].reason is None
    for device in ("lone", "lone-compass"):
        assert by_id[device].reason is not None and "heading" in by_id[device].reason
    # the compass places it, but far too loosely to be used
    assert by_id["lone-compass"].source == "compass"


def test_a_phone_picked_up_during_the_recording_is_cut_there():
    base = ground(5)
    recording = phone("p", 0, base, 30.0, seed=1)
    acc = np.array(recording.acc_m_s2)
    cut = int(36.0 * FS)  # picked up 4 s after the shaking ends, tilted 40 deg in the hand
    hand = minimal_rotation(np.array([math.sin(math.radians(40)), 0.0, 1.0]))
    acc[cut:] = acc[cut:] @ hand
    picked = io.PhoneRecording(recording.metadata, recording.time_s, acc, "contract")
    epoch = math.floor(float(recording.time_s[0]))
    still = orient.level_grid(own_grid(recording, fs_hz=FS, epoch_s=epoch, cfg=CFG))
    moved = orient.level_grid(own_grid(picked, fs_hz=FS, epoch_s=epoch, cfg=CFG))
    assert still.moved is None and still.grid.own.valid.all()
    assert moved.moved is not None and "moved at" in moved.moved
    kept = moved.grid.own.valid
    # left out from about the pick-up (within the averaging window) to the end
    assert abs(np.argmin(kept) / FS - 36.0) < orient.MOVED_AVERAGE_S
    assert not kept[cut:].any() and kept[: int(30 * FS)].all()
    # the shaking itself (up to 2.3 m/s^2 here) never reads as a move
    assert np.max(np.abs(base)) > 1.0
