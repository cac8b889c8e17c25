"""Bench of the whole assessment: quaketag's chain against the conventional baseline.

1. A benchmark set of simulated buildings (:mod:`clients.sim.scenario`): 4-, 6-
   and 10-story steel moment frames (T1 = 0.8, 1.2, 1.9 s) shaken by FEMA P-695
   far-field records, each scaled so the TRUE largest story drift lands near
   0.4 % (green), 1.2 % (yellow) or 3 % (red). The scale comes from a quick
   building-only pre-pass (OpenSees at 200 Hz, a log-log secant on the scale);
   the tag reported as true is the one of the full simulation's truth. 3 to 5
   phones per floor in the simulator's default mix (five models, four
   surfaces, every fourth phone on a light table that may slide), clocks as
   the simulator draws them (not synchronised: 20 ms sd, one phone in ten up to
   +/- 1 s off), and in one scenario per building an intermediate floor
   without phones. The set is generated once, two processes at a time, and
   cached under ``bench/.cache/assess/`` per scenario, keyed by a hash of the
   scenario's definition, the simulator's source files and the record's bytes.
2. Every scenario is assessed by :func:`pipeline.chain.assess_folder` (quaketag)
   and :func:`pipeline.seedrepro.baseline.assess_baseline` (the analyst's conventional
   processing), and both are compared with ``truth/truth.json``: median
   relative |error| of story peak IDR (all estimated stories, and stories with
   at least 3 *sticking* phones on both of their floors), tag agreement, red
   buildings tagged green, stories reported unknown, and the improvement
   factor baseline / quaketag.
3. Timing: ``assess_folder`` on 4 stories x 5 Galaxy S7 per floor x 90 s at
   200 Hz (best of 3, nothing else running), and one banded MDTW of
   :func:`pipeline.seedrepro.dtw.dtw` against dtaidistance's C ``warping_path`` on the
   same two 12,000-sample phone records with the same band.

4. With ``--calibrated`` every phone is first calibrated the seed's way (§3.3.1):
   its six static positions are recorded by the simulator with the phone's own
   sensor errors, noise, anti-alias filter and quantisation
   (:func:`clients.sim.sensor.record_phone`, ``CALIBRATION_S`` each), fitted
   by :func:`pipeline.calibration.six_position_calibration`, and the result
   laid beside the phone's recording as ``<stem>.calibration.json`` (in
   ``bench/.cache/assess-calibrated/``, the recordings linked, not copied),
   which :func:`pipeline.io.read_folder` applies. The phones' uncalibrated
   scale errors (0.8-2.2 % per axis) are what this shows the cost of.

Run: ``.venv/bin/python -m bench.assess [--quick] [--regenerate] [--calibrated]
[--ground-motions DIR]`` (writes bench/results/assess.md, .json and .png).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import multiprocessing
import os
import platform
import shutil
import statistics
import subprocess
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import scipy
from scipy.signal.windows import tukey

from bench.paths import DEFAULT_GROUND_MOTIONS, REPO, RESULTS_DIR
from bench.slip_data import TEST_EVENTS as HELD_OUT_EVENTS  # the slip LSTM never saw these
from clients.sim import building as building_model
from clients.sim import scenario as sim_scenario
from clients.sim import sensor as sim_sensor
from clients.sim.groundmotion import GroundMotion, pad_quiet, read_ground_motion, resample
from pipeline import resample as pl_resample
from pipeline.io import read_folder
from pipeline.seedrepro import dtw as seed_dtw
from pipeline.seedrepro.baseline import assess_baseline
from pipeline.tagging import DEFAULT_DRIFT_LIMITS
from pipeline.units import STANDARD_GRAVITY_M_S2

CACHE_DIR = REPO / "bench" / ".cache" / "assess"
SIM_SOURCES = sorted((REPO / "clients" / "sim").glob("*.py"))
GENERATOR_VERSION = 1  # bump when this file changes how a scenario is generated

STRUCTURE_TYPE = "steel-moment-frame"
BUILDINGS: dict[str, tuple[int, float]] = {"b4": (4, 0.8), "b6": (6, 1.2), "b10": (10, 1.9)}
"""Building key -> (stories, first-mode period in s)."""
FIRST_STORY_M, TYPICAL_STORY_M = 4.57, 3.96

TARGET_IDR = {"green": 0.004, "yellow": 0.012, "red": 0.03}
"""Target true max peak IDR per intended tag (limits 0.007 / 0.025, CONTRACT §4)."""

RECORDS = (
    "RSN1111_KOBE_NIS000.txt",
    "RSN1116_KOBE_SHI000.txt",
    "RSN1148_KOCAELI_ARE000.txt",
    "RSN1158_KOCAELI_DZC180.txt",
    "RSN1602_DUZCE_BOL000.txt",
    "RSN174_IMPVALL.H_H-E11140.txt",
    "RSN1787_HECTOR_HEC000.txt",
    "RSN900_LANDERS_YER270.txt",
    "RSN953_NORTHR_MUL009.txt",
    "RSN960_NORTHR_LOS000.txt",
)
"""P-695 far-field records used (RSN169 DLT262, 100 s long, is left out to bound the runtime)."""

QUICK = ("b4-green-0", "b4-yellow-0", "b4-red-0", "b6-yellow-1", "b6-red-2")

STICKING_MAX_SLIP_FRACTION = 0.0
"""A phone *sticks* when its truth ``slip_fraction_vs_floor`` is exactly 0: it never
moved against its floor during the whole recording (the strict definition)."""
STICKING_LOOSE_MAX_SLIP_FRACTION = 0.005
"""The looser variant also reported: below 0.5 % of the recorded samples sliding."""
MIN_STICKING_PHONES = 3

PREPASS_FS_HZ = 200.0
PREPASS_TOLERANCE = 0.08
PREPASS_MAX_RUNS = 6

TIMING_SPEC_NAME = "timing-4x5"
TIMING_RECORD_S = 40.0  # 30 s before + 40 s + 20 s after = 90 s recorded
DTW_SAMPLES = 12_000
DTW_WINDOW_SAMPLES = 200  # 1 s at 200 Hz: clock offsets up to ~1 s


@dataclass(frozen=True)
class ScenarioSpec:
    """One benchmark building: which structure, record, intensity and phones."""

    name: str
    building: str
    record: str
    target_idr: float
    phones_per_floor: int
    skip_floors: tuple[int, ...] = ()
    seed: int = 0
    model: str | None = None  # None: the simulator's default mix; else every phone is this
    record_s: float | None = None  # keep only the first record_s seconds of the record

    @property
    def intended_tag(self) -> str:
        return min(TARGET_IDR, key=lambda t: abs(math.log(TARGET_IDR[t] / self.target_idr)))


def full_scenarios() -> list[ScenarioSpec]:
    """3 buildings x 3 intensities x 3 records = 27 scenarios."""
    specs = []
    for bi, (key, (n, _)) in enumerate(BUILDINGS.items()):
        for ti, (tag, target) in enumerate(TARGET_IDR.items()):
            for rep in range(3):
                specs.append(
                    ScenarioSpec(
                        name=f"{key}-{tag}-{rep}",
                        building=key,
                        record=RECORDS[(bi + 3 * ti + rep) % len(RECORDS)],
                        target_idr=target,
                        phones_per_floor=(3, 4, 5)[(ti + rep) % 3],
                        skip_floors=(n // 2,) if (tag == "yellow" and rep == 0) else (),
                        seed=len(specs),
                    )
                )
    return specs


def timing_spec() -> ScenarioSpec:
    return ScenarioSpec(
        name=TIMING_SPEC_NAME,
        building="b4",
        record="RSN1111_KOBE_NIS000.txt",
        target_idr=TARGET_IDR["yellow"],
        phones_per_floor=5,
        seed=1000,
        model="galaxy-s7",
        record_s=TIMING_RECORD_S,
    )


def building_doc(spec: ScenarioSpec) -> dict:
    n, period_s = BUILDINGS[spec.building]
    return {
        "building_id": spec.name,
        "name": f"bench {n}-story steel moment frame",
        "story_heights_m": [FIRST_STORY_M] + [TYPICAL_STORY_M] * (n - 1),
        "structure_type": STRUCTURE_TYPE,
        "first_period_s": period_s,
    }


def load_motion(spec: ScenarioSpec, gm_dir: Path) -> GroundMotion:
    motion = read_ground_motion(gm_dir / "p695_far_field" / spec.record)
    if spec.record_s is not None:
        keep = round(spec.record_s / motion.dt_s)
        motion = GroundMotion(motion.name, motion.dt_s, motion.values[:keep], motion.quantity)
    return motion


def phones_for(spec: ScenarioSpec) -> list[sim_scenario.PhoneSpec]:
    n, _ = BUILDINGS[spec.building]
    if spec.model is None:
        return sim_scenario.default_phones(n, spec.phones_per_floor, skip_floors=spec.skip_floors)
    return [
        sim_scenario.PhoneSpec(floor=f, model=spec.model)
        for f in range(n + 1)
        if f not in spec.skip_floors
        for _ in range(spec.phones_per_floor)
    ]


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def cache_key(spec: ScenarioSpec, gm_dir: Path) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(asdict(spec), sort_keys=True).encode())
    h.update(f"generator {GENERATOR_VERSION} prepass {PREPASS_FS_HZ} {PREPASS_TOLERANCE}".encode())
    for path in SIM_SOURCES:
        h.update(path.name.encode() + _file_digest(path).encode())
    h.update(_file_digest(gm_dir / "p695_far_field" / spec.record).encode())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- generation


def _prepass_ground(motion: GroundMotion) -> np.ndarray:
    """The record as the scenario generator prepares it (taper, quiet padding), at 200 Hz."""
    taper = tukey(motion.values.size, alpha=min(1.0, 2.0 / motion.duration_s))
    tapered = GroundMotion(motion.name, motion.dt_s, motion.values * taper, motion.quantity)
    padded = pad_quiet(
        tapered, before_s=sim_scenario.PRE_EVENT_S, after_s=sim_scenario.POST_EVENT_S
    )
    return resample(padded, PREPASS_FS_HZ).values


def secant_scale(max_idr_at, target_idr: float) -> tuple[float, list]:
    """Scale factor whose max peak IDR ``max_idr_at(scale)`` is within 8 % of the target.

    A secant on log(IDR) against log(scale), starting from the elastic slope 1, at most
    ``PREPASS_MAX_RUNS`` evaluations. Returns the best scale and the (scale, max IDR) pairs
    tried.
    """
    tried: list[tuple[float, float]] = []
    scale, slope = 1.0, 1.0
    for _ in range(PREPASS_MAX_RUNS):
        idr = max_idr_at(scale)
        tried.append((scale, idr))
        if abs(idr / target_idr - 1.0) <= PREPASS_TOLERANCE:
            break
        if len(tried) >= 2:
            (s0, d0), (s1, d1) = tried[-2], tried[-1]
            if s0 != s1 and d0 != d1:
                slope = float(np.clip(math.log(d1 / d0) / math.log(s1 / s0), 0.5, 3.0))
        scale *= (target_idr / idr) ** (1.0 / slope)
    best = min(tried, key=lambda p: abs(math.log(p[1] / target_idr)))
    return best[0], tried


def find_scale(motion: GroundMotion, doc: dict, target_idr: float) -> tuple[float, list]:
    """Scale factor whose building-only max peak IDR is within 8 % of the target
    (:func:`secant_scale` on the building alone at 200 Hz).

    Returns the scale and the (scale, max IDR) pairs tried.
    """
    structure = building_model.building_from_json(doc)
    ground = _prepass_ground(motion)
    return secant_scale(
        lambda scale: (
            building_model.simulate_building(structure, ground * scale, PREPASS_FS_HZ).max_peak_idr
        ),
        target_idr,
    )


def generate_one(job: tuple[ScenarioSpec, str, str]) -> dict:
    """Worker: pre-pass, simulate and write one scenario into the cache (atomic rename)."""
    spec, gm_dir, folder = job
    out = Path(folder)
    started = time.perf_counter()
    motion = load_motion(spec, Path(gm_dir))
    doc = building_doc(spec)
    scale, tried = find_scale(motion, doc, spec.target_idr)
    scen = sim_scenario.simulate_scenario(
        motion.scaled(scale), doc, phones_for(spec), seed=spec.seed
    )
    meta = {
        "spec": asdict(spec),
        "scale": scale,
        "prepass": [{"scale": s, "max_peak_idr": d} for s, d in tried],
        "pga_m_s2": motion.peak * scale,
        "generation_s": round(time.perf_counter() - started, 1),
    }
    write_cached(scen, out, meta)
    return {"name": spec.name, "generation_s": meta["generation_s"]}


def write_cached(scen: sim_scenario.Scenario, out: Path, meta: dict) -> None:
    """Write a scenario and its ``bench_scenario.json`` into ``out`` (atomic rename: a folder
    with ``bench_scenario.json`` is always complete)."""
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    sim_scenario.write_scenario(scen, tmp)
    (tmp / "bench_scenario.json").write_text(json.dumps(meta, indent=2) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)


CALIBRATION_S = 10.0
"""Seconds the simulated phone lies still in each of the six calibration positions."""

CALIBRATED_CACHE_DIR = REPO / "bench" / ".cache" / "assess-calibrated"


def six_position_sidecar(device: dict, seed: int) -> dict:
    """The calibration document of one simulated phone (its truth entry ``device``).

    The phone's six static recordings, simulated with its own sensor errors (the truth's
    ``sensor.sensor_errors``) and its model's noise, filter and quantisation, fitted by
    :func:`pipeline.calibration.six_position_calibration`.
    """
    from pipeline.calibration import POSITIONS, six_position_calibration

    errors = sim_sensor.SensorErrors(
        scale=np.array(device["sensor"]["sensor_errors"]["scale"]),
        bias_m_s2=np.array(device["sensor"]["sensor_errors"]["bias_m_s2"]),
    )
    model = sim_sensor.phone_model(device["model"])
    fs = sim_scenario.FS_SIM_HZ
    t = np.arange(round(CALIBRATION_S * fs)) / fs
    rng = np.random.default_rng(seed)
    recordings = {}
    for k, position in enumerate(POSITIONS):
        force = np.zeros((t.size, 3))
        force[:, k // 2] = STANDARD_GRAVITY_M_S2 if k % 2 == 0 else -STANDARD_GRAVITY_M_S2
        rec = sim_sensor.record_phone(
            t, force, fs, model, rng, start_epoch_s=0.0, errors=errors,
            timing=sim_sensor.TimingModel.ideal(),
        )  # fmt: skip
        recordings[position] = rec.acc_m_s2[round(0.5 * model.rate_hz) :]  # filter settled
    return six_position_calibration(recordings).to_dict()


def calibrated_copy(folder: Path) -> Path:
    """``folder`` with a six-position calibration beside every phone (module docstring, 4)."""
    out = CALIBRATED_CACHE_DIR / folder.name
    if (out / "bench_scenario.json").exists():
        return out
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for item in folder.iterdir():
        (tmp / item.name).symlink_to(item.resolve())
    truth = json.loads((folder / "truth" / "truth.json").read_text())
    for index, device in enumerate(truth["devices"]):
        doc = six_position_sidecar(device, seed=truth["seed"] * 1000 + index)
        (tmp / f"{device['device_id']}.calibration.json").write_text(json.dumps(doc) + "\n")
    (tmp / "bench_scenario.json").unlink()
    shutil.copy(folder / "bench_scenario.json", tmp / "bench_scenario.json")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def ensure_generated(
    specs: list[ScenarioSpec],
    gm_dir: Path,
    *,
    regenerate: bool,
    processes: int,
    cache_dir: Path | None = None,
    key=cache_key,
    worker=generate_one,
) -> dict[str, Path]:
    """Cache folders of every spec, generating the missing ones in ``processes`` workers.

    ``cache_dir`` (default ``CACHE_DIR``), ``key(spec, gm_dir)`` and ``worker((spec, gm_dir,
    folder))`` (a module-level function: the workers are spawned) let another bench keep its
    own scenarios the same way (bench/assess2d.py).
    """
    cache_dir = CACHE_DIR if cache_dir is None else cache_dir
    folders = {s.name: cache_dir / f"{s.name}-{key(s, gm_dir)}" for s in specs}
    todo = [
        s for s in specs if regenerate or not (folders[s.name] / "bench_scenario.json").is_file()
    ]
    if todo:
        cache_dir.mkdir(parents=True, exist_ok=True)
        print(f"generating {len(todo)} scenario(s) with {processes} process(es) ...", flush=True)
        jobs = [(s, str(gm_dir), str(folders[s.name])) for s in todo]
        started = time.perf_counter()
        with _pool(processes) as pool:
            for done in pool.imap_unordered(worker, jobs):
                print(f"  {done['name']}: {done['generation_s']:.0f} s", flush=True)
        print(f"generated in {time.perf_counter() - started:.0f} s", flush=True)
    return folders


def _pool(processes: int):
    # Spawned workers (not forked): OpenSees keeps global state per process.
    # One BLAS thread each, so two workers share the two cores instead of fighting;
    # the variables are set only while the workers start (nproc reads OMP_NUM_THREADS).
    saved = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        return multiprocessing.get_context("spawn").Pool(processes)
    finally:
        os.environ.clear()
        os.environ.update(saved)


# ----------------------------------------------------------------------------- assessment


def _slim(result: dict) -> dict:
    """What the comparison needs from a result (its provenance is large)."""
    prov = result.get("provenance") or {}
    return {
        "tag": result["tag"],
        "max_peak_idr": result["max_peak_idr"],
        "stories": result["stories"],
        "floors": [
            {
                "floor": f["floor"],
                "devices_used": len(f["devices_used"]),
                "devices_rejected": [r["reason"][:80] for r in f["devices_rejected"]],
                "peak_displacement_m": f["peak_displacement_m"],
            }
            for f in result["floors"]
        ],
        "tag_reason": prov.get("tag_reason"),
    }


def assess_one(job: tuple[str, list[str], dict]) -> dict:
    """Worker: quaketag's chain (once per slip method, the first is the headline; ``config``
    overrides merged into each) and the baseline on one folder, with wall times."""
    from pipeline.chain import assess_folder

    folder, slip_methods, config = job
    out: dict = {"folder": folder}
    for k, method in enumerate(slip_methods):
        key = "quaketag" if k == 0 else f"quaketag:{method}"
        overrides = copy.deepcopy(config)
        overrides.setdefault("slip", {})["method"] = method
        started = time.perf_counter()
        try:
            out[key] = _slim(assess_folder(folder, overrides))
        except Exception as exc:  # a chain bug must not stop the bench: report it
            out[key] = {"error": f"{type(exc).__name__}: {exc}"}
            out[f"{key}_traceback"] = traceback.format_exc(limit=6)
        out[f"{key}_s"] = time.perf_counter() - started
    started = time.perf_counter()
    out["baseline"] = _slim(assess_baseline(read_folder(folder)))
    out["baseline_s"] = time.perf_counter() - started
    return out


def sticking_counts(truth: dict, max_slip: float) -> dict[int, int]:
    """Floor -> number of phones whose truth slip fraction vs the floor is 0 or < max_slip."""
    counts: dict[int, int] = {}
    for d in truth["devices"]:
        slip = d["slip_fraction_vs_floor"]
        if slip == 0 or slip < max_slip:
            counts[d["floor"]] = counts.get(d["floor"], 0) + 1
    return counts


def sticking_stories(truth: dict, max_slip: float) -> set[int]:
    counts = sticking_counts(truth, max_slip)
    return {
        s["story"]
        for s in truth["stories"]
        if min(counts.get(s["story"] - 1, 0), counts.get(s["story"], 0)) >= MIN_STICKING_PHONES
    }


def story_errors(result: dict, truth: dict) -> dict[int, float]:
    """Story -> relative |error| of peak IDR, for the stories the result estimated."""
    if "error" in result:
        return {}
    true = {s["story"]: s["peak_idr"] for s in truth["stories"]}
    return {
        s["story"]: abs(s["peak_idr"] - true[s["story"]]) / true[s["story"]]
        for s in result["stories"]
        if s["peak_idr"] is not None
    }


def _median(values) -> float:
    values = list(values)
    return statistics.median(values) if values else math.nan


def band_hits(result: dict, truth: dict) -> tuple[int, int]:
    """(stories whose 90 % band holds the true peak IDR, stories with a band)."""
    if "error" in result:
        return 0, 0
    true = {s["story"]: s["peak_idr"] for s in truth["stories"]}
    banded = [s for s in result["stories"] if "peak_idr_low" in s and "peak_idr_high" in s]
    hits = sum(s["peak_idr_low"] <= true[s["story"]] <= s["peak_idr_high"] for s in banded)
    return hits, len(banded)


def score(result: dict, truth: dict) -> dict:
    errors = story_errors(result, truth)
    hits, banded = band_hits(result, truth)
    strict = sticking_stories(truth, STICKING_MAX_SLIP_FRACTION)
    loose = sticking_stories(truth, STICKING_LOOSE_MAX_SLIP_FRACTION)
    tag = result.get("tag", "error")
    return {
        "tag": tag,
        "errors": errors,
        "median": _median(errors.values()),
        "median_sticking": _median(e for k, e in errors.items() if k in strict),
        "n_sticking": len(strict & set(errors)),
        "median_sticking_loose": _median(e for k, e in errors.items() if k in loose),
        "tag_ok": tag == truth["tag"],
        "red_to_green": truth["tag"] == "red" and tag == "green",
        "unknown_stories": len(truth["stories"]) - len(errors),
        "band_hits": hits,
        "band_n": banded,
    }


# ----------------------------------------------------------------------------- timing


def time_assess(folder: Path, repeats: int = 3) -> dict:
    from pipeline.chain import assess_folder

    chain_s, base_s, result = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            result = assess_folder(folder)
        except Exception as exc:
            result = {"error": f"{type(exc).__name__}: {exc}"}
        chain_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        assess_baseline(read_folder(folder))
        base_s.append(time.perf_counter() - t0)
    return {"assess_folder_s": chain_s, "baseline_s": base_s, "result": result}


def dtw_inputs(folder: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """x of two top-floor phones, each resampled on its own clock at 200 Hz, 12,000 samples."""
    reading = read_folder(folder)
    top = max(r.metadata.floor for r in reading.recordings)
    recs = [r for r in reading.recordings if r.metadata.floor == top][:2]
    out = []
    for rec in recs:
        clean = pl_resample.clean_stamps(rec.time_s, rec.metadata.nominal_rate_hz)
        t = clean.time_s - clean.time_s[0]
        uni = pl_resample.resample_uniform(t, np.asarray(rec.acc_m_s2)[clean.kept, 0], 200.0)
        x = np.asarray(uni.acc_m_s2, dtype=float)
        ok = np.isfinite(x)
        x = np.interp(np.arange(x.size), np.flatnonzero(ok), x[ok])  # dtaidistance takes no NaN
        start = round(15.0 * 200.0)  # from 15 s: pre-event noise, the shaking, the coda
        out.append(np.ascontiguousarray(x[start : start + DTW_SAMPLES] - x.mean()))
    return out[0], out[1], [r.device_id for r in recs]


def time_dtw(x: np.ndarray, y: np.ndarray, repeats: int = 3) -> dict:
    from dtaidistance import dtw as dtai_dtw

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    w = DTW_WINDOW_SAMPLES
    out = {
        "mdtw_s": best(lambda: seed_dtw.dtw(x, y, method="mdtw", window_samples=w)),
        "dtw_s": best(lambda: seed_dtw.dtw(x, y, method="dtw", window_samples=w)),
        # dtaidistance's band is |i - j| < window: window = w + 1 is our |i - j| <= w.
        "dtaidistance_s": best(lambda: dtai_dtw.warping_path(x, y, window=w + 1, use_c=True)),
    }
    ours = seed_dtw.dtw(x, y, method="dtw", window_samples=w)
    theirs = np.asarray(
        dtai_dtw.warping_path(x, y, window=w + 1, use_c=True, inner_dist="euclidean")
    )
    out["path_len"] = {"pipeline_dtw": int(ours.i.size), "dtaidistance": int(theirs.shape[0])}
    # Same cost (|x - y|), same band: the optimal cumulative costs must agree.
    out["path_cost"] = {
        "pipeline_dtw": float(np.sum(np.abs(x[ours.i] - y[ours.j]))),
        "dtaidistance_distance": float(
            dtai_dtw.distance(x, y, window=w + 1, use_c=True, inner_dist="euclidean")
        ),
        "dtaidistance_path": float(np.sum(np.abs(x[theirs[:, 0]] - y[theirs[:, 1]]))),
    }
    return out


# ----------------------------------------------------------------------------- report


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    except OSError:
        nproc = str(os.cpu_count())
    try:
        import dtaidistance

        dtai = dtaidistance.__version__
    except ImportError:
        dtai = "not installed"
    return {
        "nproc": nproc,
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "dtaidistance": dtai,
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }


def _pct(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{100 * x:.1f} %"


def _factor(base: float, ours: float) -> str:
    if math.isnan(base) or math.isnan(ours):
        return "n/a"
    return "inf" if ours == 0 else f"{base / ours:.1f}x"


def overall(rows: list[dict], method: str) -> dict:
    errs, sticking, loose = [], [], []
    for r in rows:
        s = r[method]
        strict = sticking_stories(r["truth"], STICKING_MAX_SLIP_FRACTION)
        lset = sticking_stories(r["truth"], STICKING_LOOSE_MAX_SLIP_FRACTION)
        for k, e in s["errors"].items():
            errs.append(e)
            if k in strict:
                sticking.append(e)
            if k in lset:
                loose.append(e)
    n = len(rows)
    n_banded = sum(r[method]["band_n"] for r in rows)
    return {
        "median": _median(errs),
        "n_stories": len(errs),
        "median_sticking": _median(sticking),
        "n_sticking": len(sticking),
        "median_sticking_loose": _median(loose),
        "n_sticking_loose": len(loose),
        "tag_agreement": sum(r[method]["tag_ok"] for r in rows) / n if n else math.nan,
        "red_to_green": sum(r[method]["red_to_green"] for r in rows),
        "unknown_stories": sum(r[method]["unknown_stories"] for r in rows),
        "unknown_tags": sum(r[method]["tag"] == "unknown" for r in rows),
        "errors_raised": sum(r[method]["tag"] == "error" for r in rows),
        "band_coverage": (
            sum(r[method]["band_hits"] for r in rows) / n_banded if n_banded else math.nan
        ),
        "n_banded": n_banded,
    }


def common_factor(rows: list[dict], stories_of) -> tuple[float, float, int]:
    """Median errors of baseline and quaketag over the stories BOTH estimated."""
    q, b = [], []
    for r in rows:
        keep = stories_of(r) & set(r["quaketag"]["errors"]) & set(r["baseline"]["errors"])
        q += [r["quaketag"]["errors"][k] for k in keep]
        b += [r["baseline"]["errors"][k] for k in keep]
    return _median(b), _median(q), len(q)


def slip_method_table(totals: dict, rows: list[dict]) -> list[str]:
    """The chain with each slip method's masks in step 3 (issue 4's "effect on the chain")."""
    n_held = sum(r["spec"]["record"].split("_")[1] in HELD_OUT_EVENTS for r in rows)
    lines = [
        "",
        "## Slip masks in the chain",
        "",
        "The same scenarios assessed with each slip method in step 3 (`--slip-methods`). "
        f"'held out': the {n_held} scenarios whose record is from an earthquake the LSTM never "
        f"trained on ({', '.join(HELD_OUT_EVENTS)}; `bench/slip_data.py`); the other records "
        "were among its training ground motions (in other buildings, with other phones).",
        "",
        "| slip method | scenarios | median rel. IDR error | sticking stories | tag agreement "
        "| red -> green |",
        "|---|---|---|---|---|---|",
    ]
    for label, group in (("all", "slip_methods"), ("held out", "slip_methods_held_out")):
        for method, t in totals[group].items():
            n = len(rows) if label == "all" else n_held
            lines.append(
                f"| {method} ({label}) | {n} | {_pct(t['median'])} (n={t['n_stories']}) | "
                f"{_pct(t['median_sticking'])} (n={t['n_sticking']}) | "
                f"{_pct(t['tag_agreement'])} | {t['red_to_green']} |"
            )
    return lines


def markdown(rows, totals, timing, dtw_t, mach, args, runtime) -> str:
    q, b = totals["quaketag"], totals["baseline"]
    fb_all, fq_all, n_all = common_factor(
        rows, lambda r: {s["story"] for s in r["truth"]["stories"]}
    )
    fb_st, fq_st, n_st = common_factor(
        rows, lambda r: sticking_stories(r["truth"], STICKING_MAX_SLIP_FRACTION)
    )
    true_tags = [r["truth"]["tag"] for r in rows]
    cmd = "python -m bench.assess" + (" --quick" if args.quick else "")
    if args.calibrated:
        cmd += " --calibrated"
    if args.config:
        cmd += f" --config '{json.dumps(args.config)}'"
    if args.slip_methods != "lstm,kcof":
        cmd += f" --slip-methods {args.slip_methods}"
    if args.out_dir.resolve() != RESULTS_DIR.resolve():
        out = args.out_dir.resolve()
        cmd += f" --out-dir {out.relative_to(REPO) if out.is_relative_to(REPO) else out}"
    lines = [
        "# Assessment benchmark: quaketag vs the conventional baseline",
        "",
        f"Command: `.venv/bin/{cmd}`. Machine: {mach['nproc']} CPUs ({mach['cpu']}), "
        f"Python {mach['python']}, numpy {mach['numpy']}, scipy {mach['scipy']}, "
        f"dtaidistance {mach['dtaidistance']}; 1-min load average {mach['loadavg_1min']} when "
        "the bench started (other jobs on the machine slow every timing here). Bench wall time "
        f"{runtime['total_s']:.0f} s "
        f"(generation {runtime['generation_s']:.0f} s, 0 when cached; assessing "
        f"{runtime['assess_s']:.0f} s, two scenarios at a time).",
        "",
        f"{len(rows)} scenarios ({'quick subset' if args.quick else 'full set'}); true tags: "
        + ", ".join(f"{t} {true_tags.count(t)}" for t in ("green", "yellow", "red"))
        + ". Buildings: "
        + ", ".join(f"{n}-story T1 = {p} s" for n, p in BUILDINGS.values())
        + " steel moment frames (OpenSees shear buildings), FEMA P-695 far-field records scaled "
        "to a target true max drift (0.4 / 1.2 / 3 %) by a building-only pre-pass; default phone "
        "mix (5 models, 4 surfaces, every 4th phone on a light table), 3-5 phones per floor, "
        "the simulator's unsynchronised clocks, one scenario per building with an empty "
        "intermediate floor.",
        "",
        "Baseline (`pipeline.seedrepro.baseline`): per floor, every phone on its own stamps "
        "(no clock correction) on one 200 Hz epoch grid, each less its mean, averaged; mean "
        "removed, acausal 4th-order Butterworth high-pass at 0.1 Hz (sosfiltfilt), "
        "cumulative-trapezoid double integration; floors without phones give unknown stories.",
        "",
        "Error = |estimated - true| / true story peak IDR, over the stories a method estimated "
        "(unknown stories are counted apart). *Sticking* stories: at least "
        f"{MIN_STICKING_PHONES} phones on each of the story's two floors whose truth "
        "`slip_fraction_vs_floor` is exactly 0 (never moved against the floor in the whole "
        "recording); the looser variant allows < 0.5 % of samples sliding. Tag agreement counts "
        "`unknown` (and a chain error) as a disagreement.",
        "",
        "## Overall",
        "",
        "| | quaketag | baseline | target |",
        "|---|---|---|---|",
        f"| median rel. IDR error, all estimated stories | {_pct(q['median'])} (n={q['n_stories']})"
        f" | {_pct(b['median'])} (n={b['n_stories']}) | |",
        f"| median rel. IDR error, sticking stories | {_pct(q['median_sticking'])} "
        f"(n={q['n_sticking']}) | {_pct(b['median_sticking'])} (n={b['n_sticking']}) | <= 5 % |",
        f"| same, sticking < 0.5 % | {_pct(q['median_sticking_loose'])} "
        f"(n={q['n_sticking_loose']}) | {_pct(b['median_sticking_loose'])} "
        f"(n={b['n_sticking_loose']}) | |",
        f"| 90 % band holds the true peak IDR | {_pct(q['band_coverage'])} "
        f"(n={q['n_banded']}) | no band | 90 % |",
        f"| tag agreement | {_pct(q['tag_agreement'])} | {_pct(b['tag_agreement'])} | >= 95 % |",
        f"| red buildings tagged green | {q['red_to_green']} | {b['red_to_green']} | 0 |",
        f"| stories reported unknown | {q['unknown_stories']} | {b['unknown_stories']} | |",
        f"| buildings tagged unknown | {q['unknown_tags']} | {b['unknown_tags']} | |",
        f"| scenarios where the method raised | {q['errors_raised']} | {b['errors_raised']} | 0 |",
        "",
        "Improvement factor (baseline median error / quaketag median error, over the stories "
        f"both estimated; target >= 5x): all stories {_factor(fb_all, fq_all)} "
        f"({_pct(fb_all)} vs {_pct(fq_all)}, n={n_all}); sticking stories "
        f"{_factor(fb_st, fq_st)} ({_pct(fb_st)} vs {_pct(fq_st)}, n={n_st}).",
        "",
        "## Per scenario",
        "",
        "med = median rel. error over estimated stories; stick = the same over sticking stories "
        "(their count in brackets); unk = stories unknown; times are wall seconds with two "
        "scenarios running at once.",
        "",
        "| scenario | record | scale | PGA g | phones | empty floor | true tag (max IDR) | "
        "qt tag | qt med | qt stick | qt unk | bl tag | bl med | bl stick | bl unk | qt s | bl s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        spec, tr, qs, bs = r["spec"], r["truth"], r["quaketag"], r["baseline"]
        lines.append(
            f"| {spec['name']} | {spec['record'].split('_', 1)[1].rsplit('.', 1)[0]} | "
            f"{r['scale']:.2f} | {r['pga_m_s2'] / 9.80665:.2f} | "
            f"{len(tr['devices'])} ({spec['phones_per_floor']}/fl) | "
            f"{','.join(map(str, spec['skip_floors'])) or '-'} | "
            f"{tr['tag']} ({tr['max_peak_idr']:.4f}) | {qs['tag']} | {_pct(qs['median'])} | "
            f"{_pct(qs['median_sticking'])} ({qs['n_sticking']}) | {qs['unknown_stories']} | "
            f"{bs['tag']} | {_pct(bs['median'])} | {_pct(bs['median_sticking'])} "
            f"({bs['n_sticking']}) | {bs['unknown_stories']} | {r['quaketag_s']:.1f} | "
            f"{r['baseline_s']:.1f} |"
        )
    errors = [r for r in rows if "error" in r["quaketag_raw"]]
    if errors:
        lines += ["", "Chain errors:", ""]
        lines += [f"- {r['spec']['name']}: {r['quaketag_raw']['error'][:300]}" for r in errors]
    lines += slip_method_table(totals, rows)
    lines += ["", "## Timing", ""]
    if timing is not None:
        ts = timing["assess_folder_s"]
        res = timing["result"]
        lines += [
            "`assess_folder` on 4 stories x 5 Galaxy S7 per floor (25 phones) x 90 s at 200 Hz "
            f"(Kobe NIS000, first {TIMING_RECORD_S:.0f} s, scaled to ~1.2 % drift), in this "
            "process with nothing else running; reading the folder included.",
            "",
            "| | best of 3, s | all runs, s | target |",
            "|---|---|---|---|",
            f"| quaketag `assess_folder` | {min(ts):.2f} | "
            + ", ".join(f"{t:.2f}" for t in ts)
            + " | <= 5 s |",
            f"| baseline (read + assess) | {min(timing['baseline_s']):.2f} | "
            + ", ".join(f"{t:.2f}" for t in timing["baseline_s"])
            + " | |",
            "",
            f"(quaketag's answer there: tag {res.get('tag', res.get('error'))}, max peak IDR "
            f"{res.get('max_peak_idr')}; truth {timing['truth_tag']} "
            f"{timing['truth_max_idr']:.4f}.)",
        ]
    if dtw_t is not None:
        lines += [
            "",
            f"One banded DTW on two {DTW_SAMPLES:,}-sample records (x of two top-floor phones of "
            f"the timing scenario: {', '.join(dtw_t['devices'])}, each resampled on its own "
            f"clock at 200 Hz, 15-75 s), band |i - j| <= {DTW_WINDOW_SAMPLES} (dtaidistance "
            f"`window={DTW_WINDOW_SAMPLES + 1}`, its band being |i - j| < window), best of 3:",
            "",
            "| implementation | local cost | s |",
            "|---|---|---|",
            '| `pipeline.seedrepro.dtw.dtw(method="mdtw")` (numba) | MDTW | '
            f"{dtw_t['mdtw_s']:.2f} |",
            '| `pipeline.seedrepro.dtw.dtw(method="dtw")` (numba) | abs diff | '
            f"{dtw_t['dtw_s']:.2f} |",
            f"| `dtaidistance.dtw.warping_path(use_c=True)` {mach['dtaidistance']} | squared "
            f"diff | {dtw_t['dtaidistance_s']:.3f} |",
            "",
            f"MDTW / dtaidistance: {dtw_t['mdtw_s'] / dtw_t['dtaidistance_s']:.0f}x. Check "
            'with the same cost (|x - y|, dtaidistance `inner_dist="euclidean"`): optimal cost '
            f"{dtw_t['path_cost']['pipeline_dtw']:.4f} along pipeline's path vs "
            f"{dtw_t['path_cost']['dtaidistance_distance']:.4f} from `dtaidistance.dtw.distance`"
            "; the path `warping_path` returns sums to "
            f"{dtw_t['path_cost']['dtaidistance_path']:.4f} (path lengths "
            f"{dtw_t['path_len']['pipeline_dtw']} vs {dtw_t['path_len']['dtaidistance']}): its "
            "back-tracking is not exactly optimal, as a brute-force DP on small inputs also shows.",
        ]
    lines.append("")
    return "\n".join(lines)


def plot(rows, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharex=True, sharey=True)
    limits = DEFAULT_DRIFT_LIMITS[STRUCTURE_TYPE]
    for ax, method in zip(axes, ("quaketag", "baseline"), strict=True):
        for r in rows:
            true = {s["story"]: s["peak_idr"] for s in r["truth"]["stories"]}
            strict = sticking_stories(r["truth"], STICKING_MAX_SLIP_FRACTION)
            for s in r[method + "_raw"].get("stories", []):
                if s["peak_idr"] is None:
                    continue
                colour = "tab:blue" if s["story"] in strict else "tab:orange"
                marker = "o" if s.get("source") == "measured" else "^"
                ax.scatter(
                    true[s["story"]], max(s["peak_idr"], 1e-5), s=14, c=colour, marker=marker
                )
        span = np.array([1e-4, 0.3])
        ax.plot(span, span, "k-", lw=0.8)
        ax.fill_between(span, span * 0.95, span * 1.05, color="0.85", zorder=0)
        for v in limits.values():
            ax.axvline(v, color="0.6", ls=":", lw=0.8)
            ax.axhline(v, color="0.6", ls=":", lw=0.8)
        ax.set(xscale="log", yscale="log", xlim=(5e-4, 0.1), ylim=(1e-4, 0.3))
        ax.set_xlabel("true story peak IDR")
        ax.set_title(f"{method} (blue: sticking story, o measured, ^ interpolated)", fontsize=9)
    axes[0].set_ylabel("estimated story peak IDR")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"only {len(QUICK)} scenarios")
    parser.add_argument("--regenerate", action="store_true", help="ignore the cache")
    parser.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate every phone by the six-position method first (module docstring, 4)",
    )
    parser.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    parser.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument(
        "--slip-methods",
        default="lstm,kcof",
        help="comma-separated slip methods for the chain's step 3; the first is the headline, "
        "the others are compared in their own table",
    )
    parser.add_argument(
        "--config",
        type=json.loads,
        default={},
        help="chain config overrides (JSON) merged into every run, e.g. "
        '\'{"drift": {"height_filter": true}}\'',
    )
    args = parser.parse_args(argv)
    if not isinstance(args.config, dict):
        raise ValueError(f"--config must be a JSON object of chain steps, got {args.config!r}")
    slip_methods = [m.strip() for m in args.slip_methods.split(",") if m.strip()]
    if not slip_methods:
        raise ValueError("--slip-methods names no method")
    gm_dir = args.ground_motions.resolve()
    if not (gm_dir / "p695_far_field").is_dir():
        raise ValueError(f"--ground-motions {gm_dir} has no p695_far_field/ folder")
    if args.processes < 1:
        raise ValueError(f"--processes must be >= 1, got {args.processes}")
    started = time.perf_counter()
    mach = machine()

    specs = full_scenarios()
    if args.quick:
        specs = [s for s in specs if s.name in QUICK]
    t_spec = timing_spec()
    t0 = time.perf_counter()
    folders = ensure_generated(
        [*specs, t_spec], gm_dir, regenerate=args.regenerate, processes=args.processes
    )
    if args.calibrated:
        folders = {name: calibrated_copy(path) for name, path in folders.items()}
    generation_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    print(f"assessing {len(specs)} scenario(s) ...", flush=True)
    with _pool(args.processes) as pool:
        jobs = [(str(folders[s.name]), slip_methods, args.config) for s in specs]
        assessed = pool.map(assess_one, jobs)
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
                "truth": truth,
                "quaketag": score(a["quaketag"], truth),
                "baseline": score(a["baseline"], truth),
                "quaketag_raw": a["quaketag"],
                "baseline_raw": a["baseline"],
                "quaketag_s": a["quaketag_s"],
                "baseline_s": a["baseline_s"],
                "quaketag_traceback": a.get("quaketag_traceback"),
            }
        )
        for method in slip_methods[1:]:
            rows[-1][f"quaketag:{method}"] = score(a[f"quaketag:{method}"], truth)
    totals = {m: overall(rows, m) for m in ("quaketag", "baseline")}
    totals["slip_methods"] = {slip_methods[0]: totals["quaketag"]} | {
        m: overall(rows, f"quaketag:{m}") for m in slip_methods[1:]
    }
    held_out = [r for r in rows if r["spec"]["record"].split("_")[1] in HELD_OUT_EVENTS]
    totals["slip_methods_held_out"] = {
        m: overall(held_out, "quaketag" if k == 0 else f"quaketag:{m}")
        for k, m in enumerate(slip_methods)
    }

    print("timing ...", flush=True)
    t_folder = folders[t_spec.name]
    timing = time_assess(t_folder)
    t_truth = json.loads((t_folder / "truth" / "truth.json").read_text())
    timing["truth_tag"], timing["truth_max_idr"] = t_truth["tag"], t_truth["max_peak_idr"]
    timing["result"] = (
        _slim(timing["result"]) if "error" not in timing["result"] else timing["result"]
    )
    x, y, devices = dtw_inputs(t_folder)
    dtw_t = time_dtw(x, y)
    dtw_t["devices"] = devices

    runtime = {
        "total_s": time.perf_counter() - started,
        "generation_s": generation_s,
        "assess_s": assess_s,
    }
    table = markdown(rows, totals, timing, dtw_t, mach, args, runtime)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stem = "assess"  # --quick writes the same files, marked as the quick subset
    (args.out_dir / f"{stem}.md").write_text(table, encoding="utf-8")
    dump = {
        "machine": mach,
        "runtime": runtime,
        "totals": totals,
        "timing": timing,
        "dtw": dtw_t,
        "scenarios": [
            {
                "spec": r["spec"],
                "scale": r["scale"],
                "truth": {
                    "tag": r["truth"]["tag"],
                    "max_peak_idr": r["truth"]["max_peak_idr"],
                    "stories": r["truth"]["stories"],
                },
                "quaketag": r["quaketag_raw"],
                "baseline": r["baseline_raw"],
                "quaketag_s": r["quaketag_s"],
                "baseline_s": r["baseline_s"],
                "quaketag_traceback": r["quaketag_traceback"],
            }
            for r in rows
        ],
    }
    (args.out_dir / f"{stem}.json").write_text(
        json.dumps(dump, indent=1, default=_json_default) + "\n", encoding="utf-8"
    )
    plot(rows, args.out_dir / f"{stem}.png")
    print(table)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


if __name__ == "__main__":
    main()
