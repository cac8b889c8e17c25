"""Labelled stick/slip data for the classifiers of seed Ch. 4, made with the scenario simulator.

Every scenario is a ``quaketag simulate`` folder (:func:`clients.sim.scenario.write_scenario`):
a building shaken by one ground motion, phones on every floor, and the simulator's per-sample
slip labels in ``truth/<device>.slip.csv`` (CONTRACT §6: sliding on its own surface). The set
spans what seed §4.3.1 varied on its shake table and what a building adds:

- ground motions: the 22 FEMA P-695 far-field records (both components) and stochastic
  Clough-Penzien records (:func:`clients.sim.groundmotion.stochastic_ground_motion`);
- intensity: PGA drawn log-uniformly in 0.15-0.7 g, so floors range from no sliding to most
  phones sliding;
- buildings: 2 to 8 stories, T1 = 0.1 s per story +/- 30 % (floor motion from broadband to the
  narrow-band first-mode motion of a tall building);
- phones: 3 per floor, model drawn from seed Table 4-1, surface from the four of seed §5.3.1
  (KCOF 0.164-0.508, +/- 10 % per phone), one in four on a light table that may slide itself.

Split by earthquake, never by phone: the records of the Kobe and Hector Mine earthquakes
(RSN1111, RSN1116, RSN1787, both components) are the held-out test set; every other record and
every stochastic motion trains. No record, and no earthquake, is in both.

Writes ``<out>/<scenario>/`` folders and ``<out>/manifest.json`` (scenario -> record, event,
split, PGA, building). Deterministic for ``--seed``. Run:
``.venv/bin/python -m bench.slip_data --out bench/.cache/slip [--ground-motions DIR]``
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
from pathlib import Path

import numpy as np

from bench.paths import DEFAULT_GROUND_MOTIONS, REPO
from clients.sim import scenario as sim_scenario
from clients.sim import sensor
from clients.sim.groundmotion import read_ground_motion, stochastic_ground_motion
from pipeline.units import STANDARD_GRAVITY_M_S2

DEFAULT_OUT = REPO / "bench" / ".cache" / "slip"
TEST_EVENTS = ("KOBE", "HECTOR")
"""Earthquakes whose records are held out for testing."""
N_STOCHASTIC = 16
PGA_RANGE_G = (0.15, 0.7)
STORIES_RANGE = (2, 8)
PHONES_PER_FLOOR = 3
LIGHT_TABLE_SHARE = 0.25


def event_of(record: str) -> str:
    """'RSN1111_KOBE_NIS000.txt' -> 'KOBE'; stochastic records are their own event."""
    if record.startswith("stochastic"):
        return record
    return record.split("_")[1].split(".")[0]


def plan(gm_dir: Path, seed: int) -> list[dict]:
    """Every scenario of the set, as JSON-ready dicts (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    records = sorted(p.name for p in (gm_dir / "p695_far_field").glob("RSN*.txt"))
    if not records:
        raise ValueError(f"no P-695 records (RSN*.txt) under {gm_dir / 'p695_far_field'}")
    sources = records + [f"stochastic-{k}" for k in range(N_STOCHASTIC)]
    jobs = []
    for k, record in enumerate(sources):
        stories = int(rng.integers(STORIES_RANGE[0], STORIES_RANGE[1] + 1))
        event = event_of(record)
        jobs.append(
            {
                "name": f"s{k:03d}",
                "record": record,
                "event": event,
                "split": "test" if event in TEST_EVENTS else "train",
                "pga_g": float(np.exp(rng.uniform(*np.log(PGA_RANGE_G)))),
                "stories": stories,
                "first_period_s": round(0.1 * stories * rng.uniform(0.7, 1.3), 3),
                "seed": int(rng.integers(2**31)),
            }
        )
    return jobs


def phones(job: dict) -> list[sim_scenario.PhoneSpec]:
    rng = np.random.default_rng(job["seed"])
    models = sorted(sensor.CATALOGUE)
    surfaces = sorted(sim_scenario.SURFACES)
    return [
        sim_scenario.PhoneSpec(
            floor=floor,
            model=models[rng.integers(len(models))],
            surface=surfaces[rng.integers(len(surfaces))],
            furniture="light-table" if rng.random() < LIGHT_TABLE_SHARE else "desk",
        )
        for floor in range(job["stories"] + 1)
        for _ in range(PHONES_PER_FLOOR)
    ]


def generate(args: tuple[dict, str, str]) -> str:
    job, gm_dir, out = args
    folder = Path(out) / job["name"]
    if (folder / sim_scenario.TRUTH_DIR / "truth.json").is_file():
        return f"{job['name']} cached"
    if job["record"].startswith("stochastic"):
        motion = stochastic_ground_motion(duration_s=30.0, fs=200.0, seed=job["seed"])
    else:
        motion = read_ground_motion(Path(gm_dir) / "p695_far_field" / job["record"])
    motion = motion.scaled(job["pga_g"] * STANDARD_GRAVITY_M_S2 / motion.peak)
    n = job["stories"]
    doc = {
        "building_id": job["name"],
        "name": f"slip-data {n}-story",
        "story_heights_m": [4.0] * n,
        "structure_type": "steel-moment-frame",
        "first_period_s": job["first_period_s"],
    }
    scenario = sim_scenario.simulate_scenario(motion, doc, phones(job), seed=job["seed"])
    sim_scenario.write_scenario(scenario, folder)
    return f"{job['name']} {job['record']} pga {job['pga_g']:.2f} g {n} stories"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1))
    args = ap.parse_args(argv)
    jobs = plan(args.ground_motions, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    work = [(j, str(args.ground_motions), str(args.out)) for j in jobs]
    with multiprocessing.get_context("spawn").Pool(args.processes) as pool:
        for line in pool.imap(generate, work):
            print(line, flush=True)
    manifest = {"seed": args.seed, "test_events": list(TEST_EVENTS), "scenarios": jobs}
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {len(jobs)} scenarios and manifest.json to {args.out}")


if __name__ == "__main__":
    main()
