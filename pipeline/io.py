"""Readers for recorded phone files and building descriptions (CONTRACT §1-2).

Three recording formats are read, told apart by the CSV's header line
(:mod:`pipeline.csvformats`): the contract's, a phyphox export and a Sensor Kinetics
export. For the two app formats the metadata must give ``start_epoch_s``: the stamps
become ``start_epoch_s + time``.

Stamps are kept exactly as written and in file order (never sorted): one
output row per input row is a contract promise of later steps (``quaketag
slip``). Cleaning repeated, backwards and bursty stamps is
:func:`pipeline.resample.clean_stamps`' job.

A phone's pair may have beside it ``<stem>.noise.csv`` (CONTRACT §1): the phone lying
still within the 24 h before the recording, so that the recording may start at its
trigger (CONTRACT §7). :func:`read_folder` reads it into the recording's ``noise`` when it
passes :func:`pipeline.contract.noise_problems`; one that does not is left out with the
reason in :attr:`FolderReading.notes`, and the recording is read all the same.

A folder may also hold, beside a phone's pair, ``<stem>.calibration.json``: the
phone's six-position calibration as ``quaketag calibrate --out`` writes it (seed
§3.3.1). Not in CONTRACT §1 (whose folders have none, and read as before): an
uncalibrated phone's scale error (about 1-2 % per axis) reaches the drift of a
tall building's stories, whose floors move nearly together. :func:`read_folder`
applies it (seed Eq. 3-12, per axis) to the phone's readings and its noise recording; a
calibration without its recording is ignored.

Errors are ``ValueError`` with a sentence naming the file and the problem;
:func:`read_folder` turns a phone's error into a failure entry and goes on
with the other phones (one bad phone never stops a building).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import contract
from pipeline.calibration import POSITIONS, Calibration, position_problems
from pipeline.csvformats import detect_format, parse_rows
from pipeline.units import STANDARD_GRAVITY_M_S2

__all__ = [
    "Building",
    "FolderReading",
    "NoiseWindow",
    "PhoneMetadata",
    "PhoneRecording",
    "read_building",
    "read_folder",
    "read_metadata",
    "read_noise",
    "read_recording",
    "read_six_positions",
]

GRAVITY_CHECK_RANGE_M_S2 = (0.5 * STANDARD_GRAVITY_M_S2, 1.5 * STANDARD_GRAVITY_M_S2)
"""Median |a| outside this range earns a warning: a phone at rest reads about g."""


# --------------------------------------------------------------------------
# Metadata and building
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PhoneMetadata:
    """A phone's ``<stem>.json`` (CONTRACT §1), validated.

    ``nominal_rate_hz`` is the rate the phone was asked for, Hz;
    ``start_epoch_s`` (UNIX epoch seconds) is given only for app exports whose
    time column counts seconds from the start. ``heading_deg`` is the compass azimuth
    of the phone's x axis (degrees clockwise from north, [0, 360); indoors often tens of
    degrees off) and ``position_m`` where on its floor it lies ((x, y) m, building
    frame), when given. ``extra`` keeps fields the contract does not know (they also
    earn a warning on the recording).
    """

    device_id: str
    building_id: str
    floor: int
    model: str
    nominal_rate_hz: float
    surface: str | None = None
    start_epoch_s: float | None = None
    heading_deg: float | None = None
    position_m: tuple[float, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(
        cls,
        doc: object,
        where: str = "metadata",
        *,
        n_stories: int | None = None,
        building_id: str | None = None,
    ) -> PhoneMetadata:
        """Build from a parsed JSON document; ValueError listing every problem.

        ``n_stories`` and ``building_id`` (from the building, when known) add
        the checks that the floor exists and the building matches.
        """
        metadata, _ = _metadata_from_dict(doc, where, n_stories=n_stories, building_id=building_id)
        return metadata


def _metadata_from_dict(
    doc: object, where: str, *, n_stories: int | None, building_id: str | None
) -> tuple[PhoneMetadata, list[str]]:
    report = contract.validate_metadata(doc, where, n_stories=n_stories, building_id=building_id)
    if not report.ok:
        raise ValueError("; ".join(report.problems))
    assert isinstance(doc, dict)  # validate_metadata rejects anything else
    known = {
        "device_id",
        "building_id",
        "floor",
        "model",
        "nominal_rate_hz",
        "surface",
        "start_epoch_s",
        "heading_deg",
        "position_m",
    }
    start = doc.get("start_epoch_s")
    heading = doc.get("heading_deg")
    position = doc.get("position_m")
    metadata = PhoneMetadata(
        device_id=doc["device_id"],
        building_id=doc["building_id"],
        floor=int(doc["floor"]),
        model=doc["model"],
        nominal_rate_hz=float(doc["nominal_rate_hz"]),
        surface=doc.get("surface"),
        start_epoch_s=None if start is None else float(start),
        heading_deg=None if heading is None else float(heading),
        position_m=None if position is None else (float(position[0]), float(position[1])),
        extra={k: v for k, v in doc.items() if k not in known},
    )
    return metadata, list(report.warnings)


def _read_json(path: Path) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path.name}: cannot be read ({exc.strerror or exc})") from exc
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path.name}: not valid JSON ({exc})") from exc


def read_metadata(
    path: str | Path, *, n_stories: int | None = None, building_id: str | None = None
) -> PhoneMetadata:
    """Read and validate a phone's metadata JSON (CONTRACT §1); ValueError on problems."""
    path = Path(path)
    return PhoneMetadata.from_dict(
        _read_json(path), path.name, n_stories=n_stories, building_id=building_id
    )


