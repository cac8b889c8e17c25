"""Exports for the tools users already have: GeoJSON, QuakeML, miniSEED and StationXML.

Pure functions from the store's documents to bytes or JSON; the REST routes
(:mod:`service.api.routes.exports`) and ``quaketag export`` call them.

- :func:`assessments_geojson`: a RFC 7946 FeatureCollection, one Point
  (``[lon, lat]``) per located building with its latest tag and max peak
  drift, for GIS and ShakeCast-style tools.
- :func:`events_quakeml`: QuakeML 1.2 through ObsPy's ``Catalog``. A quaketag
  event is shaking DETECTED AT ONE BUILDING, not a located earthquake: it
  becomes an ``Event`` of type ``earthquake`` with certainty ``suspected``,
  and, where the building's location is known, an ``Origin`` whose time is
  the shaking's start and whose latitude/longitude are the BUILDING's, with
  no depth, evaluation ``automatic``/``preliminary`` and a comment saying it
  is not a hypocentre. The end of the shaking, the tag and the max peak
  drift (QuakeML has no field for them) go into the event's comment. One
  earthquake felt in several buildings gives one QuakeML event per building.
- :func:`floor_records_mseed` / :func:`floor_records_stationxml`: a
  building's fused floor records (horizontal acceleration along the
  building axis, m/s^2) as miniSEED with StationXML, SEED ids
  ``QT.<station>.<floor>.<band>N1`` (:func:`seed_id`).

ObsPy is imported inside the functions that need it, so the service (and
the GeoJSON export) start without it.
"""

from __future__ import annotations

import hashlib
import io
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from pipeline.arrays import runs

NETWORK_CODE = "QT"
"""SEED network code of quaketag's exports (a temporary-style code; not FDSN-registered)."""

INSTRUMENT_CODE = "N"
"""SEED instrument code of an accelerometer."""

ORIENTATION_CODE = "1"
"""SEED orientation code of a horizontal component not aligned with north or east: the
building axis of CONTRACT §1, whose azimuth the contract does not record."""

ACCELERATION_UNITS = "M/S**2"
"""StationXML unit of the records: they are acceleration in m/s^2, not counts."""

MAX_STATION_CHARS = 5
"""A SEED station code has at most five characters."""

_STATION_OK = re.compile(r"^[A-Z0-9]{1,5}$")
_BASE36 = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ"

BAND_CODES = (
    (1000.0, 5000.0, "F"),
    (250.0, 1000.0, "C"),
    (80.0, 250.0, "H"),
    (10.0, 80.0, "B"),
    (1.0, 10.0, "M"),
)
"""SEED band codes by sampling rate ``[low, high)`` in Hz, the broadband rows of the SEED
manual's Appendix A (a MEMS accelerometer is DC-coupled: its corner period is unbounded)."""

GEOJSON_MEDIA_TYPE = "application/geo+json"
QUAKEML_MEDIA_TYPE = "application/xml"
STATIONXML_MEDIA_TYPE = "application/xml"
MSEED_MEDIA_TYPE = "application/vnd.fdsn.mseed"
"""Media types as the FDSN web services and RFC 7946 name them."""


# --------------------------------------------------------------------------- SEED codes


def station_code(building_id: str) -> str:
    """The SEED station code of a building: at most five of ``A-Z0-9``.

    An id that already is such a code (case aside) is used upper-cased
    (``b17`` -> ``B17``). A longer id keeps its first two letters or digits
    and gets three base-36 characters of its SHA-1, so that ids sharing a
    prefix still get different codes (a collision needs the same two-letter
    prefix and a 1-in-46 656 hash match). Two ids that differ only in case
    share a code. The StationXML names the building id in the station's
    site, so the code maps back.
    """
    if not building_id:
        raise ValueError("building_id is empty; a station code needs at least one character")
    upper = building_id.upper()
    if _STATION_OK.match(upper):
        return upper
    prefix = re.sub(r"[^A-Z0-9]", "", upper)[:2]
    digest = int.from_bytes(hashlib.sha1(building_id.encode("utf-8")).digest()[:8], "big")
    suffix = ""
    for _ in range(MAX_STATION_CHARS - len(prefix)):
        digest, digit = divmod(digest, 36)
        suffix += _BASE36[digit]
    return prefix + suffix


def location_code(floor: int) -> str:
    """The SEED location code of a floor: two digits, ``00`` (ground level) to ``99``."""
    if isinstance(floor, bool) or not isinstance(floor, (int, np.integer)) or not 0 <= floor <= 99:
        raise ValueError(f"floor {floor!r} does not fit a two-digit SEED location code (0..99)")
    return f"{int(floor):02d}"


