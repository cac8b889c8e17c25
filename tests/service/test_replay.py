"""The replay client: chunking, the noise window, the time shift, pacing, and its confirmations."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from clients.replay import (
    POST_SHAKING_S,
    Phone,
    ReplayError,
    chunk_frames,
    confirm_noise_all,
    noise_frame,
    replay,
    to_ns,
    upload_window,
)
from protocol.senders import DeviceRef
from protocol.wire import decode_frame, decode_payload
from service.demo import free_port
from service.serve import Service
from service.settings import Settings
from service.store.chunks import chunks_in_range
from service.store.db import make_engine, make_sessionmaker, session_scope
from service.transport import MemoryTransport
from tests.service.helpers import ADMIN_KEY, BUILDING, device_doc

S = 1_000_000_000


def test_chunks_split_at_the_span_and_at_every_repeated_or_backwards_stamp():
    t = np.array([0, 1, 2, 2, 3, 1, 2, 5, 6, 7, 8], dtype=np.int64) * (S // 4)
    acc = np.arange(t.size * 3, dtype=float).reshape(-1, 3)
    frames = chunk_frames("d", t, acc, chunk_s=1.0, max_samples=100)
    # 0.25 s steps: [0 1 2] | repeated 2: [2 3] | backwards 1: [1 2] | 5 is a full 1 s
    # (4 steps) after 1: [5 6 7 8]
    q = S // 4
    assert [f.time_ns.tolist() for f in frames] == [
        [0, q, 2 * q],
        [2 * q, 3 * q],
        [q, 2 * q],
        [5 * q, 6 * q, 7 * q, 8 * q],
    ]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    # concatenated by seq they are the recording, row for row
    assert np.array_equal(np.concatenate([f.time_ns for f in frames]), t)
    assert np.array_equal(np.concatenate([f.acc_m_s2 for f in frames]), acc.astype(np.float32))


def test_a_chunk_never_holds_more_than_the_sample_limit():
    t = np.arange(1000, dtype=np.int64) * 1000
    frames = chunk_frames("d", t, np.zeros((1000, 3)), chunk_s=10.0, max_samples=300)
    assert [f.n for f in frames] == [300, 300, 300, 100]


def test_the_noise_window_is_the_first_seconds_with_increasing_stamps():
    t = np.array([0, 1, 1, 2, 3, 2, 4, 30], dtype=np.int64) * S
    frame = noise_frame("d", t, np.zeros((t.size, 3)), noise_s=10.0)
    assert frame.time_ns.tolist() == [0, S, 2 * S, 3 * S, 4 * S]


def test_the_shift_is_whole_seconds_and_keeps_the_fractions():
    t = np.array([1_798_761_600.004913, 1_798_761_600.009913])
    ns = to_ns(t, -1_000_000)
    # exact but for float64's resolution at 1.8e9 s (2**-22 s = 238 ns)
    want = np.array([1_797_761_600_004_913_000, 1_797_761_600_009_913_000])
    assert np.all(np.abs(ns - want) <= 238)
    assert ns.dtype == np.int64


class RecordingTransport(MemoryTransport):
    """The memory transport, noting the replay's clock at each message."""

    def __init__(self, ingestor, clock) -> None:
        super().__init__(ingestor)
        self.clock = clock
        self.log = []

    def publish(self, key, payload, attachment=None):
        self.log.append((self.clock(), key, payload))
        return super().publish(key, payload, attachment)


def phone_folder(tmp_path, duration_s: float = 20.0, rate_hz: float = 50.0):
    folder = tmp_path / "b17"
    folder.mkdir()
    (folder / "building.json").write_text(json.dumps(BUILDING))
    for device_id, floor in (("b17-f0-p01", 0), ("b17-f3-p02", 3)):
        doc = device_doc(device_id, floor, nominal_rate_hz=rate_hz)
        (folder / f"{device_id}.json").write_text(json.dumps(doc))
        n = round(duration_s * rate_hz)
        t = 1_798_761_600.25 + np.arange(n) / rate_hz  # 2027: the future, as simulated
        rows = [f"{ti:.6f},0.01,-0.02,9.81" for ti in t]
        text = "time_s,ax_mps2,ay_mps2,az_mps2\n" + "\n".join(rows)
        (folder / f"{device_id}.csv").write_text(text)
    return folder


@pytest.fixture
def service(tmp_path):
    settings = Settings(
        data_dir=tmp_path,
        admin_key=ADMIN_KEY,
        zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
    )
    with Service(settings, port=0, chain_processes=0) as svc:
        yield svc