@dataclass(frozen=True)
class Building:
    """A ``building.json`` (CONTRACT §2), validated.

    ``story_heights_m[k - 1]`` is the height of story k, which joins floor
    k - 1 and floor k, in m. ``location`` is ``{"lat": ..., "lon": ...}`` in
    degrees when given. Optional too: ``axes_azimuth_deg``, the azimuth of the
    building's x axis (degrees clockwise from north); ``floor_masses_kg[k - 1]``, the
    mass of floor k (floors 1..N), kg; ``priority``, 1 = assess first. ``extra`` keeps
    keys the contract does not name.
    """

    building_id: str
    story_heights_m: tuple[float, ...]
    structure_type: str
    name: str | None = None
    location: dict[str, float] | None = None
    axes_azimuth_deg: float | None = None
    floor_masses_kg: tuple[float, ...] | None = None
    priority: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_stories(self) -> int:
        """Number of stories N; the floors are 0..N."""
        return len(self.story_heights_m)

    @classmethod
    def from_dict(cls, doc: object, where: str = contract.BUILDING_FILE) -> Building:
        """Build from a parsed JSON document; ValueError listing every problem."""
        report = contract.validate_building(doc, where)
        if not report.ok:
            raise ValueError("; ".join(report.problems))
        assert isinstance(doc, dict)  # validate_building rejects anything else
        known = {
            "building_id",
            "story_heights_m",
            "structure_type",
            "name",
            "location",
            "axes_azimuth_deg",
            "floor_masses_kg",
            "priority",
        }
        location = doc.get("location")
        azimuth = doc.get("axes_azimuth_deg")
        masses = doc.get("floor_masses_kg")
        return cls(
            building_id=doc["building_id"],
            story_heights_m=tuple(float(h) for h in doc["story_heights_m"]),
            structure_type=doc["structure_type"],
            name=doc.get("name"),
            location=None if location is None else dict(location),
            axes_azimuth_deg=None if azimuth is None else float(azimuth),
            floor_masses_kg=None if masses is None else tuple(float(m) for m in masses),
            priority=doc.get("priority"),
            extra={k: v for k, v in doc.items() if k not in known},
        )


def read_building(path: str | Path) -> Building:
    """Read and validate a ``building.json`` (CONTRACT §2); ValueError on problems."""
    path = Path(path)
    return Building.from_dict(_read_json(path), path.name)


# --------------------------------------------------------------------------
# Recordings
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class NoiseWindow:
    """A phone lying still before its recording (CONTRACT §1 noise recording, or the noise
    window a phone sends the service): ``time_s`` (n,) UNIX epoch seconds as stamped,
    ``acc_m_s2`` (n, 3) phone-frame x, y, z in m/s^2, gravity included, both read-only;
    ``source`` names where it came from."""

    time_s: np.ndarray
    acc_m_s2: np.ndarray
    source: str


