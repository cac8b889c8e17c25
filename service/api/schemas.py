"""Request and response bodies of the REST API (pydantic, apart from the ORM models).

Request bodies are strict: unknown fields are refused (``extra="forbid"``),
numbers must be JSON numbers (no ``"1.5"``, no ``true``), NaN and Infinity
are refused, arrays have length caps. The one exception: a registered
building or device document may carry a few fields the CONTRACT does not
name, as its files do (:class:`_ContractDoc`). The ingest bodies are the wire
format's models (:mod:`protocol.wire`), re-exported here for the OpenAPI
schema. Times in responses are ISO-8601 UTC with milliseconds and ``Z``
(CONTRACT §3).
"""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    StringConstraints,
    field_validator,
    model_validator,
)

from pipeline.calibration import Calibration
from pipeline.contract import ID_PATTERN
from protocol.wire import ChunkBatchJSON, ChunkJSON, NoiseJSON

__all__ = [
    "AssessmentDoc",
    "AssessmentRecord",
    "BuildingIn",
    "BuildingOut",
    "ChunkBatchJSON",
    "ChunkJSON",
    "DeviceIn",
    "DeviceOut",
    "DeviceRegistered",
    "EventOut",
    "Health",
    "IngestResult",
    "NoiseJSON",
    "NoiseResult",
]

MAX_STORIES = 200
"""Cap on ``story_heights_m`` (the tallest buildings have about 160 stories)."""

MAX_EXTRA_FIELDS = 32
"""Cap on the fields a registered document may carry beyond the CONTRACT's."""

_EXTRA_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


def iso_z(value: datetime) -> str:
    """``2027-01-01T00:00:30.000Z``: the CONTRACT's ISO-8601 UTC form."""
    value = value.astimezone(UTC)
    return value.strftime("%Y-%m-%dT%H:%M:%S.") + f"{value.microsecond // 1000:03d}Z"


IsoTime = Annotated[datetime, PlainSerializer(iso_z, return_type=str, when_used="json")]
Id = Annotated[str, StringConstraints(pattern=ID_PATTERN.pattern)]
Tag = Literal["green", "yellow", "red", "unknown"]
_STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------------- requests


class Location(BaseModel):
    model_config = _STRICT

    lat: float = Field(ge=-90, le=90, description="latitude, degrees")
    lon: float = Field(ge=-180, le=180, description="longitude, degrees")


class _ContractDoc(BaseModel):
    """A registered CONTRACT document: its fields strict, and a few extra fields kept.

    CONTRACT readers keep fields the contract does not name (``building.json``
    files carry e.g. ``first_period_s``; :class:`pipeline.io.Building` keeps
    them in ``extra``), so registration takes the same files as they are:
    up to :data:`MAX_EXTRA_FIELDS` more fields with identifier names, any
    JSON value but no NaN or infinity. The named fields are strict.
    """

    model_config = ConfigDict(strict=True, extra="allow", allow_inf_nan=False)

    @model_validator(mode="after")
    def _check_extra(self):
        extra = self.model_extra or {}
        if len(extra) > MAX_EXTRA_FIELDS:
            raise ValueError(
                f"{len(extra)} fields beyond the contract's; at most {MAX_EXTRA_FIELDS} are kept"
            )
        for key, value in extra.items():
            if not _EXTRA_KEY.match(key):
                raise ValueError(f"extra field name {key!r} is not an identifier")
            if not _finite_json(value):
                raise ValueError(f"extra field {key!r} holds NaN or infinity")
        return self


