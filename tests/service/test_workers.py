"""Workers end to end on the memory transport: no broker, a real store, a stub chain.

Phones of building b17 publish their noise and 2 s chunks through
:class:`MemoryTransport` (the zenoh path's ingest: token, key, frame checks,
store, listener); the workers run synchronously on a fake wall clock; the
chain is a stub that records what it was given, so each test takes a
fraction of a second and asserts exact counts.
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest
from sqlalchemy import func, select

from protocol import wire
from protocol.keys import device_key
from service.store.buildings import register_building
from service.store.chunks import stored_seqs
from service.store.db import session_scope
from service.store.devices import register_device
from service.store.models import Assessment, Device, Event
from service.store.noise import latest_noise_profile, latest_noise_stats, store_noise
from service.store.transactions import unit_of_work
from service.transport import Ingestor, MemoryTransport
from service.workers import WorkerConfig, Workers
from service.workers.assessment import devices_on_probation
from tests.service.helpers import BUILDING, T0_NS, device_doc

FS_HZ = 100.0
STEP_NS = round(1e9 / FS_HZ)
CHUNK_S = 2.0
DURATION_S = 60.0
BURST = (30.0, 40.0)  # s after T0: the shaking
N_STORIES = len(BUILDING["story_heights_m"])


class Clock:
    """A wall clock the test moves by hand (monotonic seconds)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class StubChain:
    """Stands in for the chain (``run_chain``); keeps each reading it was handed, and the
    devices on probation that came with it."""

    def __init__(self) -> None:
        self.readings = []
        self.on_probation = []
        self.provenance = {}
        """Added to each result's provenance."""

    def __call__(self, reading, config, on_probation):
        self.readings.append(reading)
        self.on_probation.append(dict(on_probation))
        return {
            "building_id": reading.building.building_id,
            "event": {"start": "2026-01-01T00:00:30.000Z", "end": "2026-01-01T00:00:40.000Z"},
            "tag": "green",
            "max_peak_idr": 0.001,
            "stories": [
                {"story": k, "peak_idr": 0.001, "source": "measured"}
                for k in range(1, N_STORIES + 1)
            ],
            "floors": [],
            "provenance": {"stub": True, "phones": len(reading.recordings), **self.provenance},
        }


@pytest.fixture
def rig(settings, sessions):
    """Building b17, the workers (synchronous), the memory transport, and a publisher."""
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
    clock, chain = Clock(), StubChain()
    config = WorkerConfig.from_settings(settings, idle_timeout_s=5.0, reassess_debounce_s=1.0)
    workers = Workers(sessions, config, assess_fn=chain, clock=clock)
    transport = MemoryTransport(Ingestor(sessions, settings, workers.on_ingest))
    transport.start()

    class Rig:
        pass

    rig = Rig()
    rig.clock, rig.chain, rig.workers, rig.transport, rig.sessions = (
        clock,
        chain,
        workers,
        transport,
        sessions,
    )
    rig.tokens = {}

    def phone(device_id: str, floor: int, *, shaken: bool, seed: int):
        with session_scope(sessions) as session, unit_of_work(session):
            _, token, _ = register_device(session, device_doc(device_id, floor))
        rig.tokens[device_id] = token
        n = round(DURATION_S * FS_HZ)
        rng = np.random.default_rng(seed)
        acc = rng.normal(0.0, 0.01, size=(n, 3)) + np.array([0.0, 0.0, 9.81])
        t_s = np.arange(n) / FS_HZ
        if shaken:
            inside = (t_s >= BURST[0]) & (t_s < BURST[1])
            acc[inside, 0] += 0.3 * np.sin(2 * np.pi * 1.5 * t_s[inside])
        time_ns = T0_NS + STEP_NS * np.arange(n, dtype=np.int64)
        per = round(CHUNK_S * FS_HZ)
        chunks = [
            wire.Frame(wire.FrameKind.CHUNK, device_id, k, time_ns[i : i + per], acc[i : i + per])
            for k, i in enumerate(range(0, n, per))
        ]
        noise = wire.Frame(wire.FrameKind.NOISE, device_id, 0, time_ns[:1000], acc[:1000])
        publish(device_id, floor, "noise", noise)
        return chunks

    def publish(device_id, floor, what, frame):
        key = device_key("b17", floor, device_id, what)
        token = rig.tokens[device_id].encode()
        outcome = transport.publish(key, wire.encode_frame(frame), token)
        assert outcome.ok, outcome.error

    def play(phones: dict, until_s: float, *, skip=()):
        """Publish every phone's chunks that end by ``until_s``, interleaved; one tick each."""
        sent = rig.sent
        for k in range(max(len(c) for c, _ in phones.values())):
            published = False
            for device_id, (chunks, floor) in phones.items():
                if k >= len(chunks) or (device_id, k) in sent or (device_id, k) in skip:
                    continue
                if (chunks[k].t_last_ns - T0_NS) / 1e9 > until_s:
                    continue
                publish(device_id, floor, "chunk", chunks[k])
                sent.add((device_id, k))
                published = True
            if published:
                clock.now += 0.01
                workers.tick()

    rig.phone, rig.publish, rig.play, rig.sent = phone, publish, play, set()
    yield rig
    transport.close()


