"""The data contract v1 (``shared/spec/CONTRACT.md`` §1-2): shapes and a validator.

One place holds what a recorded phone file, its metadata and a building
file must look like. :func:`validate_folder` checks a whole recording folder
and returns every problem it finds (it does not stop at the first), so the
simulator's output, uploads and user folders are judged by the same rules.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CONTRACT_VERSION = 1
CSV_HEADER = "time_s,ax_mps2,ay_mps2,az_mps2"
BUILDING_FILE = "building.json"

CALIBRATION_SUFFIX = ".calibration.json"

NOISE_SUFFIX = ".noise.csv"
"""``<stem>.noise.csv``: the phone lying still, beside a recording that may start at its trigger
(CONTRACT §1, §7)."""
"""A phone's six-position calibration beside its pair, ``<stem>.calibration.json``: a
quaketag extension outside contract v1 (:mod:`pipeline.io` reads it)."""
ID_PATTERN = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
"""Building and device ids. Python code checks with ``fullmatch``: in Python's ``re`` the
``$`` also matches before a final newline, so ``match`` would take ``"b17\n"``. The
pattern's text also goes to pydantic and FastAPI (Rust's regex, where ``$`` is the end)."""

MIN_RECORDING_S = 20.0
"""At least 10 s of stillness before the shaking and 10 s of quiet after it."""

MAX_NON_INCREASING_FRACTION = 0.01
"""Repeated or backwards stamps must stay rare; more than 1 % of steps is broken data."""

EARLIEST_EPOCH_S = 946_684_800.0
"""2000-01-01T00:00:00Z: a contract stamp before this is not a UNIX epoch time."""

_METADATA_REQUIRED = {
    "device_id": str,
    "building_id": str,
    "floor": int,
    "model": str,
    "nominal_rate_hz": (int, float),
}
_METADATA_OPTIONAL = {"surface": str, "start_epoch_s": (int, float)}
_BUILDING_REQUIRED = {"building_id": str, "story_heights_m": list, "structure_type": str}
_BUILDING_OPTIONAL = {"name": str, "location": dict}


@dataclass
class ValidationReport:
    """Problems (contract violations) and warnings (allowed but suspicious)."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_fields(
    doc: object, required: dict, optional: dict, where: str, report: ValidationReport
) -> bool:
    if not isinstance(doc, dict):
        report.problems.append(f"{where}: expected a JSON object, got {type(doc).__name__}")
        return False
    for key, kind in required.items():
        if key not in doc:
            report.problems.append(f"{where}: missing required field {key!r}")
        elif not _has_type(doc[key], kind):
            report.problems.append(f"{where}: field {key!r} has the wrong type ({doc[key]!r})")
    for key, kind in optional.items():
        if key in doc and not _has_type(doc[key], kind):
            report.problems.append(f"{where}: field {key!r} has the wrong type ({doc[key]!r})")
    return True


def _has_type(value: object, kind: type | tuple[type, ...]) -> bool:
    if isinstance(value, bool):
        return kind is bool
    if kind == (int, float):
        return _is_number(value) and math.isfinite(value)
    return isinstance(value, kind)


def validate_building(doc: object, where: str = BUILDING_FILE) -> ValidationReport:
    """Check a ``building.json`` document (CONTRACT §2)."""
    report = ValidationReport()
    if not _check_fields(doc, _BUILDING_REQUIRED, _BUILDING_OPTIONAL, where, report):
        return report
    building_id = doc.get("building_id")
    if isinstance(building_id, str) and not ID_PATTERN.fullmatch(building_id):
        report.problems.append(
            f"{where}: building_id {building_id!r} is not [A-Za-z0-9._-]{{1,64}}"
        )
    heights = doc.get("story_heights_m")
    if isinstance(heights, list):
        if not heights:
            report.problems.append(f"{where}: story_heights_m is empty; a building has >= 1 story")
        for i, h in enumerate(heights, start=1):
            if not (_is_number(h) and math.isfinite(h) and h > 0):
                report.problems.append(f"{where}: story {i} height {h!r} is not a positive number")
    location = doc.get("location")
    if isinstance(location, dict):
        lat, lon = location.get("lat"), location.get("lon")
        if not (_is_number(lat) and -90 <= lat <= 90):
            report.problems.append(f"{where}: location.lat {lat!r} is not in [-90, 90]")
        if not (_is_number(lon) and -180 <= lon <= 180):
            report.problems.append(f"{where}: location.lon {lon!r} is not in [-180, 180]")
    return report


