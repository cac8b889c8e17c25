"""The binary frame codec (layout: :mod:`protocol.wire`), one frame or many at once."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import numpy as np

from protocol.errors import WireError, WireFormatError
from protocol.wire.frame import (
    HARD_MAX_FRAMES_PER_REQUEST,
    HARD_MAX_SAMPLES_PER_FRAME,
    HEADER,
    MAGIC,
    MAX_SEQ,
    SAMPLE_BYTES,
    SAMPLE_DTYPE,
    STAMP_DTYPE,
    VERSION,
    Frame,
    FrameKind,
    check_device_id,
)

log = logging.getLogger(__name__)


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
        frame = Frame.of_payload(frame_kind, device_id, seq, bytes(view[start + id_len : end]))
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
                decode_rows(bufs, rows, length, max_samples, out)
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


def decode_rows(
    bufs: Sequence[bytes],
    rows: list[int],
    length: int,
    max_samples: int,
    out: list[Frame | WireError | None],
) -> None:
    """:func:`decode_many` of ``bufs[rows]``, all ``length`` bytes long: fills ``out`` with
    the frames of those that pass every check of :func:`_decode_at` and of :class:`Frame`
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
        stamps = table[:, start : start + 8 * n].view(STAMP_DTYPE)
        ok = (
            (head["magic"] == MAGIC)
            & (head["version"] == VERSION)
            & (head["reserved"] == 0)
            & np.isin(head["kind"], list(_KINDS))
            & (head["id_len"] == id_len)
            & (head["n"] == n)  # else trailing bytes, or too few
            & (head["seq"] <= MAX_SEQ)
            & np.isfinite(table[:, start + 8 * n :].view(SAMPLE_DTYPE)).all(axis=1)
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
                    check_device_id(device_id)
                except (UnicodeDecodeError, WireError):
                    continue  # decode_frame names it
                if len(_device_ids) >= _DEVICE_IDS_KEPT:
                    _device_ids.clear()
                _device_ids[raw_id] = device_id
            payload = joined[offset + start : offset + length]
            frame = object.__new__(Frame)
            # as Frame.of_payload builds it, the checks done above for the block at once
            frame.__dict__.update(
                kind=_KINDS[kinds[row]],
                device_id=device_id,
                seq=seqs[row],
                time_ns=np.frombuffer(payload, dtype=STAMP_DTYPE, count=n),
                acc_m_s2=np.frombuffer(payload, dtype=SAMPLE_DTYPE, offset=8 * n).reshape(n, 3),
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
    time_ns = np.frombuffer(payload, dtype=STAMP_DTYPE, count=n_samples)
    acc = np.frombuffer(payload, dtype=SAMPLE_DTYPE, offset=8 * n_samples).reshape(n_samples, 3)
    return time_ns, acc
