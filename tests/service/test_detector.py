"""The per-device STA/LTA trigger and the device stream's bounds (no database, no transport)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.transport.base import DeviceInfo
from service.wire import Frame, FrameKind
from service.workers.buffer import MAX_PENDING_CHUNKS, DeviceStream
from service.workers.detector import StaLta

FS_HZ = 200.0
NOISE_SD = 0.01  # m/s^2 per axis
STEP_NS = round(1e9 / FS_HZ)
T0_NS = 1_767_225_600 * 1_000_000_000


def record(duration_s: float, *, burst=None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Still phone (gravity on z, white noise), plus ``burst = (t0_s, t1_s, amp)`` on x at 2 Hz."""
    n = round(duration_s * FS_HZ)
    rng = np.random.default_rng(seed)
    acc = rng.normal(0.0, NOISE_SD, size=(n, 3)) + np.array([0.0, 0.0, 9.81])
    t_s = np.arange(n) / FS_HZ
    if burst is not None:
        t0, t1, amp = burst
        inside = (t_s >= t0) & (t_s < t1)
        acc[inside, 0] += amp * np.sin(2 * np.pi * 2.0 * (t_s[inside] - t0))
    return T0_NS + STEP_NS * np.arange(n, dtype=np.int64), acc


def detector(**kw) -> StaLta:
    params = dict(fs_hz=FS_HZ, sta_s=1.0, lta_s=10.0, trigger_ratio=4.0, detrigger_ratio=1.5)
    params.update(kw)
    return StaLta(**params)


def run(det: StaLta, t, acc, chunk: int = 200) -> list:
    seen = []
    for i in range(0, t.size, chunk):
        for trig in det.process(t[i : i + chunk], acc[i : i + chunk]):
            if all(trig is not s for s in seen):
                seen.append(trig)
    return seen


def test_noise_alone_never_triggers():
    t, acc = record(120.0, seed=1)
    det = detector()
    det.set_noise(acc[:2000].mean(axis=0), acc[:2000].std(axis=0, ddof=1))
    assert run(det, t, acc) == []
    assert det.trigger is None


def test_a_burst_triggers_once_at_its_onset_and_ends_after_it():
    amp = 0.2
    t, acc = record(60.0, burst=(30.0, 35.0, amp), seed=2)
    det = detector()
    det.set_noise(acc[:2000].mean(axis=0), acc[:2000].std(axis=0, ddof=1))
    triggers = run(det, t, acc)
    assert len(triggers) == 1
    trig = triggers[0]
    # closed form: STA (time constant 1 s) climbs from the noise energy E_n towards
    # E_n + amp^2/2, and the ratio to E_n reaches 4 after -ln(1 - 3 E_n / (amp^2 / 2)) s
    noise_energy = 3 * NOISE_SD**2
    on_expected_s = 30.0 - math.log(1 - 3 * noise_energy / (amp**2 / 2))
    on_s = (trig.on_ns - T0_NS) / 1e9
    assert on_s == pytest.approx(on_expected_s, abs=0.1)
    # after the burst STA decays from ~amp^2/2 towards E_n with 1 s; against a frozen LTA of
    # at least E_n the ratio is below 1.5 once amp^2/2 exp(-t) < 0.5 E_n, so at the latest
    # ln(amp^2 / E_n) s after the burst (an LTA that rose before the trigger only shortens it)
    off_s = (trig.off_ns - T0_NS) / 1e9
    assert 35.0 < off_s < 35.0 + math.log(amp**2 / noise_energy) + 1.0
    assert trig.peak_ratio > 4.0


def test_the_noise_floor_sets_the_threshold():
    """A sinusoid of amplitude a over noise of sd s per axis has a steady energy ratio
    1 + a^2 / (6 s^2): 1.67 for a = 2 s (no trigger at 4), 17.7 for a = 10 s (one)."""
    for amp_sd, triggers_expected in ((2.0, 0), (10.0, 1)):
        t, acc = record(60.0, burst=(30.0, 40.0, amp_sd * NOISE_SD), seed=3)
        det = detector()
        det.set_noise(acc[:2000].mean(axis=0), acc[:2000].std(axis=0, ddof=1))
        assert len(run(det, t, acc)) == triggers_expected, amp_sd


def test_without_a_noise_window_the_detector_warms_up_first():
    t, acc = record(30.0, burst=(2.0, 6.0, 0.5), seed=4)
    det = detector()
    assert run(det, t, acc) == []  # within the first lta_s nothing can fire
    assert det.ready


def test_a_trigger_longer_than_the_limit_is_ended():
    t, acc = record(80.0, burst=(10.0, 80.0, 0.5), seed=5)
    det = detector(max_trigger_s=20.0)
    det.set_noise(acc[:1000].mean(axis=0), acc[:1000].std(axis=0, ddof=1))
    triggers = run(det, t, acc)
    first = triggers[0]
    assert first.off_ns is not None
    assert (first.off_ns - first.on_ns) / 1e9 == pytest.approx(20.0, abs=0.01)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="sta_s < lta_s"):
        detector(sta_s=10.0, lta_s=1.0)
    with pytest.raises(ValueError, match="detrigger_ratio"):
        detector(detrigger_ratio=5.0)


# --------------------------------------------------------------------------- the stream


def stream(reorder_s: float = 5.0, buffer_s: float = 600.0, max_triggers: int = 64):
    info = DeviceInfo("b17-f1-p01", "b17", 1, FS_HZ)
    return DeviceStream(
        info=info,
        detector=detector(),
        reorder_s=reorder_s,
        buffer_s=buffer_s,
        max_triggers=max_triggers,
    )


def chunks(t, acc, n: int = 50) -> list[Frame]:
    return [
        Frame(FrameKind.CHUNK, "b17-f1-p01", k, t[i : i + n], acc[i : i + n])
        for k, i in enumerate(range(0, t.size, n))
    ]


def test_the_reorder_buffer_stays_within_its_bound_and_gives_up_a_gap():
    t, acc = record(60.0, seed=6)
    frames = chunks(t, acc)  # 0.25 s each
    s = stream(reorder_s=5.0)
    s.add(frames[0], 0.0)
    bound = s.max_pending_samples
    assert bound == 1000  # 5 s at 200 Hz
    ran_total = 1
    for frame in frames[2:]:  # seq 1 never comes
        ran, late = s.add(frame, 0.0)
        ran_total += len(ran)
        assert not late
        assert s.pending_samples <= bound
        assert len(s.pending) <= MAX_PENDING_CHUNKS
    assert s.skipped_seqs == 1
    ran_total += len(s.flush())
    assert ran_total == len(frames) - 1
    assert s.latest_ns == int(t[-1])
    # seq 1 at last: late, not run through the detector
    assert s.add(frames[1], 1.0) == ([], True)


def test_the_trigger_history_is_bounded_in_count_and_in_data_time():
    # ten bursts, 20 s apart, in a 200 s record
    t, acc = record(200.0, seed=7)
    t_s = np.arange(t.size) / FS_HZ
    for k in range(10):
        inside = (t_s >= 20 * k + 12) & (t_s < 20 * k + 14)
        acc[inside, 0] += 0.5
    s = stream(max_triggers=4, buffer_s=60.0)
    s.set_noise((acc[:2000].mean(axis=0), acc[:2000].std(axis=0, ddof=1)))
    for frame in chunks(t, acc, n=200):
        s.add(frame, 0.0)
        assert len(s.triggers) <= 4
    assert len(s.triggers) >= 2
    horizon = s.latest_ns - 60 * 1_000_000_000
    assert all(trig.end_ns(s.latest_ns) >= horizon for trig in s.triggers)
