"""Bench of the 2-D assessment: phones at any heading in buildings shaken along both axes.

The 2-D version of :mod:`bench.assess` that issue 21 asks for ("Targets").

1. A scenario set in the simulator's planar mode (:mod:`clients.sim.scenario`): the
   4-, 6- and 10-story steel moment frames of :mod:`bench.assess` with a y frame of its own
   first period (``first_period_y_s``), shaken by both horizontal components of a FEMA P-695
   far-field pair (``MetaData.csv``), the pair scaled by one factor so that the TRUE largest
   story drift, the peak length of the drift vector, lands near 0.4 % (green), 1.2 %
   (yellow) or 3 % (red) (a building-only pre-pass of both frames at 200 Hz, the secant of
   :func:`bench.assess.secant_scale`). The default phone mix, every phone at a uniform random
   heading on a surface tilted by up to ``max_tilt_deg``, compasses with the simulator's
   indoor errors, the simulator's unsynchronised clocks; ``axes_azimuth_deg`` is given in
   half the scenarios (the chain may then work in the building's axes) and left out in the
   others (the chain's headings are then relative to a reference phone), and one scenario
   per building has an intermediate floor without phones. The set is generated once, two
   processes at a time, and cached under ``bench/.cache/assess2d/`` per scenario, keyed by
   :func:`bench.assess.cache_key` plus the y record's bytes.
2. Every scenario is assessed by :func:`pipeline.chain.assess_folder` and compared with
   ``truth/truth.json`` (planar truth: ``stories[k].peak_idr`` is the vector peak): median
   relative |error| of story peak IDR, placard agreement, red and yellow buildings tagged
   green, stories reported unknown; where the chain reports them, ``peak_idr_axes`` against
   the truth's, and each phone's heading and tilt (``provenance.phones[i]``: ``heading_deg``,
   ``tilt_deg``) against its true pose (:func:`heading_errors`), overall, per phone model and
   per floor. Keys the chain does not report are not scored (and said so).
3. Timing: ``assess_folder`` on 4 stories x 5 Galaxy S7 per floor x 90 s in 2-D (Kobe NIS000
   and NIS090, random headings) against the same on :mod:`bench.assess`'s 1-D timing
   scenario, both best of 3 in this process (:func:`bench.assess.time_assess`), so that the
   ratio (target <= 1.5x) is taken on one machine under one load.

Heading convention (:mod:`pipeline.orientation`): a phone's heading psi is the angle from the
building frame's x to the phone's *leveled* x axis, counterclockwise seen from above;
``phone_to_building = rotz(psi) @ R_level``. The true psi follows from the truth's
``pose.phone_to_building`` exactly (:func:`true_heading_deg`); for a flat phone it is the
pose's ``yaw_in_building_deg`` to within a fraction of a degree of tilt. In the chain's
``"building-axes"`` frame its headings are compared with the true ones directly; in its
``"reference-phone"`` frame they are relative to ``reference_device``, so each phone's
heading less the reference's is compared with the same difference of the true headings (the
reference phone itself, 0 by construction, is left out of the statistics).

Run: ``.venv/bin/python -m bench.assess2d [--quick] [--regenerate] [--ground-motions DIR]``
(writes bench/results/assess2d.md and .json).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bench import assess
from bench.paths import DEFAULT_GROUND_MOTIONS, REPO, RESULTS_DIR
from clients.sim import building as building_model
from clients.sim import orientation as sim_orientation
from clients.sim import scenario as sim_scenario
from clients.sim.groundmotion import GroundMotion
from pipeline.orientation import minimal_rotation
from pipeline.units import STANDARD_GRAVITY_M_S2

CACHE_DIR = REPO / "bench" / ".cache" / "assess2d"
GENERATOR_VERSION = 1  # bump when this file changes how a scenario is generated

FIRST_PERIOD_Y_S = {"b4": 1.0, "b6": 1.0, "b10": 2.3}
"""Building key -> first-mode period of its y frame, s (x: :data:`bench.assess.BUILDINGS`):
longer than x in two buildings, shorter in one."""

AXES_AZIMUTHS_DEG = (35.0, 128.0, 251.0, 302.5, 17.0, 196.0)
"""``axes_azimuth_deg`` of the scenarios that give one, in turn."""

QUICK = ("b4-green-0", "b4-yellow-0", "b4-red-0", "b6-yellow-1")
"""Two scenarios with ``axes_azimuth_deg`` and two without, the three tags, an empty floor."""

TIMING_SPEC_NAME = "timing2d-4x5"
TARGETS = {
    "median": 0.06,
    "tag_agreement": 0.90,
    "red_to_green": 0,
    "yellow_to_green": 0,
    "heading_median_deg": 3.0,
    "time_ratio": 1.5,
}
"""Issue 21's targets for this bench."""


