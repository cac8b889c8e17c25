"""PostgreSQL stores chunks by binary COPY: the same rows; driver errors read as SQLAlchemy's."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import select, text
from sqlalchemy.exc import IntegrityError, OperationalError

from service.store import sql
from service.store.chunks import CHUNK_COLUMNS, chunk_frames
from service.store.models import Chunk
from service.store.transactions import commit_chunks
from tests.service.helpers import make_frame, register

A = "b17-f1-p01"

pytestmark = pytest.mark.parametrize("db_backend", ["postgresql"], indirect=True)


@pytest.fixture
def device(client):
    register(client, A)
    return A


def _row(frame, received_at):
    return (
        A,
        frame.seq,
        frame.t_first_ns,
        frame.t_last_ns,
        frame.n,
        frame.payload_sha256(),
        frame.payload(),
        received_at,
    )


def test_copied_chunks_read_back_exactly(sessions, device):
    frames = [make_frame(A, seq, n=200) for seq in range(5)]
    received_at = datetime(2026, 12, 15, 10, 0, 0, 123456, tzinfo=UTC)
    with sessions() as session:
        report = commit_chunks(session, {A: frames}, received_at=received_at)[A]
    assert report.accepted == list(range(5))
    with sessions() as session:
        rows = session.execute(select(Chunk).order_by(Chunk.seq)).scalars().all()
        got = [tuple(getattr(r, c) for c in CHUNK_COLUMNS) for r in rows]
    assert got == [_row(f, received_at) for f in frames]
    # and what the workers read back is the same frame
    with sessions() as session:
        back = chunk_frames(session, [(A, 3)])[A][0]
    assert back.payload() == frames[3].payload()


def test_a_key_stored_meanwhile_raises_sqlalchemys_integrity_error(sessions, device):
    frame = make_frame(A, 0)
    now = datetime.now(UTC)
    with sessions() as session:
        commit_chunks(session, {A: [frame]})
    with sessions() as session, pytest.raises(IntegrityError):
        sql.copy_rows(session, "chunks", CHUNK_COLUMNS, [_row(frame, now)])


def test_a_lost_connection_is_an_operational_error_and_leaves_the_pool_usable(sessions, device):
    with sessions() as session:
        pid = session.execute(text("SELECT pg_backend_pid()")).scalar_one()
        with sessions() as other:  # the server drops this session's connection mid-transaction
            other.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
        with pytest.raises(OperationalError) as raised:
            rows = [_row(make_frame(A, 0), datetime.now(UTC))]
            sql.copy_rows(session, "chunks", CHUNK_COLUMNS, rows)
        assert raised.value.connection_invalidated
        session.rollback()
    with sessions() as session:  # a fresh connection stores
        assert commit_chunks(session, {A: [make_frame(A, 0)]})[A].accepted == [0]