def channel_code(fs: float) -> str:
    """The SEED channel of a horizontal accelerometer along the building axis at ``fs`` Hz.

    Band code from the sampling rate (:data:`BAND_CODES`), ``N`` for an
    accelerometer, ``1`` for a horizontal off north/east: 200 Hz gives ``HN1``.
    """
    for low, high, band in BAND_CODES:
        if low <= fs < high:
            return band + INSTRUMENT_CODE + ORIENTATION_CODE
    raise ValueError(
        f"sampling rate {fs!r} Hz has no SEED band code here; supported are 1 to 5000 Hz"
    )


def seed_id(building_id: str, floor: int, fs: float) -> str:
    """``NET.STA.LOC.CHA`` of a floor's record, e.g. ``QT.B17.02.HN1``."""
    return ".".join(
        (NETWORK_CODE, station_code(building_id), location_code(floor), channel_code(fs))
    )


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class FloorRecords:
    """A building's fused floor records on one time base.

    ``acc_m_s2[floor]`` is the floor's horizontal acceleration along the
    building axis in m/s^2, sampled at ``fs`` Hz from ``starttime_s`` (UNIX
    epoch seconds, the building's synchronised time base); NaN marks
    samples with no estimate. Floors without a record are absent.
    """

    building_id: str
    starttime_s: float
    fs: float
    acc_m_s2: Mapping[int, np.ndarray]
    disp_starttime_s: float | None = None
    """Start of the floor displacements (the shaking window), UNIX epoch s; same ``fs``."""
    disp_m: Mapping[int, np.ndarray] = field(default_factory=dict)
    """Floor displacement histories of the chain's step 6, m (every floor, NaN if unknown)."""
    disp_source: Mapping[int, str] = field(default_factory=dict)
    """Per floor: measured, interpolated (spline over height) or unknown."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fs) and self.fs > 0):
            raise ValueError(f"fs {self.fs!r} Hz must be a positive number")
        if not math.isfinite(self.starttime_s):
            raise ValueError(f"starttime_s {self.starttime_s!r} must be a finite epoch time")
        for floor, acc in self.acc_m_s2.items():
            location_code(floor)
            if np.ndim(acc) != 1 or np.size(acc) == 0:
                raise ValueError(
                    f"record of floor {floor} must be a non-empty 1-D array, "
                    f"got shape {np.shape(acc)}"
                )

    @property
    def has_samples(self) -> bool:
        """Whether any floor has at least one finite sample."""
        return any(np.isfinite(acc).any() for acc in self.acc_m_s2.values())


@dataclass(frozen=True)
class AssessedBuilding:
    """A registered building (CONTRACT §2) with its latest assessment (CONTRACT §3) or none."""

    building: Mapping[str, Any]
    result: Mapping[str, Any] | None = None
    updated: datetime | None = None


@dataclass(frozen=True)
class DetectedEvent:
    """An event the service detected at one building, with its newest assessment if any."""

    event_id: int
    building: Mapping[str, Any]
    start: datetime
    end: datetime | None
    status: str
    detected_at: datetime
    result: Mapping[str, Any] | None = field(default=None)


# --------------------------------------------------------------------------- GeoJSON


def building_location(building: Mapping[str, Any]) -> tuple[float, float] | None:
    """``(lon, lat)`` in degrees from a CONTRACT §2 document, or ``None`` without a location."""
    location = building.get("location")
    if location is None:
        return None
    try:
        lat, lon = float(location["lat"]), float(location["lon"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"location {location!r} of building {building.get('building_id')!r} "
            "needs numbers lat and lon"
        ) from None
    if not (math.isfinite(lat) and -90 <= lat <= 90 and math.isfinite(lon) and -180 <= lon <= 180):
        raise ValueError(
            f"location lat={lat}, lon={lon} of building {building.get('building_id')!r} "
            "is outside -90..90, -180..180"
        )
    return lon, lat


def assessments_geojson(buildings: Iterable[AssessedBuilding]) -> dict[str, Any]:
    """A RFC 7946 FeatureCollection: one Point per building that has a location.

    Coordinates are ``[longitude, latitude]`` (RFC 7946 §3.1.1). Properties:
    ``building_id``, ``name``, ``structure_type``, ``tag`` (null while
    unassessed), ``max_peak_idr`` (a fraction; null when unknown),
    ``event_start``/``event_end`` (ISO-8601 Z) and ``updated`` (when the
    assessment was made). Buildings without a location are left out: a
    null-geometry Feature is legal GeoJSON, but map tools drop or refuse it.
    """
    features = []
    for item in buildings:
        where = building_location(item.building)
        if where is None:
            continue
        result = item.result or {}
        event = result.get("event") or {}
        features.append(
            {
                "type": "Feature",
                "id": item.building["building_id"],
                "geometry": {"type": "Point", "coordinates": [where[0], where[1]]},
                "properties": {
                    "building_id": item.building["building_id"],
                    "name": item.building.get("name"),
                    "structure_type": item.building.get("structure_type"),
                    "tag": result.get("tag"),
                    "max_peak_idr": result.get("max_peak_idr"),
                    "event_start": event.get("start"),
                    "event_end": event.get("end"),
                    "updated": None if item.updated is None else iso_z(item.updated),
                },
            }
        )
    return {"type": "FeatureCollection", "features": features}


def geojson_from_results(
    results: Sequence[Mapping[str, Any]], buildings: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """:func:`assessments_geojson` of ``quaketag assess`` results and their ``building.json``.

    A result carries no location, so each needs its building's document
    (matched by ``building_id``) with a ``location``; ``updated`` is null.
    """
    docs = {b.get("building_id"): b for b in buildings}
    items = []
    for result in results:
        building_id = result.get("building_id")
        doc = docs.get(building_id)
        if doc is None:
            raise ValueError(
                f"result of building {building_id!r} has no building document to place it "
                "(pass its building.json)"
            )
        if building_location(doc) is None:
            raise ValueError(f"building {building_id!r} has no location to place it on a map")
        items.append(AssessedBuilding(building=doc, result=result))
    return assessments_geojson(items)


def iso_z(value: datetime) -> str:
    """``2027-01-01T00:00:30.000Z`` (CONTRACT §3) from an aware datetime."""
    if value.tzinfo is None:
        raise ValueError(f"datetime {value!r} has no time zone; pass an aware UTC time")
    value = value.astimezone(UTC)
    return value.strftime("%Y-%m-%dT%H:%M:%S.") + f"{value.microsecond // 1000:03d}Z"


# --------------------------------------------------------------------------- QuakeML


def events_quakeml(events: Sequence[DetectedEvent]) -> bytes:
    """QuakeML 1.2 of detected building events (mapping: see the module docstring)."""
    from obspy import UTCDateTime
    from obspy.core.event import (
        Catalog,
        Comment,
        CreationInfo,
        Event,
        EventDescription,
        Origin,
        ResourceIdentifier,
    )

    catalog = Catalog(
        resource_id=ResourceIdentifier("smi:quaketag/catalog"),
        description="quaketag: shaking detected at buildings by phones lying on desks",
        creation_info=CreationInfo(author="quaketag", creation_time=UTCDateTime()),
    )
    for item in events:
        building_id = item.building["building_id"]
        name = item.building.get("name")
        result = item.result or {}
        event = Event(
            resource_id=ResourceIdentifier(f"smi:quaketag/event/{item.event_id}"),
            event_type="earthquake",
            event_type_certainty="suspected",
            creation_info=CreationInfo(
                author="quaketag", creation_time=UTCDateTime(item.detected_at)
            ),
        )
        label = building_id if not name else f"{building_id} ({name})"
        event.event_descriptions.append(
            EventDescription(text=f"Shaking detected in building {label}", type="felt report")
        )
        event.comments.append(
            Comment(
                resource_id=ResourceIdentifier(f"smi:quaketag/event/{item.event_id}/comment"),
                text=_event_comment(item, result),
            )
        )
        where = building_location(item.building)
        if where is not None:
            origin = Origin(
                resource_id=ResourceIdentifier(f"smi:quaketag/origin/{item.event_id}"),
                time=UTCDateTime(item.start),
                longitude=where[0],
                latitude=where[1],
                evaluation_mode="automatic",
                evaluation_status="preliminary",
                comments=[
                    Comment(
                        resource_id=ResourceIdentifier(
                            f"smi:quaketag/origin/{item.event_id}/comment"
                        ),
                        text="Not a hypocentre: time is the start of the shaking detected at "
                        f"building {building_id}, latitude/longitude are the building's "
                        "location, depth is unknown.",
                    )
                ],
            )
            event.origins.append(origin)
            event.preferred_origin_id = origin.resource_id
        catalog.append(event)
    buffer = io.BytesIO()
    catalog.write(buffer, format="QUAKEML")
    return buffer.getvalue()


def _event_comment(item: DetectedEvent, result: Mapping[str, Any]) -> str:
    span = (
        f"from {iso_z(item.start)}, not ended yet"
        if item.end is None
        else f"from {iso_z(item.start)} to {iso_z(item.end)}"
    )
    text = (
        f"quaketag event {item.event_id} of building {item.building['building_id']}: "
        f"shaking {span}; status {item.status}"
    )
    if result:
        peak = result.get("max_peak_idr")
        peak_text = "unknown" if peak is None else f"{peak:.5f}"
        text += f"; damage tag {result.get('tag')}, max peak interstory drift ratio {peak_text}"
    return text + "."


# --------------------------------------------------------------------------- miniSEED


def floor_records_stream(records: FloorRecords):
    """An ObsPy ``Stream``: per floor, one ``Trace`` per run of finite samples (gaps stay gaps)."""
    from obspy import Stream, Trace, UTCDateTime

    stream = Stream()
    for floor in sorted(records.acc_m_s2):
        acc = np.asarray(records.acc_m_s2[floor], dtype=np.float64)
        net, sta, loc, cha = seed_id(records.building_id, floor, records.fs).split(".")
        for start, stop in runs(np.isfinite(acc)):
            header = {
                "network": net,
                "station": sta,
                "location": loc,
                "channel": cha,
                "sampling_rate": records.fs,
                "starttime": UTCDateTime(records.starttime_s + start / records.fs),
            }
            stream.append(Trace(data=np.ascontiguousarray(acc[start:stop]), header=header))
    return stream


def floor_records_mseed(records: FloorRecords) -> bytes:
    """miniSEED (FLOAT64, lossless) of the fused floor records; ValueError when all are NaN."""
    stream = floor_records_stream(records)
    if not stream:
        raise ValueError(f"building {records.building_id!r} has no finite floor record samples")
    buffer = io.BytesIO()
    stream.write(buffer, format="MSEED", encoding="FLOAT64")
    return buffer.getvalue()


# --------------------------------------------------------------------------- StationXML


def floor_records_inventory(records: FloorRecords, building: Mapping[str, Any]):
    """An ObsPy ``Inventory``: network QT, the building's station, a channel per floor record.

    Station latitude/longitude are the building's; its ground elevation is
    not in the contract and is given as 0 m (a comment says so). A floor's
    channel sits at the floor's height above grade (``depth`` is minus that
    height), dip 0, azimuth unset (the building axis is not oriented in the
    contract), ``sample_rate`` from the records, and a response whose
    sensitivity is 1 from m/s^2 to m/s^2: the samples are acceleration.
    """
    from obspy import UTCDateTime
    from obspy.core.inventory import (
        Channel,
        Comment,
        Equipment,
        InstrumentSensitivity,
        Inventory,
        Network,
        Response,
        Site,
        Station,
    )

    if building.get("building_id") != records.building_id:
        raise ValueError(
            f"records are of building {records.building_id!r}, the document of "
            f"{building.get('building_id')!r}"
        )
    where = building_location(building)
    if where is None:
        raise ValueError(
            f"building {records.building_id!r} has no location; StationXML needs a "
            "latitude and longitude"
        )
    lon, lat = where
    heights = [float(h) for h in building["story_heights_m"]]
    elevations = np.concatenate(([0.0], np.cumsum(heights)))
    longest = max(np.size(a) for a in records.acc_m_s2.values()) if records.acc_m_s2 else 1
    start = UTCDateTime(records.starttime_s)
    end = UTCDateTime(records.starttime_s + (longest - 1) / records.fs)
    channels = []
    for floor in sorted(records.acc_m_s2):
        if floor >= elevations.size:
            raise ValueError(
                f"floor {floor} is above the roof of building {records.building_id!r} "
                f"(floors 0..{elevations.size - 1})"
            )
        height = float(elevations[floor])
        channels.append(
            Channel(
                code=channel_code(records.fs),
                location_code=location_code(floor),
                latitude=lat,
                longitude=lon,
                elevation=height,
                depth=-height,
                dip=0.0,
                sample_rate=records.fs,
                start_date=start,
                end_date=end,
                sensor=Equipment(
                    type="fused smartphone accelerometers",
                    description=f"floor {floor}: Kalman fusion of the floor's sticking phones "
                    "(quaketag chain), horizontal along the building axis",
                ),
                response=Response(
                    instrument_sensitivity=InstrumentSensitivity(
                        value=1.0,
                        frequency=1.0,
                        input_units=ACCELERATION_UNITS,
                        output_units=ACCELERATION_UNITS,
                        input_units_description="acceleration in metres per second squared",
                        output_units_description="acceleration in metres per second squared",
                    )
                ),
            )
        )
    name = building.get("name") or records.building_id
    station = Station(
        code=station_code(records.building_id),
        latitude=lat,
        longitude=lon,
        elevation=0.0,
        site=Site(name=str(name), description=f"quaketag building {records.building_id}"),
        channels=channels,
        start_date=start,
        end_date=end,
        comments=[
            Comment(
                value="Ground elevation is not known to quaketag; 0 m is a placeholder. "
                "Channel elevation and depth give the floor's height above grade."
            )
        ],
    )
    network = Network(
        code=NETWORK_CODE,
        stations=[station],
        description="quaketag: fused floor records of phones lying on desks",
    )
    return Inventory(networks=[network], source="quaketag")


def floor_records_stationxml(records: FloorRecords, building: Mapping[str, Any]) -> bytes:
    """FDSN StationXML of :func:`floor_records_inventory`."""
    buffer = io.BytesIO()
    floor_records_inventory(records, building).write(buffer, format="STATIONXML")
    return buffer.getvalue()
