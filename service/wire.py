"""The ingest wire format: phone chunks and pre-event noise windows, binary and JSON.

A phone sends its accelerometer stream as numbered *chunks* and, before that,
one *noise* message: a raw window of it lying still (the pre-event
stationary noise of seed §5.2.1 that thresholds and denoising start from).
Both carry the same content, CONTRACT §1 samples with their stamps:

- ``device_id``: the registered device, ``[A-Za-z0-9._-]{1,64}``;
- ``seq``: the chunk's sequence number, 0 <= seq < 2**63 (a u64 on the wire
  kept within SQL ``BIGINT``). ``(device_id, seq)`` is the idempotency key:
  the same chunk sent twice is stored once. Ignored for noise;
- ``time_ns``: n int64 stamps, UNIX epoch nanoseconds from the phone's own
  clock, strictly increasing inside one message (a phone whose clock steps
  back starts a new chunk there);
- ``acc_m_s2``: n samples (x, y, z) in m/s^2, the phone's own frame, gravity
  included (CONTRACT §1), carried as float32; all finite.

Binary frame (Content-Type ``application/vnd.quaketag.frames``; zenoh payloads),
little-endian, no padding::

    offset  size    field
    0       4       magic b"QTAG"
    4       1       version u8 = 1
    5       1       kind u8: 1 = chunk, 2 = noise
    6       2       reserved u16 = 0
    8       8       seq u64
    16      4       n u32 (number of samples, >= 1)
    20      2       id_len u16
    22      id_len  device_id, UTF-8
    ...     8 n     time_ns, n x int64
    ...     12 n    acc_m_s2, n x (x, y, z) float32, sample-major

An HTTP batch is frames concatenated back to back. The *payload* stored per
chunk is the frame's last two blocks (stamps then samples) unchanged, and its
SHA-256 tells an identical resend from a conflicting one.

JSON (Content-Type ``application/json``): a chunk is
``{"device_id": "b17-f2-p03", "seq": 0, "time_ns": [...], "acc_m_s2": [[x, y, z], ...]}``,
a batch ``{"chunks": [chunk, ...]}``, a noise message the chunk without
``seq``. Numbers are strict: ``"1.5"`` or ``true`` is not a number, stamps
are JSON integers, NaN and Infinity are refused. Samples are stored as
float32 whatever the form, so a JSON chunk and its binary twin are the same
chunk (same payload hash).

Decoders raise :class:`WireFormatError` (400) for bytes that are not a frame
and :class:`WireError` (422, a ``ValueError``) for a frame that breaks a
rule, with a sentence naming the value and a ``code``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Annotated, Any

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from pipeline.contract import EARLIEST_EPOCH_S, ID_PATTERN
from pipeline.units import NS_PER_S
from service.errors import WireError, WireFormatError, validation_details

__all__ = [
    "HARD_MAX_FRAMES_PER_REQUEST",
    "HARD_MAX_SAMPLES_PER_FRAME",
    "HEADER",
    "MAGIC",
    "MAX_SEQ",
    "MEDIA_TYPE",
    "VERSION",
    "ChunkBatchJSON",
    "ChunkJSON",
    "Frame",
    "FrameKind",
    "NoiseJSON",
    "WireError",
    "WireFormatError",
    "check_stamp_range",
    "decode_frame",
    "decode_frames",
    "decode_json_chunks",
    "decode_json_noise",
    "decode_many",
    "decode_payload",
    "encode_frame",
    "encode_frames",
    "encode_json_chunks",
    "encode_json_noise",
    "frame_to_json",
]

log = logging.getLogger(__name__)

MAGIC = b"QTAG"
VERSION = 1
MEDIA_TYPE = "application/vnd.quaketag.frames"
HEADER = struct.Struct("<4sBBHQIH")
"""magic, version, kind, reserved, seq, n, id_len: 22 bytes."""

MAX_SEQ = 2**63 - 1
"""Largest sequence number: the u64 field is kept within a signed SQL BIGINT."""

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
_STAMP_DTYPE = np.dtype("<i8")
_SAMPLE_DTYPE = np.dtype("<f4")
SAMPLE_BYTES = _STAMP_DTYPE.itemsize + 3 * _SAMPLE_DTYPE.itemsize
"""Bytes per sample in a frame and in a stored payload: one stamp and three axes."""

_EMPTY_FRAME = "a frame holds at least one sample, got 0"
"""The refusal of a frame without samples (the constructor's and the decoder's)."""

HARD_MAX_SAMPLES_PER_FRAME = 100_000
"""Upper bound of the ``max_*_samples`` settings and of the JSON schema's array caps."""