def _finite_json(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite_json(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite_json(v) for v in value)
    return True


class BuildingIn(_ContractDoc):
    """A building (CONTRACT §2), plus up to 32 fields the contract does not name."""

    building_id: Id
    name: Annotated[str, StringConstraints(max_length=200)] | None = None
    story_heights_m: list[Annotated[float, Field(gt=0)]] = Field(
        min_length=1,
        max_length=MAX_STORIES,
        description="story k joins floor k-1 and floor k; heights in m",
    )
    structure_type: Annotated[str, StringConstraints(min_length=1, max_length=64)] = Field(
        description="selects the drift limits of the tag (CONTRACT §4)"
    )
    location: Location | None = None
    axes_azimuth_deg: float | None = Field(
        None, ge=0, lt=360, description="azimuth of the building's x axis, degrees from north"
    )
    floor_masses_kg: list[Annotated[float, Field(gt=0)]] | None = Field(
        None,
        max_length=MAX_STORIES,
        description="masses of floors 1..N, kg (one per story; checked with the building)",
    )
    priority: int | None = Field(None, ge=1, description="1 = assess first (hospitals...)")


class DeviceIn(_ContractDoc):
    """A phone's metadata (CONTRACT §1), plus up to 32 fields the contract does not name."""

    device_id: Id
    building_id: Id
    floor: int = Field(ge=0, le=MAX_STORIES, description="0 = ground level, 1..N above")
    model: Annotated[str, StringConstraints(max_length=200)] = Field(
        description="free text; known models get priors"
    )
    nominal_rate_hz: float = Field(gt=0, le=10_000, description="requested sampling rate, Hz")
    surface: Annotated[str, StringConstraints(max_length=200)] | None = Field(
        None, description='"bare" | "shell" | free text'
    )
    start_epoch_s: float | None = Field(
        None, description="only for app exports with relative time (CONTRACT §1); unused here"
    )
    heading_deg: float | None = Field(
        None,
        ge=0,
        lt=360,
        description="compass azimuth of the phone's x axis, degrees clockwise from north "
        "(a prior: indoors often tens of degrees off)",
    )
    position_m: list[float] | None = Field(
        None,
        min_length=2,
        max_length=2,
        description="where on its floor the phone lies, [x, y] m in the building frame",
    )
    calibration: dict[str, Any] | None = Field(
        None,
        description="the phone's six-position calibration as `quaketag calibrate --out` "
        "writes it (seed §3.3.1); applied to its data before the assessment (seed Eq. 3-12)",
    )

    @field_validator("calibration")
    @classmethod
    def _check_calibration(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        if value is not None:
            Calibration.from_dict(value)  # ValueError: a 422 naming what is wrong
        return value


# --------------------------------------------------------------------------- CONTRACT §3


class EventWindow(BaseModel):
    start: str = Field(description="ISO-8601 UTC, Z")
    end: str = Field(description="ISO-8601 UTC, Z")


class StoryResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    story: int
    peak_idr: float | None
    source: Literal["measured", "interpolated", "unknown"]
    peak_idr_low: float | None = None
    peak_idr_high: float | None = None


class RejectedDevice(BaseModel):
    device_id: str
    reason: str


class FloorResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    floor: int
    devices_used: list[str]
    devices_rejected: list[RejectedDevice]
    peak_displacement_m: float | None


class AssessmentDoc(BaseModel):
    """An assessment (CONTRACT §3); ``provenance`` only when asked for."""

    model_config = ConfigDict(extra="allow")

    building_id: str
    event: EventWindow
    tag: Tag
    max_peak_idr: float | None
    stories: list[StoryResult]
    floors: list[FloorResult]
    provenance: dict[str, Any] | None = None


# --------------------------------------------------------------------------- responses


class BuildingOut(BaseModel):
    """A building with its latest tag (null until its first assessment)."""

    building: dict[str, Any] = Field(description="the CONTRACT §2 document as registered")
    tag: Tag | None = Field(description="tag of the latest event's newest assessment")
    max_peak_idr: float | None
    assessed_at: IsoTime | None
    event: EventWindow | None


class DeviceRegistered(BaseModel):
    device_id: str
    building_id: str
    floor: int
    token: str = Field(description="bearer token for ingest; shown once, stored only hashed")
    rotated: bool = Field(description="true when an existing device got a new token")


class DeviceOut(BaseModel):
    device_id: str
    building_id: str
    floor: int
    metadata: dict[str, Any]
    created_at: IsoTime
    token_issued_at: IsoTime


class RejectedSeq(BaseModel):
    seq: int
    reason: str


class IngestResult(BaseModel):
    """What happened to each chunk of a request (all committed before this answer)."""

    device_id: str
    accepted: list[int] = Field(description="stored now")
    duplicate: list[int] = Field(description="already stored with the same payload")
    rejected: list[RejectedSeq] = Field(
        description="already stored with a different payload: the stored one is kept"
    )


class NoiseResult(BaseModel):
    device_id: str
    noise_profile_id: int
    n_samples: int
    fs_hz: float = Field(description="effective rate of the window, (n - 1) / span, Hz")
    mean_m_s2: tuple[float, float, float]
    std_m_s2: tuple[float, float, float]


class EventOut(BaseModel):
    id: int
    building_id: str
    start: IsoTime
    end: IsoTime | None
    status: str
    detected_at: IsoTime


class AssessmentRecord(BaseModel):
    """One row of a building's assessment history."""

    id: int
    event_id: int
    created_at: IsoTime
    tag: Tag
    max_peak_idr: float | None
    assessment: AssessmentDoc


class Health(BaseModel):
    status: str
    database: str | None = None
    revision: str | None = None
