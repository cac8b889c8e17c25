"""Training the LSTM of :mod:`pipeline.sliplearn.lstm` on simulated, labelled phones (seed §4.3.7).

Deterministic on CPU for a seed: the data order, the window draws and the weights come from
one ``torch.Generator`` and one numpy ``Generator``, and torch runs with deterministic
algorithms on one thread (``TrainConfig.threads``): a different thread count may change the
floating-point summation order, and on a busy 2-core machine two spinning threads stall
each other for minutes. The tests check that two runs give identical weights.

Sequences: every phone's inputs at MODEL_FS_HZ are cut into TRAIN_WINDOW_S windows. Still
records are mostly trivially sticking, so windows are drawn with their start inside the
phone's active part (:func:`pipeline.sliplearn.dataset.active_window`) and a share
QUIET_WINDOW_SHARE anywhere else, so the network also sees pre-event noise and the decay.
Missing samples carry no loss.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.sliplearn import metrics
from pipeline.sliplearn.dataset import LabelledPhone, iter_labelled_folder
from pipeline.sliplearn.lstm import (
    DEFAULT_THRESHOLD,
    MODEL_FS_HZ,
    LstmConfig,
    SlipLSTM,
    model_inputs,
    predict_proba_batch,
    save_model,
)
from pipeline.times import iso_utc

__all__ = [
    "PreparedPhone",
    "TrainConfig",
    "choose_threshold",
    "prepare",
    "train_from_folder",
    "train_lstm",
]

TRAIN_WINDOW_S = 8.0
QUIET_WINDOW_SHARE = 0.15


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (seed Tables 4-2 and 4-3 where the seed gives them)."""

    epochs: int = 12
    batch_size: int = 20  # seed Table 4-2
    learning_rate: float = 3e-3  # Adam's step; the seed gives none
    clip_norm: float = 7.0  # seed Table 4-3, c = 7
    windows_per_phone: int = 6  # per epoch
    slide_weight: float = 2.0  # class weight of 'sliding' in the cross entropy (recall first)
    seed: int = 0
    threads: int = 1  # torch intra-op threads while training (module notes)


@dataclass(frozen=True)
class PreparedPhone:
    """One phone's network inputs and labels at MODEL_FS_HZ."""

    x: np.ndarray  # (m, 2) float32
    y: np.ndarray  # (m,) int64 0/1
    valid: np.ndarray  # (m,) bool
    active: slice


def prepare(phone: LabelledPhone) -> PreparedPhone:
    """Inputs of :func:`model_inputs` with the labels moved to MODEL_FS_HZ (nearest sample)."""
    x, valid = model_inputs(phone.magnitude_m_s2, phone.fs)
    m = x.shape[0]
    src = np.rint(np.arange(m) * phone.fs / MODEL_FS_HZ).astype(int)
    src = np.clip(src, 0, phone.sliding.size - 1)
    y = phone.sliding[src].astype(np.int64)
    scale = MODEL_FS_HZ / phone.fs
    active = slice(int(phone.active.start * scale), int(phone.active.stop * scale))
    return PreparedPhone(x=x, y=y, valid=valid & phone.valid[src], active=active)