HARD_MAX_FRAMES_PER_REQUEST = 1_000
"""Upper bound of the ``max_chunks_per_request`` setting and of the JSON batch cap."""


class FrameKind(IntEnum):
    """What a frame carries."""

    CHUNK = 1
    NOISE = 2


@dataclass(frozen=True, eq=False)
class Frame:
    """One decoded chunk or noise window (see the module docstring for the fields).

    Construction validates and canonicalises: ``time_ns`` becomes a
    contiguous int64 (n,) array and ``acc_m_s2`` a float32 (n, 3) array.
    """

    kind: FrameKind
    device_id: str
    seq: int
    time_ns: np.ndarray
    acc_m_s2: np.ndarray
    # derived once at construction (the arrays are read-only): the checks, the store and
    # the workers each ask, and a property per ask cost more than the rest of a frame
    n: int = field(init=False, repr=False)
    """Number of samples."""
    t_first_ns: int = field(init=False, repr=False)
    t_last_ns: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            kind = FrameKind(self.kind)
        except ValueError:
            raise WireError(f"frame kind {self.kind!r} is not 1 (chunk) or 2 (noise)") from None
        _check_device_id(self.device_id)
        _check_seq(self.seq)
        time_ns = np.ascontiguousarray(self.time_ns)
        if time_ns.dtype.kind not in "iu":
            raise WireError(
                f"time_ns must hold integer nanoseconds, got dtype {time_ns.dtype}",
                code="bad_stamps",
            )
        if (
            time_ns.dtype != _STAMP_DTYPE  # an int64 array holds nothing outside int64
            and time_ns.size
            and (time_ns.min() < _INT64_MIN or time_ns.max() > _INT64_MAX)
        ):
            raise WireError("time_ns holds values outside int64", code="bad_stamps")
        time_ns = time_ns.astype(_STAMP_DTYPE, copy=False)
        if isinstance(self.acc_m_s2, np.ndarray) and self.acc_m_s2.dtype == _SAMPLE_DTYPE:
            # decoded frames already hold float32: one copy, no float64 round trip
            acc = acc32 = np.array(self.acc_m_s2, dtype=_SAMPLE_DTYPE, order="C", copy=True)
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                acc = np.ascontiguousarray(np.asarray(self.acc_m_s2, dtype=np.float64))
                acc32 = acc.astype(_SAMPLE_DTYPE)
        _check_samples(time_ns, acc, acc32, HARD_MAX_SAMPLES_PER_FRAME)
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "seq", int(self.seq))
        object.__setattr__(self, "time_ns", time_ns)
        object.__setattr__(self, "acc_m_s2", acc32)
        object.__setattr__(self, "n", int(time_ns.size))
        object.__setattr__(self, "t_first_ns", int(time_ns[0]))
        object.__setattr__(self, "t_last_ns", int(time_ns[-1]))
        time_ns.setflags(write=False)
        acc32.setflags(write=False)

    @classmethod
    def _of_payload(cls, kind: FrameKind, device_id: str, seq: int, payload: bytes) -> Frame:
        """A frame over a stored-layout ``payload`` (immutable ``bytes``, ``n * SAMPLE_BYTES``
        long): the arrays are read-only views of it and it is :meth:`payload` itself.

        What decoding uses: the constructor's checks (device id, seq, samples), without its
        copies and conversions of arrays that already have the stored dtypes. A decoded
        chunk costs one copy (the payload out of the message) instead of three.
        """
        _check_device_id(device_id)
        _check_seq(seq)
        n = len(payload) // SAMPLE_BYTES
        if n == 0:
            raise WireError(_EMPTY_FRAME, code="empty_frame")
        time_ns = np.frombuffer(payload, dtype=_STAMP_DTYPE, count=n)
        acc = np.frombuffer(payload, dtype=_SAMPLE_DTYPE, offset=8 * n).reshape(n, 3)
        _check_values(time_ns, acc, acc)  # the shapes are right by construction
        frame = object.__new__(cls)
        # a frozen dataclass: its fields are set as __init__ would, the payload kept too
        frame.__dict__.update(
            kind=kind,
            device_id=device_id,
            seq=seq,
            time_ns=time_ns,
            acc_m_s2=acc,
            n=n,
            t_first_ns=int(time_ns[0]),
            t_last_ns=int(time_ns[-1]),
            _payload=payload,
        )
        return frame

    @classmethod
    def of_stored(cls, device_id: str, seq: int, payload: bytes) -> Frame:
        """A chunk read back from the store: :meth:`payload` ``payload``, arrays over it."""
        return cls._of_payload(FrameKind.CHUNK, device_id, seq, payload)

    def payload(self) -> bytes:
        """The stored form: n int64 stamps, then n x 3 float32 samples (little-endian)."""
        payload = self.__dict__.get("_payload")
        if payload is None:  # built once: the store, the hash and the encoder all ask
            payload = self.__dict__["_payload"] = self.time_ns.tobytes() + self.acc_m_s2.tobytes()
        return payload

    def payload_sha256(self) -> str:
        """SHA-256 hex of :meth:`payload`: equal for an identical resend (computed once)."""
        digest = self.__dict__.get("_sha256")
        if digest is None:
            digest = self.__dict__["_sha256"] = hashlib.sha256(self.payload()).hexdigest()
        return digest


