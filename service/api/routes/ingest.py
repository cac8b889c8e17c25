"""``/v1/ingest``: chunks and pre-event noise from registered phones (bearer token).

Both endpoints read JSON (``application/json``) or binary frames
(``application/vnd.quaketag.frames``), the wire format of :mod:`protocol.wire`.
A request is checked whole before anything is stored
(:mod:`service.transport.checks`, the checks zenoh ingest runs too): one bad
chunk (NaN, stamps not increasing, lengths that do not match, too many
samples, stamps out of range, another device's id) refuses the request with
a 4xx and stores nothing. Chunks that pass are stored once per ``(device_id, seq)``
and committed before the answer; the answer says which were new, which
were identical resends, and which conflicted with a stored payload.

The chunks of requests that arrive together are committed together
(:class:`~service.store.group_commit.GroupCommitter`, the app's
``group_commit``): one transaction, one fsync, for all of them, each request
answered after that commit with its own outcome. The checks run in the
threadpool before the request is queued; the handler then awaits its commit
without holding a thread or a database connection.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from protocol import wire
from protocol.keys import HTTP_CHUNKS_PATH, HTTP_NOISE_PATH
from protocol.wire import Frame, FrameKind
from service.api.deps import BodyDep, DeviceDep, NowNsDep, SessionDep, SettingsDep
from service.api.schemas import IngestResult, NoiseResult, RejectedSeq
from service.errors import UnsupportedMediaType
from service.settings import Settings
from service.store.group_commit import GroupCommitter
from service.store.models import Device
from service.store.noise import store_noise
from service.store.transactions import unit_of_work
from service.transport.checks import HTTP_WORDING, check_frames, check_rate

router = APIRouter(tags=["ingest"])

JSON_MEDIA_TYPE = "application/json"


def _body_doc(json_schema: str, binary: str) -> dict:
    return {
        "requestBody": {
            "required": True,
            "content": {
                JSON_MEDIA_TYPE: {"schema": {"$ref": f"#/components/schemas/{json_schema}"}},
                wire.MEDIA_TYPE: {
                    "schema": {"type": "string", "format": "binary", "description": binary}
                },
            },
        }
    }


_ERRORS = {
    400: {"description": "body is not JSON / not frames"},
    401: {"description": "no device token, or an unknown one"},
    403: {"description": "data of another device than the token's"},
    413: {"description": "body over max_request_bytes"},
    415: {"description": "Content-Type neither JSON nor frames"},
    422: {"description": "a rule broken: NaN, lengths, stamps, limits (code names it)"},
    429: {"description": "the device's token is over its ingest rate; see Retry-After"},
}


def _media_type(content_type: str | None) -> str:
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media not in (JSON_MEDIA_TYPE, wire.MEDIA_TYPE):
        raise UnsupportedMediaType(
            f"Content-Type {content_type!r} is not {JSON_MEDIA_TYPE} or {wire.MEDIA_TYPE}"
        )
    return media


def _checked(
    request: Request,
    frames: Sequence[Frame],
    kind: FrameKind,
    device: Device,
    settings: Settings,
    now_ns: int,
) -> None:
    """Every frame's checks, then the device's rate for them (:mod:`service.transport.checks`)."""
    check_frames(frames, kind, device.device_id, settings, now_ns, HTTP_WORDING)
    check_rate(request.app.state.rate_limiter, device, len(frames), HTTP_WORDING)


def _notify(request: Request, device: Device, frames: Sequence[Frame]) -> None:
    if frames:
        request.app.state.notify_ingest(device, frames)


@router.post(
    HTTP_CHUNKS_PATH,
    response_model=IngestResult,
    summary="A batch of chunks of one device (JSON or binary frames)",
    description=(
        "All chunks must belong to the token's device. Idempotent by `(device_id, seq)`; "
        "out-of-order seqs are accepted. Every chunk is committed before the answer.\n\n"
        "Wire format:\n\n" + (wire.__doc__ or "")
    ),
    openapi_extra=_body_doc("ChunkBatchJSON", "concatenated chunk frames (kind 1)"),
    responses=_ERRORS,
)
async def ingest_chunks(
    request: Request,
    device: DeviceDep,
    body: BodyDep,
    session: SessionDep,
    settings: SettingsDep,
    now_ns: NowNsDep,
    content_type: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> IngestResult:
    frames = await run_in_threadpool(
        _checked_chunks, request, device, body, session, settings, now_ns, content_type
    )
    committer: GroupCommitter = request.app.state.group_commit
    # committed (and the listeners told) when it resolves; the database's error otherwise
    report = await asyncio.wrap_future(committer.submit(device, frames))
    return IngestResult(
        device_id=device.device_id,
        accepted=report.accepted,
        duplicate=report.duplicate,
        rejected=[RejectedSeq(seq=r.seq, reason=r.reason) for r in report.rejected],
    )


def _checked_chunks(
    request: Request,
    device: Device,
    body: bytes,
    session: Session,
    settings: Settings,
    now_ns: int,
    content_type: str | None,
) -> list[Frame]:
    """The request's chunks after every check and the rate limit (a 4xx raises: nothing
    is queued), their payloads hashed here rather than in the committer's one thread
    (as ``Ingestor.check_many`` does). Ends the session the token was looked up in, so
    the request holds no pooled connection while it waits for the committer, which
    needs one."""
    session.close()
    if _media_type(content_type) == JSON_MEDIA_TYPE:
        frames = wire.decode_json_chunks(
            body,
            max_samples=settings.max_samples_per_chunk,
            max_frames=settings.max_chunks_per_request,
        )
    else:
        frames = wire.decode_frames(
            body,
            max_samples=settings.max_samples_per_chunk,
            max_frames=settings.max_chunks_per_request,
        )
    _checked(request, frames, FrameKind.CHUNK, device, settings, now_ns)
    for frame in frames:
        frame.payload_sha256()
    return list(frames)


@router.post(
    HTTP_NOISE_PATH,
    response_model=NoiseResult,
    status_code=201,
    summary="A pre-event stationary noise window of one device (JSON or one binary frame)",
    description=(
        "The raw window of the phone lying still before any shaking (seed §5.2.1); the "
        "service keeps it with per-axis mean and standard deviation. A newer window "
        "replaces an older one as the device's profile.\n\nWire format: see "
        f"`POST {HTTP_CHUNKS_PATH}`; here one frame of kind 2."
    ),
    openapi_extra=_body_doc("NoiseJSON", "one noise frame (kind 2)"),
    responses=_ERRORS,
)
def ingest_noise(
    request: Request,
    device: DeviceDep,
    body: BodyDep,
    session: SessionDep,
    settings: SettingsDep,
    now_ns: NowNsDep,
    content_type: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> NoiseResult:
    if _media_type(content_type) == JSON_MEDIA_TYPE:
        frame = wire.decode_json_noise(body, max_samples=settings.max_noise_samples)
    else:
        frame = wire.decode_frame(body, max_samples=settings.max_noise_samples)
    _checked(request, [frame], FrameKind.NOISE, device, settings, now_ns)
    with unit_of_work(session):
        profile = store_noise(session, device.device_id, frame)
    _notify(request, device, [frame])
    return NoiseResult(
        device_id=device.device_id,
        noise_profile_id=profile.id,
        n_samples=profile.n_samples,
        fs_hz=profile.fs_hz,
        mean_m_s2=(profile.mean_x_m_s2, profile.mean_y_m_s2, profile.mean_z_m_s2),
        std_m_s2=(profile.std_x_m_s2, profile.std_y_m_s2, profile.std_z_m_s2),
    )
