"""Check that the default simulator writes byte-identical folders to a reference checkout.

``python -m bench.sim_identity --reference /path/to/other/checkout`` simulates the same small
default scenarios (no y motion, aligned phones, no tilt) with this checkout's simulator and with
the reference's (its own ``.venv/bin/python``, its code first on ``PYTHONPATH``), then compares
every file of the two folders byte for byte. bench/assess.py caches scenarios by the
simulator's source hash, so a change to clients/sim must leave the default path's output
unchanged for its figures to stand; this is the check. Exit status 0 when every file matches.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_SIMULATE = """
import sys
from pathlib import Path
import numpy as np
from clients.sim import scenario
from clients.sim.groundmotion import GroundMotion, read_ground_motion, stochastic_ground_motion

out, gm_dir = Path(sys.argv[1]), Path(sys.argv[2])
building = {"building_id": "ident", "story_heights_m": [4.0, 3.5],
            "structure_type": "steel-moment-frame"}
motions = {
    "stochastic": stochastic_ground_motion(duration_s=15.0, pga_m_s2=3.0, seed=2),
}
record = gm_dir / "p695_far_field" / "RSN1111_KOBE_NIS000.txt"
if record.is_file():
    m = read_ground_motion(record)
    keep = round(20.0 / m.dt_s)
    motions["kobe"] = GroundMotion(m.name, m.dt_s, m.values[:keep] * 1.5, m.quantity)
for name, motion in motions.items():
    phones = scenario.default_phones(2, 2)
    result = scenario.simulate_scenario(motion, building, phones, seed=3)
    scenario.write_scenario(result, out / name)
"""


def simulate(root: Path, out: Path, gm_dir: Path) -> None:
    """Run the scenarios with the simulator of checkout ``root`` into ``out``."""
    python = root / ".venv" / "bin" / "python"
    env = dict(os.environ, PYTHONPATH=str(root))
    subprocess.run(
        [str(python), "-c", _SIMULATE, str(out), str(gm_dir)], cwd=root, env=env, check=True
    )


def compare(a: Path, b: Path) -> list[str]:
    """Relative paths that differ or exist on one side only."""
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    bad = [f"only in one: {p}" for p in sorted(files_a ^ files_b)]
    for rel in sorted(files_a & files_b):
        if not filecmp.cmp(a / rel, b / rel, shallow=False):
            bad.append(f"differs: {rel}")
    return bad


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True, type=Path, help="other checkout's root")
    parser.add_argument(
        "--ground-motions",
        type=Path,
        default=Path(
            os.environ.get("QUAKETAG_GROUND_MOTIONS", REPO.parent / "shared/data/ground_motions")
        ),
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="quaketag-identity-") as tmp:
        ours, theirs = Path(tmp) / "ours", Path(tmp) / "reference"
        simulate(REPO, ours, args.ground_motions)
        simulate(args.reference.resolve(), theirs, args.ground_motions)
        n_files = sum(1 for p in ours.rglob("*") if p.is_file())
        bad = compare(ours, theirs)
    for line in bad:
        print(line)
    print(f"{n_files} files compared: {'IDENTICAL' if not bad else f'{len(bad)} DIFFER'}")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
