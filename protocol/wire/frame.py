"""One chunk or noise window (:class:`Frame`), its layout constants and its checks.

The fields, units and rules are :mod:`protocol.wire`'s docstring; a frame that
breaks one raises :class:`~protocol.errors.WireError` naming it.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from pipeline.contract import ID_PATTERN
from protocol.errors import WireError

MAGIC = b"QTAG"
VERSION = 1
MEDIA_TYPE = "application/vnd.quaketag.frames"
HEADER = struct.Struct("<4sBBHQIH")
"""magic, version, kind, reserved, seq, n, id_len: 22 bytes."""

MAX_SEQ = 2**63 - 1
"""Largest sequence number: the u64 field is kept within a signed SQL BIGINT."""

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
STAMP_DTYPE = np.dtype("<i8")
SAMPLE_DTYPE = np.dtype("<f4")
SAMPLE_BYTES = STAMP_DTYPE.itemsize + 3 * SAMPLE_DTYPE.itemsize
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
        check_device_id(self.device_id)
        _check_seq(self.seq)
        time_ns = np.ascontiguousarray(self.time_ns)
        if time_ns.dtype.kind not in "iu":
            raise WireError(
                f"time_ns must hold integer nanoseconds, got dtype {time_ns.dtype}",
                code="bad_stamps",
            )
        if (
            time_ns.dtype != STAMP_DTYPE  # an int64 array holds nothing outside int64
            and time_ns.size
            and (time_ns.min() < INT64_MIN or time_ns.max() > INT64_MAX)
        ):
            raise WireError("time_ns holds values outside int64", code="bad_stamps")
        time_ns = time_ns.astype(STAMP_DTYPE, copy=False)
        if isinstance(self.acc_m_s2, np.ndarray) and self.acc_m_s2.dtype == SAMPLE_DTYPE:
            # decoded frames already hold float32: one copy, no float64 round trip
            acc = acc32 = np.array(self.acc_m_s2, dtype=SAMPLE_DTYPE, order="C", copy=True)
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                acc = np.ascontiguousarray(np.asarray(self.acc_m_s2, dtype=np.float64))
                acc32 = acc.astype(SAMPLE_DTYPE)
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
    def of_payload(cls, kind: FrameKind, device_id: str, seq: int, payload: bytes) -> Frame:
        """A frame over a stored-layout ``payload`` (immutable ``bytes``, ``n * SAMPLE_BYTES``
        long): the arrays are read-only views of it and it is :meth:`payload` itself.

        What decoding uses: the constructor's checks (device id, seq, samples), without its
        copies and conversions of arrays that already have the stored dtypes. A decoded
        chunk costs one copy (the payload out of the message) instead of three.
        """
        check_device_id(device_id)
        _check_seq(seq)
        n = len(payload) // SAMPLE_BYTES
        if n == 0:
            raise WireError(_EMPTY_FRAME, code="empty_frame")
        time_ns = np.frombuffer(payload, dtype=STAMP_DTYPE, count=n)
        acc = np.frombuffer(payload, dtype=SAMPLE_DTYPE, offset=8 * n).reshape(n, 3)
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
        return cls.of_payload(FrameKind.CHUNK, device_id, seq, payload)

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


def check_device_id(device_id: object) -> None:
    """A CONTRACT id, ``[A-Za-z0-9._-]{1,64}``; :class:`WireError` ``bad_device_id`` otherwise."""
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