def _check_device_id(device_id: object) -> None:
    if not isinstance(device_id, str) or not ID_PATTERN.fullmatch(device_id):
        raise WireError(
            f"device_id {device_id!r} is not [A-Za-z0-9._-]{{1,64}}", code="bad_device_id"
        )


def _check_seq(seq: object) -> None:
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)):
        raise WireError(f"seq {seq!r} is not an integer", code="bad_seq")
    if not 0 <= int(seq) <= MAX_SEQ:
        raise WireError(f"seq {seq} is outside 0..2**63-1", code="bad_seq")


def _check_samples(
    time_ns: np.ndarray, acc: np.ndarray, acc32: np.ndarray, max_samples: int
) -> None:
    if time_ns.ndim != 1:
        raise WireError(f"time_ns must be one-dimensional, got shape {time_ns.shape}")
    n = time_ns.size
    if n == 0:
        raise WireError(_EMPTY_FRAME, code="empty_frame")
    if n > max_samples:
        raise WireError(
            f"{n} samples exceed the limit of {max_samples} per frame", code="too_many_samples"
        )
    if acc.ndim != 2 or acc.shape[1] != 3 or acc.shape[0] != n:
        raise WireError(
            f"acc_m_s2 has shape {acc.shape}; {n} stamps need ({n}, 3) samples",
            code="axis_length_mismatch",
        )
    _check_values(time_ns, acc, acc32)


def _check_values(time_ns: np.ndarray, acc: np.ndarray, acc32: np.ndarray) -> None:
    """Samples finite (as float32) and stamps strictly increasing; the shapes are checked."""
    if not np.isfinite(acc32).all():  # the method: a quarter of np.all's overhead
        bad = int(np.argmin(np.isfinite(acc32).all(axis=1)))
        raise WireError(
            f"sample {bad} is not finite as float32 ({acc[bad].tolist()})",
            code="non_finite_sample",
        )
    if time_ns.size > 1:
        backwards = time_ns[1:] <= time_ns[:-1]  # np.diff's overhead is most of a 1-s chunk's
        if backwards.any():
            bad = int(np.argmax(backwards))
            raise WireError(
                f"stamps must increase inside a frame: time_ns[{bad + 1}] = "
                f"{int(time_ns[bad + 1])} follows {int(time_ns[bad])}",
                code="stamps_not_increasing",
            )


# --------------------------------------------------------------------------- binary


def encode_frame(frame: Frame) -> bytes:
    """One binary frame (see the module docstring for the layout)."""
    device = frame.device_id.encode("utf-8")
    header = HEADER.pack(MAGIC, VERSION, int(frame.kind), 0, frame.seq, frame.n, len(device))
    return header + device + frame.payload()


