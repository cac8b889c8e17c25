"""Where a phone sends its frames and how it proves who it is: keys, paths, token, status.

zenoh key expressions (the memory transport uses the same strings)::

    quaketag/v1/<building_id>/<floor>/<device_id>/chunk    one chunk frame (kind 1)
    quaketag/v1/<building_id>/<floor>/<device_id>/noise    one noise frame (kind 2)
    quaketag/v1/<building_id>/<floor>/<device_id>/status   query: what is stored

The payload of ``chunk`` and ``noise`` is exactly one binary frame of
:mod:`protocol.wire`; the attachment carries the device's token (UTF-8), the
one ``POST /v1/devices`` returned. ``status`` is the acknowledgement of a
fire-and-forget transport: a query with the token as attachment is answered
with a JSON document ``{device_id, n_stored, stored_seqs, noise_stored,
rejected}``, the stored seqs as inclusive ranges (:func:`seq_ranges`), the
device's latest refusals as ``{kind, code, detail, seq}``; a refused query is
a reply error ``{"code", "detail"}``.

Over HTTP the same frames go to :data:`HTTP_CHUNKS_PATH` (frames back to back,
or JSON) and :data:`HTTP_NOISE_PATH` (one frame) with the token as
``Authorization: Bearer <token>`` (:func:`bearer_header`); the answer, given
after commit, lists the seqs stored.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from pipeline.contract import ID_PATTERN
from protocol.errors import BadRequest

KEY_PREFIX = "quaketag/v1"
CHUNK, NOISE, STATUS = "chunk", "noise", "status"
CHUNK_SUBSCRIPTION = f"{KEY_PREFIX}/*/*/*/{CHUNK}"
NOISE_SUBSCRIPTION = f"{KEY_PREFIX}/*/*/*/{NOISE}"
STATUS_QUERYABLE = f"{KEY_PREFIX}/*/*/*/{STATUS}"

HTTP_INGEST_PREFIX = "/v1/ingest"
HTTP_CHUNKS_PATH = f"{HTTP_INGEST_PREFIX}/chunks"
HTTP_NOISE_PATH = f"{HTTP_INGEST_PREFIX}/noise"


@dataclass(frozen=True)
class DataKey:
    """A parsed key: ``quaketag/v1/<building_id>/<floor>/<device_id>/<what>``."""

    building_id: str
    floor: int
    device_id: str
    what: str

    def __str__(self) -> str:
        return device_key(self.building_id, self.floor, self.device_id, self.what)


def device_key(building_id: str, floor: int, device_id: str, what: str) -> str:
    """The key of one device's ``chunk``, ``noise`` or ``status``."""
    if what not in (CHUNK, NOISE, STATUS):
        raise ValueError(f"key suffix {what!r} is not one of chunk, noise, status")
    return f"{KEY_PREFIX}/{building_id}/{int(floor)}/{device_id}/{what}"


def parse_key(key: str) -> DataKey:
    """Split a key; :class:`~protocol.errors.BadRequest` naming the part that is wrong."""
    parts = str(key).split("/")
    if len(parts) != 6 or "/".join(parts[:2]) != KEY_PREFIX:
        raise BadRequest(
            f"key {key!r} is not {KEY_PREFIX}/<building_id>/<floor>/<device_id>/<chunk|noise>",
            code="bad_key",
        )
    _, _, building_id, floor, device_id, what = parts
    if not ID_PATTERN.fullmatch(building_id) or not ID_PATTERN.fullmatch(device_id):
        raise BadRequest(f"key {key!r}: ids must be [A-Za-z0-9._-]{{1,64}}", code="bad_key")
    if not floor.isdigit() or len(floor) > 4:
        raise BadRequest(f"key {key!r}: floor {floor!r} is not a number 0..9999", code="bad_key")
    if what not in (CHUNK, NOISE, STATUS):
        raise BadRequest(f"key {key!r}: suffix {what!r} is not chunk, noise or status")
    return DataKey(building_id, int(floor), device_id, what)


def token_attachment(token: str) -> bytes:
    """The attachment of a zenoh put or ``status`` query: the device token, UTF-8."""
    return token.encode("utf-8")


def attachment_token(attachment: bytes | None) -> str | None:
    """The token an attachment carries (``None``: no attachment; bad UTF-8 is replaced)."""
    return None if attachment is None else attachment.decode("utf-8", "replace")


def bearer_header(token: str) -> dict[str, str]:
    """The HTTP header that carries the device token."""
    return {"Authorization": f"Bearer {token}"}


def seq_ranges(seqs: Iterable[int]) -> list[list[int]]:
    """Sorted seqs as inclusive ``[first, last]`` runs: ``[0, 1, 2, 5]`` -> ``[[0, 2], [5, 5]]``."""
    runs: list[list[int]] = []
    for seq in sorted(set(seqs)):
        if runs and seq == runs[-1][1] + 1:
            runs[-1][1] = seq
        else:
            runs.append([seq, seq])
    return runs


def expand_ranges(runs: Iterable[Sequence[int]]) -> set[int]:
    """The inverse of :func:`seq_ranges`."""
    out: set[int] = set()
    for first, last in runs:
        out.update(range(int(first), int(last) + 1))
    return out
