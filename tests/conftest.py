"""Shared fixtures: where the real PEER records live (never copied into the repo)."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def ground_motions_dir() -> Path:
    """The shared PEER records: $QUAKETAG_GROUND_MOTIONS or ../shared/data/ground_motions.

    CI lays shared/ beside the clone, so a missing folder is a broken setup and
    fails the test rather than skipping it.
    """
    path = Path(
        os.environ.get("QUAKETAG_GROUND_MOTIONS", REPO.parent / "shared/data/ground_motions")
    )
    if not path.is_dir():
        pytest.fail(f"ground motion records not found at {path}; set QUAKETAG_GROUND_MOTIONS")
    return path
