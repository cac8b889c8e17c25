"""Units of work: where the store's transactions are committed.

The store's functions (:mod:`.buildings`, :mod:`.devices`, :mod:`.chunks`, ...) only add,
flush and query; the caller that owns a unit of work (a request handler, a worker's
event write or result transaction, an ingest batch) commits it, once, here:

- :func:`unit_of_work`: the block's writes commit together when it ends, or roll back
  when it raises, so a caller that got past the block knows its data is durable;
- :func:`commit_chunks`: ingest's unit (an HTTP group, a zenoh batch): the chunks of many
  devices in one transaction, classified again after a concurrent insert of the same key
  (service/DURABILITY.md §1).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from protocol.wire import Frame
from service.errors import ServiceUnavailable
from service.store.chunks import IngestReport, store_chunks_of_devices
from service.store.models import utc_now

CHUNK_ATTEMPTS = 3
"""Transactions :func:`commit_chunks` tries before a concurrent insert is a 503."""


@contextmanager
def unit_of_work(session: Session) -> Iterator[Session]:
    """Commit ``session`` when the block ends, roll it back when it raises (and re-raise).

    What the session did before the block (a read, the token lookup of a request) is part
    of the same transaction.
    """
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise


def commit_chunks(
    session: Session,
    frames_by_device: Mapping[str, Sequence[Frame]],
    *,
    received_at: datetime | None = None,
    attempts: int = CHUNK_ATTEMPTS,
) -> dict[str, IngestReport]:
    """:func:`~service.store.chunks.store_chunks_of_devices` in one transaction, committed;
    nothing is committed unless all is.

    A concurrent transaction that stored one of the keys meanwhile (``IntegrityError``)
    rolls this one back and it is classified again (the key is then a duplicate or
    rejected); after ``attempts`` transactions, :class:`ServiceUnavailable`.
    """
    received_at = received_at or utc_now()
    for attempt in range(attempts):
        try:
            with unit_of_work(session):
                return store_chunks_of_devices(session, frames_by_device, received_at=received_at)
        except IntegrityError:
            if attempt == attempts - 1:
                names = ", ".join(repr(d) for d in sorted(frames_by_device)[:3])
                raise ServiceUnavailable(
                    f"chunks of {names} are being stored concurrently; retry"
                ) from None
    raise AssertionError("unreachable")
