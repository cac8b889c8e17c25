"""The export formats (service.exports), re-read by ObsPy and checked against their schemas."""

from __future__ import annotations

import io
import json
import re
from datetime import UTC, datetime

import numpy as np
import obspy
import pytest
from obspy.io.quakeml.core import _validate as validate_quakeml
from obspy.io.stationxml.core import validate_stationxml

from service import exports
from tests.service.helpers import BUILDING

T0 = datetime(2026, 1, 1, 0, 0, 30, tzinfo=UTC)
T0_S = T0.timestamp()
RESULT = {
    "building_id": "b17",
    "event": {"start": "2026-01-01T00:00:30.000Z", "end": "2026-01-01T00:01:00.000Z"},
    "tag": "yellow",
    "max_peak_idr": 0.012,
    "stories": [],
    "floors": [],
}


def records(fs: float = 200.0) -> exports.FloorRecords:
    """Floor 0 a sine, floor 2 with a 10-sample gap, floor 4 (the roof) ramps."""
    n = 400
    gap = np.sin(np.arange(n) / 7.0)
    gap[100:110] = np.nan
    return exports.FloorRecords(
        building_id="b17",
        starttime_s=T0_S,
        fs=fs,
        acc_m_s2={0: 0.3 * np.sin(np.arange(n) / 5.0), 2: gap, 4: np.linspace(-1, 1, n)},
    )


# --------------------------------------------------------------------------- SEED codes


def test_seed_codes():
    assert exports.seed_id("b17", 2, 200.0) == "QT.B17.02.HN1"
    assert exports.location_code(0) == "00" and exports.location_code(99) == "99"
    # SEED manual Appendix A, broadband rows: H 80-250 Hz, B 10-80, C 250-1000, M 1-10
    assert [exports.channel_code(fs) for fs in (100.0, 200.0, 50.0, 400.0, 5.0)] == [
        "HN1",
        "HN1",
        "BN1",
        "CN1",
        "MN1",
    ]
    for bad in (-1, 100, True, 1.5):
        with pytest.raises(ValueError, match="location code"):
            exports.location_code(bad)
    with pytest.raises(ValueError, match="band code"):
        exports.channel_code(0.5)


def test_station_codes_fit_seed_and_keep_ids_apart():
    assert exports.station_code("b17") == "B17"
    long_ids = ["building-north", "building-south", "b17.annex", "x"]
    codes = [exports.station_code(i) for i in long_ids]
    assert all(re.fullmatch(r"[A-Z0-9]{1,5}", c) for c in codes), codes
    assert len(set(codes)) == len(codes)
    assert codes[0].startswith("BU") and codes == [exports.station_code(i) for i in long_ids]
    with pytest.raises(ValueError, match="empty"):
        exports.station_code("")


# --------------------------------------------------------------------------- GeoJSON


def test_geojson_points_are_lon_lat_and_carry_the_tag():
    unlocated = {**BUILDING, "building_id": "b18"}
    del unlocated["location"]
    never = {**BUILDING, "building_id": "b19", "location": {"lat": -33.9, "lon": 18.4}}
    updated = datetime(2026, 1, 1, 0, 2, tzinfo=UTC)
    doc = exports.assessments_geojson(
        [
            exports.AssessedBuilding(BUILDING, RESULT, updated),
            exports.AssessedBuilding(unlocated, RESULT, updated),
            exports.AssessedBuilding(never),
        ]
    )
    json.dumps(doc, allow_nan=False)  # plain JSON
    assert doc["type"] == "FeatureCollection"
    assert [f["id"] for f in doc["features"]] == ["b17", "b19"]
    first, second = doc["features"]
    assert first["type"] == "Feature"
    # RFC 7946 §3.1.1: longitude first; BUILDING is at lat 34.05, lon -118.25
    assert first["geometry"] == {"type": "Point", "coordinates": [-118.25, 34.05]}
    assert first["properties"] == {
        "building_id": "b17",
        "name": "Example Hall",
        "structure_type": "steel-moment-frame",
        "tag": "yellow",
        "max_peak_idr": 0.012,
        "event_start": "2026-01-01T00:00:30.000Z",
        "event_end": "2026-01-01T00:01:00.000Z",
        "updated": "2026-01-01T00:02:00.000Z",
    }
    assert second["geometry"]["coordinates"] == [18.4, -33.9]
    assert second["properties"]["tag"] is None and second["properties"]["updated"] is None


def test_geojson_refuses_a_bad_location_and_results_without_buildings():
    bad = {**BUILDING, "location": {"lat": 95.0, "lon": 0.0}}
    with pytest.raises(ValueError, match="outside"):
        exports.assessments_geojson([exports.AssessedBuilding(bad)])
    with pytest.raises(ValueError, match="no building document"):
        exports.geojson_from_results([RESULT], [])
    doc = exports.geojson_from_results([RESULT], [BUILDING])
    assert doc["features"][0]["properties"]["tag"] == "yellow"


# --------------------------------------------------------------------------- QuakeML


