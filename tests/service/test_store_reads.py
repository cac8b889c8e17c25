"""The worker's chunk reader (``chunks.chunk_frames``) on SQLite and PostgreSQL: it gives
back exactly what ingest stored, by key."""

from __future__ import annotations

import numpy as np

from service.store.buildings import register_building
from service.store.chunks import chunk_frames
from service.store.db import session_scope
from service.store.devices import register_device
from service.store.transactions import commit_chunks, unit_of_work
from tests.service.helpers import BUILDING, device_doc, make_frame


def test_chunk_frames_returns_the_stored_chunks_of_the_keys_asked_for(sessions):
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        for device_id in ("b17-f1-p01", "b17-f1-p02"):
            register_device(session, device_doc(device_id))
    stored = {
        "b17-f1-p01": [make_frame("b17-f1-p01", seq) for seq in (0, 1, 2, 3)],
        "b17-f1-p02": [make_frame("b17-f1-p02", seq, seed=100 + seq) for seq in (0, 1, 2)],
    }
    with session_scope(sessions) as session:
        commit_chunks(session, stored)
    # seqs out of order, a seq stored only for the other device, keys that were never stored
    keys = [("b17-f1-p01", 3), ("b17-f1-p01", 1), ("b17-f1-p02", 2), ("b17-f1-p02", 3)]
    keys += [("b17-f1-p01", 9), ("b17-f1-p09", 0)]
    with session_scope(sessions) as session:
        got = chunk_frames(session, keys)
    assert {d: [f.seq for f in frames] for d, frames in got.items()} == {
        "b17-f1-p01": [1, 3],
        "b17-f1-p02": [2],
    }
    for device_id, frames in got.items():
        for frame in frames:
            original = stored[device_id][frame.seq]
            assert frame.payload() == original.payload()
            assert frame.payload_sha256() == original.payload_sha256()
            np.testing.assert_array_equal(frame.time_ns, original.time_ns)
            np.testing.assert_array_equal(frame.acc_m_s2, original.acc_m_s2)
            assert (frame.device_id, frame.n) == (device_id, original.n)
    with session_scope(sessions) as session:
        assert chunk_frames(session, []) == {}
