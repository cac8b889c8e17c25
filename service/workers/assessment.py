"""An event's assessment: stored chunks to a :class:`pipeline.io.FolderReading`, then the chain.

:func:`load_reading` rebuilds what :func:`pipeline.io.read_folder` would read
from a folder of the building's recordings, restricted to the event window:
the building's CONTRACT §2 document, and per registered device its CONTRACT §1
metadata and the samples of its stored chunks in seq order (the phone's write
order, repeated or backwards stamps kept, CONTRACT §1) whose stamps lie in
the window, calibrated when its registration carried a ``calibration`` (as a
``<stem>.calibration.json`` beside a folder's pair is), with the latest noise window it
sent that ends by its last sample (as a ``<stem>.noise.csv`` beside a pair: the chain
takes the phone's stillness from it where its data start shaking, CONTRACT §7). Recordings
are sorted
by device id, as ``read_folder`` sorts by stem. A device without data in the
window is a failure entry, as an unreadable file is, its reason naming the latest noise
window it sent by the window's end (a triggered phone that did not trigger sends only
that); a stored noise window that cannot stand for a recording's stillness (older than
24 h, too short, not still) is a note (:attr:`pipeline.io.FolderReading.notes`), as a
refused ``<stem>.noise.csv`` is.

:func:`devices_on_probation` names the devices registered on their building and
floor less than ``probation_s`` before the window opens (RELIABILITY_TESTS E4).

:func:`run_chain` is what runs in the process pool: the chain on that reading
with those devices unable to change the tag
(:func:`pipeline.probation.assess_with_probation`; a few seconds per building,
twice when some device is on probation, off the event loop and the worker
thread), keeping the posted run's fused floor records (``result["records"]``),
which :func:`service.store.assessments.save_assessment` stores with the assessment
for the exports.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from pipeline import contract, io
from pipeline.units import NS_PER_S
from protocol.wire import decode_payload
from service.store.buildings import get_building
from service.store.chunks import chunks_in_range
from service.store.devices import devices_of_building
from service.store.noise import noise_before


def load_reading(
    session: Session, building_id: str, start_ns: int, end_ns: int
) -> io.FolderReading:
    """The building's stored data of ``[start_ns, end_ns]`` as the chain's input."""
    row = get_building(session, building_id)
    if row is None:
        raise ValueError(f"building {building_id!r} is not registered")
    building = io.Building.from_dict(row.doc)
    recordings: list[io.PhoneRecording] = []
    failures: list[tuple[str, str]] = []
    failed_metadata: dict[str, io.PhoneMetadata] = {}  # so a failed phone is named on its floor
    notes: list[tuple[str, str]] = []
    for device in devices_of_building(session, building_id):
        try:
            metadata = io.PhoneMetadata.from_dict(
                device.doc,
                device.device_id,
                n_stories=building.n_stories,
                building_id=building.building_id,
            )
        except ValueError as exc:
            failures.append((device.device_id, str(exc)))
            continue
        chunks = chunks_in_range(session, device.device_id, start_ns, end_ns)
        if not chunks:
            failures.append(
                (device.device_id, _no_data_reason(session, device.device_id, start_ns, end_ns))
            )
            failed_metadata[device.device_id] = metadata
            continue
        stamps, samples = [], []
        for chunk in chunks:
            time_ns, acc = decode_payload(chunk.payload, chunk.n_samples)
            keep = (time_ns >= start_ns) & (time_ns <= end_ns)
            stamps.append(time_ns[keep])
            samples.append(acc[keep])
        time_ns = np.concatenate(stamps)
        if time_ns.size < 2:
            failures.append((device.device_id, "fewer than 2 samples in the event window"))
            failed_metadata[device.device_id] = metadata
            continue
        time_s = time_ns.astype(np.float64) / NS_PER_S
        acc_m_s2 = np.concatenate(samples).astype(np.float64)
        time_s.setflags(write=False)
        acc_m_s2.setflags(write=False)
        recording, refused = _with_stored_noise(
            session, io.PhoneRecording(metadata, time_s, acc_m_s2, "contract"), time_ns[-1]
        )
        notes += [(device.device_id, problem) for problem in refused]
        if device.doc.get("calibration") is not None:
            try:  # checked at registration; a row written otherwise fails here, by name
                recording = io.with_calibration(
                    recording, device.doc["calibration"], "calibration of its registration"
                )
            except ValueError as exc:
                failures.append((device.device_id, str(exc)))
                failed_metadata[device.device_id] = metadata
                continue
        recordings.append(recording)
    recordings.sort(key=lambda r: r.device_id)
    return io.FolderReading(
        building, tuple(recordings), tuple(sorted(failures)), failed_metadata, tuple(sorted(notes))
    )


def _no_data_reason(session: Session, device_id: str, start_ns: int, end_ns: int) -> str:
    """Why a registered device has nothing in the event window ``[start_ns, end_ns]``, said
    with the latest noise window it sent by the window's end: a phone uploading around its
    own trigger (CONTRACT §7) that did not trigger sends that window and nothing else."""
    reason = "no data stored in the event window"
    profile = noise_before(session, device_id, int(end_ns))
    if profile is None:
        return f"{reason}, and no noise window sent by its end"
    lead_s = (start_ns - profile.t_last_ns) / NS_PER_S
    if lead_s > contract.MAX_NOISE_AGE_S:
        return (
            f"{reason}; its latest noise window ends {lead_s / 3600.0:.1f} h before it "
            f"(CONTRACT §1 takes one within {contract.MAX_NOISE_AGE_S / 3600.0:g} h)"
        )
    when = f"{abs(lead_s):.1f} s {'before' if lead_s >= 0 else 'after'} the window's start"
    return (
        f"{reason}, only a noise window (stored noise window {profile.id}, ending {when}): "
        "a phone uploading around its own trigger that did not trigger (CONTRACT §7)"
    )


def _with_stored_noise(
    session: Session, recording: io.PhoneRecording, until_ns: int
) -> tuple[io.PhoneRecording, list[str]]:
    """``recording`` with the device's latest stored noise window that ends by ``until_ns``,
    where it can stand for the recording's stillness (:func:`pipeline.contract.noise_problems`);
    the problems that kept it out otherwise (for :attr:`pipeline.io.FolderReading.notes`)."""
    profile = noise_before(session, recording.device_id, int(until_ns))
    if profile is None:
        return recording, []
    time_ns, acc = decode_payload(profile.payload, profile.n_samples)
    time_s = time_ns.astype(np.float64) / NS_PER_S
    still = acc.astype(np.float64)
    time_s.setflags(write=False)
    still.setflags(write=False)
    where = f"stored noise window {profile.id}"
    problems = contract.noise_problems(
        np.column_stack([time_s, still]), where, float(recording.time_s.min())
    )
    if problems:
        return recording, problems
    return replace(recording, noise=io.NoiseWindow(time_s, still, where)), []


def devices_on_probation(
    session: Session, building_id: str, start_ns: int, probation_s: float
) -> dict[str, str]:
    """``{device_id: why}`` for the building's devices placed (registered on their current
    building and floor, ``Device.placed_at``) less than ``probation_s`` before ``start_ns``,
    the event window's start; empty when ``probation_s`` is 0. The window's stamps are the
    phones' own, so a fake stamped ahead gains at most ``Settings.max_future_skew_s`` (300 s)
    on its probation."""
    if probation_s <= 0:
        return {}
    start_s = start_ns / NS_PER_S
    out = {}
    for device in devices_of_building(session, building_id):
        lead_s = start_s - device.placed_at.timestamp()
        if lead_s < probation_s:
            when = (
                f"{lead_s:.0f} s before the event"
                if lead_s >= 0
                else f"{-lead_s:.0f} s after the event's data began"
            )
            out[device.device_id] = (
                f"registered on floor {device.floor} {when}; probation {probation_s:.0f} s"
            )
    return out


def run_chain(
    reading: io.FolderReading, config: dict[str, Any], on_probation: Mapping[str, str]
) -> dict[str, Any]:
    """:func:`pipeline.probation.assess_with_probation` with ``keep_records``: the result
    holds the records of the run whose tag is posted (imported here, so a spawned worker
    imports the chain once)."""
    from pipeline.chain import assess
    from pipeline.probation import assess_with_probation

    return assess_with_probation(
        reading, config, on_probation, assess=functools.partial(assess, keep_records=True)
    )


POOL_TORCH_THREADS = 1
"""Intra-op threads of torch (the chain's LSTM slip step) in a chain pool process.

The service's own threads (HTTP, zenoh, workers) need CPU while the chain
runs; with torch's default of one OpenMP thread per core on a busy 2-core
machine the spinning threads made one LSTM call take 22 s instead of 0.04 s.
"""


def pool_init() -> None:
    """Initializer of a chain pool process: few torch threads, the chain imported."""
    try:
        import torch

        torch.set_num_threads(POOL_TORCH_THREADS)
    except ImportError:  # the chain runs without torch when the slip step does not need it
        pass
    import pipeline.chain  # noqa: F401


def warm_up() -> bool:
    """A no-op job: makes the pool start its process (and run :func:`pool_init`) now."""
    return True
