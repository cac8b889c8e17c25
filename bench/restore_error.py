"""Step 5b's own error: the story shear restoration on perfect floor records.

The 90 % band's model error (``drift.model_error_fraction``, 0.10 of the peak) was
calibrated on bench/assess.py's phones; it lumps together everything the bootstrap
over phones cannot see. This bench isolates one part of it, the error of step 5b
(:mod:`pipeline.shear`) itself, with no phones at all: the bench's three steel
moment frames (:data:`bench.assess.BUILDINGS`) are shaken by the *other* horizontal
component of each P-695 record bench/assess.py uses (so nothing here was seen when
its model error was set), at three intensities per building: the median PGA of
bench/assess.py's green, yellow and red scenarios of that building
(:data:`PGA_M_S2`). Each run's noise-free absolute floor accelerations go through
step 5 (:func:`pipeline.integrate.integrate_zupt` over the shaking window, high-pass
at the corner the chain reaches on the bench's phones, its cap: half the first-mode
frequency, at most 0.5 Hz) and step 5b (:func:`pipeline.shear.restore_low_band` with
its defaults), and each story's restored peak drift ratio is compared with the
OpenSees truth. Reported per intensity and per what the restoration did (plastic
terms, elastic model only, not applied): the relative error's median, rms and 5 %
and 95 % quantiles, and the same for the high-passed drift alone.

Run: ``.venv/bin/python -m bench.restore_error [--ground-motions DIR] [--processes 2]``
(writes bench/results/restore_error.md and .json; about 5 min on the 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from pathlib import Path

import numpy as np

from bench.assess import BUILDINGS, STRUCTURE_TYPE, ScenarioSpec, building_doc, machine
from bench.paths import DEFAULT_GROUND_MOTIONS, RESULTS_DIR
from clients.sim import building as building_model
from clients.sim import scenario as sim_scenario
from clients.sim.groundmotion import read_ground_motion
from pipeline import integrate, shear
from pipeline.tagging import DEFAULT_DRIFT_LIMITS

RECORDS = (
    "RSN1111_KOBE_NIS090.txt",
    "RSN1116_KOBE_SHI090.txt",
    "RSN1148_KOCAELI_ARE090.txt",
    "RSN1158_KOCAELI_DZC270.txt",
    "RSN1602_DUZCE_BOL090.txt",
    "RSN174_IMPVALL.H_H-E11230.txt",
    "RSN1787_HECTOR_HEC090.txt",
    "RSN900_LANDERS_YER360.txt",
    "RSN953_NORTHR_MUL279.txt",
    "RSN960_NORTHR_LOS270.txt",
)
"""The other horizontal component of each record of :data:`bench.assess.RECORDS`."""

PGA_M_S2: dict[str, dict[str, float]] = {
    "b4": {"green": 2.02, "yellow": 5.48, "red": 6.29},
    "b6": {"green": 1.42, "yellow": 3.65, "red": 5.15},
    "b10": {"green": 1.50, "yellow": 4.33, "red": 5.08},
}
"""Median PGA (m/s^2) of bench/assess.py's three scenarios per building and tag
(``pga_m_s2`` in their ``bench_scenario.json``, 2026-12-15)."""

YELLOW_LIMIT = DEFAULT_DRIFT_LIMITS[STRUCTURE_TYPE]["yellow"]
"""The chain adds step 5b's error to a building's bands once its largest estimated story
drift reaches this (:func:`pipeline.uncertainty.with_restoration_error`); the split below is
what sets ``drift.restore_error_quantiles``."""

FS_HZ = 200.0
WINDOW_NOISE_M_S2 = 0.1
"""Noise sigma the shaking window is judged against (a phone's, seed Table 4-1)."""


def corner_hz(floor_acc: np.ndarray, window: integrate.ShakingWindow) -> float:
    """The chain's corner cap on these records: half the first mode, at most 0.5 Hz."""
    w = slice(window.start, window.end)
    f1 = integrate.first_mode_hz(floor_acc[w, 0], floor_acc[w, -1], FS_HZ)
    return min(integrate.CORNER_BOUNDS_HZ[1], 0.5 * f1)


def one_case(job: tuple[str, str, str, str]) -> list[dict]:
    """Worker: one building, record and intensity; a row per story."""
    key, record, tag, gm_dir = job
    doc = building_doc(ScenarioSpec(key, key, record, 0.0, 0))
    motion = read_ground_motion(Path(gm_dir) / "p695_far_field" / record)
    motion = motion.scaled(PGA_M_S2[key][tag] / motion.peak)
    ground = sim_scenario._prepare_ground_motion(motion, FS_HZ)
    response = building_model.simulate_building(
        building_model.building_from_json(doc), ground.values, FS_HZ
    )
    acc = response.floor_acc_m_s2
    window = integrate.shaking_window(acc, FS_HZ, noise_sigma_m_s2=WINDOW_NOISE_M_S2)
    corner = corner_hz(acc, window)
    heights = np.asarray(doc["story_heights_m"])
    hp = integrate.integrate_zupt(acc, FS_HZ, window, highpass_hz=corner)
    story = np.diff(hp.disp_m, axis=1)
    restored = shear.restore_low_band(
        story, np.diff(hp.vel_m_s, axis=1), acc[window.start : window.end], FS_HZ, corner
    )
    peak_hp = np.max(np.abs(story), axis=0) / heights
    peak = np.max(np.abs(restored.drift_m), axis=0) / heights
    rows = []
    for k in range(heights.size):
        if not restored.applied[k]:
            did = "not applied"
        else:
            did = "plastic" if restored.flow_intervals[k] > 0 else "elastic"
        rows.append(
            {
                "building": key,
                "record": record,
                "tag": tag,
                "story": k + 1,
                "corner_hz": round(corner, 4),
                "true_idr": float(response.peak_idr[k]),
                "highpassed_idr": float(peak_hp[k]),
                "restored_idr": float(peak[k]),
                "restoration": did,
                "apparent_ductility": float(restored.apparent_ductility[k]),
            }
        )
    return rows


def summary(rows: list[dict], field: str) -> dict:
    """Relative error of ``field`` against the truth: n, median, rms, 5 % and 95 % quantiles."""
    e = np.array([r[field] / r["true_idr"] - 1.0 for r in rows])
    if e.size == 0:
        return {"n": 0}
    return {
        "n": int(e.size),
        "median": float(np.median(e)),
        "rms": float(np.sqrt(np.mean(e**2))),
        "q05": float(np.quantile(e, 0.05)),
        "q95": float(np.quantile(e, 0.95)),
    }


def past_yellow(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """The stories of runs whose largest restored drift reaches :data:`YELLOW_LIMIT`, and
    the others: the chain's split, made on what it can see."""
    largest: dict[tuple, float] = {}
    for r in rows:
        case = (r["building"], r["record"], r["tag"])
        largest[case] = max(largest.get(case, 0.0), r["restored_idr"])
    past = [r for r in rows if largest[(r["building"], r["record"], r["tag"])] >= YELLOW_LIMIT]
    return past, [r for r in rows if r not in past]


def markdown(rows: list[dict], meta: dict) -> str:
    def pct(x: float) -> str:
        return f"{100 * x:+.1f} %"

    def line(label: str, sel: list[dict]) -> str:
        s, h = summary(sel, "restored_idr"), summary(sel, "highpassed_idr")
        if s["n"] == 0:
            return f"| {label} | 0 | | | | | |"
        return (
            f"| {label} | {s['n']} | {pct(s['median'])} | {100 * s['rms']:.1f} % | "
            f"{pct(s['q05'])} | {pct(s['q95'])} | {pct(h['median'])} / {100 * h['rms']:.1f} % |"
        )

    out = [
        "# Step 5b's own error: story shear restoration on perfect floor records",
        "",
        f"Command: `{meta['command']}`; {meta['cases']} runs (3 buildings x "
        f"{len(RECORDS)} records x 3 intensities), {len(rows)} stories, "
        f"{meta['wall_s']:.0f} s wall on {meta['machine']['nproc']} cores "
        f"({meta['machine']['cpu']}).",
        "",
        "Relative error of the restored story peak drift ratio against OpenSees (negative: "
        "under-estimated); the last column is the high-passed drift alone (median / rms). "
        "No phones: what is left is step 5's high-pass and step 5b's model.",
        "",
        "| stories | n | median | rms | 5 % | 95 % | high-passed only |",
        "|---|---|---|---|---|---|---|",
    ]
    for tag in ("green", "yellow", "red"):
        at = [r for r in rows if r["tag"] == tag]
        out.append(line(f"**{tag}** intensity, all", at))
        for did in ("plastic", "elastic", "not applied"):
            out.append(line(f"{tag}, {did}", [r for r in at if r["restoration"] == did]))
    out.append(line("**all**", rows))
    past, under = past_yellow(rows)
    out.append(line(f"**runs whose largest restored drift >= {YELLOW_LIMIT}** (the chain's "
                    "`drift.restore_error_quantiles`: its 5 % and 95 %)", past))  # fmt: skip
    out.append(line(f"runs whose largest restored drift < {YELLOW_LIMIT}", under))
    for key in BUILDINGS:
        out.append(line(f"{key}, yellow and red", [r for r in rows if r["building"] == key
                                                   and r["tag"] != "green"]))  # fmt: skip
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = parser.parse_args(argv)
    if args.processes < 1:
        raise SystemExit(f"--processes must be at least 1, got {args.processes}")
    for record in RECORDS:
        if not (args.ground_motions / "p695_far_field" / record).is_file():
            raise SystemExit(
                f"record {record} not found under {args.ground_motions}/p695_far_field"
            )
    jobs = [(k, r, t, str(args.ground_motions)) for k in BUILDINGS for r in RECORDS
            for t in ("green", "yellow", "red")]  # fmt: skip
    started = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(args.processes) as pool:
        rows = [row for case in pool.map(one_case, jobs) for row in case]
    meta = {
        "command": "python -m bench.restore_error",
        "cases": len(jobs),
        "wall_s": time.perf_counter() - started,
        "machine": machine(),
    }
    summaries = {
        f"{tag}/{did}": summary(
            [r for r in rows if r["tag"] == tag and r["restoration"] == did], "restored_idr"
        )
        for tag in ("green", "yellow", "red")
        for did in ("plastic", "elastic", "not applied")
    }
    past, under = past_yellow(rows)
    summaries["past_yellow"] = summary(past, "restored_idr")
    summaries["under_yellow"] = summary(under, "restored_idr")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "restore_error.json").write_text(
        json.dumps({"meta": meta, "summaries": summaries, "rows": rows}, indent=1) + "\n"
    )
    text = markdown(rows, meta)
    (args.out_dir / "restore_error.md").write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
