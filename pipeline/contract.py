"""The data contract v2 (``shared/spec/CONTRACT.md`` §1-2): shapes and a validator.

One place holds what a recorded phone file, its metadata, its noise recording and a
building file must look like. :func:`validate_folder` checks a whole recording folder
and returns every problem it finds (it does not stop at the first), so the
simulator's output, uploads and user folders are judged by the same rules. Every v1
folder is a valid v2 folder.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CONTRACT_VERSION = 2
CSV_HEADER = "time_s,ax_mps2,ay_mps2,az_mps2"
BUILDING_FILE = "building.json"

CALIBRATION_SUFFIX = ".calibration.json"
"""A phone's six-position calibration beside its pair, ``<stem>.calibration.json``: a
quaketag extension outside the contract (:mod:`pipeline.io` reads it)."""

NOISE_SUFFIX = ".noise.csv"
"""A phone's noise recording beside its pair, ``<stem>.noise.csv`` (CONTRACT §1): the
contract header, at least :data:`MIN_NOISE_S` of the phone lying still as in the recording,
taken within :data:`MAX_NOISE_AGE_S` before it."""

MIN_NOISE_S = 10.0
"""A noise recording spans at least 10 s."""

MAX_NOISE_AGE_S = 24 * 3600.0
"""A noise recording ends at most 24 h before its recording starts."""

MAX_NOISE_SD_M_S2 = 0.6
"""A still phone's axes scatter by up to about 0.3 m/s^2 (seed Table 4-1: the Nexus 5X's
930 mg^2 noise mean square); a noise recording scattering more than twice that on an axis
was not taken lying still."""
ID_PATTERN = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
"""Building and device ids. Python code checks with ``fullmatch``: in Python's ``re`` the
``$`` also matches before a final newline, so ``match`` would take ``"b17\n"``. The
pattern's text also goes to pydantic and FastAPI (Rust's regex, where ``$`` is the end)."""

MIN_RECORDING_S = 20.0
"""At least 10 s of stillness before the shaking and 10 s of quiet after it."""

MIN_TRIGGERED_RECORDING_S = 10.0
"""With a valid noise recording beside it, a recording may start at the phone's trigger
(CONTRACT §7): at least the 10 s of quiet after the shaking remain."""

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
_METADATA_OPTIONAL = {
    "surface": str,
    "start_epoch_s": (int, float),
    "heading_deg": object,  # checked by orientation_problems
    "position_m": object,
}
_BUILDING_REQUIRED = {"building_id": str, "story_heights_m": list, "structure_type": str}
_BUILDING_OPTIONAL = {
    "name": str,
    "location": dict,
    "axes_azimuth_deg": (int, float),
    "floor_masses_kg": list,
    "priority": int,
}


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
    _check_azimuth(doc, "axes_azimuth_deg", where, report)
    masses = doc.get("floor_masses_kg")
    if isinstance(masses, list):
        if isinstance(heights, list) and len(masses) != len(heights):
            report.problems.append(
                f"{where}: floor_masses_kg has {len(masses)} values; floors 1..{len(heights)} "
                f"need {len(heights)}"
            )
        for i, mass in enumerate(masses, start=1):
            if not (_is_number(mass) and math.isfinite(mass) and mass > 0):
                report.problems.append(f"{where}: floor {i} mass {mass!r} is not a positive number")
    priority = doc.get("priority")
    if isinstance(priority, int) and not isinstance(priority, bool) and priority < 1:
        report.problems.append(f"{where}: priority {priority} must be >= 1 (1 = assess first)")
    location = doc.get("location")
    if isinstance(location, dict):
        lat, lon = location.get("lat"), location.get("lon")
        if not (_is_number(lat) and -90 <= lat <= 90):
            report.problems.append(f"{where}: location.lat {lat!r} is not in [-90, 90]")
        if not (_is_number(lon) and -180 <= lon <= 180):
            report.problems.append(f"{where}: location.lon {lon!r} is not in [-180, 180]")
    return report


def _check_azimuth(doc: dict, key: str, where: str, report: ValidationReport) -> None:
    """An optional azimuth, degrees clockwise from north, must lie in [0, 360)."""
    value = doc.get(key)
    if _is_number(value) and not 0.0 <= value < 360.0:
        report.problems.append(f"{where}: {key} {value!r} is not in [0, 360) degrees")


def orientation_problems(doc: Mapping, where: str) -> list[str]:
    """What is wrong with a phone's optional ``heading_deg`` (a number in [0, 360)) and
    ``position_m`` (two finite numbers) in its metadata (CONTRACT §1); empty when nothing.
    ``quaketag assess`` refuses a folder with any (the chain would place the phone wrong)."""
    problems = []
    if "heading_deg" in doc:
        heading = doc["heading_deg"]
        if not _has_type(heading, (int, float)):
            problems.append(f"{where}: field 'heading_deg' has the wrong type ({heading!r})")
        elif not 0.0 <= heading < 360.0:
            problems.append(f"{where}: heading_deg {heading!r} is not in [0, 360) degrees")
    if "position_m" in doc:
        position = doc["position_m"]
        if not isinstance(position, list):
            problems.append(f"{where}: field 'position_m' has the wrong type ({position!r})")
        elif not (len(position) == 2 and all(_has_type(v, (int, float)) for v in position)):
            problems.append(
                f"{where}: position_m {position!r} is not two finite numbers [x_m, y_m]"
            )
    return problems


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
    report.problems.extend(orientation_problems(doc, where))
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
    data: np.ndarray,
    where: str,
    nominal_rate_hz: float | None,
    report: ValidationReport,
    *,
    min_span_s: float = MIN_RECORDING_S,
) -> None:
    """Check the samples of one contract recording (epoch stamps, finite values, a span of
    ``min_span_s``: :data:`MIN_TRIGGERED_RECORDING_S` where a valid noise recording stands
    beside it)."""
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
    if span < min_span_s:
        report.problems.append(f"{where}: recording spans {span:.1f} s, needs >= {min_span_s}")
    if nominal_rate_hz and span > 0:
        rate = (t.size - 1) / span
        if not 0.5 * nominal_rate_hz <= rate <= 1.5 * nominal_rate_hz:
            report.problems.append(
                f"{where}: effective rate {rate:.1f} Hz is far from nominal {nominal_rate_hz} Hz"
            )


def noise_problems(noise: np.ndarray, where: str, recording_start_s: float) -> list[str]:
    """Why a noise recording cannot stand for the stillness before a recording that starts
    at ``recording_start_s`` (UNIX epoch s); empty when it can (CONTRACT §1).

    ``noise`` is the (n, 4) array of :func:`load_contract_csv`. It must be finite, stamped
    in epoch seconds, span :data:`MIN_NOISE_S`, start before the recording and end at most
    :data:`MAX_NOISE_AGE_S` before it, and scatter by at most :data:`MAX_NOISE_SD_M_S2` on
    each axis (the phone lying still).
    """
    if not np.all(np.isfinite(noise)):
        return [f"{where}: samples contain NaN or infinity"]
    t = noise[:, 0]
    if t.min() < EARLIEST_EPOCH_S:
        return [f"{where}: time_s {t.min()} is not UNIX epoch seconds"]
    problems = []
    span = float(t.max() - t.min())
    if span < MIN_NOISE_S:
        problems.append(f"{where}: spans {span:.1f} s, a noise recording needs >= {MIN_NOISE_S} s")
    if t.min() > recording_start_s:
        problems.append(
            f"{where}: starts {t.min() - recording_start_s:.1f} s after its recording; "
            "it must be taken before it"
        )
    age = recording_start_s - float(t.max())
    if age > MAX_NOISE_AGE_S:
        problems.append(
            f"{where}: ends {age / 3600.0:.1f} h before its recording; at most "
            f"{MAX_NOISE_AGE_S / 3600.0:g} h"
        )
    scatter = float(np.max(np.std(noise[:, 1:4], axis=0))) if t.size > 1 else 0.0
    if scatter > MAX_NOISE_SD_M_S2:
        problems.append(
            f"{where}: an axis scatters by {scatter:.3g} m/s^2 (sd); a phone lying still "
            f"scatters by at most {MAX_NOISE_SD_M_S2} m/s^2"
        )
    return problems


def is_noise_file(path: Path) -> bool:
    """Whether ``path`` names a noise recording, ``<stem>.noise.csv``."""
    return path.name.endswith(NOISE_SUFFIX)


def validate_folder(folder: str | Path) -> ValidationReport:
    """Validate a recording folder: ``building.json`` plus ``<stem>.csv``/``<stem>.json`` pairs.

    Subfolders (e.g. a simulator's ``truth/``) are not part of the contract and
    are ignored; calibration sidecars (``CALIBRATION_SUFFIX``) are warnings. A noise
    recording (``NOISE_SUFFIX``) is checked against its recording (:func:`noise_problems`);
    one without its recording is a warning.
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
    csv_stems = {p.stem for p in folder.glob("*.csv") if not is_noise_file(p)}
    noise_stems = {p.name[: -len(NOISE_SUFFIX)] for p in folder.glob(f"*{NOISE_SUFFIX}")}
    sidecars = sorted(p.name for p in folder.glob(f"*{CALIBRATION_SUFFIX}"))
    json_stems = {
        p.stem for p in folder.glob("*.json") if not p.name.endswith(CALIBRATION_SUFFIX)
    } - {Path(BUILDING_FILE).stem}
    for name in sidecars:
        stem = name[: -len(CALIBRATION_SUFFIX)]
        report.warnings.append(
            f"{name}: a calibration sidecar (outside the contract; `quaketag assess` applies it)"
            if stem in csv_stems
            else f"{name}: a calibration sidecar without {stem}.csv; ignored"
        )
    for stem in sorted(noise_stems - csv_stems):
        report.warnings.append(
            f"{stem}{NOISE_SUFFIX}: a noise recording without {stem}.csv; ignored"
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
        start = meta.get("start_epoch_s") if isinstance(meta, dict) else None
        if start is not None:
            report.warnings.append(
                f"{stem}.csv: relative-time export (start_epoch_s given); samples not checked"
            )
            if stem in noise_stems and _is_number(start):
                _check_noise(folder, stem, float(start), report)
            continue
        try:
            data = load_contract_csv(folder / f"{stem}.csv")
        except (ValueError, OSError) as exc:
            report.problems.append(str(exc))
            continue
        noise_ok = stem in noise_stems and _check_noise(
            folder, stem, float(data[:, 0].min()), report
        )
        rate = meta.get("nominal_rate_hz") if isinstance(meta, dict) else None
        validate_recording(
            data,
            f"{stem}.csv",
            rate if _is_number(rate) else None,
            report,
            min_span_s=MIN_TRIGGERED_RECORDING_S if noise_ok else MIN_RECORDING_S,
        )
    return report


def _check_noise(
    folder: Path, stem: str, recording_start_s: float, report: ValidationReport
) -> bool:
    """Add the problems of ``<stem>.noise.csv`` to ``report``; whether it is valid."""
    try:
        noise = load_contract_csv(folder / f"{stem}{NOISE_SUFFIX}")
    except (ValueError, OSError) as exc:
        report.problems.append(str(exc))
        return False
    problems = noise_problems(noise, f"{stem}{NOISE_SUFFIX}", recording_start_s)
    report.problems.extend(problems)
    return not problems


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