def events(sessions) -> list[Event]:
    with session_scope(sessions) as session:
        return list(session.scalars(select(Event).order_by(Event.id)))


def n_assessments(sessions, event_id: int) -> int:
    with session_scope(sessions) as session:
        return session.scalar(
            select(func.count()).select_from(Assessment).where(Assessment.event_id == event_id)
        )


def four_phones(rig, *, shaken_floors: tuple[int, ...]) -> dict:
    phones = {}
    for i, floor in enumerate((0, 0, 2, 2)):
        device_id = f"b17-f{floor}-p{i:02d}"
        chunks = rig.phone(device_id, floor, shaken=floor in shaken_floors, seed=i)
        phones[device_id] = (chunks, floor)
    return phones


def test_shaking_on_one_floor_only_is_no_event(rig):
    phones = four_phones(rig, shaken_floors=(0,))
    rig.play(phones, DURATION_S)
    rig.clock.now += 60.0
    rig.workers.tick()
    assert events(rig.sessions) == []
    assert rig.chain.readings == []
    triggered = [s for s in rig.workers.buildings["b17"].devices.values() if s.triggers]
    assert {s.info.device_id for s in triggered} == {"b17-f0-p00", "b17-f0-p01"}


def test_two_floors_make_one_event_that_ends_after_the_quiet_and_is_assessed_once(rig):
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, BURST[1] + 4.0)  # the shaking is over, not yet 10 s of quiet
    (event,) = events(rig.sessions)
    assert event.status == "open" and event.end_time is None
    start_s = event.start_time.timestamp() - T0_NS / 1e9
    assert BURST[0] <= start_s < BURST[0] + 1.0

    rig.play(phones, DURATION_S)  # quiet_end_s = 10 s of quiet: the event ends
    (event,) = events(rig.sessions)
    end_s = event.end_time.timestamp() - T0_NS / 1e9
    assert BURST[1] < end_s < BURST[1] + 10.0  # the last trigger's end, after the burst
    # the assessment waits for data up to end + post_event_s (40 s) or an idle building
    assert event.status == "closed" and rig.chain.readings == []
    rig.clock.now += 5.0  # idle_timeout_s of wall time without data
    rig.workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "assessed"
    assert n_assessments(rig.sessions, event.id) == 1
    (reading,) = rig.chain.readings
    assert sorted(r.device_id for r in reading.recordings) == sorted(phones)
    # the window opens pre_event_s (40 s) before the first trigger: the record's start
    assert min(r.time_s[0] for r in reading.recordings) == pytest.approx(T0_NS / 1e9)
    rig.clock.now += 30.0
    rig.workers.tick()
    assert n_assessments(rig.sessions, event.id) == 1


