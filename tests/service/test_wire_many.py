"""``wire.decode_many`` against ``wire.decode_frame`` one buffer at a time: same frames and errors.

The reference is the one-frame decoder, which the hand-packed layout test in
test_wire.py pins down; the batch decoder must agree with it on every buffer
of a batch, whatever the batch mixes: good chunks and noise windows, other
device-id lengths, and buffers broken in every field (a random byte changed,
cut short, bytes appended, a NaN sample, stamps out of order).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import wire
from protocol.errors import WireError
from protocol.wire import binary
from tests.service.helpers import T0_NS

N_SAMPLES = 20


def good_frame(device_id: str, seq: int, kind=wire.FrameKind.CHUNK, n: int = N_SAMPLES):
    rng = np.random.default_rng(seq)
    stamps = T0_NS + 5_000_000 * np.arange(n, dtype=np.int64) + 5_000_000 * n * seq
    return wire.Frame(kind, device_id, seq, stamps, rng.normal(0, 1, (n, 3)))


def reference(buf: bytes, max_samples: int):
    try:
        return wire.decode_frame(buf, max_samples=max_samples)
    except WireError as exc:
        return exc


def assert_same(got, want) -> None:
    if isinstance(want, WireError):
        assert type(got) is type(want)
        assert (got.code, got.detail) == (want.code, want.detail)
        return
    assert isinstance(got, wire.Frame)
    fields = ("kind", "device_id", "seq", "n", "t_first_ns", "t_last_ns")
    assert [getattr(got, f) for f in fields] == [getattr(want, f) for f in fields]
    assert got.payload() == want.payload()
    assert got.payload_sha256() == want.payload_sha256()
    assert np.array_equal(got.time_ns, want.time_ns)
    assert np.array_equal(got.acc_m_s2, want.acc_m_s2)
    assert got.time_ns.dtype == want.time_ns.dtype and got.acc_m_s2.dtype == want.acc_m_s2.dtype
    assert not got.time_ns.flags.writeable and not got.acc_m_s2.flags.writeable


def mutated(buf: bytes, how: str, where: int, value: int) -> bytes:
    """``buf`` broken one way; ``where`` and ``value`` say where and with what."""
    data = bytearray(buf)
    if how == "byte":
        data[where % len(data)] = value % 256
    elif how == "truncate":
        del data[where % len(data) :]
    elif how == "append":
        data += bytes([value % 256]) * (1 + where % 30)
    elif how == "nan":
        n = int.from_bytes(data[16:20], "little")
        id_len = int.from_bytes(data[20:22], "little")
        at = 22 + id_len + 8 * n + 4 * (where % (3 * n))
        data[at : at + 4] = np.float32(np.nan).tobytes()
    elif how == "stamps":  # a stamp repeated: not increasing
        id_len = int.from_bytes(data[20:22], "little")
        at = 22 + id_len + 8 * (1 + where % (N_SAMPLES - 1))
        data[at : at + 8] = data[at - 8 : at]
    return bytes(data)


batches = st.lists(
    st.tuples(
        st.sampled_from(["good", "byte", "truncate", "append", "nan", "stamps"]),
        st.integers(0, 10_000),
        st.integers(0, 255),
        st.sampled_from(["b17-f2-p03", "b17-f2-p04", "other-length-id", "x"]),
        st.sampled_from(list(wire.FrameKind)),
    ),
    min_size=1,
    max_size=40,
)


@settings(max_examples=300, deadline=None)
@given(batches, st.sampled_from([N_SAMPLES, N_SAMPLES - 1, 100]))
def test_a_mixed_batch_decodes_as_each_buffer_alone(batch, max_samples):
    bufs = []
    for i, (how, where, value, device_id, kind) in enumerate(batch):
        buf = wire.encode_frame(good_frame(device_id, i, kind))
        bufs.append(buf if how == "good" else mutated(buf, how, where, value))
    got = wire.decode_many(bufs, max_samples=max_samples)
    assert len(got) == len(bufs)
    for buf, frame in zip(bufs, got, strict=True):
        assert_same(frame, reference(buf, max_samples))


def test_a_large_batch_of_one_layout_is_decoded_whole():
    """Blocks of the batch decoder (256 rows) cut anywhere give the same frames."""
    frames = [good_frame(f"p{i % 7:03d}", i) for i in range(600)]
    bufs = [wire.encode_frame(f) for f in frames]
    bufs[300] = mutated(bufs[300], "nan", 5, 0)
    got = wire.decode_many(bufs)
    for buf, frame in zip(bufs, got, strict=True):
        assert_same(frame, reference(buf, wire.HARD_MAX_SAMPLES_PER_FRAME))
    assert isinstance(got[300], WireError) and got[300].code == "non_finite_sample"


@pytest.mark.parametrize("bufs", [[], [b""], [b"QTAG"], [b"\0" * 22, b"\0" * 23]])
def test_empty_and_tiny_buffers(bufs):
    got = wire.decode_many(bufs)
    assert len(got) == len(bufs)
    for buf, frame in zip(bufs, got, strict=True):
        assert_same(frame, reference(buf, wire.HARD_MAX_SAMPLES_PER_FRAME))


def test_an_unexpected_value_error_refuses_its_buffer_only(monkeypatch):
    """decode_frame promises WireErrors; any other ValueError still refuses just that buffer."""
    good = wire.encode_frame(good_frame("b17-f2-p03", 0))
    odd = b"\0" * 40  # another length: decoded alone

    def decode_frame(buf, *, max_samples):
        raise ValueError("numpy said no")

    monkeypatch.setattr(binary, "decode_frame", decode_frame)  # where decode_many finds it
    got = wire.decode_many([good, odd])
    assert isinstance(got[0], wire.Frame)
    assert isinstance(got[1], WireError) and got[1].detail == "numpy said no"


def test_a_device_id_with_a_final_newline_is_refused_by_both_decoders():
    from protocol.keys import parse_key

    buf = wire.encode_frame(good_frame("b17-f2-p03", 0))
    # same length: "b17-f2-p03" -> "b17-f2-p0\n"
    bad = buf.replace(b"b17-f2-p03", b"b17-f2-p0\n")
    for got in (wire.decode_many([bad, buf])[0], reference(bad, wire.HARD_MAX_SAMPLES_PER_FRAME)):
        assert isinstance(got, WireError) and got.code == "bad_device_id"
    with pytest.raises(WireError, match="device_id"):
        good_frame("p\n", 0)
    with pytest.raises(Exception, match="ids must be"):
        parse_key("quaketag/v1/b17/2/p03\n/chunk")
    assert parse_key("quaketag/v1/b17/2/p03/chunk").device_id == "p03"


def test_a_failure_of_the_batch_path_falls_back_to_one_by_one(monkeypatch, caplog):
    bufs = [wire.encode_frame(good_frame("b17-f2-p03", i)) for i in range(3)]
    bufs.append(mutated(bufs[0], "nan", 1, 0))

    def broken(bufs, rows, length, max_samples, out):
        out[rows[0]] = "half-done"  # what a bug might leave behind
        raise IndexError("a bug")

    monkeypatch.setattr(binary, "decode_rows", broken)
    got = wire.decode_many(bufs)
    for buf, frame in zip(bufs, got, strict=True):
        assert_same(frame, reference(buf, wire.HARD_MAX_SAMPLES_PER_FRAME))
    assert "decoded one by one" in caplog.text
