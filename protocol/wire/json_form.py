"""The JSON form of chunks and noise windows (rules: :mod:`protocol.wire`), strict pydantic."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from pipeline.contract import ID_PATTERN
from protocol.errors import WireError, WireFormatError, validation_details
from protocol.wire.frame import (
    HARD_MAX_FRAMES_PER_REQUEST,
    HARD_MAX_SAMPLES_PER_FRAME,
    INT64_MAX,
    INT64_MIN,
    MAX_SEQ,
    Frame,
    FrameKind,
)

_DeviceId = Annotated[str, StringConstraints(pattern=ID_PATTERN.pattern)]
_Stamp = Annotated[int, Field(ge=INT64_MIN, le=INT64_MAX)]
_Sample = tuple[float, float, float]
_STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class ChunkJSON(BaseModel):
    """One chunk in JSON (module docstring: fields, units, rules)."""

    model_config = _STRICT

    device_id: _DeviceId = Field(description="registered device, [A-Za-z0-9._-]{1,64}")
    seq: int = Field(ge=0, le=MAX_SEQ, description="sequence number, the idempotency key")
    time_ns: list[_Stamp] = Field(
        min_length=1,
        max_length=HARD_MAX_SAMPLES_PER_FRAME,
        description="UNIX epoch ns stamps of the phone's clock, strictly increasing",
    )
    acc_m_s2: list[_Sample] = Field(
        min_length=1,
        max_length=HARD_MAX_SAMPLES_PER_FRAME,
        description="(x, y, z) m/s^2 per stamp, phone frame, gravity included",
    )


class NoiseJSON(BaseModel):
    """A pre-event noise window in JSON: a chunk without ``seq`` (given, it is ignored)."""

    model_config = _STRICT

    device_id: _DeviceId = Field(description="registered device, [A-Za-z0-9._-]{1,64}")
    seq: int = Field(0, ge=0, le=MAX_SEQ, description="ignored")
    time_ns: list[_Stamp] = Field(
        min_length=2,
        max_length=HARD_MAX_SAMPLES_PER_FRAME,
        description="UNIX epoch ns stamps of the phone's clock, strictly increasing",
    )
    acc_m_s2: list[_Sample] = Field(
        min_length=2,
        max_length=HARD_MAX_SAMPLES_PER_FRAME,
        description="(x, y, z) m/s^2 per stamp while the phone lies still",
    )


class ChunkBatchJSON(BaseModel):
    """The JSON body of ``POST /v1/ingest/chunks``."""

    model_config = _STRICT

    chunks: list[ChunkJSON] = Field(min_length=1, max_length=HARD_MAX_FRAMES_PER_REQUEST)


def _parse_json(model: type[BaseModel], body: bytes | str) -> Any:
    try:
        return model.model_validate_json(body)
    except pydantic.ValidationError as exc:
        errors = exc.errors(include_url=False)
        details = validation_details(errors)
        types = {e["type"] for e in errors}
        if "json_invalid" in types or "json_type" in types:
            raise WireFormatError(details, code="invalid_json") from None
        code = "non_finite_sample" if "finite_number" in types else "invalid_input"
        raise WireError(details, code=code) from None


def _frame_from_model(doc: ChunkJSON | NoiseJSON, kind: FrameKind, where: str) -> Frame:
    if len(doc.time_ns) != len(doc.acc_m_s2):
        raise WireError(
            f"{where}: {len(doc.time_ns)} stamps but {len(doc.acc_m_s2)} samples",
            code="axis_length_mismatch",
        )
    try:
        return Frame(
            kind,
            doc.device_id,
            doc.seq if kind is FrameKind.CHUNK else 0,
            np.asarray(doc.time_ns, dtype=np.int64),
            np.asarray(doc.acc_m_s2, dtype=np.float64),
        )
    except WireError as exc:
        exc.detail = f"{where}: {exc.detail}"
        raise


def decode_json_chunks(
    body: bytes | str,
    *,
    max_samples: int = HARD_MAX_SAMPLES_PER_FRAME,
    max_frames: int = HARD_MAX_FRAMES_PER_REQUEST,
) -> list[Frame]:
    """``{"chunks": [...]}`` to frames, every rule checked."""
    batch: ChunkBatchJSON = _parse_json(ChunkBatchJSON, body)
    if len(batch.chunks) > max_frames:
        raise WireError(
            f"{len(batch.chunks)} chunks exceed the limit of {max_frames} per request",
            code="too_many_chunks",
        )
    frames = []
    for i, doc in enumerate(batch.chunks):
        if len(doc.time_ns) > max_samples:
            raise WireError(
                f"chunks[{i}]: {len(doc.time_ns)} samples exceed the limit of {max_samples}",
                code="too_many_samples",
            )
        frames.append(_frame_from_model(doc, FrameKind.CHUNK, f"chunks[{i}]"))
    return frames


def decode_json_noise(body: bytes | str, *, max_samples: int = HARD_MAX_SAMPLES_PER_FRAME) -> Frame:
    """One JSON noise message to a noise frame."""
    doc: NoiseJSON = _parse_json(NoiseJSON, body)
    if len(doc.time_ns) > max_samples:
        raise WireError(
            f"{len(doc.time_ns)} samples exceed the limit of {max_samples} per noise window",
            code="too_many_samples",
        )
    return _frame_from_model(doc, FrameKind.NOISE, "noise")


def frame_to_json(frame: Frame) -> dict[str, Any]:
    """The JSON form of a frame (a chunk keeps ``seq``, a noise window drops it)."""
    doc: dict[str, Any] = {"device_id": frame.device_id}
    if frame.kind is FrameKind.CHUNK:
        doc["seq"] = frame.seq
    # float32 -> float is exact, so decoding gives back the same float32 samples
    doc["time_ns"] = frame.time_ns.tolist()
    doc["acc_m_s2"] = frame.acc_m_s2.astype(np.float64).tolist()
    return doc


def encode_json_chunks(frames: Sequence[Frame]) -> bytes:
    """A JSON batch body ``{"chunks": [...]}``."""
    return json.dumps(
        {"chunks": [frame_to_json(f) for f in frames]}, allow_nan=False, separators=(",", ":")
    ).encode("utf-8")


def encode_json_noise(frame: Frame) -> bytes:
    """A JSON noise body."""
    return json.dumps(frame_to_json(frame), allow_nan=False, separators=(",", ":")).encode()
