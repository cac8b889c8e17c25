"""Bench of the shipped stick/slip LSTM (seed §4.3.7) on held-out earthquakes, and its speed.

1. Accuracy: the test split of the labelled set of :mod:`bench.slip_data` (Kobe and Hector
   Mine records: earthquakes the model never saw), per-sample accuracy, slip recall and
   precision over whole records and over the shaking (the phones' active parts,
   :mod:`pipeline.sliplearn.metrics`), for the LSTM, the KCOF method (seed §3.6.3 + §3.7, the
   chain's method before the LSTM) and the seed §3.7 threshold at each phone's TRUE KCOF (the
   best a threshold can do); also per phone model and per surface for the LSTM.
2. Speed: :func:`pipeline.sliplearn.lstm.predict_proba_batch` on 25 phones x 90 s at 200 Hz
   (25 Galaxy S7 test records cut or padded with their own pre-event noise to 90 s), best of
   3, after one warm-up call, with the torch thread count of the machine.

Run: ``.venv/bin/python -m bench.slip_lstm [--data bench/.cache/slip]`` (after
``python -m bench.slip_data``); writes bench/results/slip_lstm.md and .json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from bench.paths import RESULTS_DIR
from bench.slip_data import DEFAULT_OUT
from pipeline import slip
from pipeline.sliplearn import lstm, metrics
from pipeline.sliplearn.dataset import LabelledPhone, iter_labelled_folder

TIMING_PHONES = 25
TIMING_S = 90.0


def test_phones(data_dir: Path) -> tuple[list[LabelledPhone], dict[str, float]]:
    """The test split's phones and each device's true KCOF (from truth.json)."""
    manifest = json.loads((data_dir / "manifest.json").read_text())
    phones, mu_k = [], {}
    for s in manifest["scenarios"]:
        if s["split"] != "test":
            continue
        truth = json.loads((data_dir / s["name"] / "truth" / "truth.json").read_text())
        mu_k |= {d["device_id"]: d["mu_k"] for d in truth["devices"]}
        phones.extend(iter_labelled_folder(data_dir / s["name"]))
    return phones, mu_k


def masks_for(method: str, phones: list[LabelledPhone], mu_k: dict[str, float]) -> list:
    fn = slip.slip_method(method)
    out = []
    for p in phones:
        params = {"mu_k": mu_k[p.device_id]} if method == "threshold" else {}
        out.append(fn(p.slip_input(), **params).mask & p.valid)
    return out


def timing_records(phones: list[LabelledPhone]) -> list[np.ndarray]:
    """25 x 90 s at 200 Hz from the S7 test phones (pre-event noise repeated to pad)."""
    s7 = [p for p in phones if p.fs == 200.0]
    if not s7:
        raise ValueError("no 200 Hz phone in the test split to time with")
    n = round(TIMING_S * 200.0)
    records = []
    for k in range(TIMING_PHONES):
        mag = s7[k % len(s7)].magnitude_m_s2
        if mag.size < n:
            noise = mag[:2000]
            mag = np.concatenate([mag, np.resize(noise, n - mag.size)])
        records.append(np.ascontiguousarray(mag[:n]))
    return records


def time_inference(model, records: list[np.ndarray], repeats: int = 3) -> float:
    fss = [200.0] * len(records)
    lstm.predict_proba_batch(model, records, fss)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        lstm.predict_proba_batch(model, records, fss)
        best = min(best, time.perf_counter() - t0)
    return best


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def markdown(results: dict, card: dict, by_model: dict, by_surface: dict, timing: dict) -> str:
    lines = [
        "# Stick/slip LSTM on held-out earthquakes",
        "",
        f"Model: `pipeline/sliplearn/models/lstm.pt` ({card['architecture']}), trained "
        f"{card['trained_at']} on {card['data']['fit_phones']} phones of "
        f"{len(card['data']['train_records'])} records; threshold {card['threshold']} "
        f"({card['threshold_rule']}).",
        f"Test: {results['phones']} phones of {len(results['records'])} records of the Kobe and "
        f"Hector Mine earthquakes ({', '.join(results['records'])}), none seen in training.",
        "",
        "| method | accuracy (shaking) | slip recall (shaking) | precision (shaking) "
        "| accuracy (whole records) |",
        "| --- | --- | --- | --- | --- |",
    ]
    names = {
        "lstm": "LSTM (shipped)",
        "kcof": "KCOF identification + threshold (seed §3.6.3, §3.7)",
        "threshold": "threshold at the TRUE KCOF (seed §3.7, best case)",
    }
    for m, r in results["methods"].items():
        lines.append(
            f"| {names[m]} | {_pct(r['active_accuracy'])} | {_pct(r['active_recall'])} "
            f"| {_pct(r['active_precision'])} | {_pct(r['accuracy'])} |"
        )
    lines += [
        "",
        "Seed Ch. 4 (shake table, 10-fold CV, one phone at a time): LSTM 93.2 %, MLP 89.0 %, "
        "SVM 86.1 % accuracy. Targets of issue 4: accuracy >= 96 %, slip recall >= 95 % on "
        "held-out records.",
        "",
        "Shaking = each phone's active part (5-95 % Arias interval of |a_bar| +/- 1 s); "
        f"{results['methods']['lstm']['active_n_sliding']} of "
        f"{results['methods']['lstm']['active_n_samples']} samples there are sliding.",
        "",
        "## LSTM by phone model and surface (shaking)",
        "",
        "| group | phones | sliding samples | accuracy | slip recall | precision |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for label, group in [*by_model.items(), *by_surface.items()]:
        lines.append(
            f"| {label} | {group['phones']} | {group['active_n_sliding']} "
            f"| {_pct(group['active_accuracy'])} | {_pct(group['active_recall'])} "
            f"| {_pct(group['active_precision'])} |"
        )
    lines += [
        "",
        "## Inference time",
        "",
        f"{TIMING_PHONES} phones x {TIMING_S:.0f} s at 200 Hz: **{timing['best_s']:.2f} s** "
        f"(best of 3; target <= 1 s) on {timing['machine']}.",
        "",
        "Run: `.venv/bin/python -m bench.slip_lstm`.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    if not (args.data / "manifest.json").is_file():
        raise SystemExit(f"{args.data}: no manifest.json; run `python -m bench.slip_data` first")
    phones, mu_k = test_phones(args.data)
    card = json.loads(lstm.SHIPPED_MODEL.with_suffix(".card.json").read_text())
    results = {
        "phones": len(phones),
        "records": sorted({p.record for p in phones}),
        "methods": {},
    }
    all_masks = {}
    for method in ("lstm", "kcof", "threshold"):
        all_masks[method] = masks_for(method, phones, mu_k)
        results["methods"][method] = metrics.score_masks(phones, all_masks[method])
        print(method, results["methods"][method], flush=True)

    def grouped(key) -> dict:
        groups: dict[str, list[int]] = {}
        for i, p in enumerate(phones):
            groups.setdefault(str(key(p)), []).append(i)
        return {
            name: {
                "phones": len(idx),
                **metrics.score_masks(
                    [phones[i] for i in idx], [all_masks["lstm"][i] for i in idx]
                ),
            }
            for name, idx in sorted(groups.items())
        }

    by_model = grouped(lambda p: p.model)
    by_surface = grouped(lambda p: f"surface: {p.surface}")
    model = lstm.load_model()
    timing = {
        "best_s": time_inference(model, timing_records(phones)),
        "machine": f"{platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch threads, torch {torch.__version__}",
    }
    print(f"inference {timing['best_s']:.3f} s", flush=True)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "slip_lstm.md").write_text(
        markdown(results, card, by_model, by_surface, timing), encoding="utf-8"
    )
    dump = {"results": results, "by_model": by_model, "by_surface": by_surface}
    dump |= {"timing": timing, "card": card}
    (args.out_dir / "slip_lstm.json").write_text(json.dumps(dump, indent=1) + "\n")
    print((args.out_dir / "slip_lstm.md").read_text())


if __name__ == "__main__":
    main()
