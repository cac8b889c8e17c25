"""The chain's input for phones that upload around their own trigger (CONTRACT §7).

:func:`service.workers.assessment.load_reading` names, on its floor and with a reason,
a phone that sent its noise window and nothing in the event window (it did not
trigger), one that sent nothing, and one whose last noise window is older than 24 h;
and a stored noise window that cannot stand for a recording's stillness is a note
(:attr:`pipeline.io.FolderReading.notes`), not dropped silently.
"""

from __future__ import annotations

from protocol import wire
from service.store.buildings import register_building
from service.store.chunks import store_chunks_of_devices
from service.store.db import session_scope
from service.store.devices import register_device
from service.store.noise import store_noise
from service.store.transactions import unit_of_work
from service.workers.assessment import load_reading
from tests.service.helpers import BUILDING, T0_NS, device_doc, make_frame

S = 1_000_000_000
HOUR = 3600 * S
START, END = T0_NS, T0_NS + 60 * S
"""The event window."""


def noise(device_id: str, end_ns: int) -> wire.Frame:
    """12 s of a still phone at 50 Hz that ends at ``end_ns``."""
    return make_frame(
        device_id, 0, n=601, fs_hz=50.0, t0_ns=end_ns - 12 * S, kind=wire.FrameKind.NOISE
    )


def reading_of(sessions, noise_end_ns: dict[str, int], with_data: set[str], silent=()):
    """The reading of the event window of devices that sent noise windows ending at
    ``noise_end_ns``, 2 s of data inside the window (``with_data``) or nothing (``silent``)."""
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        for i, device_id in enumerate(sorted({*noise_end_ns, *with_data, *silent})):
            register_device(session, device_doc(device_id, floor=1 + i % 3))
        for device_id, end_ns in noise_end_ns.items():
            store_noise(session, device_id, noise(device_id, end_ns))
        store_chunks_of_devices(
            session,
            {d: [make_frame(d, 0, n=400, t0_ns=START + 20 * S)] for d in with_data},
        )
    with session_scope(sessions) as session:
        return load_reading(session, BUILDING["building_id"], START, END)


def test_a_phone_with_only_its_noise_window_is_named_with_why(sessions):
    reading = reading_of(
        sessions,
        {
            "b17-f1-quiet": START - 5 * S,  # sent its noise, never triggered
            "b17-f2-stale": START - 30 * HOUR,  # its noise is from yesterday and more
            "b17-f3-used": START - 2 * S,
        },
        with_data={"b17-f3-used"},
    )
    why = {device_id: reason for _, device_id, reason in reading.rejections()}
    assert set(why) == {"b17-f1-quiet", "b17-f2-stale"}
    assert "only a noise window" in why["b17-f1-quiet"]
    assert "ending 5.0 s before the window's start" in why["b17-f1-quiet"]
    assert "did not trigger" in why["b17-f1-quiet"]
    assert "30.0 h before it" in why["b17-f2-stale"]
    floors = {device_id: floor for floor, device_id, _ in reading.rejections()}
    assert floors == {"b17-f1-quiet": 1, "b17-f2-stale": 2}  # named on their floors
    (used,) = reading.recordings
    assert used.device_id == "b17-f3-used" and used.noise is not None
    assert reading.notes == ()


def test_a_phone_that_sent_nothing_says_so(sessions):
    reading = reading_of(sessions, {}, with_data={"b17-f1-used"}, silent={"b17-f2-silent"})
    ((_, device_id, reason),) = reading.rejections()
    assert device_id == "b17-f2-silent"
    assert reason.endswith(
        "no data stored in the event window, and no noise window sent by its end"
    )


def test_a_stale_noise_window_of_a_phone_with_data_is_a_note_not_dropped_silently(sessions):
    reading = reading_of(sessions, {"b17-f1-old": START - 30 * HOUR}, with_data={"b17-f1-old"})
    (recording,) = reading.recordings
    assert recording.noise is None  # the chain falls back on the record's own first seconds
    ((device_id, note),) = reading.notes
    assert device_id == "b17-f1-old"
    assert "h before its recording; at most 24 h" in note
