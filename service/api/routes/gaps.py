"""``/v1/devices/{device_id}/gaps``: the gaps and overlaps of a phone's stored stream (admin).

The report and the policy (what the assessment does with gaps and overlaps)
are :mod:`service.store.gaps`'s; this router only serves it.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query
from pydantic import BaseModel, Field

from pipeline.contract import ID_PATTERN
from service.api.deps import AdminDep, SessionDep
from service.errors import NotFound
from service.store import devices, gaps

router = APIRouter(prefix="/v1/devices", tags=["devices"])


class GapOut(BaseModel):
    from_seq: int = Field(description="first missing seq")
    to_seq: int = Field(description="last missing seq (inclusive)")
    n_missing: int
    after_t_ns: int = Field(description="last stamp before the gap, UNIX epoch ns")
    before_t_ns: int = Field(description="first stamp after the gap, UNIX epoch ns")
    duration_s: float = Field(description="time without data, s")


class OverlapOut(BaseModel):
    seq: int = Field(description="the earlier chunk, in seq order")
    next_seq: int = Field(description="the next stored chunk, which starts before it ends")
    overlap_s: float = Field(description="earlier chunk's last stamp minus next's first, s")


class StreamReportOut(BaseModel):
    device_id: str
    n_stored: int
    first_seq: int | None
    last_seq: int | None
    complete: bool = Field(description="no seq missing between first_seq and last_seq")
    n_missing: int
    n_gaps: int
    n_overlaps: int
    gaps: list[GapOut] = Field(description="at most `limit`, lowest seqs first")
    overlaps: list[OverlapOut] = Field(description="at most `limit`, lowest seqs first")


@router.get(
    "/{device_id}/gaps",
    dependencies=[AdminDep],
    response_model=StreamReportOut,
    summary="Missing seq ranges and time overlaps of a phone's stored chunks",
    description="Computed from the store. A gap is missing data (the chain's gap-aware "
    "resampling marks those samples invalid); of overlapping chunks the rows of the earlier "
    "seq are kept (the chain's stamp cleaning drops the later rows that step back).",
    responses={
        401: {"description": "X-Admin-Key missing or wrong"},
        404: {"description": "no such device"},
    },
)
def device_gaps(
    device_id: Annotated[str, Path(pattern=ID_PATTERN.pattern)],
    session: SessionDep,
    limit: Annotated[int, Query(ge=1, le=gaps.REPORT_LIMIT)] = 100,
) -> StreamReportOut:
    if devices.get_device(session, device_id) is None:
        raise NotFound(f"device {device_id!r} is not registered", code="unknown_device")
    report = gaps.stream_report(session, device_id, limit=limit)
    return StreamReportOut(
        device_id=report.device_id,
        n_stored=report.n_stored,
        first_seq=report.first_seq,
        last_seq=report.last_seq,
        complete=report.complete,
        n_missing=report.n_missing,
        n_gaps=report.n_gaps,
        n_overlaps=report.n_overlaps,
        gaps=[
            GapOut(
                from_seq=g.from_seq,
                to_seq=g.to_seq,
                n_missing=g.n_missing,
                after_t_ns=g.after_t_ns,
                before_t_ns=g.before_t_ns,
                duration_s=g.duration_s,
            )
            for g in report.gaps
        ],
        overlaps=[
            OverlapOut(seq=o.seq, next_seq=o.next_seq, overlap_s=o.overlap_s)
            for o in report.overlaps
        ],
    )