@dataclass(frozen=True)
class PlanarSpec(assess.ScenarioSpec):
    """One 2-D benchmark building: :class:`bench.assess.ScenarioSpec` (``record`` is the x
    component) plus the y component, the building's axes and the phones' tilt."""

    record_y: str = ""
    axes_azimuth_deg: float | None = None  # None: building.json says nothing of its axes
    max_tilt_deg: float = sim_orientation.DEFAULT_MAX_TILT_DEG

    def __post_init__(self) -> None:
        if not self.record_y:
            raise ValueError(f"scenario {self.name} has no y record")


def record_pairs(gm_dir: Path) -> dict[str, str]:
    """x record file -> y record file of every P-695 far-field pair (``MetaData.csv``)."""
    path = gm_dir / "p695_far_field" / "MetaData.csv"
    with path.open(newline="") as handle:
        return {row["AccelXfile"]: row["AccelYfile"] for row in csv.DictReader(handle)}


def full_scenarios(pairs: dict[str, str]) -> list[PlanarSpec]:
    """3 buildings x 4 scenarios: green, yellow (an empty middle floor), red and one more
    (green in b4, yellow in b6, red in b10); ``axes_azimuth_deg`` in every other one."""
    specs: list[PlanarSpec] = []
    for bi, (key, (n, _)) in enumerate(assess.BUILDINGS.items()):
        tags = ["green", "yellow", "red", ("green", "yellow", "red")[bi]]
        for k, tag in enumerate(tags):
            index = len(specs)
            record = assess.RECORDS[index % len(assess.RECORDS)]
            rep = tags[:k].count(tag)
            specs.append(
                PlanarSpec(
                    name=f"{key}-{tag}-{rep}",
                    building=key,
                    record=record,
                    record_y=pairs[record],
                    target_idr=assess.TARGET_IDR[tag],
                    phones_per_floor=(3, 4, 5)[(bi + k) % 3],
                    skip_floors=(n // 2,) if (tag == "yellow" and rep == 0) else (),
                    seed=2000 + index,
                    axes_azimuth_deg=(
                        AXES_AZIMUTHS_DEG[(index // 2) % len(AXES_AZIMUTHS_DEG)]
                        if index % 2 == 0
                        else None
                    ),
                )
            )
    return specs


def timing_spec(pairs: dict[str, str]) -> PlanarSpec:
    """:func:`bench.assess.timing_spec` in 2-D: the same building, phones and record, with
    its y component and random headings."""
    one_d = assess.timing_spec()
    return PlanarSpec(
        **asdict(one_d) | {"name": TIMING_SPEC_NAME, "seed": 3000},
        record_y=pairs[one_d.record],
    )


def building_doc(spec: PlanarSpec) -> dict:
    """:func:`bench.assess.building_doc` with the y frame's period and, if any, the axes."""
    doc = assess.building_doc(spec)
    doc["name"] = doc["name"].replace("bench", "bench 2-D")
    doc["first_period_y_s"] = FIRST_PERIOD_Y_S[spec.building]
    if spec.axes_azimuth_deg is not None:
        doc["axes_azimuth_deg"] = spec.axes_azimuth_deg
    return doc


def load_pair(spec: PlanarSpec, gm_dir: Path) -> tuple[GroundMotion, GroundMotion]:
    """Both components (:func:`bench.assess.load_motion`, ``record_s`` applied to each)."""
    return (
        assess.load_motion(spec, gm_dir),
        assess.load_motion(replace(spec, record=spec.record_y), gm_dir),
    )


def cache_key(spec: PlanarSpec, gm_dir: Path) -> str:
    """:func:`bench.assess.cache_key` (spec, simulator sources, x record) plus this
    generator's version and the y record's bytes."""
    h = hashlib.sha256(assess.cache_key(spec, gm_dir).encode())
    h.update(f"assess2d generator {GENERATOR_VERSION}".encode())
    h.update(hashlib.sha256((gm_dir / "p695_far_field" / spec.record_y).read_bytes()).digest())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- generation


def find_scale_pair(
    motion_x: GroundMotion, motion_y: GroundMotion, doc: dict, target_idr: float
) -> tuple[float, list]:
    """One scale factor for both components whose building-only max peak IDR (peak length of
    the drift vector of the two uncoupled frames) is within 8 % of the target."""
    frame_x = building_model.building_from_json(doc)
    frame_y = building_model.building_from_json(doc, axis="y")
    n = max(motion_x.values.size, motion_y.values.size)  # as the simulator pads a pair
    ground_x, ground_y = (
        assess._prepass_ground(
            GroundMotion(m.name, m.dt_s, np.pad(m.values, (0, n - m.values.size)), m.quantity)
        )
        for m in (motion_x, motion_y)
    )

    def max_idr_at(scale: float) -> float:
        fs = assess.PREPASS_FS_HZ
        rx = building_model.simulate_building(frame_x, ground_x * scale, fs)
        ry = building_model.simulate_building(frame_y, ground_y * scale, fs)
        return float(np.max(np.hypot(rx.story_drift_ratio, ry.story_drift_ratio)))

    return assess.secant_scale(max_idr_at, target_idr)


def generate_one(job: tuple[PlanarSpec, str, str]) -> dict:
    """Worker: pre-pass, simulate in 2-D and write one scenario into the cache."""
    spec, gm_dir, folder = job
    started = time.perf_counter()
    motion_x, motion_y = load_pair(spec, Path(gm_dir))
    doc = building_doc(spec)
    scale, tried = find_scale_pair(motion_x, motion_y, doc, spec.target_idr)
    scen = sim_scenario.simulate_scenario(
        motion_x.scaled(scale), doc, assess.phones_for(spec), seed=spec.seed,
        motion_y=motion_y.scaled(scale), orientation_mode="random",
        max_tilt_deg=spec.max_tilt_deg,
    )  # fmt: skip
    meta = {
        "spec": asdict(spec),
        "scale": scale,
        "prepass": [{"scale": s, "max_peak_idr": d} for s, d in tried],
        "pga_m_s2": motion_x.peak * scale,
        "pga_y_m_s2": motion_y.peak * scale,
        "generation_s": round(time.perf_counter() - started, 1),
    }
    assess.write_cached(scen, Path(folder), meta)
    return {"name": spec.name, "generation_s": meta["generation_s"]}


# ----------------------------------------------------------------------------- assessment

PHONE_KEYS = ("heading_deg", "heading_sd_deg", "tilt_deg", "tilt_sd_deg")


def slim(result: dict) -> dict:
    """:func:`bench.assess._slim` plus what the 2-D scoring reads from the provenance: the
    orientation frame and each phone's heading and tilt (absent keys stay absent)."""
    out = assess._slim(result)
    prov = result.get("provenance") or {}
    if "orientation" in prov:
        out["orientation"] = prov["orientation"]
    out["phones"] = [
        {"device_id": p["device_id"], "floor": p.get("floor"), "model": p.get("model"),
         "used": p.get("used")} | {k: p[k] for k in PHONE_KEYS if k in p}
        for p in prov.get("phones", [])
    ]  # fmt: skip
    return out


def assess_one(folder: str) -> dict:
    """Worker: the chain on one folder, with its wall time (a raised error is reported)."""
    from pipeline.chain import assess_folder

    out: dict = {"folder": folder}
    started = time.perf_counter()
    try:
        out["quaketag"] = slim(assess_folder(folder))
    except Exception as exc:  # a chain bug must not stop the bench: report it
        out["quaketag"] = {"error": f"{type(exc).__name__}: {exc}"}
        out["quaketag_traceback"] = traceback.format_exc(limit=6)
    out["quaketag_s"] = time.perf_counter() - started
    return out


# ----------------------------------------------------------------------------- scoring


def wrap_deg(angle_deg: float) -> float:
    """``angle_deg`` wrapped into [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


def true_heading_deg(device: dict) -> float | None:
    """A phone's true heading in the building frame, degrees (module docstring): the angle
    from building x to its leveled x axis, counterclockwise from above, from the truth's
    ``pose.phone_to_building`` R as ``rotz(psi) = R @ R_level^T`` with ``R_level`` the
    minimal rotation taking the phone-frame vertical ``R^T e_z`` onto ``e_z``. None for a
    device without a pose (a 1-D scenario)."""
    pose = device.get("pose")
    if not pose:
        return None
    rotation = np.asarray(pose["phone_to_building"], dtype=float)
    turn = rotation @ minimal_rotation(rotation[2]).T  # rotation[2] = R^T e_z
    return math.degrees(math.atan2(turn[1, 0], turn[0, 0]))


def true_tilt_deg(device: dict) -> float | None:
    """Angle between the phone's z axis and the vertical, degrees (a phone upright in a
    holder included); None without a pose."""
    pose = device.get("pose")
    if not pose:
        return None
    z_up = float(np.asarray(pose["phone_to_building"], dtype=float)[2, 2])
    return math.degrees(math.acos(max(-1.0, min(1.0, z_up))))


def heading_errors(result: dict, truth: dict) -> dict:
    """Each phone's heading and tilt error against its true pose (module docstring).

    ``result``: a (slim) chain result; ``truth``: the scenario's ``truth.json``. Returns
    ``frame``, ``reference_device``, ``entries`` (one per phone, reference phone excluded
    in the ``"reference-phone"`` frame: ``device_id``, ``model``, ``floor``,
    ``heading_error_deg`` (signed, wrapped; None where the chain gave no heading),
    ``heading_sd_deg``, ``tilt_error_deg``) and ``reason`` (why headings are not scored at
    all, else None).
    """
    devices = {d["device_id"]: d for d in truth.get("devices", [])}
    reported = {p["device_id"]: p for p in result.get("phones", []) or []}
    frame_doc = result.get("orientation") or {}
    frame, reference = frame_doc.get("frame"), frame_doc.get("reference_device")
    out = {"frame": frame, "reference_device": reference, "entries": [], "reason": None}
    if "error" in result:
        out["reason"] = "the chain raised"
        return out
    offset = None  # what is subtracted from both sides: 0 in building axes
    if frame == "building-axes":
        offset = (0.0, 0.0)
    elif frame == "reference-phone":
        ref = reported.get(reference, {})
        ref_true = true_heading_deg(devices[reference]) if reference in devices else None
        if ref.get("heading_deg") is None or ref_true is None:
            out["reason"] = f"reference device {reference!r} has no heading or no true pose"
        else:
            offset = (float(ref["heading_deg"]), ref_true)
    else:
        out["reason"] = "the chain reports no orientation frame"
    for device_id, device in devices.items():
        if frame == "reference-phone" and device_id == reference:
            continue
        phone = reported.get(device_id, {})
        entry = {
            "device_id": device_id,
            "model": device["model"],
            "floor": device["floor"],
            "heading_error_deg": None,
            "heading_sd_deg": phone.get("heading_sd_deg"),
            "tilt_error_deg": None,
        }
        true_h = true_heading_deg(device)
        if offset is not None and phone.get("heading_deg") is not None and true_h is not None:
            entry["heading_error_deg"] = wrap_deg(
                (float(phone["heading_deg"]) - offset[0]) - (true_h - offset[1])
            )
        true_t = true_tilt_deg(device)
        if phone.get("tilt_deg") is not None and true_t is not None:
            entry["tilt_error_deg"] = float(phone["tilt_deg"]) - true_t
        out["entries"].append(entry)
    return out


def _median_p90(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    a = np.abs(np.asarray(values, dtype=float))
    return float(np.median(a)), float(np.percentile(a, 90))


def heading_stats(entries: list[dict]) -> dict:
    """|heading error| median and 90th percentile (deg) of ``entries``, how many were scored
    and how many had no heading, the share within 2 reported sd, and the |tilt error|."""
    scored = [e for e in entries if e["heading_error_deg"] is not None]
    median, p90 = _median_p90([e["heading_error_deg"] for e in scored])
    with_sd = [e for e in scored if e.get("heading_sd_deg")]
    within = [abs(e["heading_error_deg"]) <= 2.0 * e["heading_sd_deg"] for e in with_sd]
    tilts = [e["tilt_error_deg"] for e in entries if e.get("tilt_error_deg") is not None]
    tilt_median, tilt_p90 = _median_p90(tilts)
    return {
        "n": len(scored),
        "n_missing": len(entries) - len(scored),
        "median_deg": median,
        "p90_deg": p90,
        "within_2sd": sum(within) / len(within) if within else math.nan,
        "n_tilt": len(tilts),
        "tilt_median_deg": tilt_median,
        "tilt_p90_deg": tilt_p90,
    }


def grouped_heading_stats(entries: list[dict], key: str) -> dict:
    """:func:`heading_stats` per value of ``entries[i][key]`` (``"model"``, ``"floor"``),
    in sorted order of the key."""
    groups: dict = {}
    for e in entries:
        groups.setdefault(e[key], []).append(e)
    return {g: heading_stats(groups[g]) for g in sorted(groups)}


def axes_errors(result: dict, truth: dict) -> dict[str, list[float]]:
    """Relative |error| of ``peak_idr_axes`` per axis over the stories where both the result
    and the truth give them."""
    out: dict[str, list[float]] = {"x": [], "y": []}
    if "error" in result:
        return out
    true = {s["story"]: s.get("peak_idr_axes") for s in truth["stories"]}
    for s in result.get("stories", []):
        ours, theirs = s.get("peak_idr_axes"), true.get(s["story"])
        if not ours or not theirs:
            continue
        for axis in ("x", "y"):
            if ours.get(axis) is not None and theirs.get(axis):
                out[axis].append(abs(ours[axis] - theirs[axis]) / theirs[axis])
    return out


def score(result: dict, truth: dict) -> dict:
    """:func:`bench.assess.score` plus yellow tagged green, the axes' errors and headings."""
    out = assess.score(result, truth)
    out["yellow_to_green"] = truth["tag"] == "yellow" and out["tag"] == "green"
    out["axes_errors"] = axes_errors(result, truth)
    out["headings"] = heading_errors(result, truth)
    out["heading_stats"] = heading_stats(out["headings"]["entries"])
    return out


def overall(rows: list[dict]) -> dict:
    """:func:`bench.assess.overall` of the chain plus yellow tagged green, the axes' median
    errors and the heading statistics overall, per phone model and per floor."""
    out = assess.overall(rows, "quaketag")
    out["yellow_to_green"] = sum(r["quaketag"]["yellow_to_green"] for r in rows)
    for axis in ("x", "y"):
        errors = [e for r in rows for e in r["quaketag"]["axes_errors"][axis]]
        out[f"axes_median_{axis}"] = assess._median(errors)
        out[f"n_axes_{axis}"] = len(errors)
    entries = [e for r in rows for e in r["quaketag"]["headings"]["entries"]]
    out["headings"] = heading_stats(entries)
    out["headings_by_model"] = grouped_heading_stats(entries, "model")
    out["headings_by_floor"] = grouped_heading_stats(entries, "floor")
    frames = [r["quaketag"]["headings"]["frame"] for r in rows]
    out["frames"] = {str(f): frames.count(f) for f in dict.fromkeys(frames)}
    out["headings_not_scored"] = sum(r["quaketag"]["headings"]["reason"] is not None for r in rows)
    return out


# ----------------------------------------------------------------------------- timing


def timing(gm_dir: Path, t_folder: Path) -> dict:
    """2-D and 1-D ``assess_folder`` timings in this process (:func:`bench.assess.time_assess`)
    and the 1-D figure of the last full ``bench.assess`` run, if any."""
    one_d_spec = assess.timing_spec()
    one_d = assess.ensure_generated([one_d_spec], gm_dir, regenerate=False, processes=1)
    out = {}
    for label, folder in (("2d", t_folder), ("1d", one_d[one_d_spec.name])):
        t = assess.time_assess(folder)
        truth = json.loads((folder / "truth" / "truth.json").read_text())
        res = t["result"]
        out[label] = {
            "folder": folder.name,
            "assess_folder_s": t["assess_folder_s"],
            "result": {"error": res["error"]} if "error" in res else assess._slim(res),
            "truth_tag": truth["tag"],
            "truth_max_idr": truth["max_peak_idr"],
        }
    out["ratio"] = min(out["2d"]["assess_folder_s"]) / min(out["1d"]["assess_folder_s"])
    committed = RESULTS_DIR / "assess.json"
    if committed.is_file():
        try:
            out["1d_committed_best_s"] = min(
                json.loads(committed.read_text())["timing"]["assess_folder_s"]
            )
        except (KeyError, ValueError, TypeError):
            pass
    return out


# ----------------------------------------------------------------------------- report


def _deg(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.1f}"


def _short(record: str) -> str:
    return record.split("_", 1)[1].rsplit(".", 1)[0]


def _ok(value: float, target: float, higher_is_better: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    good = value >= target if higher_is_better else value <= target
    return "yes" if good else "**no**"


def _heading_table(title: str, groups: dict) -> list[str]:
    lines = [
        f"| {title} | phones scored | no heading | median, deg | 90th pct, deg | within 2 sd "
        "| tilt median, deg |",
        "|---|---|---|---|---|---|---|",
    ]
    for group, h in groups.items():
        lines.append(
            f"| {group} | {h['n']} | {h['n_missing']} | {_deg(h['median_deg'])} | "
            f"{_deg(h['p90_deg'])} | {assess._pct(h['within_2sd'])} | "
            f"{_deg(h['tilt_median_deg'])} |"
        )
    return lines


def markdown(rows, totals, timing_doc, mach, args, runtime) -> str:
    q = totals
    true_tags = [r["truth"]["tag"] for r in rows]
    cmd = "python -m bench.assess2d" + (" --quick" if args.quick else "")
    h = q["headings"]
    lines = [
        "# 2-D assessment benchmark: phones at any heading, both horizontal directions",
        "",
        f"Command: `.venv/bin/{cmd}`. Machine: {mach['nproc']} CPUs ({mach['cpu']}), "
        f"Python {mach['python']}, numpy {mach['numpy']}, scipy {mach['scipy']}; 1-min load "
        f"average {mach['loadavg_1min']} when the bench started. Bench wall time "
        f"{runtime['total_s']:.0f} s (generation {runtime['generation_s']:.0f} s, 0 when "
        f"cached; assessing {runtime['assess_s']:.0f} s, two scenarios at a time; timing "
        f"{runtime['timing_s']:.0f} s).",
        "",
        f"{len(rows)} scenarios ({'quick subset' if args.quick else 'full set'}); true tags: "
        + ", ".join(f"{t} {true_tags.count(t)}" for t in ("green", "yellow", "red"))
        + ". Buildings: "
        + ", ".join(
            f"{n}-story T1 = {p} s (y {FIRST_PERIOD_Y_S[k]} s)"
            for k, (n, p) in assess.BUILDINGS.items()
        )
        + " steel moment frames (two uncoupled OpenSees shear buildings), both components of "
        "a FEMA P-695 far-field pair scaled together to a target true max drift (peak length "
        "of the drift vector: 0.4 / 1.2 / 3 %) by a building-only pre-pass of both frames; "
        "default phone mix, 3-5 phones per floor, every phone at a uniform random heading on "
        f"a surface tilted up to {sim_orientation.DEFAULT_MAX_TILT_DEG:g} deg, compasses with "
        "the simulator's indoor errors, unsynchronised clocks, `axes_azimuth_deg` given in "
        "every other scenario, one scenario per building with an empty intermediate floor.",
        "",
        "Story error = |estimated - true| / true story peak IDR (the vector peak), over the "
        "stories the chain estimated (unknown stories counted apart); tag agreement counts "
        "`unknown` and a chain error as a disagreement. Heading error = the chain's "
        "`provenance.phones[i].heading_deg` less the phone's true heading (building frame, "
        "leveled x axis, counterclockwise), wrapped to +/-180 deg; in the chain's "
        "`reference-phone` frame both less the reference phone's (which is then left out). "
        "A key the chain does not report is not scored.",
        "",
        "## Overall",
        "",
        "| | quaketag | target | met |",
        "|---|---|---|---|",
        f"| median rel. story peak-IDR error | {assess._pct(q['median'])} (n={q['n_stories']}) "
        f"| <= 6 % | {_ok(q['median'], TARGETS['median'])} |",
        f"| placards exact | {assess._pct(q['tag_agreement'])} | >= 90 % | "
        f"{_ok(q['tag_agreement'], TARGETS['tag_agreement'], higher_is_better=True)} |",
        f"| red tagged green | {q['red_to_green']} | 0 | {_ok(q['red_to_green'], 0)} |",
        f"| yellow tagged green | {q['yellow_to_green']} | 0 | {_ok(q['yellow_to_green'], 0)} |",
        f"| stories reported unknown | {q['unknown_stories']} | | |",
        f"| buildings tagged unknown | {q['unknown_tags']} | | |",
        f"| scenarios where the chain raised | {q['errors_raised']} | 0 | "
        f"{_ok(q['errors_raised'], 0)} |",
        f"| 90 % band holds the true peak IDR | {assess._pct(q['band_coverage'])} "
        f"(n={q['n_banded']}) | | |",
        f"| median rel. error of `peak_idr_axes` x / y | {assess._pct(q['axes_median_x'])} "
        f"(n={q['n_axes_x']}) / {assess._pct(q['axes_median_y'])} (n={q['n_axes_y']}) | | |",
        f"| heading error, median | {_deg(h['median_deg'])} deg (n={h['n']}, "
        f"{h['n_missing']} without) | <= 3 deg | "
        f"{_ok(h['median_deg'], TARGETS['heading_median_deg'])} |",
        f"| heading error, 90th percentile | {_deg(h['p90_deg'])} deg | | |",
        f"| heading error within 2 reported sd | {assess._pct(h['within_2sd'])} | | |",
        f"| tilt error, median / 90th pct | {_deg(h['tilt_median_deg'])} / "
        f"{_deg(h['tilt_p90_deg'])} deg (n={h['n_tilt']}) | | |",
    ]
    if timing_doc is not None:
        lines.append(
            f"| `assess_folder` 2-D / 1-D time | {timing_doc['ratio']:.2f}x | <= 1.5x | "
            f"{_ok(timing_doc['ratio'], TARGETS['time_ratio'])} |"
        )
    lines += [
        "",
        "Chain frames: "
        + ", ".join(f"{f} {n}" for f, n in q["frames"].items())
        + f"; scenarios whose headings could not be scored: {q['headings_not_scored']}.",
        "",
        "## Heading error per phone model",
        "",
        *_heading_table("model", q["headings_by_model"]),
        "",
        "## Heading error per floor",
        "",
        *_heading_table("floor", q["headings_by_floor"]),
        "",
        "## Per scenario",
        "",
        "med = median rel. error over estimated stories; unk = stories unknown; axes = the "
        "building.json's `axes_azimuth_deg` (- when not given); frame = the chain's; heading "
        "|error| median / 90th percentile in deg (phones scored); s = wall seconds of "
        "`assess_folder` with two scenarios running at once.",
        "",
        "| scenario | records (x / y) | scale | PGA x / y, g | phones | empty floor | axes, deg "
        "| true tag (max IDR) | qt tag | qt med | qt unk | frame | heading med / p90 (n) | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    g = STANDARD_GRAVITY_M_S2
    for r in rows:
        spec, tr, qs = r["spec"], r["truth"], r["quaketag"]
        hs = qs["heading_stats"]
        axes = spec["axes_azimuth_deg"]
        lines.append(
            f"| {spec['name']} | {_short(spec['record'])} / {_short(spec['record_y'])} | "
            f"{r['scale']:.2f} | {r['pga_m_s2'] / g:.2f} / {r['pga_y_m_s2'] / g:.2f} | "
            f"{len(tr['devices'])} ({spec['phones_per_floor']}/fl) | "
            f"{','.join(map(str, spec['skip_floors'])) or '-'} | "
            f"{'-' if axes is None else f'{axes:g}'} | "
            f"{tr['tag']} ({tr['max_peak_idr']:.4f}) | {qs['tag']} | "
            f"{assess._pct(qs['median'])} | {qs['unknown_stories']} | "
            f"{qs['headings']['frame'] or '-'} | {_deg(hs['median_deg'])} / "
            f"{_deg(hs['p90_deg'])} ({hs['n']}) | {r['quaketag_s']:.1f} |"
        )
    errors = [r for r in rows if "error" in r["quaketag_raw"]]
    if errors:
        lines += ["", "Chain errors:", ""]
        lines += [f"- {r['spec']['name']}: {r['quaketag_raw']['error'][:300]}" for r in errors]
    if timing_doc is not None:
        t2, t1 = timing_doc["2d"], timing_doc["1d"]
        committed = timing_doc.get("1d_committed_best_s")

        def answer(t):
            res = t["result"]
            return (
                f"tag {res.get('tag', res.get('error'))}, max peak IDR "
                f"{res.get('max_peak_idr')}; truth {t['truth_tag']} {t['truth_max_idr']:.4f}"
            )

        lines += [
            "",
            "## Timing",
            "",
            "`assess_folder` on 4 stories x 5 Galaxy S7 per floor (25 phones) x 90 s "
            f"(Kobe NIS000, first {assess.TIMING_RECORD_S:.0f} s, scaled to ~1.2 % drift), "
            "reading the folder included, in this process after the scenarios were assessed; "
            "the 2-D scenario adds NIS090 along y and random headings. Both timed in this run, "
            "so the ratio is on one machine under one load.",
            "",
            "| | best of 3, s | all runs, s |",
            "|---|---|---|",
            f"| 2-D | {min(t2['assess_folder_s']):.2f} | "
            + ", ".join(f"{t:.2f}" for t in t2["assess_folder_s"])
            + " |",
            f"| 1-D (bench.assess's timing scenario) | {min(t1['assess_folder_s']):.2f} | "
            + ", ".join(f"{t:.2f}" for t in t1["assess_folder_s"])
            + " |",
            "",
            f"2-D / 1-D: {timing_doc['ratio']:.2f}x (target <= 1.5x)."
            + (
                ""
                if committed is None
                else f" The 1-D figure in bench/results/assess.json: {committed:.2f} s."
            ),
            "",
            f"(The chain's answers there: 2-D {answer(t2)}; 1-D {answer(t1)}.)",
        ]
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"only {len(QUICK)} scenarios")
    parser.add_argument("--regenerate", action="store_true", help="ignore the cache")
    parser.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    parser.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--no-timing", action="store_true", help="skip the timing section")
    args = parser.parse_args(argv)
    gm_dir = args.ground_motions.resolve()
    if not (gm_dir / "p695_far_field" / "MetaData.csv").is_file():
        raise ValueError(f"--ground-motions {gm_dir} has no p695_far_field/MetaData.csv")
    if not 1 <= args.processes <= 2:
        raise ValueError(f"--processes must be 1 or 2, got {args.processes}")
    started = time.perf_counter()
    mach = assess.machine()
    pairs = record_pairs(gm_dir)

    specs = full_scenarios(pairs)
    if args.quick:
        specs = [s for s in specs if s.name in QUICK]
    t_spec = timing_spec(pairs)
    t0 = time.perf_counter()
    folders = assess.ensure_generated(
        [*specs] + ([] if args.no_timing else [t_spec]), gm_dir,
        regenerate=args.regenerate, processes=args.processes, cache_dir=CACHE_DIR,
        key=cache_key, worker=generate_one,
    )  # fmt: skip
    generation_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    print(f"assessing {len(specs)} scenario(s) ...", flush=True)
    with assess._pool(args.processes) as pool:
        assessed = pool.map(assess_one, [str(folders[s.name]) for s in specs])
    assess_s = time.perf_counter() - t0

    rows = []
    for spec, a in zip(specs, assessed, strict=True):
        folder = folders[spec.name]
        truth = json.loads((folder / "truth" / "truth.json").read_text())
        meta = json.loads((folder / "bench_scenario.json").read_text())
        rows.append(
            {
                "spec": asdict(spec),
                "scale": meta["scale"],
                "pga_m_s2": meta["pga_m_s2"],
                "pga_y_m_s2": meta["pga_y_m_s2"],
                "truth": truth,
                "quaketag": score(a["quaketag"], truth),
                "quaketag_raw": a["quaketag"],
                "quaketag_s": a["quaketag_s"],
                "quaketag_traceback": a.get("quaketag_traceback"),
            }
        )
    totals = overall(rows)

    t0 = time.perf_counter()
    timing_doc = None
    if not args.no_timing:
        print("timing ...", flush=True)
        timing_doc = timing(gm_dir, folders[t_spec.name])
    runtime = {
        "total_s": time.perf_counter() - started,
        "generation_s": generation_s,
        "assess_s": assess_s,
        "timing_s": time.perf_counter() - t0,
    }
    table = markdown(rows, totals, timing_doc, mach, args, runtime)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stem = "assess2d"  # --quick writes the same files, marked as the quick subset
    (args.out_dir / f"{stem}.md").write_text(table, encoding="utf-8")
    dump = {
        "machine": mach,
        "quick": args.quick,
        "runtime": runtime,
        "targets": TARGETS,
        "totals": totals,
        "timing": timing_doc,
        "scenarios": [
            {
                "spec": r["spec"],
                "scale": r["scale"],
                "truth": {
                    "tag": r["truth"]["tag"],
                    "max_peak_idr": r["truth"]["max_peak_idr"],
                    "stories": r["truth"]["stories"],
                },
                "score": {k: v for k, v in r["quaketag"].items() if k != "errors"},
                "quaketag": r["quaketag_raw"],
                "quaketag_s": r["quaketag_s"],
                "quaketag_traceback": r["quaketag_traceback"],
            }
            for r in rows
        ],
    }
    (args.out_dir / f"{stem}.json").write_text(
        json.dumps(dump, indent=1, default=_json_default) + "\n", encoding="utf-8"
    )
    print(table)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


if __name__ == "__main__":
    main()