def encode_frames(frames: Iterable[Frame]) -> bytes:
    """Frames back to back: the body of a binary HTTP batch."""
    return b"".join(encode_frame(f) for f in frames)


def _decode_at(buf: bytes | memoryview, offset: int, max_samples: int) -> tuple[Frame, int]:
    view = memoryview(buf)
    if len(view) - offset < HEADER.size:
        raise WireFormatError(
            f"{_at(offset)}: {len(view) - offset} bytes left, a frame header needs {HEADER.size}",
            code="truncated_frame",
        )
    magic, version, kind, reserved, seq, n, id_len = HEADER.unpack_from(view, offset)
    if magic != MAGIC:
        raise WireFormatError(
            f"{_at(offset)}: magic {bytes(magic)!r} is not {MAGIC!r}", code="bad_magic"
        )
    if version != VERSION:
        raise WireFormatError(
            f"{_at(offset)}: version {version} is not supported (only {VERSION})",
            code="bad_version",
        )
    if reserved != 0:
        raise WireFormatError(f"{_at(offset)}: reserved field is {reserved}, must be 0")
    frame_kind = _KINDS.get(kind)
    if frame_kind is None:
        raise WireError(
            f"{_at(offset)}: kind {kind} is not 1 (chunk) or 2 (noise)", code="bad_kind"
        )
    if n > max_samples:
        # refuse before touching the samples: the size check is the cheap one
        raise WireError(
            f"{_at(offset)}: {n} samples exceed the limit of {max_samples} per frame",
            code="too_many_samples",
        )
    start = offset + HEADER.size
    end = start + id_len + n * SAMPLE_BYTES
    if end > len(view):
        raise WireFormatError(
            f"{_at(offset)}: declares {end - offset} bytes (id_len {id_len}, n {n}), "
            f"only {len(view) - offset} present",
            code="truncated_frame",
        )
    try:
        device_id = str(view[start : start + id_len], "utf-8")
    except UnicodeDecodeError:
        raise WireFormatError(
            f"{_at(offset)}: device_id is not UTF-8", code="bad_device_id"
        ) from None
    try:
        # the stored layout is the frame's tail: one copy out of the (maybe mutable) buffer
        frame = Frame._of_payload(frame_kind, device_id, seq, bytes(view[start + id_len : end]))
    except WireError as exc:
        exc.detail = f"{_at(offset)}: {exc.detail}"
        raise
    return frame, end


_KINDS = {int(kind): kind for kind in FrameKind}


def _at(offset: int) -> str:
    """How a refusal names the frame it found wrong."""
    return f"frame at byte {offset}"


def decode_frame(buf: bytes, *, max_samples: int = HARD_MAX_SAMPLES_PER_FRAME) -> Frame:
    """Exactly one binary frame (a zenoh payload); trailing bytes are an error."""
    frame, end = _decode_at(buf, 0, max_samples)
    if end != len(buf):
        raise WireFormatError(
            f"{len(buf) - end} bytes after the frame's end", code="trailing_bytes"
        )
    return frame


_HEADER_DTYPE = np.dtype(
    [
        ("magic", "S4"),
        ("version", "u1"),
        ("kind", "u1"),
        ("reserved", "<u2"),
        ("seq", "<u8"),
        ("n", "<u4"),
        ("id_len", "<u2"),
    ]
)
""":data:`HEADER` as a numpy record (22 bytes, no padding): the headers of many frames at once."""

_DEVICE_IDS_KEPT = 100_000
"""Decoded device ids :func:`decode_many` keeps (a phone's id repeats in every chunk)."""

_device_ids: dict[bytes, str] = {}

_ROWS_PER_BLOCK = 256
"""Buffers :func:`decode_many` decodes as one array."""


