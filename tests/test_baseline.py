"""The conventional baseline (pipeline.seedrepro.baseline): closed forms and PEER's processing."""

import numpy as np

from clients.sim.groundmotion import read_ground_motion
from pipeline import io
from pipeline.seedrepro.baseline import acc_to_displacement, assess_baseline, highpass_acausal
from pipeline.units import STANDARD_GRAVITY_M_S2

FS_HZ = 200.0
EPOCH_S = 1_798_761_600.0
RECORD_S = 60.0
SHAKE_S = (10.0, 50.0)
FREQ_HZ = 1.0


def _drift_and_acc(amplitude_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t (s), u(t) = A w(t) sin(2 pi f t) with a sin^2 envelope w, and u'' in closed form."""
    t = np.arange(round(RECORD_S * FS_HZ)) / FS_HZ
    a = np.pi / (SHAKE_S[1] - SHAKE_S[0])
    tau = t - SHAKE_S[0]
    on = (t >= SHAKE_S[0]) & (t <= SHAKE_S[1])
    w = np.where(on, np.sin(a * tau) ** 2, 0.0)
    dw = np.where(on, a * np.sin(2 * a * tau), 0.0)
    ddw = np.where(on, 2 * a**2 * np.cos(2 * a * tau), 0.0)
    om = 2 * np.pi * FREQ_HZ
    s, ds, dds = np.sin(om * t), om * np.cos(om * t), -(om**2) * np.sin(om * t)
    u = amplitude_m * w * s
    acc = amplitude_m * (ddw * s + 2 * dw * ds + w * dds)
    return t, u, acc


def _phone(building: io.Building, floor: int, k: int, t: np.ndarray, ax: np.ndarray):
    meta = io.PhoneMetadata(
        device_id=f"b-f{floor}-p{k}",
        building_id=building.building_id,
        floor=floor,
        model="galaxy-s7",
        nominal_rate_hz=FS_HZ,
    )
    acc = np.column_stack([ax, np.zeros_like(ax), np.full_like(ax, STANDARD_GRAVITY_M_S2)])
    return io.PhoneRecording(meta, EPOCH_S + t, acc, "contract")


def _reading(heights_m, phone_floors, floor_acc):
    building = io.Building("b", tuple(heights_m), "steel-moment-frame")
    recs = []
    t = floor_acc["t"]
    for floor in phone_floors:
        for k in range(2):  # two identical perfect phones per floor
            recs.append(_phone(building, floor, k, t, floor_acc[floor]))
    return io.FolderReading(building=building, recordings=tuple(recs), failures=())


def test_recovers_a_known_sinusoidal_drift():
    height_m = 3.5
    t, u, acc = _drift_and_acc(amplitude_m=0.042)  # peak drift 1.2 %: yellow
    floor_acc = {"t": t, 0: np.zeros_like(t), 1: acc}
    result = assess_baseline(_reading([height_m], [0, 1], floor_acc), fs=FS_HZ)

    true_peak = np.max(np.abs(u)) / height_m
    story = result["stories"][0]
    assert story["source"] == "measured"
    assert abs(story["peak_idr"] - true_peak) / true_peak < 0.01
    assert result["tag"] == "yellow"
    assert result["max_peak_idr"] == story["peak_idr"]
    assert result["floors"][1]["devices_used"] == ["b-f1-p0", "b-f1-p1"]
    assert abs(result["floors"][1]["peak_displacement_m"] - np.max(np.abs(u))) < 0.01 * 0.042
    assert result["floors"][0]["peak_displacement_m"] < 1e-9


def test_floor_without_phones_makes_its_stories_unknown():
    t, _, acc = _drift_and_acc(amplitude_m=0.042)
    floor_acc = {"t": t, 0: np.zeros_like(t), 1: acc}
    result = assess_baseline(_reading([3.5, 3.5], [0, 1], floor_acc), fs=FS_HZ)

    assert [s["source"] for s in result["stories"]] == ["measured", "unknown"]
    assert result["stories"][1]["peak_idr"] is None
    assert result["floors"][2]["peak_displacement_m"] is None
    # a missing story is never read as 0: a yellow drift elsewhere cannot make the tag yellow
    assert result["tag"] == "unknown"


def test_peer_displacement_after_the_same_highpass(ground_motions_dir):
    folder = ground_motions_dir / "with_velocity_displacement"
    acc = read_ground_motion(folder / "RSN1616_DUZCE_362-N.AT2")
    peer = read_ground_motion(folder / "RSN1616_DUZCE_362-N.DT2")
    assert (acc.quantity, peer.quantity) == ("acceleration", "displacement")
    assert acc.dt_s == peer.dt_s and acc.values.size == peer.values.size

    ours = acc_to_displacement(acc.values, acc.fs, highpass_hz=0.1)
    reference = highpass_acausal(peer.values, acc.fs, highpass_hz=0.1)
    nrmse = np.sqrt(np.mean((ours - reference) ** 2) / np.mean(reference**2))
    assert nrmse < 0.05
    peak_ours, peak_ref = np.max(np.abs(ours)), np.max(np.abs(reference))
    assert abs(peak_ours - peak_ref) / peak_ref < 0.02


def test_displacement_of_white_noise_matches_its_spectral_integral():
    # Stationary white noise of sd sigma at fs has the one-sided density 2 sigma^2 / fs; the
    # displacement variance is its integral times |H|^4 (filtfilt runs H twice) / (2 pi f)^4.
    # Without zero padding the filter's start-up transient, integrated twice, is far larger.
    fs, sigma, corner, order = 100.0, 0.2, 0.1, 4
    f = np.linspace(1e-4, fs / 2, 1_000_001)
    h2 = 1.0 / (1.0 + (corner / f) ** (2 * order))
    expected_sd = np.sqrt(np.trapezoid(2 * sigma**2 / fs * h2**2 / (2 * np.pi * f) ** 4, f))

    acc = sigma * np.random.default_rng(1).standard_normal((round(120 * fs), 40))
    disp = acc_to_displacement(acc, fs, highpass_hz=corner, order=order)
    measured_sd = np.sqrt(np.mean(disp**2))
    assert 0.85 < measured_sd / expected_sd < 1.15