def test_quakeml_maps_building_events_honestly():
    unlocated = {"building_id": "b18", "story_heights_m": [3.0]}
    events = [
        exports.DetectedEvent(7, BUILDING, T0, T0.replace(minute=1), "assessed", T0, RESULT),
        exports.DetectedEvent(8, unlocated, T0, None, "open", T0),
    ]
    body = exports.events_quakeml(events)
    assert validate_quakeml(io.BytesIO(body)) is True  # the QuakeML 1.2 BED schema
    catalog = obspy.read_events(io.BytesIO(body))
    assert len(catalog) == 2
    located, open_event = catalog
    assert str(located.resource_id) == "smi:quaketag/event/7"
    assert located.event_type == "earthquake" and located.event_type_certainty == "suspected"
    origin = located.preferred_origin()
    assert origin.time == obspy.UTCDateTime("2026-01-01T00:00:30Z")
    assert (origin.latitude, origin.longitude) == (34.05, -118.25)
    assert origin.depth is None
    assert "Not a hypocentre" in origin.comments[0].text
    assert "damage tag yellow" in located.comments[0].text
    assert "to 2026-01-01T00:01:30.000Z" in located.comments[0].text
    assert open_event.origins == []
    assert "not ended yet" in open_event.comments[0].text


# --------------------------------------------------------------------------- miniSEED


def test_mseed_reads_back_with_seed_ids_rate_and_samples():
    rec = records()
    stream = obspy.read(io.BytesIO(exports.floor_records_mseed(rec)), format="MSEED")
    ids = sorted({tr.id for tr in stream})
    assert ids == ["QT.B17.00.HN1", "QT.B17.02.HN1", "QT.B17.04.HN1"]
    assert all(tr.stats.sampling_rate == 200.0 for tr in stream)
    assert all(tr.stats.mseed.encoding == "FLOAT64" for tr in stream)
    ground = stream.select(location="00")[0]
    assert ground.stats.starttime == obspy.UTCDateTime(T0_S)
    np.testing.assert_array_equal(ground.data, rec.acc_m_s2[0])  # FLOAT64: lossless
    before, after = sorted(stream.select(location="02"), key=lambda tr: tr.stats.starttime)
    assert (before.stats.npts, after.stats.npts) == (100, 290)
    assert after.stats.starttime - before.stats.starttime == pytest.approx(110 / 200.0)
    np.testing.assert_array_equal(after.data, rec.acc_m_s2[2][110:])


def test_mseed_band_code_follows_the_sampling_rate():
    stream = obspy.read(io.BytesIO(exports.floor_records_mseed(records(fs=50.0))))
    assert {tr.stats.channel for tr in stream} == {"BN1"}
    assert {tr.stats.sampling_rate for tr in stream} == {50.0}


def test_records_without_samples_are_refused():
    empty = exports.FloorRecords("b17", T0_S, 200.0, {1: np.full(10, np.nan)})
    assert not empty.has_samples
    with pytest.raises(ValueError, match="no finite"):
        exports.floor_records_mseed(empty)
    with pytest.raises(ValueError, match="fs"):
        exports.FloorRecords("b17", T0_S, 0.0, {})
    with pytest.raises(ValueError, match="1-D"):
        exports.FloorRecords("b17", T0_S, 200.0, {0: np.zeros((3, 2))})


# --------------------------------------------------------------------------- StationXML


def test_stationxml_describes_the_channels_of_the_mseed():
    rec = records()
    body = exports.floor_records_stationxml(rec, BUILDING)
    ok, errors = validate_stationxml(io.BytesIO(body))
    assert ok, errors
    inventory = obspy.read_inventory(io.BytesIO(body), format="STATIONXML")
    network = inventory[0]
    station = network[0]
    assert (network.code, station.code) == ("QT", "B17")
    assert (station.latitude, station.longitude) == (34.05, -118.25)
    assert "b17" in station.site.description
    channels = {ch.location_code: ch for ch in station}
    assert sorted(channels) == ["00", "02", "04"]
    heights = np.cumsum([0.0, *BUILDING["story_heights_m"]])  # 0, 4.57, 8.53, 12.49, 16.45
    for loc, ch in channels.items():
        assert ch.code == "HN1" and ch.sample_rate == 200.0 and ch.dip == 0.0
        assert ch.depth == pytest.approx(-heights[int(loc)])
        sens = ch.response.instrument_sensitivity
        assert (sens.input_units, sens.output_units, sens.value) == ("M/S**2", "M/S**2", 1.0)
    # every miniSEED trace finds its channel in the inventory
    for tr in exports.floor_records_stream(rec):
        assert inventory.select(
            network=tr.stats.network,
            station=tr.stats.station,
            location=tr.stats.location,
            channel=tr.stats.channel,
        ).get_contents()["channels"]


def test_stationxml_needs_a_location_and_the_right_building():
    unlocated = {k: v for k, v in BUILDING.items() if k != "location"}
    with pytest.raises(ValueError, match="no location"):
        exports.floor_records_stationxml(records(), unlocated)
    with pytest.raises(ValueError, match="records are of building"):
        exports.floor_records_stationxml(records(), {**BUILDING, "building_id": "b18"})
    short = {**BUILDING, "story_heights_m": [3.0]}
    with pytest.raises(ValueError, match="above the roof"):
        exports.floor_records_stationxml(records(), short)