@dataclass(frozen=True)
class PhoneRecording:
    """One phone's recording as written, plus its metadata.

    ``time_s`` (n,) are UNIX epoch seconds exactly as stamped (for app
    exports, ``start_epoch_s`` plus the file's time), in file order: they may
    repeat, step backwards or come in bursts (clean them with
    :func:`pipeline.resample.clean_stamps`). ``acc_m_s2`` (n, 3) are the
    phone-frame axes x, y, z in m/s^2, gravity included. Both arrays are
    read-only. ``source_format`` is one of :data:`pipeline.csvformats.SOURCE_FORMATS`;
    ``warnings`` are allowed-but-suspicious findings for the provenance.
    """

    metadata: PhoneMetadata
    time_s: np.ndarray
    acc_m_s2: np.ndarray
    source_format: str
    warnings: tuple[str, ...] = ()
    calibration_source: str | None = None
    """Where the calibration applied to ``acc_m_s2`` came from, if any: the sidecar's file
    name (module docstring) or the service's device registration."""
    noise: NoiseWindow | None = None
    """The phone lying still before the recording, when a valid noise recording was given."""

    @property
    def device_id(self) -> str:
        return self.metadata.device_id

    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)


def read_recording(
    csv_path: str | Path,
    json_path: str | Path | None = None,
    *,
    building: Building | None = None,
) -> PhoneRecording:
    """Read one phone's ``<stem>.csv`` and ``<stem>.json`` (CONTRACT §1).

    ``json_path`` defaults to the CSV's path with a ``.json`` suffix. With a
    ``building``, the metadata is also checked against it (floor exists,
    same building_id). The format is told from the header (module
    docstring). Raises ValueError, naming the file, when the metadata is
    invalid, the header is unknown, a row is not the right number of numbers,
    a value is NaN or infinite (naming the line), fewer than 2 samples are
    present, an app export lacks ``start_epoch_s``, or contract stamps are not
    epoch seconds.
    """
    csv_path = Path(csv_path)
    json_path = csv_path.with_suffix(".json") if json_path is None else Path(json_path)
    where = csv_path.name
    metadata, warnings = _metadata_from_dict(
        _read_json(json_path),
        json_path.name,
        n_stories=None if building is None else building.n_stories,
        building_id=None if building is None else building.building_id,
    )
    try:
        text = csv_path.read_text(encoding="utf-8-sig")  # -sig: drop a spreadsheet's BOM
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{where}: cannot be read as UTF-8 text ({exc})") from exc
    lines = text.splitlines()
    if not lines:
        raise ValueError(f"{where}: the file is empty")
    source_format, delimiter, n_columns = detect_format(lines[0], where)

    line_numbers = [i for i, line in enumerate(lines[1:], start=2) if line.strip()]
    rows = [lines[i - 1] for i in line_numbers]
    if delimiter != ",":
        # Non-comma exports write decimal commas (locale variants); a comma
        # cannot be anything else there.
        rows = [row.replace(",", ".") for row in rows]
    if len(rows) < 2:
        raise ValueError(f"{where}: {len(rows)} sample(s) after the header; at least 2 needed")
    data = parse_rows(rows, line_numbers, delimiter, n_columns, where)[:, :4]

    finite = np.isfinite(data).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(
            f"{where}: line {line_numbers[bad]} holds a non-finite value "
            f"({rows[bad].strip()!r}); {int(np.count_nonzero(~finite))} such row(s) in all"
        )

    time_s = data[:, 0].copy()
    if source_format == "contract":
        if metadata.start_epoch_s is not None:
            warnings.append(
                f"{where}: contract file with start_epoch_s in its metadata; the stamps are "
                "taken as epoch seconds and start_epoch_s is ignored"
            )
        if time_s[0] < contract.EARLIEST_EPOCH_S:
            raise ValueError(
                f"{where}: time_s {time_s[0]} is not UNIX epoch seconds (a contract file "
                "stamps epoch time; relative times need an app export with start_epoch_s)"
            )
    else:
        if metadata.start_epoch_s is None:
            raise ValueError(
                f"{where}: a {source_format} export counts time from the start, so "
                f"{json_path.name} must give start_epoch_s (UNIX epoch seconds of time 0)"
            )
        if abs(time_s[0]) >= contract.EARLIEST_EPOCH_S:
            raise ValueError(
                f"{where}: time {time_s[0]} already looks like epoch seconds, but a "
                f"{source_format} export counts seconds from the start"
            )
        time_s = metadata.start_epoch_s + time_s

    acc = np.ascontiguousarray(data[:, 1:4])
    median_g = float(np.median(np.linalg.norm(acc, axis=1)))
    low, high = GRAVITY_CHECK_RANGE_M_S2
    if not low <= median_g <= high:
        hint = " (it looks like g units)" if 0.5 <= median_g <= 1.5 else ""
        warnings.append(
            f"{where}: median |a| is {median_g:.3g} m/s^2, far from g = "
            f"{STANDARD_GRAVITY_M_S2} m/s^2{hint}; values must be m/s^2 with gravity included"
        )
    time_s.setflags(write=False)
    acc.setflags(write=False)
    return PhoneRecording(
        metadata=metadata,
        time_s=time_s,
        acc_m_s2=acc,
        source_format=source_format,
        warnings=tuple(warnings),
    )


