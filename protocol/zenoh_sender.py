"""The zenoh sender: a phone's peer that publishes frames and confirms through ``status``.

Configuration follows zenoh-python's examples (:func:`zenoh_config`, which the
service's own peer also uses): a :class:`zenoh.Config` from a JSON5 file
(``QUAKETAG_ZENOH_CONFIG_FILE``, else the ``ZENOH_CONFIG`` environment
variable, else the defaults), then ``insert_json5`` overrides for the mode,
the listen and connect endpoints and multicast scouting (off unless asked
for, so tests and demos stay on loopback).

:class:`ZenohSender` connects to the service, declares one publisher per key
(:mod:`protocol.keys`) with ``CongestionControl.BLOCK`` and
``Reliability.RELIABLE`` (a full service slows the phone down instead of
losing data), and confirms chunks and noise windows by polling the device's ``status``
key.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from protocol import wire
from protocol.keys import CHUNK, NOISE, STATUS, device_key, expand_ranges, token_attachment
from protocol.senders import DeliveryError, DeviceRef
from protocol.wire import Frame

MATCH_TIMEOUT_S = 10.0
"""How long a sender waits for the service's subscriber before its first put."""

QUERY_TIMEOUT_S = 5.0
"""Timeout of one ``status`` query."""


def zenoh_config(
    *,
    config_file: str | Path | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast_scouting: bool = False,
    mode: str = "peer",
) -> zenoh.Config:
    """A zenoh config: file (or ``ZENOH_CONFIG``) first, then these overrides.

    ``listen``/``connect`` of ``None`` keep the file's endpoints; a list
    (also empty) replaces them.
    """
    if config_file is not None:
        config = zenoh.Config.from_file(str(config_file))
    elif os.environ.get("ZENOH_CONFIG"):
        config = zenoh.Config.from_env()
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return config


class ZenohSender:
    """Client side: publishes frames (BLOCK, RELIABLE) and confirms through ``status``."""

    def __init__(self, connect: Sequence[str], *, config_file: str | Path | None = None) -> None:
        self.connect = list(connect)
        # a replaying client only connects: it listens nowhere
        self.session = zenoh.open(zenoh_config(config_file=config_file, listen=[], connect=connect))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._refusals: dict[str, list[dict]] = {}

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            deadline = time.monotonic() + MATCH_TIMEOUT_S
            while not pub.matching_status.matching:
                if time.monotonic() > deadline:
                    pub.undeclare()
                    raise DeliveryError(
                        f"no quaketag service subscribes to {key} after {MATCH_TIMEOUT_S:.0f} s "
                        f"(is `quaketag serve` running and listening on {self.connect}?)"
                    )
                time.sleep(0.01)
            self._publishers[key] = pub
        return pub

    def _put(self, device: DeviceRef, what: str, frame: Frame) -> None:
        key = device_key(device.building_id, device.floor, device.device_id, what)
        self._publisher(key).put(
            wire.encode_frame(frame), attachment=token_attachment(device.token)
        )

    def send_noise(self, device: DeviceRef, frame: Frame) -> None:
        self._put(device, NOISE, frame)

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None:
        for frame in frames:
            self._put(device, CHUNK, frame)

    def status(self, device: DeviceRef) -> dict:
        """One ``status`` query; :class:`DeliveryError` for a refusal or no answer."""
        key = device_key(device.building_id, device.floor, device.device_id, STATUS)
        replies = self.session.get(
            key, attachment=token_attachment(device.token), timeout=QUERY_TIMEOUT_S
        )
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            try:
                err = json.loads(reply.err.payload.to_bytes())
            except ValueError:
                err = {
                    "code": "?",
                    "detail": reply.err.payload.to_bytes().decode("utf-8", "replace"),
                }
            raise DeliveryError(f"{key}: status refused ({err['code']}): {err['detail']}")
        raise DeliveryError(f"{key}: no status answer within {QUERY_TIMEOUT_S:.0f} s")

    def confirm(self, device: DeviceRef, seqs: set[int], *, timeout_s: float = 30.0) -> set[int]:
        """Poll ``status`` until every seq is stored, or nothing new arrived for ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        stored_before = -1
        missing = set(seqs)
        while True:
            status = self.status(device)
            self._refusals[device.device_id] = status.get("rejected", [])
            conflicts = sorted(
                {r["seq"] for r in self._refusals[device.device_id] if r.get("code") == "conflict"}
                & set(seqs)
            )
            if conflicts:
                raise DeliveryError(
                    f"{device.device_id}: {len(conflicts)} chunk(s) (seq {conflicts[0]}, ...) are "
                    "stored with another payload; a folder replayed twice into one database "
                    "differs by its time shift: use a fresh database"
                )
            missing = set(seqs) - expand_ranges(status["stored_seqs"])
            if not missing:
                return missing
            if status["n_stored"] > stored_before:  # progress: the service is still storing
                stored_before = status["n_stored"]
                deadline = time.monotonic() + timeout_s
            elif time.monotonic() > deadline:
                return missing
            time.sleep(0.05)

    def confirm_noise(self, device: DeviceRef, *, timeout_s: float = 30.0) -> bool:
        """Poll ``status`` until a noise window of the device is stored, or ``timeout_s``
        passes (noise has a subscriber of its own on the service: it may be stored after
        chunks sent after it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = self.status(device)
            self._refusals[device.device_id] = status.get("rejected", [])
            if status["noise_stored"]:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)

    def refusals(self, device: DeviceRef) -> list[dict]:
        """The device's latest refusals the service reported in ``status``."""
        return self._refusals.get(device.device_id, [])

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        self.session.close()
