"""Per-sample scores of slip masks against the labels (seed §4.4, Fig. 4-9), shared by the benches.

Every score is pooled over the samples of all phones (micro average), counting only valid
samples (x and y finite; the label and every mask are False elsewhere anyway):

- ``accuracy``: correctly classified samples / samples (the seed's "number of correctly
  classified actions by the total number of instances");
- ``recall``: sliding samples called sliding / sliding samples (the seed's sliding recall;
  the complement is the critical error of seed §4.4.2, sliding taken for sticking);
- ``precision``: sliding samples among those called sliding;
- the same three with the prefix ``active_`` over each phone's active part only
  (:attr:`pipeline.sliplearn.dataset.LabelledPhone.active`: the shaking, where the classes
  are hard to tell apart; whole records are mostly stillness).

A score whose denominator is 0 is None (e.g. recall on phones that never slid).
:func:`confusion` gives the seed Fig. 4-9 layout: shares of all samples, rows = actual class,
columns = predicted class, with per-row recall and per-column precision.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["confusion", "counts", "score_masks"]


def _ratio(num: int, den: int) -> float | None:
    return float(num) / float(den) if den else None


def counts(phones: Sequence, masks: Sequence[np.ndarray], *, active: bool = False) -> dict:
    """Pooled ``tp, fp, fn, tn`` (sliding = positive) over valid samples (module notes)."""
    if len(phones) != len(masks):
        raise ValueError(f"{len(masks)} masks for {len(phones)} phones.")
    tp = fp = fn = tn = 0
    for phone, mask in zip(phones, masks, strict=True):
        mask = np.asarray(mask, dtype=bool)
        truth = np.asarray(phone.sliding, dtype=bool)
        if mask.shape != truth.shape:
            raise ValueError(
                f"{phone.device_id}: mask of shape {mask.shape}, labels of shape {truth.shape}."
            )
        part = phone.active if active else slice(None)
        m = mask[part]
        t = truth[part]
        v = np.asarray(phone.valid, dtype=bool)[part]
        tp += int(np.sum(m & t & v))
        fp += int(np.sum(m & ~t & v))
        fn += int(np.sum(~m & t & v))
        tn += int(np.sum(~m & ~t & v))
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn}


def _scores(c: dict) -> dict:
    n = c["tp"] + c["fp"] + c["fn"] + c["tn"]
    return {
        "accuracy": _ratio(c["tp"] + c["tn"], n),
        "recall": _ratio(c["tp"], c["tp"] + c["fn"]),
        "precision": _ratio(c["tp"], c["tp"] + c["fp"]),
    }


def score_masks(phones: Sequence, masks: Sequence[np.ndarray]) -> dict:
    """Accuracy, recall, precision over whole records and over the active parts (notes).

    ``phones``: :class:`pipeline.sliplearn.dataset.LabelledPhone` (anything with ``sliding``,
    ``valid``, ``active``, ``device_id``); ``masks``: one (n,) bool mask per phone. Returns
    ``accuracy, recall, precision, active_accuracy, active_recall, active_precision`` (floats
    or None) and the pooled counts ``n_samples, n_sliding, active_n_samples,
    active_n_sliding``.
    """
    whole = counts(phones, masks)
    act = counts(phones, masks, active=True)
    out = _scores(whole) | {f"active_{k}": v for k, v in _scores(act).items()}
    out["n_samples"] = sum(whole.values())
    out["n_sliding"] = whole["tp"] + whole["fn"]
    out["active_n_samples"] = sum(act.values())
    out["active_n_sliding"] = act["tp"] + act["fn"]
    return out


def confusion(phones: Sequence, masks: Sequence[np.ndarray], *, active: bool = False) -> dict:
    """Seed Fig. 4-9: shares of samples by actual (rows) and predicted (columns) class.

    Returns ``{"sliding": {"sliding": share, "sticking": share, "recall": r}, "sticking":
    {...}, "precision": {"sliding": p, "sticking": p}, "accuracy": a}`` (shares of all valid
    samples, None where undefined).
    """
    c = counts(phones, masks, active=active)
    n = sum(c.values())
    return {
        "sliding": {
            "sliding": _ratio(c["tp"], n),
            "sticking": _ratio(c["fn"], n),
            "recall": _ratio(c["tp"], c["tp"] + c["fn"]),
        },
        "sticking": {
            "sliding": _ratio(c["fp"], n),
            "sticking": _ratio(c["tn"], n),
            "recall": _ratio(c["tn"], c["tn"] + c["fp"]),
        },
        "precision": {
            "sliding": _ratio(c["tp"], c["tp"] + c["fp"]),
            "sticking": _ratio(c["tn"], c["tn"] + c["fn"]),
        },
        "accuracy": _ratio(c["tp"] + c["tn"], n),
    }