# --------------------------------------------------------------------------
# A building's folder
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class FolderReading:
    """Everything read from one building's folder.

    ``recordings`` are the phones that read cleanly, sorted by stem;
    ``failures`` are ``(stem, reason)`` for those that did not, and
    ``failed_metadata`` holds the metadata of the failed ones whose JSON is
    valid (a CSV that does not parse still names its device and floor).
    ``notes`` are ``(stem, reason)`` for what was left out without leaving out a
    phone: a noise recording refused, or one without its recording.
    """

    building: Building
    recordings: tuple[PhoneRecording, ...]
    failures: tuple[tuple[str, str], ...]
    failed_metadata: dict[str, PhoneMetadata] = field(default_factory=dict)
    notes: tuple[tuple[str, str], ...] = ()

    def rejections(self) -> list[tuple[int | None, str, str]]:
        """``(floor, device_id, reason)`` of every failure, as an assessment's
        ``devices_rejected`` lists it; floor None (and the stem) where the JSON
        itself could not be read."""
        out = []
        for stem, reason in self.failures:
            meta = self.failed_metadata.get(stem)
            if meta is None:
                out.append((None, stem, f"unreadable: {reason}"))
            else:
                out.append((meta.floor, meta.device_id, f"unreadable: {reason}"))
        return out


def with_calibration(recording: PhoneRecording, doc: object, source: str) -> PhoneRecording:
    """``recording`` with the calibration document ``doc`` (parsed JSON, as ``quaketag
    calibrate`` writes it) applied, seed Eq. 3-12 per axis, to its samples and its noise
    window; ``source`` names where it came from. ValueError naming ``source`` when ``doc``
    is not a calibration document."""
    try:
        calibration = Calibration.from_dict(doc)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    acc = calibration.apply(recording.acc_m_s2)
    acc.setflags(write=False)
    noise = recording.noise
    if noise is not None:
        noise_acc = calibration.apply(noise.acc_m_s2)
        noise_acc.setflags(write=False)
        noise = replace(noise, acc_m_s2=noise_acc)
    return replace(recording, acc_m_s2=acc, calibration_source=source, noise=noise)


def calibrated(recording: PhoneRecording, path: str | Path) -> PhoneRecording:
    """``recording`` with the sidecar at ``path`` applied (:func:`with_calibration`).

    ValueError naming the file when it is not JSON or not a calibration document.
    """
    path = Path(path)
    return with_calibration(recording, _read_json(path), path.name)


def read_noise(path: str | Path, recording_start_s: float) -> NoiseWindow:
    """Read a noise recording ``<stem>.noise.csv`` (CONTRACT §1) for a recording that
    starts at ``recording_start_s`` (UNIX epoch s). ValueError naming the file when its
    header or rows are not the contract's, or it fails
    :func:`pipeline.contract.noise_problems` (too short, taken after the recording or more
    than 24 h before it, not still)."""
    path = Path(path)
    data = contract.load_contract_csv(path)
    problems = contract.noise_problems(data, path.name, recording_start_s)
    if problems:
        raise ValueError("; ".join(problems))
    time_s = data[:, 0].copy()
    acc = np.ascontiguousarray(data[:, 1:4])
    time_s.setflags(write=False)
    acc.setflags(write=False)
    return NoiseWindow(time_s, acc, path.name)