def stored_stamps(svc, device_id: str) -> np.ndarray:
    engine = make_engine(svc.settings.database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            chunks = chunks_in_range(session, device_id)
            return np.concatenate([decode_payload(c.payload, c.n_samples)[0] for c in chunks])
    finally:
        engine.dispose()


def test_speed_1_paces_messages_by_the_recordings_clock(tmp_path, service):
    folder = phone_folder(tmp_path)
    fake = {"now": time.time()}
    start = fake["now"]

    def sleep(seconds: float) -> None:
        fake["now"] += seconds

    transport = RecordingTransport(service.ingestor, lambda: fake["now"])
    transport.start()
    report = replay(
        folder,
        transport="memory",
        api=service.url,
        admin_key=ADMIN_KEY,
        speed="1",
        memory=transport,
        clock=lambda: fake["now"],
        sleep=sleep,
    )
    assert report.devices == 2 and report.chunks == 2 * 20
    # the record's start maps to the present: shift floor(now - t_first) whole seconds
    assert report.shift_s == int(np.floor(start - 1_798_761_600.25))
    stamps = stored_stamps(service, "b17-f0-p01")
    assert stamps[0] / S == pytest.approx(1_798_761_600.25 + report.shift_s, abs=1e-6)
    assert stamps[0] / S <= start
    # every message leaves once the wall clock has reached its last stamp, not before
    for sent_at, _, payload in transport.log:
        frame = decode_frame(payload)
        assert sent_at >= frame.t_last_ns / S
        assert sent_at - frame.t_last_ns / S < 1.0
    kinds = [key.rsplit("/", 1)[1] for _, key, _ in transport.log]
    first_noise = kinds.index("noise")
    assert first_noise > 0  # a phone sends its noise once its first 10 s are recorded
    # the last sample (19.98 s in) goes out 19.98 s after the start, less the shift's rounding
    rounding_s = (start - 1_798_761_600.25) % 1.0
    assert fake["now"] - start == pytest.approx(19.98 - rounding_s, abs=1e-3)


def test_speed_max_maps_the_end_to_now_and_sends_noise_first(tmp_path, service):
    folder = phone_folder(tmp_path)
    transport = RecordingTransport(service.ingestor, time.time)
    transport.start()
    before = time.time()
    report = replay(
        folder, transport="memory", api=service.url, admin_key=ADMIN_KEY, memory=transport
    )
    stamps = stored_stamps(service, "b17-f3-p02")
    assert stamps[-1] / S <= before + 1.0  # nothing in the future
    assert before - stamps[-1] / S < 2.0  # and the end is the present
    kinds = [key.rsplit("/", 1)[1] for _, key, _ in transport.log]
    assert kinds[:2] == ["noise", "noise"] and set(kinds[2:]) == {"chunk"}
    assert report.chunks == 40


def test_a_refused_replay_says_why(tmp_path, service):
    folder = phone_folder(tmp_path)
    with pytest.raises(ReplayError, match=r"HTTP 401.*--admin-key"):
        replay(folder, transport="http", api=service.url, admin_key="wrong")
    with pytest.raises(ReplayError, match="cannot reach"):
        replay(folder, transport="http", api=f"http://127.0.0.1:{free_port()}", admin_key="k")
    with pytest.raises(ReplayError, match="speed"):
        replay(folder, transport="http", api=service.url, admin_key=ADMIN_KEY, speed="2")


def test_a_calibration_beside_a_recording_goes_with_its_registration(tmp_path):
    from clients.replay import read_recordings

    folder = phone_folder(tmp_path, duration_s=2.0)
    doc = {
        "format": "quaketag-calibration",
        "version": 1,
        "scale": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]],
        "bias_m_s2": [0.1, 0.1, 0.1],
    }
    (folder / "b17-f3-p02.calibration.json").write_text(json.dumps(doc))
    _, recordings, skipped = read_recordings(folder)
    assert skipped == []
    by_stem = {r.stem: r for r in recordings}
    assert by_stem["b17-f3-p02"].doc["calibration"] == doc
    assert "calibration" not in by_stem["b17-f0-p01"].doc
    # the data goes as the phone recorded it: the service applies the registered calibration
    np.testing.assert_array_equal(by_stem["b17-f3-p02"].recording.acc_m_s2[0], [0.01, -0.02, 9.81])


def _shaken(rate_hz: float = 50.0, duration_s: float = 60.0, shaking_s=(30.0, 35.0)):
    """Stamps (ns) and (n, 3) samples of a still phone shaken at 2 Hz over ``shaking_s``."""
    t = np.arange(round(duration_s * rate_hz)) / rate_hz
    rng = np.random.default_rng(3)
    acc = rng.normal(0.0, 0.01, (t.size, 3)) + np.array([0.0, 0.0, 9.81])
    on = (t >= shaking_s[0]) & (t < shaking_s[1])
    acc[on, 0] += np.sin(2 * np.pi * 2.0 * t[on])
    return (1_798_761_600 + t) * S, acc, t


