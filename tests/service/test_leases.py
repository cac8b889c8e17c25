"""Building leases on SQLite and PostgreSQL: one owner at a time, takeover only after expiry."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from service.store import leases
from service.store.buildings import register_building
from service.store.db import session_scope
from service.store.transactions import unit_of_work
from tests.service.helpers import BUILDING

T0 = datetime(2026, 12, 14, 12, 0, tzinfo=UTC)
LEASE_S = 10.0


def _register(sessions) -> str:
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
    return BUILDING["building_id"]


def test_one_owner_until_the_lease_expires(sessions):
    b = _register(sessions)
    with session_scope(sessions) as s:
        assert leases.acquire(s, b, "w1", T0, LEASE_S)
        assert not leases.acquire(s, b, "w2", T0 + timedelta(seconds=9), LEASE_S)
        assert leases.acquire(s, b, "w1", T0 + timedelta(seconds=9), LEASE_S)  # renew by acquire
        assert leases.owned(s, "w1") == {b} and leases.owned(s, "w2") == set()
        # renewed at t0+9: still held at t0+18, expired at t0+20
        assert not leases.acquire(s, b, "w2", T0 + timedelta(seconds=18), LEASE_S)
        assert leases.expired(s, "w2", T0 + timedelta(seconds=20)) == [b]
        assert leases.expired(s, "w1", T0 + timedelta(seconds=20)) == []  # its own
        assert leases.acquire(s, b, "w2", T0 + timedelta(seconds=20), LEASE_S)
        assert leases.owned(s, "w1") == set()
        assert leases.renew(s, "w1", T0 + timedelta(seconds=21), LEASE_S) == set()
        assert leases.renew(s, "w2", T0 + timedelta(seconds=21), LEASE_S) == {b}


def test_a_write_needs_the_lease(sessions):
    b = _register(sessions)
    with session_scope(sessions) as s:
        assert leases.acquire(s, b, "w1", T0, LEASE_S)
        assert leases.hold_for_write(s, b, "w1", T0, LEASE_S)
        s.commit()
        assert not leases.hold_for_write(s, b, "w2", T0, LEASE_S)
        s.rollback()
        # w1 stalls past its lease; w2 takes the building; w1's late write is refused
        assert leases.acquire(s, b, "w2", T0 + timedelta(seconds=11), LEASE_S)
        assert not leases.hold_for_write(s, b, "w1", T0 + timedelta(seconds=12), LEASE_S)
        s.rollback()


def test_release_frees_the_building_at_once(sessions):
    b = _register(sessions)
    with session_scope(sessions) as s:
        assert leases.acquire(s, b, "w1", T0, LEASE_S)
        leases.release(s, [b], "w2", T0)  # not w2's: nothing happens
        assert leases.owned(s, "w1") == {b}
        leases.release(s, [b], "w1", T0)
        assert leases.owned(s, "w1") == set()
        assert leases.expired(s, "w2", T0 + timedelta(seconds=1)) == []  # released, not dead
        assert leases.acquire(s, b, "w2", T0 + timedelta(seconds=1), LEASE_S)


def _result(building_id: str) -> dict:
    return {
        "building_id": building_id,
        "event": {"start": "2026-12-14T12:00:00.000Z", "end": "2026-12-14T12:00:30.000Z"},
        "tag": "green",
        "max_peak_idr": 0.001,
        "stories": [],
        "floors": [],
    }


def test_owned_workers_write_each_event_once_and_only_with_the_lease(sessions):
    from sqlalchemy import func, select

    from service.store.models import Assessment, Event, utc_now
    from service.workers.building import AssessmentJob, WorkerConfig
    from service.workers.jobs import LeaseLost
    from service.workers.owned import OwnedWorkers

    b = _register(sessions)
    config = WorkerConfig()
    w1 = OwnedWorkers(sessions, config, owner="w1", lease_s=LEASE_S)
    w2 = OwnedWorkers(sessions, config, owner="w2", lease_s=LEASE_S)
    with session_scope(sessions) as s, unit_of_work(s):
        assert leases.acquire(s, b, "w1", utc_now(), LEASE_S)
    start_ns = int(T0.timestamp() * 1e9)
    event_id = w1.building(b).port.open_event(b, start_ns)
    # the same event detected again (a takeover rebuilding state) is the stored row
    assert w1.building(b).port.open_event(b, start_ns + 2 * 10**9) == event_id
    with pytest.raises(LeaseLost):
        w2.building(b).port.open_event(b, start_ns)
    job = AssessmentJob(b, event_id, start_ns, start_ns + 30 * 10**9, attempt=1)
    with session_scope(sessions) as s:
        assert w1.jobs.write_result(s, job, _result(b)) is not None
    with session_scope(sessions) as s:
        assert (
            w1.jobs.write_result(s, job, _result(b)) is None
        )  # a first run again: already assessed
    w1.building(b).port.close_event(event_id, start_ns + 30 * 10**9)  # must not undo assessed
    with session_scope(sessions) as s:
        assert s.get(Event, event_id).status == "assessed"
        assert s.scalar(select(func.count()).select_from(Assessment)) == 1
    with session_scope(sessions) as s, unit_of_work(s):
        leases.release(s, [b], "w1", utc_now())
        assert leases.acquire(s, b, "w2", utc_now(), LEASE_S)
    rerun = AssessmentJob(b, event_id, start_ns, start_ns + 30 * 10**9, attempt=2)
    with session_scope(sessions) as s:
        with pytest.raises(LeaseLost):
            w1.jobs.write_result(s, rerun, _result(b))
    with session_scope(sessions) as s:
        assert s.scalar(select(func.count()).select_from(Assessment)) == 1
