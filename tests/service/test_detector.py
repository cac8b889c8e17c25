"""The per-device STA/LTA trigger and the device stream's bounds (no database, no transport)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from pipeline import trigger as detector_module
from pipeline.trigger import StaLta, process_many
from protocol.wire import Frame, FrameKind
from service.transport.base import DeviceInfo
from service.workers.buffer import MAX_PENDING_CHUNKS, DetectionBatch, DeviceStream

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


# --------------------------------------------------------------------------- batched detection


def bursty_records(k: int, duration_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` phones' records of ``duration_s``: noise plus random steps and bursts on x."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * FS_HZ)
    acc = rng.normal(0.0, NOISE_SD, size=(k, n, 3)) + np.array([0.0, 0.0, 9.81])
    for j in range(k):
        for _ in range(4):
            start = int(rng.integers(0, n - 100))
            acc[j, start : start + int(rng.integers(20, 6000)), 0] += rng.uniform(0.01, 1.0)
    return T0_NS + STEP_NS * np.arange(n, dtype=np.int64), acc.astype(np.float32)


def state(det: StaLta) -> tuple:
    trig = det.trigger
    return (
        det.mean.tobytes() if det.mean is not None else None,
        det.sta,
        det.lta,
        det.seen,
        None if trig is None else (trig.on_ns, trig.peak_ratio),
    )


@pytest.mark.parametrize("batch_samples", [detector_module.BATCH_SAMPLES, 500])
def test_process_many_is_process_chunk_by_chunk_bit_for_bit(batch_samples, monkeypatch):
    # 24 phones (a third with a noise window), chunks of irregular lengths, 60 s with bursts
    # longer than max_trigger_s: triggers on, off, cut, and chunks that trigger mid-way;
    # with 500 samples per vectorised step the phones are stacked a few at a time
    monkeypatch.setattr(detector_module, "BATCH_SAMPLES", batch_samples)
    k = 24
    t, acc = bursty_records(k, 60.0, seed=11)
    one = [detector(max_trigger_s=15.0) for _ in range(k)]
    many = [detector(max_trigger_s=15.0) for _ in range(k)]
    for j in range(0, k, 3):
        for det in (one[j], many[j]):
            det.set_noise(np.array([0.0, 0.0, 9.81]), np.full(3, NOISE_SD))
    rng = np.random.default_rng(12)
    edges = np.unique(np.r_[0, rng.integers(1, t.size, size=150), t.size])
    n_triggers = 0
    for a, b in itertools.pairwise(edges):
        expected = [det.process(t[a:b], acc[j, a:b]) for j, det in enumerate(one)]
        got = process_many([(det, t[a:b], acc[j, a:b]) for j, det in enumerate(many)])
        for j in range(k):
            assert [(x.on_ns, x.off_ns, x.peak_ratio) for x in got[j]] == [
                (x.on_ns, x.off_ns, x.peak_ratio) for x in expected[j]
            ], (a, j)
            assert state(many[j]) == state(one[j]), (a, j)
        n_triggers += sum(len(x) for x in expected)
    assert n_triggers > 3 * k  # the bursts did trigger (the comparison is not of empty lists)


def test_process_many_takes_one_chunk_per_detector():
    det = detector()
    t, acc = record(2.0)
    with pytest.raises(ValueError, match="one chunk per detector"):
        process_many([(det, t[:200], acc[:200]), (det, t[200:], acc[200:])])


def test_a_detection_batch_gives_the_streams_their_one_chunk_at_a_time_triggers():
    # two phones' 0.5-s chunks, out of order, several per batch, with a gap given up
    t, acc = bursty_records(2, 40.0, seed=13)
    acc[:, 4000:5000, 0] += 0.3  # a 5-s step 20 s in, on both: one trigger each at least
    frames = [
        [
            Frame(FrameKind.CHUNK, f"b17-f1-p0{j}", s, t[i : i + 100], acc[j, i : i + 100])
            for s, i in enumerate(range(0, t.size, 100))
        ]
        for j in range(2)
    ]
    # seqs arrive swapped in pairs (1, 0, 3, 2, 5, 4, ...), a batch per four
    order = np.arange(len(frames[0]) // 4 * 4).reshape(-1, 4)
    alone, batched = [stream(), stream()], [stream(), stream()]
    for s in alone + batched:
        s.set_noise((np.array([0.0, 0.0, 9.81]), np.full(3, NOISE_SD)))
    batch = DetectionBatch()
    for block in order:
        for seq in block[[1, 0, 3, 2]]:
            if seq == 9:  # never arrives: the reorder bound gives the gap up
                continue
            for j in range(2):
                ran_now, late_now = alone[j].add(frames[j][seq], 0.0)
                ran_later, late_later = batched[j].add(frames[j][seq], 0.0, batch)
                assert ran_later == ran_now and late_later == late_now
        batch.run()
        assert len(batch) == 0
        for j in range(2):
            assert [(x.on_ns, x.off_ns, x.peak_ratio) for x in batched[j].triggers] == [
                (x.on_ns, x.off_ns, x.peak_ratio) for x in alone[j].triggers
            ]
            assert batched[j].latest_ns == alone[j].latest_ns
            assert state(batched[j].detector) == state(alone[j].detector)
    assert sum(len(s.triggers) for s in alone) >= 2
    assert [(s.skipped_seqs, s.late_chunks) for s in batched] == [
        (s.skipped_seqs, s.late_chunks) for s in alone
    ]
    assert alone[0].skipped_seqs >= 1  # seq 9 was given up


def test_a_stream_cut_anywhere_gives_the_same_result_bit_for_bit():
    # the workers run a device's queued chunks as one piece: it must not matter
    t, acc = bursty_records(6, 60.0, seed=15)
    rng = np.random.default_rng(16)
    n_triggers = 0
    for j in range(acc.shape[0]):
        whole, cut = detector(max_trigger_s=15.0), detector(max_trigger_s=15.0)
        expected = [(x.on_ns, x.off_ns, x.peak_ratio) for x in whole.process(t, acc[j])]
        edges = np.unique(np.r_[0, rng.integers(1, t.size, size=80), t.size])
        got = []
        for a, b in itertools.pairwise(edges):
            for trig in cut.process(t[a:b], acc[j, a:b]):
                if all(trig is not seen for seen in got):
                    got.append(trig)
        assert [(x.on_ns, x.off_ns, x.peak_ratio) for x in got] == expected
        assert state(cut) == state(whole)
        n_triggers += len(expected)
    assert n_triggers >= 2  # the bursts triggered (the comparison is not of empty lists)


def reference_sta_lta(t, acc, *, fs_hz, sta_s, lta_s, on, off, max_trigger_s, noise_sd=None):
    """The module docstring's trigger sample by sample, in plain Python (the reference).

    Returns ``[(on_ns, off_ns or None, peak_ratio)]``.
    """
    a_sta, a_lta = 1.0 / (sta_s * fs_hz), 1.0 / (lta_s * fs_hz)
    warmup = math.ceil(lta_s * fs_hz)
    x = np.asarray(acc, dtype=float)
    floor = 1e-12 if noise_sd is None else max(3 * noise_sd**2, 1e-12)
    mean = np.array([0.0, 0.0, 9.81]) if noise_sd is not None else x[0].copy()
    sta = lta = 0.0 if noise_sd is None else floor
    seen, trig, out = 0, None, []
    for i in range(t.size):
        cf = float(np.sum((x[i] - mean) ** 2))
        sta += a_sta * (cf - sta)
        seen += 1
        if trig is None:
            lta += a_lta * (cf - lta)
            mean = mean + a_lta * (x[i] - mean)
            ratio = sta / max(lta, floor)
            if (noise_sd is not None or seen >= warmup) and ratio >= on:
                trig = [int(t[i]), None, ratio]
                out.append(trig)
            continue
        ratio = sta / max(lta, floor)
        trig[2] = max(trig[2], ratio)
        too_long = t[i] - trig[0] > max_trigger_s * 1e9
        if ratio < off or too_long:
            trig[1] = int(t[i])
            trig = None
            if too_long:
                mean, lta = x[i].copy(), max(sta, floor)
                sta = lta
    return [tuple(x) for x in out]


@pytest.mark.parametrize("with_noise", [False, True])
def test_the_detector_is_the_sample_by_sample_reference(with_noise):
    t, acc = bursty_records(4, 60.0, seed=17)
    params = dict(sta_s=1.0, lta_s=10.0, trigger_ratio=4.0, detrigger_ratio=1.5)
    n_triggers = 0
    for j in range(acc.shape[0]):
        det = detector(max_trigger_s=15.0, **params)
        if with_noise:
            det.set_noise(np.array([0.0, 0.0, 9.81]), np.full(3, NOISE_SD))
        got = []
        for i in range(0, t.size, 200):
            for trig in det.process(t[i : i + 200], acc[j, i : i + 200]):
                if all(trig is not seen for seen in got):
                    got.append(trig)
        expected = reference_sta_lta(
            t,
            acc[j],
            fs_hz=FS_HZ,
            sta_s=1.0,
            lta_s=10.0,
            on=4.0,
            off=1.5,
            max_trigger_s=15.0,
            noise_sd=NOISE_SD if with_noise else None,
        )
        assert [(x.on_ns, x.off_ns) for x in got] == [(on, off_ns) for on, off_ns, _ in expected]
        assert [x.peak_ratio for x in got] == pytest.approx([p for _, _, p in expected], rel=1e-9)
        n_triggers += len(expected)
    assert n_triggers >= acc.shape[0]
