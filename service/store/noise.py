"""Noise windows: a device's pre-event stationary noise, stored with its per-axis statistics.

Nothing here commits: the caller's unit of work does
(:func:`service.store.transactions.unit_of_work`).
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from protocol.errors import WireError
from protocol.wire import Frame, FrameKind
from service.errors import Forbidden
from service.store import sql
from service.store.models import NoiseProfile, utc_now


def store_noise(
    session: Session, device_id: str, frame: Frame, *, received_at: datetime | None = None
) -> NoiseProfile:
    """Store a device's pre-event noise window with its per-axis statistics (flushed: the
    profile has its id)."""
    if frame.kind is not FrameKind.NOISE:
        raise WireError(f"frame {frame.seq} is a {frame.kind.name.lower()}, not a noise window")
    if frame.device_id != device_id:
        raise Forbidden(
            f"noise names device {frame.device_id!r}; the token is for {device_id!r}",
            code="device_mismatch",
        )
    if frame.n < 2:
        raise WireError(
            f"a noise window needs at least 2 samples, got {frame.n}", code="noise_too_short"
        )
    acc = frame.acc_m_s2.astype(np.float64)
    mean = acc.mean(axis=0)
    std = acc.std(axis=0, ddof=1)
    span_s = (frame.t_last_ns - frame.t_first_ns) / 1e9
    profile = NoiseProfile(
        device_id=device_id,
        received_at=received_at or utc_now(),
        t_first_ns=frame.t_first_ns,
        t_last_ns=frame.t_last_ns,
        n_samples=frame.n,
        fs_hz=(frame.n - 1) / span_s,
        mean_x_m_s2=float(mean[0]),
        mean_y_m_s2=float(mean[1]),
        mean_z_m_s2=float(mean[2]),
        std_x_m_s2=float(std[0]),
        std_y_m_s2=float(std[1]),
        std_z_m_s2=float(std[2]),
        payload=frame.payload(),
    )
    session.add(profile)
    session.flush()
    return profile


def latest_noise_profile(session: Session, device_id: str) -> NoiseProfile | None:
    """The device's most recently received noise window, or ``None``."""
    return session.scalars(
        select(NoiseProfile)
        .where(NoiseProfile.device_id == device_id)
        .order_by(NoiseProfile.received_at.desc(), NoiseProfile.id.desc())
        .limit(1)
    ).first()


def noise_before(session: Session, device_id: str, until_ns: int) -> NoiseProfile | None:
    """The device's noise window that ends last at or before ``until_ns`` (its own stamps),
    or ``None``: what stands for the stillness of its data up to then (CONTRACT §7)."""
    return session.scalars(
        select(NoiseProfile)
        .where(NoiseProfile.device_id == device_id, NoiseProfile.t_last_ns <= until_ns)
        .order_by(NoiseProfile.t_last_ns.desc(), NoiseProfile.id.desc())
        .limit(1)
    ).first()


NoiseStats = tuple[tuple[float, float, float], tuple[float, float, float]]
"""A noise window's per-axis ``(mean, std)`` (m/s^2), what the detector takes."""


def latest_noise_stats(session: Session, device_ids: Iterable[str]) -> dict[str, NoiseStats]:
    """:func:`latest_noise_profile`'s mean and std for many devices, in one query per
    :data:`sql.STORED_LOOKUP_BATCH` devices: ``{device_id: (mean, std)}`` of those with a window.

    For the workers, which look up every device new to them: one query per device was
    most of their cost on a fresh batch of phones (the payload is not read).
    """
    ids = sorted(set(device_ids))
    columns = (
        NoiseProfile.device_id,
        NoiseProfile.mean_x_m_s2,
        NoiseProfile.mean_y_m_s2,
        NoiseProfile.mean_z_m_s2,
        NoiseProfile.std_x_m_s2,
        NoiseProfile.std_y_m_s2,
        NoiseProfile.std_z_m_s2,
    )
    found: dict[str, NoiseStats] = {}
    for i in range(0, len(ids), sql.STORED_LOOKUP_BATCH):
        rows = session.execute(
            select(*columns)
            .where(NoiseProfile.device_id.in_(ids[i : i + sql.STORED_LOOKUP_BATCH]))
            # newest first, as latest_noise_profile: the first row of a device is its latest
            .order_by(NoiseProfile.received_at.desc(), NoiseProfile.id.desc())
        )
        for device_id, mx, my, mz, sx, sy, sz in rows:
            found.setdefault(device_id, ((mx, my, mz), (sx, sy, sz)))
    return found
