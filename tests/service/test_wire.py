"""The wire format: byte layout from a hand-packed reference, round trips, every refusal."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import wire
from protocol.errors import WireError, WireFormatError
from service.transport.checks import check_stamp_range
from tests.service.helpers import T0_NS, make_frame

device_ids = st.from_regex(r"\A[A-Za-z0-9._-]{1,64}\Z")
finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@st.composite
def frames(draw, kind=None):
    n = draw(st.integers(1, 40))
    first = draw(st.integers(-(2**62), 2**62))
    steps = draw(st.lists(st.integers(1, 2**40), min_size=n - 1, max_size=n - 1))
    stamps = np.array([first, *(first + np.cumsum(steps, dtype=object))], dtype=object)
    samples = draw(st.lists(st.tuples(finite32, finite32, finite32), min_size=n, max_size=n))
    return wire.Frame(
        draw(st.sampled_from(list(wire.FrameKind))) if kind is None else kind,
        draw(device_ids),
        draw(st.integers(0, wire.MAX_SEQ)),
        stamps.astype(np.int64),
        np.array(samples, dtype=np.float32),
    )


def same(a: wire.Frame, b: wire.Frame) -> bool:
    return (
        a.kind == b.kind
        and a.device_id == b.device_id
        and a.seq == b.seq
        and np.array_equal(a.time_ns, b.time_ns)
        and np.array_equal(a.acc_m_s2, b.acc_m_s2)
    )


def test_layout_matches_a_hand_packed_frame():
    # the documented layout, packed field by field without the module's HEADER
    device = b"b17-f2-p03"
    expected = (
        b"QTAG"
        + bytes([1, 1])  # version, kind = chunk
        + (0).to_bytes(2, "little")
        + (7).to_bytes(8, "little")  # seq
        + (2).to_bytes(4, "little")  # n
        + len(device).to_bytes(2, "little")
        + device
        + struct.pack("<qq", 1_700_000_000_000_000_000, 1_700_000_000_005_000_000)
        + struct.pack("<6f", 0.5, -0.25, 9.75, 0.125, 1.0, -9.5)
    )
    frame = wire.Frame(
        wire.FrameKind.CHUNK,
        "b17-f2-p03",
        7,
        np.array([1_700_000_000_000_000_000, 1_700_000_000_005_000_000]),
        np.array([[0.5, -0.25, 9.75], [0.125, 1.0, -9.5]]),
    )
    assert wire.encode_frame(frame) == expected
    assert len(expected) == wire.HEADER.size + len(device) + 2 * wire.SAMPLE_BYTES
    decoded = wire.decode_frame(expected)
    assert same(decoded, frame)
    assert decoded.acc_m_s2[1].tolist() == [0.125, 1.0, -9.5]


@settings(max_examples=60, deadline=None)
@given(frames())
def test_binary_round_trip(frame):
    decoded = wire.decode_frame(wire.encode_frame(frame))
    assert same(decoded, frame)
    assert decoded.payload_sha256() == frame.payload_sha256()


@settings(max_examples=60, deadline=None)
@given(frames(kind=wire.FrameKind.CHUNK))
def test_json_and_binary_forms_are_the_same_chunk(frame):
    [decoded] = wire.decode_json_chunks(wire.encode_json_chunks([frame]))
    assert same(decoded, frame)
    # the stored payload, hence the duplicate check, does not depend on the form
    assert decoded.payload() == wire.decode_frame(wire.encode_frame(frame)).payload()


@settings(max_examples=30, deadline=None)
@given(st.lists(frames(), min_size=1, max_size=5))
def test_batch_keeps_order(batch):
    decoded = wire.decode_frames(wire.encode_frames(batch))
    assert len(decoded) == len(batch)
    assert all(same(a, b) for a, b in zip(decoded, batch, strict=True))


def test_payload_round_trip_and_length_check():
    frame = make_frame("d1", 3, n=7)
    time_ns, acc = wire.decode_payload(frame.payload(), 7)
    assert np.array_equal(time_ns, frame.time_ns)
    assert np.array_equal(acc, frame.acc_m_s2)
    with pytest.raises(ValueError, match="does not hold 8 samples"):
        wire.decode_payload(frame.payload(), 8)


def test_noise_json_drops_seq_and_round_trips():
    frame = make_frame("d1", 0, kind=wire.FrameKind.NOISE)
    doc = wire.frame_to_json(frame)
    assert "seq" not in doc
    assert same(wire.decode_json_noise(wire.encode_json_noise(frame)), frame)


# --------------------------------------------------------------------------- binary refusals


def _good() -> bytes:
    return wire.encode_frame(make_frame("d1", 0, n=4))


def _patched(offset: int, value: bytes) -> bytes:
    raw = bytearray(_good())
    raw[offset : offset + len(value)] = value
    return bytes(raw)


def _nan_sample() -> bytes:
    raw = bytearray(_good())
    samples_at = wire.HEADER.size + 2 + 4 * 8
    raw[samples_at : samples_at + 4] = struct.pack("<f", float("nan"))
    return bytes(raw)


def _backwards_stamp() -> bytes:
    raw = bytearray(_good())
    stamps_at = wire.HEADER.size + 2
    raw[stamps_at + 8 : stamps_at + 16] = struct.pack("<q", T0_NS - 1)
    return bytes(raw)


@pytest.mark.parametrize(
    ("body", "error", "code"),
    [
        (b"XTAG" + _good()[4:], WireFormatError, "bad_magic"),
        (_patched(4, b"\x02"), WireFormatError, "bad_version"),
        (_patched(6, b"\x01\x00"), WireFormatError, "malformed_frame"),
        (_patched(5, b"\x03"), WireError, "bad_kind"),
        (_good()[:10], WireFormatError, "truncated_frame"),
        (_good()[:-1], WireFormatError, "truncated_frame"),
        (_good() + b"\x00", WireFormatError, "trailing_bytes"),
        (_patched(16, struct.pack("<I", 0)), WireError, "empty_frame"),
        (_patched(wire.HEADER.size, b"\xff"), WireFormatError, "bad_device_id"),
        (_patched(wire.HEADER.size, b"/"), WireError, "bad_device_id"),
        (_patched(8, struct.pack("<Q", 2**63)), WireError, "bad_seq"),
        (_nan_sample(), WireError, "non_finite_sample"),
        (_backwards_stamp(), WireError, "stamps_not_increasing"),
    ],
)
def test_binary_refusals(body, error, code):
    with pytest.raises(error) as info:
        wire.decode_frame(body)
    assert info.value.code == code
    assert info.value.status_code == (400 if error is WireFormatError else 422)


def test_sample_limit_is_checked_before_the_samples_are_read():
    header = wire.HEADER.pack(wire.MAGIC, 1, 1, 0, 0, 1_000_000, 2) + b"d1"
    # a header that claims a million samples, with none behind it: refused for its size
    with pytest.raises(WireError) as info:
        wire.decode_frames(header, max_samples=10_000)
    assert info.value.code == "too_many_samples"


def test_frame_count_limit():
    body = wire.encode_frames(make_frame("d1", s, n=2) for s in range(4))
    assert len(wire.decode_frames(body, max_frames=4)) == 4
    with pytest.raises(WireError) as info:
        wire.decode_frames(body, max_frames=3)
    assert info.value.code == "too_many_chunks"
    with pytest.raises(WireFormatError):
        wire.decode_frames(b"")


# --------------------------------------------------------------------------- JSON refusals


def _chunk(**change) -> dict:
    doc = {
        "device_id": "d1",
        "seq": 1,
        "time_ns": [T0_NS, T0_NS + 5_000_000],
        "acc_m_s2": [[0.0, 0.1, 9.8], [0.0, -0.1, 9.8]],
    }
    doc.update(change)
    return doc


def _batch(**change) -> str:
    return json.dumps({"chunks": [_chunk(**change)]})


@pytest.mark.parametrize(
    ("body", "error", "code"),
    [
        (_batch().replace("0.1", "NaN", 1), WireError, "non_finite_sample"),
        (_batch().replace("0.1", "Infinity", 1), WireError, "non_finite_sample"),
        (_batch(acc_m_s2=[[1e39, 0.0, 9.8], [0.0, 0.0, 9.8]]), WireError, "non_finite_sample"),
        (_batch(acc_m_s2=[[0.0, 0.0, 9.8]]), WireError, "axis_length_mismatch"),
        (_batch(acc_m_s2=[[0.0, 9.8], [0.0, 9.8]]), WireError, "invalid_input"),
        (_batch(time_ns=[T0_NS, T0_NS]), WireError, "stamps_not_increasing"),
        (_batch(seq="1"), WireError, "invalid_input"),
        (_batch(seq=True), WireError, "invalid_input"),
        (_batch(seq=1.0), WireError, "invalid_input"),
        (_batch(seq=-5), WireError, "invalid_input"),
        (_batch(seq=2**63), WireError, "invalid_input"),
        (_batch(time_ns=[T0_NS, 99999999999999999999]), WireError, "invalid_input"),
        (_batch(acc_m_s2=[["0.0", 0.1, 9.8], [0.0, -0.1, 9.8]]), WireError, "invalid_input"),
        (_batch(fs=200.0), WireError, "invalid_input"),
        (_batch(device_id="b17 f1"), WireError, "invalid_input"),
        (json.dumps({"chunks": []}), WireError, "invalid_input"),
        ('{"chunks": [', WireFormatError, "invalid_json"),
        (b"\xff\xfe", WireFormatError, "invalid_json"),
    ],
)
def test_json_refusals(body, error, code):
    with pytest.raises(error) as info:
        wire.decode_json_chunks(body)
    assert info.value.code == code


def test_json_limits():
    body = json.dumps({"chunks": [_chunk(seq=s) for s in range(3)]})
    assert len(wire.decode_json_chunks(body, max_frames=3, max_samples=2)) == 3
    with pytest.raises(WireError, match="3 chunks exceed"):
        wire.decode_json_chunks(body, max_frames=2)
    with pytest.raises(WireError, match="2 samples exceed the limit of 1"):
        wire.decode_json_chunks(body, max_samples=1)


# --------------------------------------------------------------------------- stamp range


def test_stamp_range():
    frame = make_frame("d1", 0, n=3, t0_ns=T0_NS)  # last stamp T0 + 10 ms
    check_stamp_range([frame], now_ns=T0_NS, max_future_skew_s=0.011)
    with pytest.raises(WireError, match="ahead of the server's clock") as info:
        check_stamp_range([frame], now_ns=T0_NS, max_future_skew_s=0.009)
    assert info.value.code == "timestamp_out_of_range"
    check_stamp_range([frame], now_ns=T0_NS - 10**12, max_future_skew_s=None)
    with pytest.raises(WireError, match="in the past"):
        check_stamp_range(
            [frame], now_ns=T0_NS + 10 * 10**9, max_future_skew_s=None, max_past_age_s=5.0
        )
    old = make_frame("d1", 0, n=3, t0_ns=946_684_799 * 10**9)  # 1999-12-31T23:59:59Z
    with pytest.raises(WireError, match="before 2000-01-01"):
        check_stamp_range([old], now_ns=T0_NS, max_future_skew_s=None)
