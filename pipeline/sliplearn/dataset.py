"""Labelled phone records for training and scoring stick/slip classifiers (seed §4.3.1-4.3.2).

A labelled folder is a ``quaketag simulate`` output: a contract folder plus ``truth/`` with one
``<device>.slip.csv`` per phone (``time_s,sliding,sliding_vs_floor``, one row per recorded
row). Each phone goes through exactly what the chain's slip step sees
(:func:`pipeline.preprocess.prepare_phone`: stamps cleaned, gap-aware resampling at the nominal
rate, MODWPT on x and y, then :func:`pipeline.slip.horizontal_acceleration` and
:func:`pipeline.slip.denoised_magnitude`), so a classifier is trained on the inputs it will get.

The label is CONTRACT §6's ``sliding`` (speed relative to the phone's own surface above
0.01 m/s, the seed's annotation rule of §4.3.2), moved onto the uniform grid by nearest kept
row. Scores are reported over the whole record and over the *active* part
(:func:`active_window`): whole records are mostly pre- and post-event stillness, which any
classifier gets right, so only the active part says how well shaking is classified.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import io, slip
from pipeline.preprocess import PreparedPhone, already_denoised, prepare_phone

__all__ = [
    "ACTIVE_MARGIN_S",
    "LabelledPhone",
    "active_window",
    "iter_labelled_folder",
    "load_labelled",
    "read_labels",
]

ACTIVE_MARGIN_S = 1.0
"""The active window is the 5-95 % Arias interval of |a_bar|, widened by this on each side."""


@dataclass(frozen=True)
class LabelledPhone:
    """One phone's slip-method inputs on its own uniform grid, with the truth.

    ``horizontal_m_s2`` (m, 2): denoised, bias-free x, y, NaN where missing;
    ``magnitude_m_s2`` (m,): ``|a_bar|`` (seed step 2); ``valid`` (m,) bool; ``fs`` Hz;
    ``sliding`` (m,) bool label; ``active`` the slice scored as "during shaking";
    ``record``: the ground motion's name (the key of a by-record split); ``model`` and
    ``surface`` from the metadata.
    """

    scenario: str
    device_id: str
    record: str
    model: str
    surface: str | None
    fs: float
    horizontal_m_s2: np.ndarray
    magnitude_m_s2: np.ndarray
    valid: np.ndarray
    sliding: np.ndarray
    active: slice

    def slip_input(self) -> slip.SlipInput:
        """The same data as :func:`pipeline.slip.detect_slip` hands a registered method."""
        return slip.SlipInput(
            horizontal_m_s2=self.horizontal_m_s2,
            magnitude_m_s2=self.magnitude_m_s2,
            valid=self.valid,
            fs=self.fs,
        )


def read_labels(path: str | Path) -> np.ndarray:
    """``sliding`` column of a ``<device>.slip.csv`` as an (n,) bool array, file order."""
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or "sliding" not in header:
            raise ValueError(f"{path}: no 'sliding' column in the header {header!r}")
        col = header.index("sliding")
        values = [row[col] for row in reader]
    try:
        labels = np.array([int(v) for v in values], dtype=np.int8)
    except ValueError as exc:
        raise ValueError(f"{path}: 'sliding' must be 0 or 1 on every row ({exc})") from exc
    if not np.isin(labels, (0, 1)).all():
        raise ValueError(f"{path}: 'sliding' must be 0 or 1 on every row")
    return labels.astype(bool)


def active_window(magnitude_m_s2: np.ndarray, fs: float) -> slice:
    """5-95 % of the cumulative ``|a_bar|^2`` (Arias) widened by ACTIVE_MARGIN_S, as a slice."""
    energy = np.cumsum(np.nan_to_num(magnitude_m_s2) ** 2)
    if energy[-1] <= 0:
        return slice(0, 0)
    lo, hi = np.searchsorted(energy, [0.05 * energy[-1], 0.95 * energy[-1]])
    margin = round(ACTIVE_MARGIN_S * fs)
    return slice(max(0, int(lo) - margin), min(energy.size, int(hi) + margin + 1))


def _grid_labels(rec: PreparedPhone, row_labels: np.ndarray) -> np.ndarray:
    """Label of every grid sample: that of the nearest kept row (False where invalid)."""
    kept_labels = row_labels[rec.grid.kept_rows]
    t_grid = rec.own.time_s
    kept_t = rec.grid.kept_time_s
    right = np.clip(np.searchsorted(kept_t, t_grid), 1, kept_t.size - 1)
    left = right - 1
    nearer_left = (t_grid - kept_t[left]) <= (kept_t[right] - t_grid)
    nearest = np.where(nearer_left, left, right)
    return kept_labels[nearest] & rec.own.valid


def iter_labelled_folder(folder: str | Path) -> Iterator[LabelledPhone]:
    """Every phone of one simulated folder with its labels (phones that fail are skipped)."""
    folder = Path(folder)
    truth = json.loads((folder / "truth" / "truth.json").read_text(encoding="utf-8"))
    record = truth["ground_motion"]["name"]
    reading = io.read_folder(folder)
    for recording in reading.recordings:
        label_path = folder / "truth" / f"{recording.metadata.device_id}.slip.csv"
        row_labels = read_labels(label_path)
        if row_labels.size != recording.time_s.size:
            raise ValueError(
                f"{label_path}: {row_labels.size} labels for {recording.time_s.size} rows"
            )
        rec = prepare_phone(recording)
        fs = rec.own.fs
        pre = rec.pre_event
        horizontal = slip.horizontal_acceleration(rec.denoised_m_s2, fs, pre_event=pre)
        magnitude = slip.denoised_magnitude(horizontal, fs, denoise=already_denoised)
        yield LabelledPhone(
            scenario=folder.name,
            device_id=recording.metadata.device_id,
            record=record,
            model=recording.metadata.model,
            surface=recording.metadata.surface,
            fs=fs,
            horizontal_m_s2=horizontal,
            magnitude_m_s2=magnitude,
            valid=np.isfinite(horizontal).all(axis=1),
            sliding=_grid_labels(rec, row_labels),
            active=active_window(magnitude, fs),
        )


def load_labelled(data_dir: str | Path) -> list[LabelledPhone]:
    """Every phone of every simulated folder directly under ``data_dir`` (sorted by name)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"{data_dir}: not a folder of simulated scenarios")
    folders = sorted(p for p in data_dir.iterdir() if (p / "truth" / "truth.json").is_file())
    if not folders:
        raise ValueError(f"{data_dir}: no simulated scenario (no */truth/truth.json)")
    return [phone for folder in folders for phone in iter_labelled_folder(folder)]
