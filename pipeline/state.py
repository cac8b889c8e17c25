"""What the chain knows about one phone as it moves through the steps (frozen; each step
returns a new one with :func:`dataclasses.replace`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline import io, slip
from pipeline.orient import PhoneOrientation
from pipeline.orientation import Leveling
from pipeline.preprocess import OwnGrid, PreparedPhone
from pipeline.timebase.grid import PhoneClock


@dataclass(frozen=True)
class PhoneState:
    """One phone of the building.

    ``grid`` after the stamps step (leveled, ``leveling``, where the chain uses both
    horizontal axes), ``prepared`` after step 1 (turned into the building frame once
    ``orientation`` holds its heading), ``slip`` after step 3, ``clock`` from step 2 on.
    ``reject_reason`` is set once the chain stops using it; the rest stays as it was
    then, for the provenance. From the latest alignment on the
    building grid: ``consensus_rejected_fraction`` (of all its samples, those its floor
    mates outvoted), ``outvoted_share`` (of the shaking window) and
    ``usable_fraction_in_window``.
    """

    recording: io.PhoneRecording
    floor: int
    grid: OwnGrid | None = None
    leveling: Leveling | None = None
    moved: str | None = None
    """Where the phone was moved during its recording (its record left out from then)."""
    orientation: PhoneOrientation | None = None
    prepared: PreparedPhone | None = None
    slip_input: slip.SlipInput | None = field(default=None, repr=False)
    slip: slip.SlipResult | None = None
    clock: PhoneClock = field(default_factory=PhoneClock)
    reject_reason: str | None = None
    consensus_rejected_fraction: float | None = None
    outvoted_share: float | None = None
    usable_fraction_in_window: float | None = None

    @property
    def device_id(self) -> str:
        return self.recording.device_id

    @property
    def live(self) -> bool:
        return self.reject_reason is None