def decode_many(
    bufs: Sequence[bytes], *, max_samples: int = HARD_MAX_SAMPLES_PER_FRAME
) -> list[Frame | WireError]:
    """:func:`decode_frame` of each buffer (zenoh payloads received together): its frame,
    or the error it would raise, in order.

    The same frames and the same errors as one :func:`decode_frame` per buffer, for a
    third of the time a 1-s chunk: the buffers of one length are decoded as the rows of
    one array (headers as a record array, every frame's stamps and samples checked in
    one numpy call), and each frame then costs only the copy of its payload out of the
    message and the two views over it. A buffer that fails any check, or whose layout
    differs from most of its length's (another ``id_len``), goes through :func:`decode_frame`,
    whose exception is its result.
    """
    out: list[Frame | WireError | None] = [None] * len(bufs)
    by_length: dict[int, list[int]] = {}
    for i, buf in enumerate(bufs):
        by_length.setdefault(len(buf), []).append(i)
    for length, rows in by_length.items():
        if length > HEADER.size:
            try:
                _decode_rows(bufs, rows, length, max_samples, out)
            except Exception:  # a bug here must not cost the batch: those rows one by one
                log.exception(
                    "decode_many: %d buffer(s) of %d bytes decoded one by one", len(rows), length
                )
                for i in rows:
                    out[i] = None
    for i, frame in enumerate(out):
        if frame is None:  # refused above, or another layout: the one-frame decoder says why
            try:
                out[i] = decode_frame(bufs[i], max_samples=max_samples)
            except WireError as exc:  # WireFormatError included
                out[i] = exc
            except ValueError as exc:  # not one of ours: a broken frame all the same
                out[i] = WireError(str(exc))
    return out  # type: ignore[return-value]  # every slot is filled above


def _decode_rows(
    bufs: Sequence[bytes],
    rows: list[int],
    length: int,
    max_samples: int,
    out: list[Frame | WireError | None],
) -> None:
    """:func:`decode_many` of ``bufs[rows]``, all ``length`` bytes long: fills ``out`` with
    the frames of those that pass every check of :func:`_decode_at` and :func:`_check_values`
    and have the most common ``id_len`` of their block; leaves the others ``None``.

    Blocks of :data:`_ROWS_PER_BLOCK` rows keep the temporaries in the cache and under the
    allocator's mmap threshold (a block of 1-s chunks is about 1 MiB)."""
    for first in range(0, len(rows), _ROWS_PER_BLOCK):
        block = rows[first : first + _ROWS_PER_BLOCK]
        joined = b"".join([bufs[i] for i in block])
        table = np.frombuffer(joined, dtype=np.uint8).reshape(len(block), length)
        head = table[:, : HEADER.size].view(_HEADER_DTYPE)[:, 0]
        lengths, counts = np.unique(head["id_len"], return_counts=True)
        id_len = int(lengths[np.argmax(counts)])  # the phones' layout, whatever a few hold
        n = (length - HEADER.size - id_len) // SAMPLE_BYTES
        if not 1 <= n <= max_samples or HEADER.size + id_len + n * SAMPLE_BYTES != length:
            continue
        start = HEADER.size + id_len
        # views (the last axis contiguous, the rows maybe unaligned): no copy of the block
        stamps = table[:, start : start + 8 * n].view(_STAMP_DTYPE)
        ok = (
            (head["magic"] == MAGIC)
            & (head["version"] == VERSION)
            & (head["reserved"] == 0)
            & np.isin(head["kind"], list(_KINDS))
            & (head["id_len"] == id_len)
            & (head["n"] == n)  # else trailing bytes, or too few
            & (head["seq"] <= MAX_SEQ)
            & np.isfinite(table[:, start + 8 * n :].view(_SAMPLE_DTYPE)).all(axis=1)
        )
        if n > 1:
            ok &= (stamps[:, 1:] > stamps[:, :-1]).all(axis=1)
        firsts, lasts = stamps[:, 0].tolist(), stamps[:, -1].tolist()
        kinds, seqs = head["kind"].tolist(), head["seq"].tolist()
        for row in np.flatnonzero(ok).tolist():
            offset = row * length
            raw_id = joined[offset + HEADER.size : offset + start]
            device_id = _device_ids.get(raw_id)
            if device_id is None:
                try:
                    device_id = raw_id.decode("utf-8")
                    _check_device_id(device_id)
                except (UnicodeDecodeError, WireError):
                    continue  # decode_frame names it
                if len(_device_ids) >= _DEVICE_IDS_KEPT:
                    _device_ids.clear()
                _device_ids[raw_id] = device_id
            payload = joined[offset + start : offset + length]
            frame = object.__new__(Frame)
            # as Frame._of_payload builds it, the checks done above for the block at once
            frame.__dict__.update(
                kind=_KINDS[kinds[row]],
                device_id=device_id,
                seq=seqs[row],
                time_ns=np.frombuffer(payload, dtype=_STAMP_DTYPE, count=n),
                acc_m_s2=np.frombuffer(payload, dtype=_SAMPLE_DTYPE, offset=8 * n).reshape(n, 3),
                n=n,
                t_first_ns=firsts[row],
                t_last_ns=lasts[row],
                _payload=payload,
            )
            out[block[row]] = frame


