"""Where the benches read and write: one definition for every bench script."""

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = REPO / "bench" / "results"
DEFAULT_GROUND_MOTIONS = REPO.parent / "shared" / "data" / "ground_motions"
"""PEER records are read from here (never copied into the repository)."""
