"""Bench of the assessment latency: event end -> assessment row, per step, with peak memory.

Buildings of 4, 10 and 20 stories, 5 Galaxy S7 phones per floor (200 Hz), 90 s recorded
(30 s still, a 40 s stochastic Clough-Penzien motion at PGA 0.3 g, 20 s still; simulated
once and cached under ``bench/.cache/chain/``). For each, in a fresh child process (so
its peak RSS is its own):

1. read the folder (what the workers do from stored chunks instead);
2. :func:`pipeline.chain.assess`, whose ``provenance.timings_s`` gives the wall time of
   every step (stamps, denoise, slip, sync, fuse, integrate, drift);
3. write the assessment and its event in one transaction to a fresh SQLite store
   (:func:`service.store.assessments.save_assessment`), as a worker does at the event's end.

Best of 3 runs per building (the first also warms torch and the imports, reported apart),
and the child's peak RSS. Then one banded MDTW of ``pipeline.seedrepro.dtw.dtw`` against
dtaidistance's C ``warping_path`` on the same two 12,000-sample records of the 4-story
building, same band (issue target: MDTW <= 2x dtaidistance).

Run: ``.venv/bin/python -m bench.chain`` (writes bench/results/chain.md and .json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from bench.assess import dtw_inputs, time_dtw
from bench.paths import REPO, RESULTS_DIR

CACHE_DIR = REPO / "bench" / ".cache" / "chain"
STORIES = (4, 10, 20)
PHONES_PER_FLOOR = 5
REPEATS = 3
STEPS = ("stamps", "denoise", "slip", "sync", "fuse", "integrate", "drift")


def simulate(n_stories: int) -> Path:
    """The cached folder of one building (generated on first use)."""
    from clients.sim import scenario
    from clients.sim.groundmotion import stochastic_ground_motion
    from pipeline.units import STANDARD_GRAVITY_M_S2

    folder = CACHE_DIR / f"s{n_stories}x{PHONES_PER_FLOOR}"
    if (folder / "truth" / "truth.json").is_file():
        return folder
    motion = stochastic_ground_motion(
        duration_s=40.0, fs=200.0, pga_m_s2=0.3 * STANDARD_GRAVITY_M_S2, seed=n_stories
    )
    doc = {
        "building_id": f"chain-{n_stories}",
        "name": f"bench {n_stories}-story",
        "story_heights_m": [4.0] * n_stories,
        "structure_type": "steel-moment-frame",
        "first_period_s": round(0.1 * n_stories, 2),
    }
    phones = [
        scenario.PhoneSpec(floor=f, model="galaxy-s7")
        for f in range(n_stories + 1)
        for _ in range(PHONES_PER_FLOOR)
    ]
    result = scenario.simulate_scenario(motion, doc, phones, seed=n_stories)
    scenario.write_scenario(result, folder)
    return folder


CHILD = r"""
import json, resource, sys, tempfile, time
from pathlib import Path
folder = Path(sys.argv[1]); repeats = int(sys.argv[2])
t0 = time.perf_counter()
from pipeline.chain import assess
from pipeline.io import read_folder
from service import migrations
from service.store.assessments import save_assessment
from service.store.buildings import register_building
from service.store.db import make_engine, make_sessionmaker
from service.store.transactions import unit_of_work
import_s = time.perf_counter() - t0
runs = []
with tempfile.TemporaryDirectory() as tmp:
    engine = make_engine(f"sqlite:///{tmp}/q.db")
    migrations.upgrade(engine)
    sessions = make_sessionmaker(engine)
    for k in range(repeats):
        t0 = time.perf_counter()
        reading = read_folder(folder)
        t1 = time.perf_counter()
        result = assess(reading)
        t2 = time.perf_counter()
        with sessions() as session, unit_of_work(session):
            if k == 0:
                doc = json.loads((folder / "building.json").read_text())
                register_building(session, doc)
            save_assessment(session, reading.building.building_id, result)
        t3 = time.perf_counter()
        runs.append({"read_s": t1 - t0, "chain_s": t2 - t1, "store_s": t3 - t2,
                     "steps_s": result["provenance"]["timings_s"], "tag": result["tag"]})
    engine.dispose()
rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"import_s": import_s, "runs": runs, "peak_rss_mib": rss_kib / 1024}))
"""


def measure(folder: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(folder), str(REPEATS)],
        check=True,
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def markdown(rows: list[dict], dtw: dict, mach: str) -> str:
    lines = [
        "# Assessment latency: event end -> assessment row",
        "",
        f"Machine: {mach}. Command: `.venv/bin/python -m bench.chain`. "
        f"{PHONES_PER_FLOOR} Galaxy S7 per floor, 90 s at 200 Hz (stochastic motion, PGA "
        f"0.3 g); best of {REPEATS} runs in a fresh process per building (the first run, "
        "which also warms torch and the caches, is in the last column).",
        "",
        "| stories | phones | total s | read s | "
        + " | ".join(f"{s} s" for s in STEPS)
        + " | store s | peak RSS MiB | first run s |",
        "|" + "---|" * (len(STEPS) + 7),
    ]
    for r in rows:
        best = min(r["runs"], key=lambda x: x["read_s"] + x["chain_s"] + x["store_s"])
        total = best["read_s"] + best["chain_s"] + best["store_s"]
        first = r["runs"][0]
        lines.append(
            f"| {r['stories']} | {r['phones']} | **{total:.2f}** | {best['read_s']:.2f} | "
            + " | ".join(f"{best['steps_s'].get(s, 0.0):.2f}" for s in STEPS)
            + f" | {best['store_s']:.3f} | {r['peak_rss_mib']:.0f} | "
            f"{first['read_s'] + first['chain_s'] + first['store_s']:.2f} |"
        )
    ratio = dtw["mdtw_s"] / dtw["dtaidistance_s"]
    lines += [
        "",
        "Steps are the chain's own clock (`provenance.timings_s`); *read* parses the "
        "contract CSVs (the service reads stored chunks instead); *store* writes the event "
        "and the assessment in one SQLite transaction.",
        "",
        f"Banded DTW on two 12,000-sample records of the 4-story building, band "
        f"|i - j| <= 200, best of 3: MDTW (`pipeline.seedrepro.dtw.dtw`, numba) "
        f"{dtw['mdtw_s']:.3f} s, "
        f"plain DTW {dtw['dtw_s']:.3f} s, dtaidistance C `warping_path` "
        f"{dtw['dtaidistance_s']:.3f} s: MDTW / dtaidistance = **{ratio:.1f}x** "
        "(target <= 2x).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in STORIES:
        folder = simulate(n)
        print(f"{n} stories: measuring ...", flush=True)
        m = measure(folder)
        rows.append({"stories": n, "phones": (n + 1) * PHONES_PER_FLOOR, **m})
    x, y, devices = dtw_inputs(CACHE_DIR / f"s4x{PHONES_PER_FLOOR}")
    dtw = time_dtw(x, y) | {"devices": devices}
    mach = (
        f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), Python "
        f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f} at the start"
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    text = markdown(rows, dtw, mach)
    (args.out_dir / "chain.md").write_text(text, encoding="utf-8")
    dump = {"machine": mach, "buildings": rows, "dtw": dtw}
    (args.out_dir / "chain.json").write_text(json.dumps(dump, indent=1) + "\n")
    print(text)


if __name__ == "__main__":
    main()
