"""The chain's whole output on bench.assess's scenarios, written and compared across trees.

For a change that must not move the numbers (a refactor, a speed-up): write a snapshot on
the tree before and on the tree after, then compare them. A snapshot holds, per cached
``bench.assess`` folder (``bench/.cache/assess/``, made by ``python -m bench.assess``), the
whole :func:`pipeline.chain.assess` result with ``keep_records`` (stories, bands, floors,
every phone's provenance, the fused floor records), less the step timings. The comparison
walks both and lists every value that differs by more than 1e-9 (and every key one lacks).

Run: ``PYTHONPATH=<tree> .venv/bin/python -m bench.snapshot write OUT.pkl [--only NAME,...]``
in each tree, then ``.venv/bin/python -m bench.snapshot compare BEFORE.pkl AFTER.pkl``.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import pickle
from pathlib import Path

import numpy as np

TOLERANCE = 1e-9
CACHE_DIR = Path(__file__).resolve().parent / ".cache" / "assess"


def assess_one(folder: Path) -> tuple[str, dict]:
    from pipeline import chain
    from pipeline.io import read_folder

    result = chain.assess(read_folder(folder), keep_records=True)
    result["provenance"].pop("timings_s", None)
    return folder.name.rsplit("-", 1)[0], result


def differences(a, b, path: str = "") -> list[tuple[str, str]]:
    """Every (path, what) where ``a`` and ``b`` differ beyond :data:`TOLERANCE`."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            where = f"{path}/{key}"
            if key not in a or key not in b:
                out.append((where, "missing in " + ("the first" if key not in a else "the second")))
            else:
                out.extend(differences(a[key], b[key], where))
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        out = [] if len(a) == len(b) else [(path, f"length {len(a)} vs {len(b)}")]
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            out.extend(differences(x, y, f"{path}[{i}]"))
        return out
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        if x.shape != y.shape:
            return [(path, f"shape {x.shape} vs {y.shape}")]
        if not np.allclose(x, y, rtol=0.0, atol=TOLERANCE, equal_nan=True):
            return [(path, f"max |difference| {np.nanmax(np.abs(x - y)):.3g}")]
        return []
    if isinstance(a, float) and isinstance(b, float):
        same = a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= TOLERANCE
        return [] if same else [(path, f"{a!r} vs {b!r}")]
    return [] if a == b else [(path, f"{a!r} vs {b!r}")]


def write(out: Path, only: list[str] | None, processes: int) -> None:
    folders = sorted(p for p in CACHE_DIR.iterdir() if (p / "building.json").is_file())
    if only:
        folders = [f for f in folders if f.name.rsplit("-", 1)[0] in only]
    if not folders:
        raise SystemExit(f"{CACHE_DIR}: no scenarios; run `python -m bench.assess` first")
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        results = dict(pool.map(assess_one, folders))
    out.write_bytes(pickle.dumps(results))
    print(f"wrote {len(results)} scenarios to {out}")


def compare(first: Path, second: Path) -> int:
    a, b = (pickle.loads(p.read_bytes()) for p in (first, second))
    total = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name}: in one snapshot only")
            total += 1
            continue
        found = differences(a[name], b[name])
        total += len(found)
        for where, what in found:
            print(f"{name}{where}: {what}")
    print(f"{len(set(a) & set(b))} scenarios in both, {total} differences")
    return 1 if total else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    w = sub.add_parser("write", help="snapshot this tree's chain on the cached scenarios")
    w.add_argument("out", type=Path)
    w.add_argument("--only", help="comma-separated scenario names")
    w.add_argument("--processes", type=int, default=2)
    c = sub.add_parser("compare", help="list what differs between two snapshots")
    c.add_argument("first", type=Path)
    c.add_argument("second", type=Path)
    args = ap.parse_args(argv)
    if args.command == "write":
        write(args.out, args.only.split(",") if args.only else None, args.processes)
        return 0
    return compare(args.first, args.second)


if __name__ == "__main__":
    raise SystemExit(main())