def validate_metadata(
    doc: object, where: str, *, n_stories: int | None = None, building_id: str | None = None
) -> ValidationReport:
    """Check a phone's ``<stem>.json`` metadata (CONTRACT §1)."""
    report = ValidationReport()
    if not _check_fields(doc, _METADATA_REQUIRED, _METADATA_OPTIONAL, where, report):
        return report
    for key in ("device_id", "building_id"):
        value = doc.get(key)
        if isinstance(value, str) and not ID_PATTERN.fullmatch(value):
            report.problems.append(f"{where}: {key} {value!r} is not [A-Za-z0-9._-]{{1,64}}")
    floor = doc.get("floor")
    if isinstance(floor, int) and not isinstance(floor, bool):
        if floor < 0 or (n_stories is not None and floor > n_stories):
            top = "" if n_stories is None else f"..{n_stories}"
            report.problems.append(
                f"{where}: floor {floor} is outside the building's floors 0{top}"
            )
    rate = doc.get("nominal_rate_hz")
    if _is_number(rate) and rate <= 0:
        report.problems.append(f"{where}: nominal_rate_hz {rate} must be positive")
    if building_id is not None and doc.get("building_id") not in (None, building_id):
        report.problems.append(
            f"{where}: building_id {doc.get('building_id')!r} differs from building.json's "
            f"{building_id!r}"
        )
    unknown = set(doc) - set(_METADATA_REQUIRED) - set(_METADATA_OPTIONAL)
    if unknown:
        report.warnings.append(f"{where}: unknown metadata fields {sorted(unknown)}")
    return report


def load_contract_csv(path: Path) -> np.ndarray:
    """Read a contract CSV into an (n, 4) float array; ValueError naming the problem."""
    with path.open(encoding="utf-8") as fh:
        header = fh.readline().strip()
        if header != CSV_HEADER:
            raise ValueError(f"{path.name}: header {header!r} is not {CSV_HEADER!r}")
        try:
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path.name}: rows are not four numbers ({exc})") from exc
    if data.shape[0] == 0:
        raise ValueError(f"{path.name}: no samples after the header")
    if data.shape[1] != 4:
        raise ValueError(f"{path.name}: expected 4 columns, found {data.shape[1]}")
    return data


def validate_recording(
    data: np.ndarray, where: str, nominal_rate_hz: float | None, report: ValidationReport
) -> None:
    """Check the samples of one contract recording (epoch stamps, finite values)."""
    if not np.all(np.isfinite(data)):
        report.problems.append(f"{where}: samples contain NaN or infinity")
        return
    t = data[:, 0]
    if t[0] < EARLIEST_EPOCH_S:
        report.problems.append(f"{where}: time_s {t[0]} is not UNIX epoch seconds")
    steps = np.diff(t)
    bad = int(np.count_nonzero(steps <= 0))
    if steps.size and bad > MAX_NON_INCREASING_FRACTION * steps.size:
        report.problems.append(
            f"{where}: {bad} of {steps.size} time steps are repeated or backwards (max 1 %)"
        )
    elif bad:
        report.warnings.append(f"{where}: {bad} repeated or backwards stamps")
    span = float(t.max() - t.min())
    if span < MIN_RECORDING_S:
        report.problems.append(f"{where}: recording spans {span:.1f} s, needs >= {MIN_RECORDING_S}")
    if nominal_rate_hz and span > 0:
        rate = (t.size - 1) / span
        if not 0.5 * nominal_rate_hz <= rate <= 1.5 * nominal_rate_hz:
            report.problems.append(
                f"{where}: effective rate {rate:.1f} Hz is far from nominal {nominal_rate_hz} Hz"
            )


