"""Supervised stick/slip classifiers of seed §4.3-4.4 on the simulated slip data set.

For every window (zero crossing, 0.25, 0.5, 0.75, 1, 2, 3 s) and every classifier (SVM, MLP)
with every feature set (original 16 / LDA / KDA; :mod:`pipeline.sliplearn.classical`):

- 10-fold cross-validation on the 'train' split, grouped by ground-motion record
  (``sklearn GroupKFold``: no record is in two folds), pooled out-of-fold per-sample scores
  and the spread of the per-fold active accuracy;
- the held-out 'test' split (other earthquakes, bench/slip_data.py): per-sample accuracy,
  slip recall and precision over whole records and over the active part
  (:func:`pipeline.sliplearn.metrics.score_masks`).

Also: the ReliefF weights of the 16 features per window (k = 10, seed Fig. 4-6), confusion
matrices of the MLP with zero crossings (seed Fig. 4-9), the ceiling of each segmentation (the
windows' majority labels mapped back to samples: what a perfect window classifier scores),
the all-sticking guess, the registered slip methods named by ``--methods`` (default: the
threshold method 'kcof' of seed Ch. 3; any registered name, e.g. 'lstm', is scored the same
way on the same phones), the shipped 'svm'/'mlp' models, and a sweep of the sliding-window
weight. Writes bench/results/slip_classifiers.md and .json.

Run: ``.venv/bin/python -m bench.slip_classifiers [--data bench/.cache/slip] [--jobs 2]``;
``--write-models`` first retrains the shipped models on the train split
(:func:`pipeline.sliplearn.classical.train_from_data_dir`).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from joblib import Parallel, delayed
from sklearn.model_selection import GroupKFold

from bench.paths import REPO, RESULTS_DIR
from pipeline import slip
from pipeline.arrays import runs
from pipeline.sliplearn import classical, metrics
from pipeline.sliplearn import features as feat
from pipeline.sliplearn.dataset import LabelledPhone, iter_labelled_folder
from pipeline.sliplearn.relieff import relieff, relieff_ranking

DEFAULT_DATA = REPO / "bench" / ".cache" / "slip"
N_FOLDS = 10
SEED = 0
RELIEFF_WINDOWS_PER_CLASS = 2000
RELIEFF_INSTANCES = 1000
SWEEP_SLIDE_WEIGHTS: tuple[float | str, ...] = (1.0, 3.0, 10.0, "balanced")

SEED_REFERENCE = {
    "note": (
        "seed §4.4 (shake table, 5 phones, 6 records, about half the samples sliding; "
        "10-fold CV accuracy)"
    ),
    "mlp zero-crossing original": {"accuracy": 0.867, "recall": 0.795},
    "mlp zero-crossing lda": {"accuracy": 0.876, "recall": 0.800},
    "mlp zero-crossing kda": {"accuracy": 0.890, "recall": 0.829},
    "svm best": {"accuracy": 0.861},
    "svm 3 s (worst)": {"accuracy": 0.765},
    "lstm": {"accuracy": 0.932},
}


# --------------------------------------------------------------------------------------------
# Data and scoring helpers (also for other benches: the LSTM rows)


def load_split(data_dir: str | Path = DEFAULT_DATA) -> dict[str, list[LabelledPhone]]:
    """``{"train": [...], "test": [...]}`` phones of a bench.slip_data folder (its manifest)."""
    out = {}
    for split in ("train", "test"):
        folders = classical.split_folders(data_dir, split)
        out[split] = [p for folder in folders for p in iter_labelled_folder(folder)]
    return out


def method_masks(phones: Sequence[LabelledPhone], method: str, **params) -> list[np.ndarray]:
    """Masks of a slip method (:func:`pipeline.slip.slip_method`: registered, or a learned one
    such as 'lstm', imported on first use) on every phone, all phones in one batch."""
    results = slip.detect_slip_batch([p.slip_input() for p in phones], method=method, **params)
    return [np.asarray(r.mask, dtype=bool) & p.valid for r, p in zip(results, phones, strict=True)]


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def _cell(s: dict, prefix: str = "active_") -> str:
    return f"{_pct(s[prefix + 'accuracy'])} / {_pct(s[prefix + 'recall'])}"


# --------------------------------------------------------------------------------------------
# Work units


def _fit_predict(x_fit, y_fit, x_eval, classifier, reduction, seed, slide_weight):
    model = classical.fit_model(
        x_fit, y_fit, classifier, reduction, seed=seed, slide_weight=slide_weight
    )
    return np.asarray(model.predict(x_eval), dtype=bool)


def _masks_from(pred: np.ndarray, cut: Sequence, phones: Sequence) -> list[np.ndarray]:
    """Split concatenated window predictions of ``phones`` back into per-sample masks."""
    masks = []
    start = 0
    for w, p in zip(cut, phones, strict=True):
        k = w.bounds.shape[0]
        masks.append(w.to_mask(pred[start : start + k]) & p.valid)
        start += k
    return masks


def prepare_window(window, train, test, groups_phone) -> dict:
    """Windows and features of both splits for one segmentation, and the grouped CV folds."""
    cut_tr, x_tr, y_tr, own_tr = classical.training_windows(train, window)
    cut_te, x_te, _, _ = classical.training_windows(test, window)
    starts = np.r_[0, np.cumsum([w.bounds.shape[0] for w in cut_tr])]
    folds = []
    for _, held in GroupKFold(n_splits=N_FOLDS).split(np.arange(len(train)), groups=groups_phone):
        in_held = np.zeros(len(train), dtype=bool)
        in_held[held] = True
        eval_rows = np.concatenate([np.arange(starts[i], starts[i + 1]) for i in held])
        folds.append((np.flatnonzero(~in_held[own_tr]), eval_rows, held))
    return {
        "window": window,
        "cut_tr": cut_tr,
        "x_tr": x_tr,
        "y_tr": y_tr,
        "cut_te": cut_te,
        "x_te": x_te,
        "folds": folds,
    }


def evaluate_window(
    prep: dict, train, test, parallel, *, combos, slide_weight=classical.SLIDE_WEIGHT
) -> dict:
    """Grouped-CV and test scores of ``combos`` [(classifier, reduction)] for one window."""
    x_tr, y_tr, cut_tr, cut_te = prep["x_tr"], prep["y_tr"], prep["cut_tr"], prep["cut_te"]
    jobs = []
    for clf, red in combos:
        for fit_rows, eval_rows, held in prep["folds"]:
            jobs.append((clf, red, held, x_tr[fit_rows], y_tr[fit_rows], x_tr[eval_rows]))
        jobs.append((clf, red, None, x_tr, y_tr, prep["x_te"]))
    outs = parallel(
        delayed(_fit_predict)(xf, yf, xe, clf, red, SEED, slide_weight)
        for clf, red, _, xf, yf, xe in jobs
    )
    result: dict = {"n_train_windows": int(y_tr.size), "n_sliding_train_windows": int(y_tr.sum())}
    by_combo: dict = {}
    for (clf, red, held, *_), pred in zip(jobs, outs, strict=True):
        entry = by_combo.setdefault(f"{clf} {red}", {"oof": [None] * len(train), "folds": []})
        if held is not None:
            phones = [train[i] for i in held]
            masks = _masks_from(pred, [cut_tr[i] for i in held], phones)
            for i, mk in zip(held, masks, strict=True):
                entry["oof"][i] = mk
            entry["folds"].append(metrics.score_masks(phones, masks)["active_accuracy"])
        else:
            entry["test_masks"] = _masks_from(pred, cut_te, test)
    for name, entry in by_combo.items():
        fold_acc = np.array([a for a in entry["folds"] if a is not None])
        result[name] = {
            "cv": metrics.score_masks(train, entry["oof"]),
            "cv_fold_active_accuracy_mean": float(fold_acc.mean()),
            "cv_fold_active_accuracy_std": float(fold_acc.std()),
            "test": metrics.score_masks(test, entry["test_masks"]),
        }
        if name.startswith("mlp") and prep["window"] == feat.ZERO_CROSSING:
            result[name]["test_confusion_active"] = metrics.confusion(
                test, entry["test_masks"], active=True
            )
            result[name]["test_confusion_whole"] = metrics.confusion(test, entry["test_masks"])
    ceiling = [
        w.to_mask(feat.window_labels(p.sliding, w.bounds, p.valid)) & p.valid
        for w, p in zip(cut_te, test, strict=True)
    ]
    result["ceiling"] = {"test": metrics.score_masks(test, ceiling)}
    return result


def relieff_weights(x: np.ndarray, y: np.ndarray, *, seed: int = SEED) -> np.ndarray:
    """ReliefF (k = 10) on a class-balanced draw of the training windows."""
    rng = np.random.default_rng(seed)
    pos = np.flatnonzero(y)
    neg = np.flatnonzero(~y)
    n = min(RELIEFF_WINDOWS_PER_CLASS, pos.size, neg.size)
    rows = np.sort(np.r_[rng.choice(pos, n, replace=False), rng.choice(neg, n, replace=False)])
    return relieff(x[rows], y[rows], k=10, n_samples=RELIEFF_INSTANCES, seed=seed)


# --------------------------------------------------------------------------------------------
# Report


def _write_md(res: dict, path: Path) -> None:
    wnames = res["windows"]
    combos = res["combos"]
    per = res["per_window"]
    lines = [
        "# Supervised stick/slip classifiers (seed §4.3-4.4)",
        "",
        "`.venv/bin/python -m bench.slip_classifiers` on "
        f"`{res['data']}`: {res['n_train_phones']} training phones "
        f"({res['n_train_records']} ground-motion records), {res['n_test_phones']} held-out test "
        f"phones ({', '.join(res['test_records'])}; other earthquakes). Runtime "
        f"{res['runtime_s']:.0f} s with {res['jobs']} processes.",
        "",
        "Per-sample scores, pooled over phones, valid samples only "
        "(`pipeline.sliplearn.metrics.score_masks`). *Active*: each phone's 5-95 % Arias "
        "interval +/- 1 s (the shaking). Cells are **accuracy / slip recall** in %.",
        "",
        "Class balance matters for reading every number: "
        f"{_pct(res['test_sliding_share_active'])} % of the active test samples slide "
        f"({_pct(res['test_sliding_share'])} % of whole records), so calling everything "
        f"sticking scores {_pct(res['all_sticking']['active_accuracy'])} % active accuracy "
        f"({_pct(res['all_sticking']['accuracy'])} % whole) with 0 % recall. The seed's "
        "shake-table set was about half sliding (Fig. 4-9), where the same guess scores ~50 %.",
        "",
        "## Held-out test split, active part (accuracy / recall, %)",
        "",
        "| classifier | features | " + " | ".join(wnames) + " |",
        "|---|---|" + "---|" * len(wnames),
    ]
    for combo in combos:
        clf, red = combo.split()
        cells = [_cell(per[w][combo]["test"]) for w in wnames]
        lines.append(f"| {clf.upper()} | {red} | " + " | ".join(cells) + " |")
    lines.append(
        "| ceiling | window majority labels | "
        + " | ".join(_cell(per[w]["ceiling"]["test"]) for w in wnames)
        + " |"
    )
    lines += [
        "",
        "*Ceiling*: every window given its true majority label, mapped back to samples: the best "
        "a window classifier can do with that segmentation (sliding runs here last a median "
        f"{res['median_slide_run_s']:.2f} s, against the seed's average of 0.67 s, so long "
        "windows hold mostly sticking samples).",
        "",
        "## Held-out test split, whole records (accuracy / recall, %)",
        "",
        "| classifier | features | " + " | ".join(wnames) + " |",
        "|---|---|" + "---|" * len(wnames),
    ]
    for combo in combos:
        clf, red = combo.split()
        cells = [_cell(per[w][combo]["test"], "") for w in wnames]
        lines.append(f"| {clf.upper()} | {red} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"## {N_FOLDS}-fold cross-validation on the train split, grouped by record",
        "",
        "Pooled out-of-fold scores over the active part (accuracy / recall, %), and in "
        "brackets the mean +/- s.d. of the per-fold active accuracy.",
        "",
        "| classifier | features | " + " | ".join(wnames) + " |",
        "|---|---|" + "---|" * len(wnames),
    ]
    for combo in combos:
        clf, red = combo.split()
        cells = []
        for w in wnames:
            r = per[w][combo]
            cells.append(
                f"{_cell(r['cv'])} ({_pct(r['cv_fold_active_accuracy_mean'])} +/- "
                f"{_pct(r['cv_fold_active_accuracy_std'])})"
            )
        lines.append(f"| {clf.upper()} | {red} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Other methods on the same test phones",
        "",
        "| method | accuracy | recall | precision | active accuracy | active recall "
        "| active precision |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in res["methods"].items():
        lines.append(
            f"| {name} | {_pct(s['accuracy'])} | {_pct(s['recall'])} | {_pct(s['precision'])} "
            f"| {_pct(s['active_accuracy'])} | {_pct(s['active_recall'])} "
            f"| {_pct(s['active_precision'])} |"
        )
    zc = per[feat.ZERO_CROSSING]
    ref = SEED_REFERENCE
    lines += [
        "",
        "## Beside the seed",
        "",
        "Seed: 10-fold CV accuracy on its shake-table set (about half sliding). Ours: grouped "
        "10-fold CV on the train split and the held-out test split, active part, zero-crossing "
        "windows unless stated; accuracy / recall in %. Registered methods scored with "
        "`--methods` (e.g. `lstm`) get a row where the seed gives a number.",
        "",
        "| classifier | seed accuracy | seed sliding recall | ours: CV | ours: test | "
        "ours: test, whole records |",
        "|---|---|---|---|---|---|",
    ]

    def row(label, r, cv, test):
        seed_recall = _pct(r["recall"]) if "recall" in r else "n/a"
        cv_cell = "n/a" if cv is None else _cell(cv)
        lines.append(
            f"| {label} | {_pct(r['accuracy'])} | {seed_recall} | {cv_cell} | "
            f"{_cell(test)} | {_cell(test, '')} |"
        )

    for red in classical.REDUCTIONS:
        e = zc[f"mlp {red}"]
        row(f"MLP, zero crossing, {red}", ref[f"mlp zero-crossing {red}"], e["cv"], e["test"])
    _, bw, bred = max(
        (per[w][f"svm {red}"]["cv"]["active_accuracy"], w, red)
        for w in wnames
        for red in classical.REDUCTIONS
    )
    e = per[bw][f"svm {bred}"]
    row(f"SVM, best by CV ({bw}, {bred})", ref["svm best"], e["cv"], e["test"])
    e = per[wnames[-1]]["svm original"]
    row(f"SVM, {wnames[-1]}, original", ref["svm 3 s (worst)"], e["cv"], e["test"])
    for name, scores in res["methods"].items():
        if name in ref:
            row(name.upper(), ref[name], None, scores)
    lines += [
        "",
        "## Confusion matrices, MLP with zero-crossing windows (seed Fig. 4-9 layout)",
        "",
    ]
    for part in ("active", "whole"):
        lines += [f"Test split, {part} {'part' if part == 'active' else 'records'}:", ""]
        for red in classical.REDUCTIONS:
            c = zc[f"mlp {red}"][f"test_confusion_{part}"]
            lines += [
                f"**{red}**",
                "",
                "| actual \\ predicted | sliding | sticking | recall |",
                "|---|---|---|---|",
                f"| sliding | {_pct(c['sliding']['sliding'])} % | "
                f"{_pct(c['sliding']['sticking'])} % | {_pct(c['sliding']['recall'])} % |",
                f"| sticking | {_pct(c['sticking']['sliding'])} % | "
                f"{_pct(c['sticking']['sticking'])} % | {_pct(c['sticking']['recall'])} % |",
                f"| precision | {_pct(c['precision']['sliding'])} % | "
                f"{_pct(c['precision']['sticking'])} % | accuracy {_pct(c['accuracy'])} % |",
                "",
            ]
    lines += [
        "## ReliefF feature weights (k = 10; seed Fig. 4-6)",
        "",
        f"Per window on a class-balanced draw of {RELIEFF_WINDOWS_PER_CLASS} sliding + "
        f"{RELIEFF_WINDOWS_PER_CLASS} sticking training windows, {RELIEFF_INSTANCES} sampled "
        "instances; ranked by the mean over windows.",
        "",
        "| rank | feature | " + " | ".join(wnames) + " | mean |",
        "|---|---|" + "---|" * (len(wnames) + 1),
    ]
    rw = res["relieff"]
    for rank, f in enumerate(rw["ranking"], 1):
        cells = [f"{rw['weights'][w][f]:.4f}" for w in wnames]
        lines.append(f"| {rank} | {f} | " + " | ".join(cells) + f" | {rw['mean'][f]:.4f} |")
    sw = res["slide_weight_sweep"]
    lines += [
        "",
        "## Weight of sliding windows (zero crossing, original features)",
        "",
        "A sliding training window counts `slide_weight` times what it counts under the "
        "training prior (`pipeline.sliplearn.classical.class_weights`); 'balanced' makes both "
        f"classes weigh the same. Default {classical.SLIDE_WEIGHT:g}. Cells: accuracy / recall "
        "(%), active part.",
        "",
        "| classifier | slide_weight | CV (pooled) | test | test precision |",
        "|---|---|---|---|---|",
    ]
    for row in sw:
        lines.append(
            f"| {row['classifier'].upper()} | {row['slide_weight']} | {_cell(row['cv'])} | "
            f"{_cell(row['test'])} | {_pct(row['test']['active_precision'])} |"
        )
    lines += [
        "",
        "## Setup",
        "",
        "- Signal: horizontal acceleration on its principal axis; velocity: trapezoidal "
        f"integral, {feat.VELOCITY_HIGHPASS_HZ:g} Hz zero-phase high-pass "
        "(`pipeline.sliplearn.features`). Zero-crossing windows with a "
        f"{feat.ZC_HYSTERESIS_M_S2:g} m/s^2 hysteresis.",
        f"- Training sets capped at {classical.MAX_TRAIN_WINDOWS} windows (LDA/KDA/MLP) and "
        f"{classical.MAX_SVM_TRAIN_WINDOWS} (SVM): up to half of them sliding, the rest "
        "sticking, drawn at random (seeded); weights restore the training prior times "
        f"slide_weight = {classical.SLIDE_WEIGHT:g}. KDA: Nystroem RBF "
        f"({classical.KDA_COMPONENTS} landmarks) + shrinkage LDA. Seed {SEED}.",
        "- Shipped models (`pipeline/sliplearn/models/svm.npz`, `mlp.npz`): zero crossing, "
        "original features, trained on the whole train split; the 'svm'/'mlp' rows under "
        "'Other methods' run them through the registered slip methods.",
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--methods", nargs="*", default=["kcof"])
    ap.add_argument("--windows", nargs="*", default=None, help="subset, e.g. zero-crossing 0.25")
    ap.add_argument("--write-models", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "slip_classifiers")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.write_models:
        written = classical.train_from_data_dir(args.data, seed=SEED)
        print("wrote", {k: str(v) for k, v in written.items()}, flush=True)
    data = load_split(args.data)
    train, test = data["train"], data["test"]
    print(f"loaded {len(train)} train, {len(test)} test phones", flush=True)
    windows = feat.WINDOWS
    if args.windows:
        windows = tuple(w if w == feat.ZERO_CROSSING else float(w) for w in args.windows)
    records = np.array([p.record for p in train])
    _, groups_phone = np.unique(records, return_inverse=True)
    combos = [(c, r) for c in classical.CLASSIFIERS for r in classical.REDUCTIONS]
    parallel = Parallel(n_jobs=args.jobs, max_nbytes=None)  # no memmaps: quiet, small arrays
    per_window: dict = {}
    weights: dict = {}
    sweep = []
    for window in windows:
        t = time.perf_counter()
        name = feat.window_name(window)
        prep = prepare_window(window, train, test, groups_phone)
        print(f"{name}: features {time.perf_counter() - t:.0f} s", flush=True)
        r = evaluate_window(prep, train, test, parallel, combos=combos)
        w = relieff_weights(prep["x_tr"], prep["y_tr"])
        weights[name] = dict(zip(feat.FEATURE_NAMES, w.tolist(), strict=True))
        per_window[name] = r
        print(f"{name}: {time.perf_counter() - t:.0f} s", flush=True)
        if window != feat.ZERO_CROSSING:
            continue
        for clf in classical.CLASSIFIERS:
            for sw in SWEEP_SLIDE_WEIGHTS:
                if sw == classical.SLIDE_WEIGHT:
                    s = r[f"{clf} original"]
                else:
                    s = evaluate_window(
                        prep, train, test, parallel, combos=[(clf, "original")], slide_weight=sw
                    )[f"{clf} original"]
                sweep.append(
                    {"classifier": clf, "slide_weight": sw, "cv": s["cv"], "test": s["test"]}
                )
        print(f"{name}: sweep done {time.perf_counter() - t:.0f} s", flush=True)
    mean_w = {f: float(np.mean([weights[w][f] for w in weights])) for f in feat.FEATURE_NAMES}
    ranking = [feat.FEATURE_NAMES[i] for i in relieff_ranking(list(mean_w.values()))]

    zeros = [np.zeros(p.sliding.size, dtype=bool) for p in test]
    methods = {"all sticking": metrics.score_masks(test, zeros)}
    for name in [*args.methods, "svm", "mlp"]:
        t = time.perf_counter()
        label = f"{name} (shipped model)" if name in classical.CLASSIFIERS else name
        methods[label] = metrics.score_masks(test, method_masks(test, name))
        methods[label]["runtime_s"] = time.perf_counter() - t
        print(f"{label}: {time.perf_counter() - t:.0f} s", flush=True)

    run_s = []
    for p in test + train:
        run_s.extend((end - start) / p.fs for start, end in runs(p.sliding))
    n_act = sum(p.active.stop - p.active.start for p in test)
    res = {
        "data": str(args.data.relative_to(REPO) if args.data.is_relative_to(REPO) else args.data),
        "n_train_phones": len(train),
        "n_test_phones": len(test),
        "n_train_records": len(set(records.tolist())),
        "test_records": sorted({p.record for p in test}),
        "test_sliding_share": float(
            sum(p.sliding.sum() for p in test) / sum(p.sliding.size for p in test)
        ),
        "test_sliding_share_active": float(sum(p.sliding[p.active].sum() for p in test) / n_act),
        "median_slide_run_s": float(np.median(run_s)),
        "all_sticking": methods["all sticking"],
        "windows": [feat.window_name(w) for w in windows],
        "combos": [f"{c} {r}" for c, r in combos],
        "per_window": per_window,
        "relieff": {"weights": weights, "mean": mean_w, "ranking": ranking},
        "slide_weight_sweep": sweep,
        "methods": methods,
        "seed_reference": SEED_REFERENCE,
        "seed": SEED,
        "jobs": args.jobs,
        "runtime_s": time.perf_counter() - t0,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(_jsonable(res), indent=1) + "\n")
    _write_md(res, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.md')} in {res['runtime_s']:.0f} s")


if __name__ == "__main__":
    main()