def test_the_chain_is_told_which_phones_are_on_probation(rig):
    """Phones placed (registered on their floor) less than ``probation_s`` before the event
    window are on probation for it; here two were placed two days before it."""
    phones = four_phones(rig, shaken_floors=(0, 2))
    veterans = ("b17-f0-p00", "b17-f2-p02")
    with session_scope(rig.sessions) as session:
        for device_id in veterans:
            session.get(Device, device_id).placed_at = datetime.fromtimestamp(
                T0_NS / 1e9 - 2 * 86_400, UTC
            )
        session.commit()
    rig.play(phones, DURATION_S)
    rig.clock.now += 5.1
    rig.workers.tick()
    (on_probation,) = rig.chain.on_probation
    assert set(on_probation) == set(phones) - set(veterans)
    # registered by this test, long after the 2026-01-01 recording was made
    assert "after the event's data began" in on_probation["b17-f0-p01"]
    assert "probation 86400 s" in on_probation["b17-f0-p01"]
    with session_scope(rig.sessions) as session:
        assert devices_on_probation(session, "b17", T0_NS, 0.0) == {}  # 0 turns it off
        assert set(devices_on_probation(session, "b17", T0_NS, 86_400.0)) == set(on_probation)


def test_phones_on_probation_that_would_change_the_tag_raise_an_alert(rig, caplog):
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.chain.provenance = {
        "probation": {
            "devices": [{"device_id": "b17-f2-p02", "reason": "new"}],
            "tag_with_every_phone": "red",
            "tag_of_established_phones": "green",
            "rule": "the established phones decide",
        }
    }
    rig.play(phones, DURATION_S)
    rig.clock.now += 5.1
    with caplog.at_level("WARNING", logger="service.workers.jobs"):
        rig.workers.tick()
    assert events(rig.sessions)[0].status == "assessed"
    assert rig.workers.counts["probation_overruled"] == 1
    (alert,) = [r.getMessage() for r in caplog.records if "on probation" in r.getMessage()]
    assert "b17: 1 phone(s) on probation (b17-f2-p02)" in alert
    assert "from green to red; posted green" in alert


def test_phones_that_stop_sending_still_get_an_end(rig):
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, BURST[0] + 6.0)  # the phones go silent while it shakes
    (event,) = events(rig.sessions)
    assert event.status == "open"
    rig.clock.now += 4.9
    rig.workers.tick()
    assert events(rig.sessions)[0].status == "open"
    rig.clock.now += 0.2  # past idle_timeout_s (wall clock)
    rig.workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "assessed" and event.end_time is not None
    assert len(rig.chain.readings) == 1


def test_late_data_within_the_grace_reassesses_and_after_it_does_not(rig, settings):
    phones = four_phones(rig, shaken_floors=(0, 2))
    held = ("b17-f2-p02", 17)  # a chunk inside the shaking that arrives late
    rig.play(phones, DURATION_S, skip={held})
    rig.clock.now += 5.0
    rig.workers.tick()
    (event,) = events(rig.sessions)
    assert n_assessments(rig.sessions, event.id) == 1
    first = rig.chain.readings[0]
    held_n = {r.device_id: r.n_samples for r in first.recordings}["b17-f2-p02"]

    chunks, floor = phones[held[0]]
    rig.clock.now += 10.0  # within grace_s (60 s) of the assessment
    rig.publish(held[0], floor, "chunk", chunks[held[1]])
    rig.workers.tick()
    assert n_assessments(rig.sessions, event.id) == 1  # debounced: one run per burst
    rig.clock.now += 1.0
    rig.workers.tick()
    assert n_assessments(rig.sessions, event.id) == 2
    again = {r.device_id: r.n_samples for r in rig.chain.readings[1].recordings}
    assert again["b17-f2-p02"] == held_n + chunks[held[1]].n

    # a resend of an old chunk is not new data; a chunk after the grace is not re-assessed
    rig.publish(held[0], floor, "chunk", chunks[held[1]])
    rig.clock.now += settings.grace_s + 1.0
    late = wire.Frame(
        wire.FrameKind.CHUNK,
        held[0],
        10_000,
        chunks[held[1]].time_ns + 1,  # other stamps, same window
        chunks[held[1]].acc_m_s2,
    )
    rig.publish(held[0], floor, "chunk", late)
    rig.clock.now += 2.0
    rig.workers.tick()
    assert n_assessments(rig.sessions, event.id) == 2


