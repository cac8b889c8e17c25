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

# The docstring above is the OpenAPI description of the ingest routes' bodies. The frame
# and its checks are in .frame, the binary codec in .binary, the JSON form in .json_form.

from protocol.wire.binary import (
    decode_frame,
    decode_frames,
    decode_many,
    decode_payload,
    encode_frame,
    encode_frames,
)
from protocol.wire.frame import (
    HARD_MAX_FRAMES_PER_REQUEST,
    HARD_MAX_SAMPLES_PER_FRAME,
    HEADER,
    MAGIC,
    MAX_SEQ,
    MEDIA_TYPE,
    SAMPLE_BYTES,
    VERSION,
    Frame,
    FrameKind,
)
from protocol.wire.json_form import (
    ChunkBatchJSON,
    ChunkJSON,
    NoiseJSON,
    decode_json_chunks,
    decode_json_noise,
    encode_json_chunks,
    encode_json_noise,
    frame_to_json,
)

__all__ = [
    "HARD_MAX_FRAMES_PER_REQUEST",
    "HARD_MAX_SAMPLES_PER_FRAME",
    "HEADER",
    "MAGIC",
    "MAX_SEQ",
    "MEDIA_TYPE",
    "SAMPLE_BYTES",
    "VERSION",
    "ChunkBatchJSON",
    "ChunkJSON",
    "Frame",
    "FrameKind",
    "NoiseJSON",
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