def validate_folder(folder: str | Path) -> ValidationReport:
    """Validate a recording folder: ``building.json`` plus ``<stem>.csv``/``<stem>.json`` pairs.

    Subfolders (e.g. a simulator's ``truth/``) are not part of the contract and
    are ignored; calibration sidecars (``CALIBRATION_SUFFIX``) are warnings.
    """
    folder = Path(folder)
    report = ValidationReport()
    if not folder.is_dir():
        report.problems.append(f"{folder}: not a folder")
        return report
    building = _load_json(folder / BUILDING_FILE, report)
    n_stories = building_id = None
    if building is not None:
        b_report = validate_building(building)
        _merge(report, b_report)
        if b_report.ok:
            n_stories = len(building["story_heights_m"])
            building_id = building["building_id"]
    csv_stems = {p.stem for p in folder.glob("*.csv") if not p.name.endswith(NOISE_SUFFIX)}
    for p in sorted(folder.glob(f"*{NOISE_SUFFIX}")):
        stem = p.name[: -len(NOISE_SUFFIX)]
        if stem not in csv_stems:
            report.problems.append(f"{p.name} has no {stem}.csv beside it")
    sidecars = sorted(p.name for p in folder.glob(f"*{CALIBRATION_SUFFIX}"))
    json_stems = {
        p.stem for p in folder.glob("*.json") if not p.name.endswith(CALIBRATION_SUFFIX)
    } - {Path(BUILDING_FILE).stem}
    for name in sidecars:
        stem = name[: -len(CALIBRATION_SUFFIX)]
        report.warnings.append(
            f"{name}: a calibration sidecar (outside contract v1; `quaketag assess` applies it)"
            if stem in csv_stems
            else f"{name}: a calibration sidecar without {stem}.csv; ignored"
        )
    for stem in sorted(json_stems - csv_stems):
        report.problems.append(f"{stem}.json has no {stem}.csv beside it")
    for stem in sorted(csv_stems - json_stems):
        report.problems.append(f"{stem}.csv has no {stem}.json beside it")
    if not csv_stems & json_stems:
        report.problems.append(f"{folder}: no recordings (<stem>.csv + <stem>.json pairs)")
    device_ids: dict[str, str] = {}
    for stem in sorted(csv_stems & json_stems):
        meta = _load_json(folder / f"{stem}.json", report)
        if meta is None:
            continue
        m_report = validate_metadata(
            meta, f"{stem}.json", n_stories=n_stories, building_id=building_id
        )
        _merge(report, m_report)
        device_id = meta.get("device_id") if isinstance(meta, dict) else None
        if isinstance(device_id, str):
            if device_id in device_ids:
                report.problems.append(
                    f"{stem}.json: device_id {device_id!r} also used by {device_ids[device_id]}"
                )
            device_ids[device_id] = f"{stem}.json"
        if "start_epoch_s" in (meta if isinstance(meta, dict) else {}):
            report.warnings.append(
                f"{stem}.csv: relative-time export (start_epoch_s given); samples not checked"
            )
            continue
        try:
            data = load_contract_csv(folder / f"{stem}.csv")
        except (ValueError, OSError) as exc:
            report.problems.append(str(exc))
            continue
        rate = meta.get("nominal_rate_hz") if isinstance(meta, dict) else None
        validate_recording(data, f"{stem}.csv", rate if _is_number(rate) else None, report)
    return report


def _load_json(path: Path, report: ValidationReport) -> object | None:
    if not path.is_file():
        report.problems.append(f"{path.name} is missing")
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        report.problems.append(f"{path.name}: not valid JSON ({exc})")
        return None


def _merge(into: ValidationReport, other: ValidationReport) -> None:
    into.problems.extend(other.problems)
    into.warnings.extend(other.warnings)