def read_folder(folder: str | Path) -> FolderReading:
    """Read ``building.json`` and every ``<stem>.csv`` + ``<stem>.json`` pair in ``folder``.

    Subfolders (a simulator's ``truth/``) are ignored. A missing or invalid
    ``building.json`` (or a folder that is not one) is a ValueError; a phone
    that fails to read (its calibration too, when it has one), a CSV or JSON without its
    partner, and a repeated device_id become failure entries and the other phones are
    still read. A phone's ``<stem>.noise.csv`` goes into its recording's ``noise``
    (:func:`read_noise`); one refused, or without its recording, becomes a note.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    building_path = folder / contract.BUILDING_FILE
    if not building_path.is_file():
        raise ValueError(f"{folder}: {contract.BUILDING_FILE} is missing")
    building = read_building(building_path)

    building_stem = Path(contract.BUILDING_FILE).stem
    csv_stems = {
        p.stem for p in folder.glob("*.csv") if p.is_file() and not contract.is_noise_file(p)
    }
    noise_stems = {
        p.name[: -len(contract.NOISE_SUFFIX)]
        for p in folder.glob(f"*{contract.NOISE_SUFFIX}")
        if p.is_file()
    }
    notes = [
        (stem, f"{stem}{contract.NOISE_SUFFIX} has no {stem}.csv beside it; ignored")
        for stem in sorted(noise_stems - csv_stems)
    ]
    json_stems = {
        p.stem
        for p in folder.glob("*.json")
        if p.is_file() and not p.name.endswith(contract.CALIBRATION_SUFFIX)
    } - {building_stem}
    failures: list[tuple[str, str]] = []
    failed_metadata: dict[str, PhoneMetadata] = {}

    def remember_metadata(stem: str) -> None:
        try:
            failed_metadata[stem] = read_metadata(
                folder / f"{stem}.json",
                n_stories=len(building.story_heights_m),
                building_id=building.building_id,
            )
        except ValueError:
            pass  # the JSON is what failed: the stem is all there is to name it by

    for stem in sorted(json_stems - csv_stems):
        failures.append((stem, f"{stem}.json has no {stem}.csv beside it"))
        remember_metadata(stem)
    for stem in sorted(csv_stems - json_stems):
        failures.append((stem, f"{stem}.csv has no {stem}.json beside it"))

    recordings: list[PhoneRecording] = []
    seen: dict[str, str] = {}
    for stem in sorted(csv_stems & json_stems):
        try:
            recording = read_recording(
                folder / f"{stem}.csv", folder / f"{stem}.json", building=building
            )
            if stem in noise_stems:
                try:
                    noise = read_noise(
                        folder / f"{stem}{contract.NOISE_SUFFIX}", float(recording.time_s.min())
                    )
                    recording = replace(recording, noise=noise)
                except ValueError as exc:
                    notes.append((stem, f"noise recording refused: {exc}"))
            calibration = folder / f"{stem}{contract.CALIBRATION_SUFFIX}"
            if calibration.is_file():
                recording = calibrated(recording, calibration)
        except ValueError as exc:
            failures.append((stem, str(exc)))
            remember_metadata(stem)
            continue
        device_id = recording.device_id
        if device_id in seen:
            failures.append((stem, f"device_id {device_id!r} is also used by {seen[device_id]}"))
            continue
        seen[device_id] = stem
        recordings.append(recording)
    return FolderReading(
        building=building,
        recordings=tuple(recordings),
        failures=tuple(sorted(failures)),
        failed_metadata=failed_metadata,
        notes=tuple(sorted(notes)),
    )


def read_six_positions(paths: Mapping[str, str | Path]) -> dict[str, np.ndarray]:
    """The six recordings named by ``paths`` (keys ``calibration.POSITIONS``), (n, 3) m/s^2.

    Each path is a recording's ``<stem>.csv`` (or its stem; the ``.csv`` is added), read with
    :func:`read_recording` and its ``<stem>.json`` beside it (CONTRACT §1; phyphox
    and Sensor Kinetics exports are accepted as there). The result feeds
    :func:`pipeline.calibration.six_position_calibration`. Raises ValueError naming every
    missing key, unreadable file, and recordings that belong to different devices.
    """
    if not isinstance(paths, Mapping):
        raise ValueError(f"paths must map {POSITIONS} to files, got {type(paths)}.")
    problems = position_problems(paths, missing="no file given")
    out: dict[str, np.ndarray] = {}
    devices: dict[str, list[str]] = {}
    for key in POSITIONS:
        if key not in paths:
            continue
        path = Path(paths[key])
        csv_path = path if path.suffix.lower() == ".csv" else path.with_name(path.name + ".csv")
        try:
            recording = read_recording(csv_path)
        except ValueError as exc:
            problems.append(f"{key}: {exc}")
            continue
        out[key] = np.array(recording.acc_m_s2)
        devices.setdefault(recording.device_id, []).append(key)
    if len(devices) > 1:
        problems.append(f"the recordings come from different devices: {devices}")
    if problems:
        raise ValueError("Cannot read the six positions: " + "; ".join(problems) + ".")
    return out