def decode_frames(
    buf: bytes,
    *,
    max_samples: int = HARD_MAX_SAMPLES_PER_FRAME,
    max_frames: int = HARD_MAX_FRAMES_PER_REQUEST,
) -> list[Frame]:
    """Concatenated binary frames (an HTTP batch); at least one."""
    if not buf:
        raise WireFormatError("empty body: a batch holds at least one frame", code="empty_batch")
    frames: list[Frame] = []
    offset = 0
    while offset < len(buf):
        if len(frames) == max_frames:
            raise WireError(f"more than {max_frames} frames in one request", code="too_many_chunks")
        frame, offset = _decode_at(buf, offset, max_samples)
        frames.append(frame)
    return frames


def decode_payload(payload: bytes, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """A stored payload back to ``(time_ns (n,) int64, acc_m_s2 (n, 3) float32)``."""
    if len(payload) != n_samples * SAMPLE_BYTES:
        raise ValueError(
            f"payload of {len(payload)} bytes does not hold {n_samples} samples "
            f"({SAMPLE_BYTES} bytes each)"
        )
    time_ns = np.frombuffer(payload, dtype=_STAMP_DTYPE, count=n_samples)
    acc = np.frombuffer(payload, dtype=_SAMPLE_DTYPE, offset=8 * n_samples).reshape(n_samples, 3)
    return time_ns, acc


# --------------------------------------------------------------------------- JSON

_DeviceId = Annotated[str, StringConstraints(pattern=ID_PATTERN.pattern)]
_Stamp = Annotated[int, Field(ge=_INT64_MIN, le=_INT64_MAX)]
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


# --------------------------------------------------------------------------- service rules


def check_stamp_range(
    frames: Iterable[Frame],
    *,
    now_ns: int,
    max_future_skew_s: float | None,
    max_past_age_s: float | None = None,
) -> None:
    """Stamps must be UNIX epoch times after 2000-01-01 and not too far from the server's clock.

    ``max_future_skew_s`` (s): a stamp later than ``now_ns`` plus this is
    refused (a phone clock can be off by about a second, CONTRACT §1; much
    more is a broken clock or a forged message). ``max_past_age_s`` (s),
    when given, refuses stamps older than ``now_ns`` minus it. ``None``
    disables either check.
    """
    earliest_ns = int(EARLIEST_EPOCH_S * NS_PER_S)
    latest_ns = None if max_future_skew_s is None else now_ns + int(max_future_skew_s * NS_PER_S)
    oldest_ns = None if max_past_age_s is None else now_ns - int(max_past_age_s * NS_PER_S)
    for frame in frames:
        first, last = frame.t_first_ns, frame.t_last_ns
        if first < earliest_ns:
            raise WireError(
                f"{_what(frame)}: stamp {first} ns is before 2000-01-01; stamps are UNIX epoch ns",
                code="timestamp_out_of_range",
            )
        if oldest_ns is not None and first < oldest_ns:
            raise WireError(
                f"{_what(frame)}: stamp {first} ns is more than {max_past_age_s} s in the past",
                code="timestamp_out_of_range",
            )
        if latest_ns is not None and last > latest_ns:
            ahead_s = (last - now_ns) / NS_PER_S
            raise WireError(
                f"{_what(frame)}: stamp {last} ns is {ahead_s:.1f} s ahead of the server's "
                f"clock (tolerance {max_future_skew_s} s)",
                code="timestamp_out_of_range",
            )


def _what(frame: Frame) -> str:
    """How a refusal names a frame: ``chunk b17-f2-p03/7``."""
    return f"{frame.kind.name.lower()} {frame.device_id}/{frame.seq}"