def test_a_bad_token_on_the_memory_transport_stores_nothing(rig):
    phones = four_phones(rig, shaken_floors=())
    chunks, floor = phones["b17-f0-p00"]
    key = device_key("b17", floor, "b17-f0-p00", "chunk")
    outcome = rig.transport.publish(key, wire.encode_frame(chunks[0]), b"not-a-token")
    assert outcome.error is not None and outcome.error.code == "invalid_token"
    other = rig.tokens["b17-f2-p02"].encode()  # a real token of another device
    outcome = rig.transport.publish(key, wire.encode_frame(chunks[0]), other)
    assert outcome.error is not None and outcome.error.code == "key_mismatch"
    with session_scope(rig.sessions) as session:
        assert stored_seqs(session, "b17-f0-p00") == []
    assert rig.workers.counts["chunks"] == 0


def test_devices_new_to_the_workers_get_their_latest_stored_noise_window(rig):
    # noise windows stored before the workers hear of the devices (e.g. before a restart):
    # read for all the burst's new devices in one query, the latest window of each
    from datetime import UTC, datetime

    noise_sd = {"b17-f0-p00": (0.01, 0.05), "b17-f1-p01": (0.02,), "b17-f2-p02": ()}
    chunks = {}
    with session_scope(rig.sessions) as session, unit_of_work(session):
        for device_id, sds in noise_sd.items():
            floor = int(device_id.split("-f")[1][0])
            _, rig.tokens[device_id], _ = register_device(session, device_doc(device_id, floor))
            for k, sd in enumerate(sds):  # the later window wins
                acc = np.random.default_rng(k).normal(0.0, sd, size=(400, 3))
                frame = wire.Frame(
                    wire.FrameKind.NOISE, device_id, 0, T0_NS + STEP_NS * np.arange(400), acc
                )
                when = datetime(2026, 1, 1, 0, k, tzinfo=UTC)
                store_noise(session, device_id, frame, received_at=when)
            quiet = np.random.default_rng(9).normal(0.0, 0.01, size=(200, 3))
            chunks[device_id] = wire.Frame(
                wire.FrameKind.CHUNK, device_id, 0, T0_NS + STEP_NS * np.arange(200), quiet
            )
        stats = latest_noise_stats(session, list(noise_sd))
        for device_id in noise_sd:
            profile = latest_noise_profile(session, device_id)
            if profile is None:
                assert device_id not in stats
            else:
                assert stats[device_id][1] == (
                    profile.std_x_m_s2,
                    profile.std_y_m_s2,
                    profile.std_z_m_s2,
                )
    assert stats["b17-f0-p00"][1][0] == pytest.approx(0.05, rel=0.2)
    for device_id, frame in chunks.items():
        rig.publish(device_id, int(device_id.split("-f")[1][0]), "chunk", frame)
    rig.workers.tick()
    streams = rig.workers.buildings["b17"].devices
    for device_id, sds in noise_sd.items():
        energy = streams[device_id].detector.noise_energy
        if not sds:
            assert energy is None  # warms up on its own data
        else:
            std = np.array(stats[device_id][1])
            assert energy == pytest.approx(float(np.sum(std**2)))