def _draw_windows(
    phones: list[PreparedPhone], cfg: TrainConfig, rng: np.random.Generator
) -> np.ndarray:
    """(k, 2) array of (phone index, start sample) for one epoch."""
    w = round(TRAIN_WINDOW_S * MODEL_FS_HZ)
    draws = []
    for i, p in enumerate(phones):
        m = p.x.shape[0]
        if m <= w:
            draws.extend((i, 0) for _ in range(cfg.windows_per_phone))
            continue
        lo = max(0, p.active.start - w // 2)
        hi = max(lo + 1, min(m - w, p.active.stop - w // 2))
        for _ in range(cfg.windows_per_phone):
            if rng.random() < QUIET_WINDOW_SHARE:
                start = int(rng.integers(0, m - w))
            else:
                start = int(rng.integers(lo, hi))
            draws.append((i, start))
    order = rng.permutation(len(draws))
    return np.asarray(draws)[order]


def _batch(phones, draws) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    w = round(TRAIN_WINDOW_S * MODEL_FS_HZ)
    xb = np.zeros((len(draws), w, phones[0].x.shape[1]), dtype=np.float32)
    yb = np.zeros((len(draws), w), dtype=np.int64)
    mb = np.zeros((len(draws), w), dtype=bool)
    for j, (i, s) in enumerate(draws):
        p = phones[i]
        seg = slice(s, min(s + w, p.x.shape[0]))
        k = seg.stop - seg.start
        xb[j, :k] = p.x[seg]
        yb[j, :k] = p.y[seg]
        mb[j, :k] = p.valid[seg]
    return torch.from_numpy(xb), torch.from_numpy(yb), torch.from_numpy(mb)


def train_lstm(
    phones: list[PreparedPhone],
    cfg: TrainConfig = TrainConfig(),
    arch: LstmConfig | None = None,
    *,
    log=print,
) -> tuple[SlipLSTM, list[dict]]:
    """Train a :class:`SlipLSTM` (default architecture: seed Table 4-3); returns the model
    and one history entry per epoch."""
    arch = arch or LstmConfig()
    if not phones:
        raise ValueError("no phones to train on")
    torch.use_deterministic_algorithms(True)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train(phones, cfg, arch, log)
    finally:
        torch.set_num_threads(threads_before)


def _train(phones, cfg: TrainConfig, arch: LstmConfig, log) -> tuple[SlipLSTM, list[dict]]:
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = SlipLSTM(arch)
    model.reset_parameters(gen)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    weight = torch.tensor([1.0, cfg.slide_weight])
    loss_fn = nn.CrossEntropyLoss(weight=weight, reduction="none")
    history = []
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        draws = _draw_windows(phones, cfg, rng)
        total, count = 0.0, 0
        for b in range(0, len(draws), cfg.batch_size):
            xb, yb, mb = _batch(phones, draws[b : b + cfg.batch_size])
            logits = model(xb)
            loss_all = loss_fn(logits.reshape(-1, 2), yb.reshape(-1))
            mask = mb.reshape(-1).float()
            loss = (loss_all * mask).sum() / mask.sum().clamp(min=1.0)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_norm)  # seed Eq. 4-5
            opt.step()
            total += float(loss.detach()) * len(xb)
            count += len(xb)
        entry = {"epoch": epoch + 1, "loss": total / max(count, 1), "s": time.perf_counter() - t0}
        history.append(entry)
        log(f"epoch {entry['epoch']}: loss {entry['loss']:.4f} ({entry['s']:.0f} s)")
    model.eval()
    return model, history


# ----------------------------------------------------------------------------- the command


def _split_names(data_dir: Path) -> tuple[list[str], list[str]]:
    """(train, test) scenario names: from ``manifest.json`` if there is one, else all train."""
    manifest = data_dir / "manifest.json"
    folders = sorted(p.name for p in data_dir.iterdir() if (p / "truth" / "truth.json").is_file())
    if not folders:
        raise ValueError(f"{data_dir}: no simulated scenario (no */truth/truth.json)")
    if not manifest.is_file():
        return folders, []
    split = {s["name"]: s["split"] for s in json.loads(manifest.read_text())["scenarios"]}
    train = [f for f in folders if split.get(f, "train") == "train"]
    test = [f for f in folders if split.get(f) == "test"]
    return train, test


def _validation_records(phones: list[LabelledPhone], share: float, seed: int) -> set[str]:
    records = sorted({p.record for p in phones})
    rng = np.random.default_rng(seed)
    k = max(1, round(share * len(records))) if len(records) > 1 else 0
    return set(rng.choice(records, size=k, replace=False).tolist()) if k else set()


def choose_threshold(
    probs: list[np.ndarray], phones: list[LabelledPhone], min_recall: float
) -> float:
    """Largest threshold whose slip recall over the active parts is at least ``min_recall``.

    Recall first: a sliding sample read as the floor corrupts the drift (seed §4.4.2), a
    sticking sample masked by mistake only costs one measurement of several.
    """
    grid = np.round(np.arange(0.05, 0.96, 0.05), 2)
    best = float(grid[0])
    for thr in grid:
        masks = [p > thr for p in probs]
        if metrics.score_masks(phones, masks)["active_recall"] >= min_recall:
            best = float(thr)
    return best


def train_from_folder(
    data_dir: str | Path,
    out: str | Path,
    cfg: TrainConfig = TrainConfig(),
    *,
    min_recall: float = 0.95,
    log=print,
) -> dict:
    """``quaketag train-slip``: train on a folder of simulated scenarios, write model + card.

    Scenarios marked ``"split": "test"`` in ``manifest.json`` are never trained on; they are
    scored for the card. A share of the training records (by record, 15 %) is held back to
    choose the decision threshold (:func:`choose_threshold`); the network never trains on them.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"--data {data_dir}: not a folder")
    train_names, test_names = _split_names(data_dir)
    phones = [p for name in train_names for p in iter_labelled_folder(data_dir / name)]
    held = _validation_records(phones, 0.15, cfg.seed)
    fit = [p for p in phones if p.record not in held]
    val = [p for p in phones if p.record in held]
    log(
        f"training on {len(fit)} phones of {len(train_names)} scenarios; "
        f"{len(val)} phones of {len(held)} records choose the threshold"
    )
    model, history = train_lstm([prepare(p) for p in fit], cfg, log=log)
    if val:
        probs = predict_proba_batch(model, [p.magnitude_m_s2 for p in val], [p.fs for p in val])
        threshold = choose_threshold(probs, val, min_recall)
    else:
        threshold = DEFAULT_THRESHOLD
    card = {
        "model": "quaketag stick/slip LSTM (seed §4.3.7)",
        "trained_at": iso_utc(time.time()),
        "torch": torch.__version__,
        "architecture": asdict(model.config),
        "inputs": ["|a_bar| / g", "d|a_bar|/dt / (10 g/s)"],
        "model_fs_hz": MODEL_FS_HZ,
        "training": asdict(cfg),
        "threshold": threshold,
        "threshold_rule": f"largest with active slip recall >= {min_recall} on held-back records",
        "data": {
            "folder": str(data_dir),
            "train_scenarios": train_names,
            "test_scenarios": test_names,
            "fit_phones": len(fit),
            "validation_records": sorted(held),
            "train_records": sorted({p.record for p in fit}),
        },
        "history": history,
    }
    if test_names:
        test = [p for name in test_names for p in iter_labelled_folder(data_dir / name)]
        probs = predict_proba_batch(model, [p.magnitude_m_s2 for p in test], [p.fs for p in test])
        card["test"] = {
            "phones": len(test),
            "records": sorted({p.record for p in test}),
            **metrics.score_masks(test, [p > threshold for p in probs]),
        }
    save_model(model, out, card)
    return card
