"""The fused floor records of an assessment: stored with it, read by the exports.

The worker asks the chain for its records (:func:`pipeline.chain.assess` with
``keep_records``: the fused floor accelerations, seed Eq. 5-2..5-6, and step 6's
floor displacements) and :func:`add_floor_records` puts them beside the assessment
row, in the same transaction (:func:`service.store.assessments.save_assessment`).
Exports and ``/assessment/floors`` read them back with :func:`floor_records`, so the
API process never runs the chain and serves exactly the records of the posted tag.

Encoding :data:`ENCODING`: a NumPy ``.npz`` archive, DEFLATE-compressed, read without
pickle. Float64 throughout, so a round trip is exact. Arrays:

``starttime_s``, ``fs_hz``, ``disp_starttime_s``  0-d float64 (UNIX epoch s, Hz; the
                                                  last NaN when there are no histories)
``acc_floors`` (k,) int64, ``acc_m_s2`` (k, n)    floors with phones and their records
``disp_floors`` (F,) int64, ``disp_m`` (F, m)     every floor's displacement history
``disp_source`` (F,) str                          measured | interpolated | unknown
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.exports import FloorRecords
from service.store.models import FloorRecordsRow

ENCODING = "npz-float64-1"
"""The ``floor_records.encoding`` this module writes and reads (module docstring)."""


def encode(records: Mapping[str, Any]) -> bytes:
    """The chain's ``records`` (:func:`pipeline.chain.assess`, ``keep_records``) as bytes."""
    acc = records["floor_acc_m_s2"]
    disp = records["floor_disp_m"]
    source = records.get("floor_source") or {}
    disp_start = records.get("disp_starttime_s")
    acc_floors = sorted(acc)
    disp_floors = sorted(disp)
    out = io.BytesIO()
    np.savez_compressed(
        out,
        starttime_s=np.float64(records["starttime_s"]),
        fs_hz=np.float64(records["fs_hz"]),
        disp_starttime_s=np.float64(math.nan if disp_start is None else disp_start),
        acc_floors=np.array(acc_floors, dtype=np.int64),
        acc_m_s2=_rows([acc[f] for f in acc_floors]),
        disp_floors=np.array(disp_floors, dtype=np.int64),
        disp_m=_rows([disp[f] for f in disp_floors]),
        disp_source=np.array([str(source.get(f, "unknown")) for f in disp_floors], dtype=str),
    )
    return out.getvalue()


def decode(payload: bytes, building_id: str) -> FloorRecords:
    """:func:`encode`'s bytes as the exports' :class:`~service.exports.FloorRecords`."""
    with np.load(io.BytesIO(payload), allow_pickle=False) as z:
        disp_start = float(z["disp_starttime_s"])
        acc_floors = [int(f) for f in z["acc_floors"]]
        disp_floors = [int(f) for f in z["disp_floors"]]
        acc, disp, source = z["acc_m_s2"], z["disp_m"], z["disp_source"]
        return FloorRecords(
            building_id=building_id,
            starttime_s=float(z["starttime_s"]),
            fs=float(z["fs_hz"]),
            acc_m_s2={f: acc[i] for i, f in enumerate(acc_floors)},
            disp_starttime_s=None if math.isnan(disp_start) else disp_start,
            disp_m={f: disp[i] for i, f in enumerate(disp_floors)},
            disp_source={f: str(source[i]) for i, f in enumerate(disp_floors)},
        )


def _rows(arrays: list) -> np.ndarray:
    """Equal-length 1-D arrays as one (k, n) float64 array ((0, 0) for none)."""
    if not arrays:
        return np.zeros((0, 0))
    return np.stack([np.asarray(a, dtype=np.float64) for a in arrays])


def add_floor_records(session: Session, assessment_id: int, records: Mapping[str, Any]) -> None:
    """Stage the records of assessment ``assessment_id`` in ``session`` (the caller commits)."""
    session.add(
        FloorRecordsRow(assessment_id=assessment_id, encoding=ENCODING, payload=encode(records))
    )


def floor_records(session: Session, assessment_id: int, building_id: str) -> FloorRecords | None:
    """The stored records of an assessment; ``None`` when it has none (written before
    records were stored, or the chain found nothing to fuse)."""
    row = session.get(FloorRecordsRow, assessment_id)
    if row is None:
        return None
    if row.encoding != ENCODING:
        raise ValueError(
            f"floor records of assessment {assessment_id} are encoded {row.encoding!r}; "
            f"this service reads {ENCODING!r}"
        )
    return decode(row.payload, building_id)
