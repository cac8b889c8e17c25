"""Building leases: each building is owned by at most one ``quaketag worker`` at a time.

A lease is a row of ``building_leases`` (:class:`~service.store.models.BuildingLease`).
Every change is ONE conditional ``UPDATE``, atomic on SQLite (one writer at a
time) and on PostgreSQL (the row lock makes a concurrent update re-check its
``WHERE``), so no two workers can both win:

- :func:`acquire`: ``UPDATE ... SET owner = me WHERE building_id = b AND
  (owner = me OR owner IS NULL OR lease_expires_at < now)`` after inserting the
  row if it is missing (``INSERT ... ON CONFLICT DO NOTHING``);
- :func:`renew`: ``UPDATE ... WHERE owner = me``, every poll, all of a worker's
  buildings at once; a worker that was slow but whose lease nobody took keeps it;
- :func:`release`: ``owner = NULL`` once the worker has nothing left to do;
- :func:`hold_for_write`: inside the transaction of an event or assessment
  write, ``UPDATE ... WHERE building_id = b AND owner = me``; 0 rows means the
  building moved to another worker and the write is rolled back. On
  PostgreSQL the updated row stays locked until that transaction commits, so a
  takeover waits for the write in progress.

Nothing here commits: each change is the caller's unit of work
(:func:`service.store.transactions.unit_of_work`), committed at once so that a lease
row is not held locked longer than the change.

Times are the workers' UTC clocks: hosts must be NTP-synchronised to well
under ``lease_s`` (the deployment default is 15 s).
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime, timedelta

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session

from service.store import sql
from service.store.models import BuildingLease


def acquire(session: Session, building_id: str, owner: str, now: datetime, lease_s: float) -> bool:
    """Take (or keep) ``building_id`` for ``owner`` if it is free or expired; whether it did."""
    expires = now + timedelta(seconds=lease_s)
    session.execute(
        sql.dialect_insert(session, BuildingLease)
        .values(
            building_id=building_id,
            owner=None,
            lease_expires_at=now,
            heartbeat_at=now,
            acquired_at=now,
        )
        .on_conflict_do_nothing(index_elements=["building_id"])
    )
    result = session.execute(
        update(BuildingLease)
        .where(
            BuildingLease.building_id == building_id,
            or_(
                BuildingLease.owner == owner,
                BuildingLease.owner.is_(None),
                BuildingLease.lease_expires_at < now,
            ),
        )
        .values(owner=owner, lease_expires_at=expires, heartbeat_at=now, acquired_at=now)
        .execution_options(synchronize_session=False)
    )
    return result.rowcount == 1


def renew(session: Session, owner: str, now: datetime, lease_s: float) -> set[str]:
    """Extend every lease ``owner`` holds; the buildings it still owns."""
    session.execute(
        update(BuildingLease)
        .where(BuildingLease.owner == owner)
        .values(lease_expires_at=now + timedelta(seconds=lease_s), heartbeat_at=now)
        .execution_options(synchronize_session=False)
    )
    return owned(session, owner)


def owned(session: Session, owner: str) -> set[str]:
    """The buildings ``owner`` holds now."""
    return set(
        session.scalars(select(BuildingLease.building_id).where(BuildingLease.owner == owner))
    )


def expired(session: Session, owner: str, now: datetime) -> list[str]:
    """Buildings another worker held and did not renew: theirs to take over."""
    return list(
        session.scalars(
            select(BuildingLease.building_id)
            .where(
                BuildingLease.owner.is_not(None),
                BuildingLease.owner != owner,
                BuildingLease.lease_expires_at < now,
            )
            .order_by(BuildingLease.building_id)
        )
    )


def release(session: Session, building_ids: Iterable[str], owner: str, now: datetime) -> None:
    """Give buildings up (only those ``owner`` still holds)."""
    ids = list(building_ids)
    if not ids:
        return
    session.execute(
        update(BuildingLease)
        .where(BuildingLease.building_id.in_(ids), BuildingLease.owner == owner)
        .values(owner=None, lease_expires_at=now, heartbeat_at=now)
        .execution_options(synchronize_session=False)
    )


def hold_for_write(
    session: Session, building_id: str, owner: str, now: datetime, lease_s: float
) -> bool:
    """Renew and lock the lease if ``owner`` holds it (the lock lasts until the caller's
    transaction ends); whether it does."""
    result = session.execute(
        update(BuildingLease)
        .where(BuildingLease.building_id == building_id, BuildingLease.owner == owner)
        .values(lease_expires_at=now + timedelta(seconds=lease_s), heartbeat_at=now)
        .execution_options(synchronize_session=False)
    )
    return result.rowcount == 1


def loads(session: Session, now: datetime) -> dict[str, int]:
    """``{owner: buildings held}`` of the leases not expired at ``now``."""
    return dict(
        session.execute(
            select(BuildingLease.owner, func.count())
            .where(BuildingLease.owner.is_not(None), BuildingLease.lease_expires_at >= now)
            .group_by(BuildingLease.owner)
        ).all()
    )
