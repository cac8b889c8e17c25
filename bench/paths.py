"""Where the benches read and write: one definition for every bench script."""

import json
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = REPO / "bench" / "results"
DEFAULT_GROUND_MOTIONS = REPO.parent / "shared" / "data" / "ground_motions"
"""PEER records are read from here (never copied into the repository)."""


def save_run(out_dir: Path, stem: str, run_doc: dict, render: Callable[[dict], str]) -> None:
    """Merge one run into ``<stem>.json`` (keyed by its ``label``) and rewrite ``<stem>.md``
    from all the runs kept there, for benches whose table grows run by run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{stem}.json"
    runs = json.loads(path.read_text()) if path.is_file() else {}
    runs[run_doc["label"]] = run_doc
    path.write_text(json.dumps(runs, indent=1, sort_keys=True) + "\n")
    (out_dir / f"{stem}.md").write_text(render(runs), encoding="utf-8")