def test_a_triggered_phone_uploads_its_ring_buffer_to_ten_seconds_after_its_trigger():
    time_ns, acc, t = _shaken()
    time_ns = time_ns.astype(np.int64)
    noise = noise_frame("p", time_ns, acc, 10.0)
    start, end = upload_window(time_ns, acc, 50.0, noise, pre_trigger_s=2.0)
    on_s = (start - time_ns[0]) / S + 2.0  # the phone's own trigger, s into the record
    off_s = (end - time_ns[0]) / S - POST_SHAKING_S
    assert 30.0 <= on_s < 30.5  # triggers within half a second of the shaking's start
    assert 35.0 <= off_s < 45.0  # and ends once the STA's 1-s memory of it has decayed
    # a still phone never triggers: it has nothing to upload but its noise window
    still = acc.copy()
    still[:, 0] = acc[0, 0] + np.random.default_rng(4).normal(0.0, 0.01, t.size)
    assert upload_window(time_ns, still, 50.0, noise, pre_trigger_s=2.0) is None


def test_triggered_replay_stores_the_noise_and_only_the_data_around_each_trigger(tmp_path, service):
    folder = phone_folder(tmp_path, duration_s=60.0)
    time_ns, acc, _ = _shaken()
    rows = [
        f"{ti:.6f},{a[0]:.5f},{a[1]:.5f},{a[2]:.5f}" for ti, a in zip(time_ns / S, acc, strict=True)
    ]
    (folder / "b17-f3-p02.csv").write_text("time_s,ax_mps2,ay_mps2,az_mps2\n" + "\n".join(rows))
    transport = RecordingTransport(service.ingestor, time.time)
    transport.start()
    report = replay(
        folder,
        transport="memory",
        api=service.url,
        admin_key=ADMIN_KEY,
        memory=transport,
        upload="triggered",
        pre_trigger_s=3.0,
    )
    kinds = [key.rsplit("/", 2)[1:] for _, key, _ in transport.log]
    assert sum(kind == "noise" for _, kind in kinds) == 2  # both phones' noise windows
    stamps = stored_stamps(service, "b17-f3-p02") / S - report.shift_s
    ns = time_ns.astype(np.int64)
    start, end = upload_window(ns, acc, 50.0, noise_frame("p", ns, acc, 10.0), 3.0)
    # as the phone would cut it (the CSV's 5 decimals may move the trigger by a sample)
    assert stamps[0] - start / S == pytest.approx(0.0, abs=0.05)  # 3 s before its trigger
    assert stamps[-1] - end / S == pytest.approx(0.0, abs=0.05)  # 10 s past its end
    assert 26.9 <= stamps[0] - 1_798_761_600 < 27.6  # it triggered on the shaking at 30 s
    assert stored_stamps_or_none(service, "b17-f0-p01") is None  # never triggered


def stored_stamps_or_none(svc, device_id: str):
    engine = make_engine(svc.settings.database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            return chunks_in_range(session, device_id) or None
    finally:
        engine.dispose()


@pytest.mark.parametrize(("kwargs", "match"), [({"upload": "sometimes"}, "--upload"),
                                               ({"upload": "triggered", "pre_trigger_s": 12.0},
                                                "pre-trigger-s")])  # fmt: skip
def test_bad_upload_settings_are_refused(tmp_path, kwargs, match):
    with pytest.raises(ReplayError, match=match):
        replay(tmp_path, transport="memory", api="http://127.0.0.1:9", admin_key="k", **kwargs)


class NoiseLost:
    """A sender whose service stored the noise window of ``kept`` only."""

    def __init__(self, kept: str) -> None:
        self.kept = kept

    def confirm_noise(self, device, *, timeout_s):
        return device.device_id == self.kept

    def refusals(self, device):
        return [
            {"kind": "chunk", "code": "rate_limited", "detail": "slow down", "seq": 3},
            {"kind": "noise", "code": "stamp_future", "detail": "stamps ahead", "seq": None},
        ]


def test_a_noise_window_not_stored_fails_the_replay_with_the_services_reason():
    time_ns, acc, _ = _shaken()
    frame = noise_frame("p", time_ns.astype(np.int64), acc, 10.0)
    phones = [
        Phone(DeviceRef(d, "b17", 0, "t"), frame if d != "b17-f0-none" else None, [])
        for d in ("b17-f0-kept", "b17-f0-lost", "b17-f0-none")
    ]
    with pytest.raises(ReplayError) as err:
        confirm_noise_all(NoiseLost("b17-f0-kept"), phones, "zenoh")
    # the phone that sent none is not asked about; only the noise refusal is quoted
    assert str(err.value) == (
        "over zenoh: b17-f0-lost: its noise window was not stored; the service said: "
        "stamp_future: stamps ahead"
    )
