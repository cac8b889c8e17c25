"""Step 4b: each floor's time base moved onto the ground floor's through an input-output
modal model of the building (:mod:`pipeline.timebase.modal`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline import integrate
from pipeline.config import ChainConfig
from pipeline.floors import Columns, FloorRecords
from pipeline.timebase import modal

MODAL_PAD_S = 5.0
"""Seconds of record either side of the shaking window that step 4b's spectra include."""


@dataclass(frozen=True)
class Retiming:
    """What step 4b found: ``delays_s`` {floor: s to add to its phones' clock offsets} for
    the floors whose delay it accepted; ``applied`` when some floor moved (the phones are
    then fused again); ``info`` for the provenance."""

    info: dict
    delays_s: dict[int, float] = field(default_factory=dict)

    @property
    def applied(self) -> bool:
        return bool(self.info.get("applied"))


def modal_retime(
    columns: Columns,
    records: FloorRecords,
    window: integrate.ShakingWindow,
    n_floors: int,
    cfg: ChainConfig,
) -> Retiming:
    """Each floor's delay against the ground floor from the modal model, where it holds.

    :func:`pipeline.timebase.modal.floor_delays` fits the floors observed through at least
    ``sync.modal_min_observed_fraction`` of the shaking (a floor bridged through long slips
    is partly the bridge's guess) against the ground floor. Where the model explains at
    least ``sync.modal_min_explained`` of their energy (a linear building), every floor
    whose delay's sd is at most ``sync.modal_max_sd_s`` is moved by its delay.

    The phones' offset sd (step 2's, about 10 ms) is kept for the band's clock jitter,
    although the modal delays' own sd (``sd_ms``) is smaller: that jitter also carries
    errors the band has no terms for yet (a yielding story under the high-pass).
    """
    params = cfg.sync
    if not params.modal:
        return Retiming({"applied": False, "reason": "off (sync.modal)"})
    fs = columns.fs
    w = slice(window.start, window.end)
    has_phones = columns.has_phones(n_floors)
    observed = records.fused.observed[w].mean(axis=0)
    least = params.modal_min_observed_fraction
    good = [f for f in range(n_floors) if has_phones[f] and observed[f] >= least]
    if 0 not in good or len(good) < 3:
        return Retiming(
            {
                "applied": False,
                "reason": f"needs the ground floor and two more floors observed through "
                f"{least:.0%} of the shaking",
            }
        )
    floor_acc = records.acc_m_s2
    pad = round(MODAL_PAD_S * fs)
    seg = slice(max(0, w.start - pad), min(floor_acc.shape[0], w.stop + pad))
    segment = np.nan_to_num(floor_acc[seg][:, good])
    try:
        f1 = integrate.first_mode_hz(floor_acc[w, 0], floor_acc[w, good[-1]], fs)
        fit = modal.floor_delays(
            segment,
            fs,
            good,
            f1,
            max_modes=min(8, n_floors - 1),
            min_explained=params.modal_min_explained,
        )
    except ValueError as exc:  # a shaking window too short to resolve the first mode
        return Retiming(
            {"applied": False, "reason": f"the modal model could not be fitted ({exc})"}
        )
    if fit is None:
        return Retiming({"applied": False, "reason": "the modal model could not be fitted"})
    info: dict = {
        "explained": round(fit.explained, 4),
        "modes_hz": [round(f, 3) for f in fit.modes_hz],
        "damping": [round(z, 4) for z in fit.damping],
        "band_hz": [round(b, 3) for b in fit.band_hz],
    }
    if fit.explained < params.modal_min_explained:
        info.update(
            applied=False,
            reason=f"the model explains {fit.explained:.1%} of the floors' energy, under "
            f"{params.modal_min_explained:.0%}: the building did not respond linearly",
        )
        return Retiming(info)
    floors_info, delays, moved = {}, {}, False
    for f, delay, sd in zip(fit.floors, fit.delay_s, fit.sd_s, strict=True):
        accepted = bool(sd <= params.modal_max_sd_s)
        floors_info[str(f)] = {
            "delay_ms": round(1e3 * float(delay), 2),
            "sd_ms": round(1e3 * float(sd), 2),
            "accepted": accepted,
        }
        if accepted:
            delays[int(f)] = float(delay)
            moved = moved or bool(delay != 0.0)
    info.update(applied=moved, floors=floors_info)
    return Retiming(info, delays)
